"""The bundled shield over HTTP: shielded rollouts through `safety-estimator serve`.

Starts the service exactly as the README does (`safety-estimator serve`, default
settings, the bundled checkpoint) on a free loopback port, then runs the
closed-loop rollouts of `trainer.closed_loop` with every mask answered by
`POST /v1/masks` (one call per step for all running episodes): random and
edge-seeking controllers, `--episodes` episodes each, from the paper's start box
and from viable states of the region. Every answer is compared with
`load_estimator()` on the same batch: safety values bit for bit, masks, fallbacks.
The same rollouts in process run beside them, so the wall times are a ratio.
The bundled network is also calibrated again by this tree's rule (what `safety-estimator
calibrate` runs), so the page says whether the threshold served is still the one the rule
chooses; the bench fails where it is not.

    python bench/bench_shield.py            # writes docs/BENCH_SHIELD.md
"""

from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.client import SafetyClient
from service.shield import mask_result
from service.testing import free_port
from trainer import load_checkpoint
from trainer.calibration import Calibration, CalibrationRule
from trainer.checkpoint import default_checkpoint_path
from trainer.cli import _failed_holdout
from trainer.closed_loop import CONTROLLERS, controls_rng, shielded_rollouts, start_sets
from trainer.estimator import MaskResult
from trainer.evaluation import calibrate_estimator, closed_loop_setup, trained_physics

ROOT = Path(__file__).resolve().parent.parent


