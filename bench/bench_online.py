"""A system learned purely online: `init`, serve, post a random policy's transitions.

No offline training: `safety-estimator init --system tank` writes an untrained
estimator, `python -m service` serves it on a free loopback port, and a random
policy's transitions of the tank (three actions, exact truth) are posted in
batches. Once the learner has consumed them, the mask over HTTP (`POST
/v1/masks` at the served threshold) is scored against the exact truth: IoU,
precision and recall of the blocked (state, action) pairs, and the leak rate.
Writes docs/BENCH_ONLINE.md.

    python bench/bench_online.py --transitions 40000
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from service.client import SafetyClient, transition
from service.testing import ServerProcess
from trainer.closed_loop import boundary_safety
from trainer.envs.tank import TankParams, TankVector
from trainer.groundtruth import blocked_accuracy
from trainer.registry import load_system
from trainer.stats import fixed

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "bench-online-token"
TRAINING_TAU = -0.5
"""The trainer's default training threshold, at which the learned set is scored."""


def random_transitions(n: int, seed: int) -> list[dict]:
    """n transitions of a uniformly random policy on the tank (64 tanks in parallel)."""
    spec = load_system("tank").spec
    env = TankVector(list(range(seed, seed + 64)), TankParams(), spec.monitor)
    rng = np.random.default_rng(seed)
    names = spec.monitor.locations
    out: list[dict] = []
    while len(out) < n:
        s, loc = env.states.copy(), env.locations.copy()
        a = rng.integers(0, spec.n_actions, size=env.n)
        step = env.step(a)
        out += [transition(s[k].tolist(), names[loc[k]], int(a[k]),
                           step["next_states"][k].tolist(), names[step["next_locations"][k]])
                for k in range(env.n)]
        env.reset(step["terminated"] | step["truncated"])
    return out[:n]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--transitions", type=int, default=40_000)
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--updates-per-transition", type=float, default=3.0,
                   help="the learner setting (the offline trainer's est_updates default)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "BENCH_ONLINE.md")
    args = p.parse_args()
    system = load_system("tank")
    truth = system.truth()
    with tempfile.TemporaryDirectory() as tmp:
        ck = Path(tmp) / "tank-init.safetensors"
        subprocess.run([sys.executable, "-m", "service.cli", "init", "--system", "tank",
                        "--out", str(ck)], check=True, stdout=subprocess.DEVNULL)
        server = ServerProcess(ck, Path(tmp) / "data",
                               env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN}).start()
        try:
            with SafetyClient(server.url, token=TOKEN) as client:
                # Scored at the training threshold (a request may override the served one,
                # which for an untrained `init` blocks every action until calibrated).
                before = client.masks(truth.states, "Normal", threshold=TRAINING_TAU)
                client.control_learner(updates_per_transition=args.updates_per_transition)
                items = random_transitions(args.transitions, seed=0)
                t0 = time.perf_counter()
                t_post = 0.0
                for i in range(0, len(items), args.batch):
                    t1 = time.perf_counter()
                    client.post_transitions(items[i:i + args.batch], batch_id=f"b{i}")
                    t_post += time.perf_counter() - t1
                    # A controller streams while the learner keeps up: wait for the owed
                    # updates (the service caps them, so a burst would drop some).
                    deadline = time.monotonic() + 300
                    while time.monotonic() < deadline:
                        st = client.learner()
                        if st["transitions_seen"] >= i + args.batch and \
                                st["pending_updates"] == 0:
                            break
                        time.sleep(0.05)
                t_learn = time.perf_counter() - t0
                client.control_learner(publish_every=1)  # publish the last updates now
                time.sleep(1.0)
                st, model = client.learner(), client.model()
                after = client.masks(truth.states, "Normal", threshold=TRAINING_TAU)
        finally:
            server.stop()
    rows = []
    for name, doc in (("untrained (init)", before), ("after the posts", after)):
        blocked = doc["mask"] == 0
        acc = blocked_accuracy(blocked, truth.blocked)
        leak = boundary_safety(doc["safety"].astype(np.float32), truth, doc["threshold"])
        rows.append(f"| {name} | {acc.iou:.3f} | {acc.precision:.3f} | {acc.recall:.3f} | "
                    f"{fixed(leak.leak_rate, 4)} | {leak.over_blocking:.3f} |")
    lines = [
        "# A system learned purely online (the tank)",
        "",
        "Written by `python bench/bench_online.py` (see its docstring): `safety-estimator "
        "init --system tank`, `python -m service` on a loopback port, then "
        f"{len(items):,} transitions of a uniformly random policy posted in batches of "
        f"{args.batch}, each once the learner had caught up; the learner ran with the "
        f"service's default settings but {args.updates_per_transition:g} updates per "
        "transition. Scored over "
        f"HTTP (`POST /v1/masks` with threshold {after['threshold']}, the training threshold; "
        "`init` serves 1.0, every action blocked, until calibrated) against the exact "
        f"truth: {truth.states.shape[0]} states x 3 actions, {int(truth.blocked.sum())} truly "
        "blocked pairs.",
        "",
        "| model | IoU | precision | recall | leak rate | over-blocking |",
        "| --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
        f"Learner: {st['transitions_seen']:,} transitions consumed, {st['updates']:,} updates, "
        f"model version {model['version']}. Posting took {t_post:.1f} s, posting and learning "
        f"{t_learn:.1f} s. Calibrate a learned estimator before deploying it as a shield "
        "(`safety-estimator calibrate`).",
        "",
    ]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
