"""MaskablePPO on the pendulum: falls and steps/s without the shield, in process, over HTTP.

Runs `examples/maskable_ppo.py`'s three runs (the same MaskablePPO budget and seed)
side by side: no wrapper; `SafetyMask` on `load_estimator()`; `SafetyMask` asking
`python -m service` (the bundled checkpoint, default settings, a free loopback
port) with one `POST /v1/masks` per step. Needs the `sb3` extra. Writes
docs/BENCH_MASKABLE.md.

    python bench/bench_maskable.py --steps 20000
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from types import ModuleType

from service.client import SafetyClient
from service.shield import ServiceMaskSource
from service.testing import ServerProcess, load_script
from trainer import EstimatorSource, default_checkpoint_path, load_estimator

ROOT = Path(__file__).resolve().parent.parent


def _example() -> ModuleType:
    return load_script(ROOT / "examples" / "maskable_ppo.py")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "BENCH_MASKABLE.md")
    args = p.parse_args()
    example = _example()
    est = load_estimator()
    results = {}
    results["no wrapper"] = example.run(None, args.steps, args.seed)
    results["SafetyMask, in process"] = example.run(EstimatorSource(est), args.steps, args.seed)
    with tempfile.TemporaryDirectory() as tmp, \
            ServerProcess(default_checkpoint_path(), Path(tmp) / "data").start() as server, \
            SafetyClient(server.url) as client:
        results["SafetyMask, over HTTP"] = example.run(ServiceMaskSource(client), args.steps,
                                                       args.seed)
    base = results["no wrapper"]["steps_per_s"]
    lines = [
        "# MaskablePPO under the shield",
        "",
        "Written by `python bench/bench_maskable.py` (see its docstring; the `sb3` extra). "
        f"sb3-contrib's MaskablePPO, {args.steps:,} environment steps, seed {args.seed}, on "
        "the inverse pendulum; the shield is the bundled checkpoint at its served threshold "
        f"{est.threshold} and margin {est.margin}. Falls are episodes ended by the monitor's "
        "-1, counted while learning.",
        "",
        "| run | falls | episodes | steps/s | vs no wrapper |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, r in results.items():
        lines.append(f"| {name} | {r['falls']} | {r['episodes']} | {r['steps_per_s']:.0f} | "
                     f"{r['steps_per_s'] / base:.2f}x |")
    lines.append("")
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
