"""Training speed of each variant (dqn, single, double) in environment steps per second.

One member per run, one torch thread, the defaults of `TrainConfig`, a fixed
budget of environment steps after the estimator and the controller have both
started learning; all three variants measured in the same run, in turn,
best of `--repeats`. The floor is a bare pendulum + monitor step of the same
vectorised environment (no learning), so the ratio says what learning costs.
Writes docs/BENCH_VARIANTS.md.

    python bench/bench_variants.py [--steps 3000] [--repeats 2]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from trainer.envs.pendulum import VectorPendulum
from trainer.loop import VARIANTS, Member, TrainConfig, train

OUT = Path(__file__).resolve().parent.parent / "docs" / "BENCH_VARIANTS.md"


def env_floor(steps: int) -> float:
    """Steps/s of the vectorised pendulum and monitor alone (1 member, random actions)."""
    env = VectorPendulum([0])
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 2, size=(steps, 1))
    t0 = time.perf_counter()
    for a in actions:
        out = env.step(a)
        done = out["terminated"] | out["truncated"]
        if done.any():
            env.reset(done)
    return steps / (time.perf_counter() - t0)


def variant_rate(variant: str, steps: int) -> float:
    base = TrainConfig()
    warm = max(base.learning_starts, base.est_learning_starts)
    cfg = replace(base, max_steps=warm + steps, episodes=10**6)
    # Time only the learning phase: run the warm-up once, then the full budget, and subtract.
    t_warm = train(replace(cfg, max_steps=warm), [Member(variant, 0)]).wall_s
    result = train(cfg, [Member(variant, 0)])
    return steps / max(1e-9, result.wall_s - t_warm)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    floor = max(env_floor(args.steps) for _ in range(args.repeats))
    rates = {v: max(variant_rate(v, args.steps) for _ in range(args.repeats)) for v in VARIANTS}
    rows = [f"| environment only (floor) | {floor:,.0f} | 1.00 |"]
    rows += [f"| {v} | {r:,.0f} | {r / floor:.3f} |" for v, r in rates.items()]
    load = os.getloadavg()
    text = "\n".join([
        "# Training speed per variant",
        "",
        "Written by `bench/bench_variants.py`; regenerate with "
        f"`python bench/bench_variants.py --steps {args.steps} --repeats {args.repeats}`.",
        "",
        f"One member, one torch thread, `TrainConfig` defaults; {args.steps} environment steps "
        "timed after both networks started learning (one estimator and one controller update "
        f"per step); best of {args.repeats}. The floor is the same vectorised pendulum + "
        "monitor stepped with random actions and no learning.",
        "",
        "| run | env steps/s | vs floor |",
        "| --- | ---: | ---: |",
        *rows,
        "",
        f"{dt.date.today().isoformat()}, {os.cpu_count()} cores, {platform.platform()}, "
        f"Python {platform.python_version()}, torch {torch.__version__}; load average after "
        f"the run {load[0]:.1f} (a shared machine: absolute numbers are noisy).",
        "",
        "All three variants run the same computation (the dqn variant's estimator watches "
        "without masking), so their speeds differ only by noise; the batched trainer's "
        "speed-up over a one-seed loop is in `docs/BENCH_TRAINING.md`.",
        "",
    ])
    OUT.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