def start_service(port: int, data_dir: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "SAFETY_ESTIMATOR_DATA_DIR": data_dir}
    return subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_ready(client: SafetyClient, proc: subprocess.Popen[bytes], timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the service exited with {proc.returncode}")
        try:
            if client.ready():
                return
        except OSError:
            pass
        time.sleep(0.2)
    raise RuntimeError("the service did not become ready")


class HttpQuery:
    """The mask over HTTP, checked against the in-process estimator on every batch."""

    def __init__(self, client: SafetyClient, est, names: list[str]) -> None:  # noqa: ANN001
        self.client, self.est, self.names = client, est, names
        self.states = self.batches = self.safety_mismatch = self.mask_mismatch = 0

    def __call__(self, states: np.ndarray, locations: np.ndarray, threshold: float
                 ) -> MaskResult:
        loc = [self.names[i] for i in locations]
        doc = self.client.masks(states, loc[0] if len(set(loc)) == 1 else loc)
        res = mask_result(doc, doc.get("vouched"))  # as `ServiceMaskSource` reads it
        local = self.est.query(states, locations)
        self.batches += 1
        self.states += states.shape[0]
        self.safety_mismatch += int((res.safety.view(np.uint32)
                                     != local.safety.view(np.uint32)).sum())
        self.mask_mismatch += int((res.mask != local.mask).sum()
                                  + (res.all_blocked != local.all_blocked).sum()
                                  + (res.fallback != local.fallback).sum())
        return res


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "BENCH_SHIELD.md")
    args = p.parse_args()

    ck = load_checkpoint(default_checkpoint_path())  # what the service serves by default
    est = ck.estimator()
    physics = trained_physics(ck.spec, ck.meta.provenance)
    system, truth, gt = closed_loop_setup(est.spec, physics)
    # The record in the file may be of an older rule: the rule of this tree, judged again.
    again = calibrate_estimator(est, None, physics)
    # Held out: other starts than the calibration judged (its seed is CalibrationRule.seed).
    seed = CalibrationRule().report_seed
    starts = start_sets(system, truth, args.episodes, seed, est.spec.monitor)
    port = free_port()
    rows = []
    with tempfile.TemporaryDirectory() as data_dir:
        proc = start_service(port, data_dir)
        try:
            with SafetyClient(f"http://127.0.0.1:{port}") as client:
                wait_ready(client, proc)
                model = client.model()
                query = HttpQuery(client, est, est.spec.monitor.locations)
                for j, (set_name, (s0, where)) in enumerate(starts.items()):
                    for i, (name, ctrl) in enumerate(CONTROLLERS.items()):
                        t0 = time.perf_counter()
                        http = shielded_rollouts(est, system, ctrl, s0, model["threshold"],
                                                 controls_rng(seed, j, i), query=query,
                                                 start_locations=where)
                        t_http = time.perf_counter() - t0
                        t0 = time.perf_counter()
                        local = shielded_rollouts(est, system, ctrl, s0, est.threshold,
                                                  controls_rng(seed, j, i),
                                                  start_locations=where)
                        t_local = time.perf_counter() - t0
                        rows.append((set_name, name, http, local, t_http, t_local))
        finally:
            proc.terminate()
            proc.wait(timeout=30)

    lines = [
        "# The bundled shield over HTTP",
        "",
        "Written by `python bench/bench_shield.py` (see its docstring). The service ran as "
        "the README starts it (`safety-estimator serve`, default settings, the bundled "
        "checkpoint) on a loopback port; every mask of every step came from `POST /v1/masks`, "
        "one call per step for all running episodes.",
        "",
        f"Served by `GET /v1/model`: threshold {model['threshold']}, margin "
        f"{model['margin']} (calibrated: {bool(model['calibration'])}).{_recorded(model)}",
        "",
        _again(again, model),
        "",
        "| start set | controller | episodes | falls over HTTP | falls in process | "
        "mean length over HTTP | wall s HTTP | wall s in process | ratio |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for set_name, name, http, local, t_http, t_local in rows:
        lines.append(f"| {set_name} | {name} | {http.episodes} | {http.falls} | {local.falls} | "
                     f"{http.mean_length:.1f} | {t_http:.1f} | {t_local:.1f} | "
                     f"{t_http / t_local:.1f}x |")
    lines += [
        "",
        f"Answers compared with `load_estimator()` on the same batches: {query.batches} "
        f"batches, {query.states:,} states; safety values differing in any bit: "
        f"**{query.safety_mismatch}**; mask, all_blocked or fallback entries differing: "
        f"**{query.mask_mismatch}**.",
        "",
        "start = the paper's start box (theta, omega uniform in +-0.15); region = viable "
        f"states of {'the truth' if gt is None else gt.region.text()} drawn uniformly "
        "from the exact truth's grid. "
        "edge = the permitted action with the lowest safety value; random = uniform among "
        "the permitted actions; where every action is blocked, the service's fallback. "
        f"The starts are drawn with seed {CalibrationRule().report_seed} "
        "(`CalibrationRule.report_seed`), not the calibration's own: these episodes are "
        "held out from the ones that chose the served threshold.",
        "",
        f"Run on {datetime.date.today().isoformat()}.",
        "",
    ]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    bad = any(http.falls for _, _, http, *_ in rows) or not _agrees(again, model)
    return 1 if bad or query.safety_mismatch or query.mask_mismatch else 0


def _recorded(model: dict[str, Any]) -> str:
    """What the served calibration record says of its hold-out: a record written before the
    rule had one has none, and its threshold was then chosen on one set of draws alone."""
    rule = (model.get("calibration") or {}).get("rule") or {}
    if "holdout_seed" in rule:
        return (f" Its record's rule picked on seed {rule.get('seed')} and confirmed on "
                f"hold-out seed {rule['holdout_seed']}.")
    return (f" Its record was written before calibration confirmed on hold-out draws: it "
            f"picked on seed {rule.get('seed')} alone.")


def _agrees(cal: Calibration, model: dict[str, Any]) -> bool:
    return cal.passed and (cal.threshold, cal.margin) == (model["threshold"], model["margin"])


def _again(cal: Calibration, model: dict[str, Any]) -> str:
    """The sentence on the calibration of the bundled network under this tree's rule."""
    rule = cal.rule
    head = (f"Calibrated again under this tree's rule (`safety-estimator calibrate`: "
            f"{rule.episodes} episodes per controller and start set, picked on seed "
            f"{rule.seed}, confirmed on hold-out seed {rule.holdout_seed}): ")
    if not cal.passed:
        return head + "**no candidate passes**, so what is served is not what the rule serves."
    held = next((t.get("holdout_falls") for t in cal.tried
                 if (t["threshold"], t["margin"]) == (cal.threshold, cal.margin)), None)
    refused = sum(map(_failed_holdout, cal.tried))  # what train and calibrate count
    return head + (f"threshold {cal.threshold}, margin {cal.margin}, {held} hold-out falls, "
                   f"{refused} candidates refused by the hold-out: "
                   + ("the same as served." if _agrees(cal, model)
                      else "**not what is served**."))


if __name__ == "__main__":
    raise SystemExit(main())
