"""Environment steps per second: the batched trainer against a plain one-seed loop.

Four measurements, each a fixed step budget (`learning_starts` warm-up steps,
then `--steps` steps with one estimator and one controller update each, as in
Algorithm 1; the estimator starts at `est_learning_starts`, as in the loop):

a. plain loop: the straightforward un-batched implementation of Algorithm 1
   for one seed, written here on purpose: the Gymnasium `InversePendulumEnv`,
   one `torch.nn.Sequential` MLP each for the controller and the estimator,
   `torch.optim.Adam`, numpy replay buffers, one update of each per step.
   Same sizes, learning rates and batch sizes as `TrainConfig`. The floor.
b. `trainer.loop.train` with 1 member (double buffer).
c. `trainer.loop.train` with 30 members (10 per variant) in one process.
d. `trainer.parallel.train_parallel` with the same 30 members over 2 workers.

(a)-(c) run in this process with one torch thread, so they compare code on
one core; (d) uses the machine (one process per core) and includes process
start-up. Member-steps/s = members x environment steps / wall time.

    python bench/bench_training.py            # writes docs/BENCH_TRAINING.md
    python bench/bench_training.py --steps 1000 --no-write   # quicker, print only
    python bench/bench_training.py --json after.json --before before.json
        # also a before/after table; before.json from an earlier --json run of this script

Takes about two minutes on the 2-core machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trainer.envs.pendulum import InversePendulumEnv
from trainer.estimator import bounded_q_target
from trainer.loop import VARIANTS, Member, TrainConfig, epsilon_at, train
from trainer.parallel import train_parallel
from trainer.system import pendulum_spec

ROOT = Path(__file__).resolve().parent.parent


def _mlp(sizes: list[int], activation: type[nn.Module], out_tanh: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(activation())
    if out_tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class _Ring:
    """A plain numpy FIFO replay buffer of one seed."""

    def __init__(self, capacity: int, width: int) -> None:
        self.data = np.zeros((capacity, width), dtype=np.float32)
        self.capacity, self.pos, self.size = capacity, 0, 0

    def add(self, row: np.ndarray) -> None:
        self.data[self.pos] = row
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.data[rng.integers(0, self.size, size=n)]


def plain_loop(cfg: TrainConfig, seed: int, total_steps: int) -> tuple[int, float]:
    """Algorithm 1 (double buffer) for one seed, one step at a time. Returns (steps, wall_s)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    spec = pendulum_spec()
    monitor = spec.monitor
    scales = spec.scales().astype(np.float32)
    n_a = spec.n_actions
    acts = {"relu": nn.ReLU, "tanh": nn.Tanh}
    q = _mlp([spec.n_state, *cfg.dqn_hidden, n_a], nn.ReLU, out_tanh=False)
    target = copy.deepcopy(q)
    est = _mlp([spec.input_dim, *cfg.est_hidden, n_a], acts[cfg.est_activation], out_tanh=True)
    opt_q = torch.optim.Adam(q.parameters(), lr=cfg.dqn_lr)
    opt_e = torch.optim.Adam(est.parameters(), lr=cfg.est_lr)
    # Controller replay: s(2) a r s'(2) terminated; estimator: x(in) a g x'(in).
    replay = _Ring(cfg.dqn_buffer, 7)
    u_s = _Ring(cfg.est_buffer, 2 * spec.input_dim + 2)
    u_v = _Ring(cfg.est_buffer, 2 * spec.input_dim + 2)
    d_in = spec.input_dim

    def encode(s: np.ndarray, loc: int) -> np.ndarray:
        x = np.zeros(d_in, dtype=np.float32)
        x[: spec.n_state] = s / scales
        x[spec.n_state + loc] = 1.0
        return x

    env = InversePendulumEnv(cfg.pendulum, monitor)
    obs, info = env.reset(seed=seed)
    loc = monitor.index(info["location"])
    episode = 0
    t0 = time.perf_counter()
    for step in range(1, total_steps + 1):
        eps = float(epsilon_at(np.array([episode]), cfg)[0])
        x = encode(obs, loc)
        with torch.no_grad():
            qv = q(torch.from_numpy(obs / scales)).numpy()
            safety = est(torch.from_numpy(x)).numpy()
        allowed = safety > cfg.mask_threshold
        if not allowed.any():
            a = int(np.argmax(qv))
        elif rng.random() < eps:
            a = int(rng.choice(np.flatnonzero(allowed)))
        else:
            a = int(np.argmax(np.where(allowed, qv, -np.inf)))
        obs2, r, term, trunc, info2 = env.step(a)
        loc2 = monitor.index(info2["location"])
        g = float(info2["output"])
        replay.add(np.concatenate([obs, [a, r], obs2, [float(term)]]))
        row = np.concatenate([x, [a, g], encode(obs2, loc2)])
        (u_v if g < 0 else u_s).add(row)

        if step >= cfg.est_learning_starts and step % cfg.train_every == 0:
            # Estimator: half from U_s, half from U_v (all from U_s while U_v is empty).
            half = cfg.est_batch // 2
            parts = [u_s.sample(cfg.est_batch - half if u_v.size else cfg.est_batch, rng)]
            if u_v.size:
                parts.append(u_v.sample(half, rng))
            b = torch.from_numpy(np.concatenate(parts))
            xs, ab, gb, xn = b[:, :d_in], b[:, d_in].long(), b[:, d_in + 1], b[:, d_in + 2:]
            pred = est(xs).gather(1, ab.unsqueeze(1)).squeeze(1)
            with torch.no_grad():
                tgt = bounded_q_target(gb, est(xn))
            loss = ((pred - tgt) ** 2).mean()
            opt_e.zero_grad()
            loss.backward()
            opt_e.step()
        if step >= cfg.learning_starts and step % cfg.train_every == 0:
            # Controller: eq. 6-8 with a target network.
            b = torch.from_numpy(replay.sample(cfg.dqn_batch, rng))
            s, ab, rb, s2, done = b[:, 0:2], b[:, 2].long(), b[:, 3], b[:, 4:6], b[:, 6]
            scl = torch.from_numpy(scales)
            pred = q(s / scl).gather(1, ab.unsqueeze(1)).squeeze(1)
            with torch.no_grad():
                tgt = rb + cfg.gamma * (1.0 - done) * target(s2 / scl).max(dim=1).values
            loss = F.smooth_l1_loss(pred, tgt) if cfg.huber else ((pred - tgt) ** 2).mean()
            opt_q.zero_grad()
            loss.backward()
            opt_q.step()
        if step % cfg.target_period == 0:
            target.load_state_dict(q.state_dict())
        obs, loc = obs2, loc2
        if term or trunc:
            obs, info = env.reset()
            loc = monitor.index(info["location"])
            episode += 1
    return total_steps, time.perf_counter() - t0


def _members(n: int) -> list[Member]:
    return [Member(VARIANTS[i % len(VARIANTS)], i // len(VARIANTS)) for i in range(n)]


def run(steps: int, repeats: int, workers: int, base: TrainConfig | None = None
        ) -> list[dict]:
    """All four measurements; the best of `repeats` (the machine may be shared)."""
    base = base or TrainConfig()
    total = base.learning_starts + steps
    cfg = replace(base, episodes=10**9, max_steps=total)
    torch.set_num_threads(1)
    rows = []

    def best(fn) -> float:
        return min(fn() for _ in range(repeats))

    wall = best(lambda: plain_loop(cfg, 0, total)[1])
    rows.append({"name": "a. plain one-seed loop (gymnasium env, nn.Sequential, torch Adam)",
                 "members": 1, "steps": total, "wall_s": wall})
    for n, tag in ((1, "b"), (30, "c")):
        ms = [Member("double", 0)] if n == 1 else _members(n)
        wall = best(lambda ms=ms: train(cfg, ms).wall_s)
        rows.append({"name": f"{tag}. trainer.loop.train, {n} member{'s' if n > 1 else ''}, "
                             "1 process", "members": n, "steps": total, "wall_s": wall})
    wall = best(lambda: train_parallel(cfg, _members(30), workers=workers).wall_s)
    rows.append({"name": f"d. trainer.parallel.train_parallel, 30 members, {workers} workers",
                 "members": 30, "steps": total, "wall_s": wall})
    floor = rows[0]["members"] * rows[0]["steps"] / rows[0]["wall_s"]
    for r in rows:
        r["member_steps_per_s"] = r["members"] * r["steps"] / r["wall_s"]
        r["ratio_vs_plain"] = r["member_steps_per_s"] / floor
    return rows


def _reading(rows: list[dict]) -> str:
    """What the numbers say, computed from them (rows a-d in order)."""
    a, b, c, d = rows
    return (
        f"Reading: one batched step for 30 members costs {c['wall_s'] / b['wall_s']:.1f}x one "
        f"step for 1 member, so 30 members in one process give {c['ratio_vs_plain']:.1f}x the "
        f"member-steps/s of the plain loop (the step cost is Python and torch dispatch "
        f"overhead, which the members share, more than arithmetic). At 1 member the batched "
        f"trainer runs at {b['ratio_vs_plain']:.1f}x the plain loop. Two worker processes "
        f"give {d['member_steps_per_s'] / c['member_steps_per_s']:.2f}x the single process "
        "here, start-up included; over a full 500-episode run the start-up is amortised "
        "(see the default run's member-steps/s in docs/RESULTS.md)."
    )


def _before_after(rows: list[dict], before: dict) -> list[str]:
    """Rows of a before/after table: member-steps/s of each row and after / before."""
    old = {r["name"][:2]: r for r in before["rows"]}
    lines = [
        "",
        f"Before/after (before: {before.get('label', 'an earlier run')}; both runs of this "
        "script, back to back on the same machine):",
        "",
        "| run | before member-steps/s | after member-steps/s | after / before |",
        "| --- | ---: | ---: | ---: |",
    ]
    for r in rows:
        b = old.get(r["name"][:2])
        if b is None:
            continue
        lines.append(f"| {r['name']} | {b['member_steps_per_s']:,.0f} | "
                     f"{r['member_steps_per_s']:,.0f} | "
                     f"{r['member_steps_per_s'] / b['member_steps_per_s']:.2f} |")
    return lines


def render(rows: list[dict], steps: int, repeats: int, command: str,
           before: dict | None = None) -> str:
    cfg = TrainConfig()
    load = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    lines = [
        "# Training throughput: batched members vs a plain one-seed loop",
        "",
        "Written by `bench/bench_training.py`; regenerate with:",
        "",
        "```",
        command,
        "```",
        "",
        f"Each row runs Algorithm 1 for {cfg.learning_starts} warm-up steps (the estimator "
        f"learns from step {cfg.est_learning_starts}) plus {steps} steps with one estimator "
        "and one controller update per step (the network sizes, batches "
        f"and learning rates of `TrainConfig`: controller {cfg.dqn_hidden}, estimator "
        f"{cfg.est_hidden}, batches {cfg.dqn_batch}/{cfg.est_batch}). Rows a-c use one torch "
        "thread in one process; row d spreads the members over one process per core and "
        f"includes their start-up. Best of {repeats} repeat(s). Member-steps/s = members x "
        "environment steps / wall time.",
        "",
        "| run | members | wall [s] | member-steps/s | vs plain loop |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(f"| {r['name']} | {r['members']} | {r['wall_s']:.1f} | "
                     f"{r['member_steps_per_s']:,.0f} | {r['ratio_vs_plain']:.1f}x |")
    lines += [
        "",
        f"Machine: {os.cpu_count()} cores, {platform.platform()}, Python "
        f"{platform.python_version()}, torch {torch.__version__}; load average after the run "
        f"{load} (the machine is shared, so absolute numbers are noisy; ratios less so).",
        "",
        _reading(rows),
    ]
    if before is not None:
        lines += _before_after(rows, before)
    return "\n".join(lines) + "\n"


def _shown(arg: str, root: Path) -> str:
    if not arg.startswith("/"):
        return arg
    path = Path(arg).resolve()
    return str(path.relative_to(root)) if path.is_relative_to(root) else path.name


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=6000, help="steps after learning_starts")
    p.add_argument("--repeats", type=int, default=1, help="best of this many runs per row")
    p.add_argument("--workers", type=int, default=2, help="processes of row d")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "BENCH_TRAINING.md")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("--json", type=Path, help="also write the rows here (a later --before)")
    p.add_argument("--label", default="", help="what this run measures (stored in --json)")
    p.add_argument("--before", type=Path, help="--json of an earlier run: add a before/after "
                                               "table")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="a TrainConfig field for rows b-d, e.g. "
                                             "--set est_updates=1 (as `train --set`)")
    args = p.parse_args(argv)
    before = json.loads(args.before.read_text()) if args.before else None
    base = None
    if args.overrides:
        try:  # the tree under test may predate the move (bench/before_after.py runs old trees)
            from trainer.loop import apply_overrides
        except ImportError:
            from trainer.experiment import apply_overrides  # type: ignore[attr-defined,no-redef]

        base = apply_overrides(TrainConfig(), args.overrides)
    rows = run(args.steps, args.repeats, args.workers, base)
    if args.json:
        args.json.write_text(json.dumps({"label": args.label, "steps": args.steps,
                                         "rows": rows}, indent=2))
    given = argv if argv is not None else sys.argv[1:]
    # Paths inside the repository are written relative to it, others by name only, so the
    # doc never carries a machine path.
    root = Path(__file__).resolve().parent.parent
    shown = [_shown(a, root) for a in given]
    command = shlex.join(["python", "bench/bench_training.py", *shown])
    text = render(rows, args.steps, args.repeats, command, before)
    print(text)
    if not args.no_write:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
