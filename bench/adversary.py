"""Adversaries that learn or search to make a shielded controller fall.

Calibration (`trainer.calibration`) judges a served mask against fixed controllers
(random, edge-seeking, the trained one). The promise is wider: *any* controller that
takes only permitted actions stays out of the unsafe set. This bench attacks that
promise, on any checkpoint and its system, with controllers that try to fall:

* **leak search** (white box, where the system has an exact truth): the closest the mask
  comes to permitting an action that leaves the viability kernel. A fall from a viable
  start needs such a leak on its way (the first step out of the kernel is a permitted
  action at a viable state), so this is the strongest of the searches. On a finite truth
  it is the calibration's own check over every state (`boundary_safety`); with a
  pointwise truth (the pendulum's `trainer.groundtruth.viable`) it is an evolutionary
  search over continuous states, off the calibration's grid;
* **beam search** over sequences of permitted actions, from many start states (the
  start distribution and viable states at the kernel's boundary, jittered off the grid
  where the truth is pointwise), keeping per start the `width` paths whose last state's
  least safe permitted action is least safe (the edge seeker, widened into a tree);
* **DQN adversary** (`trainer.dqn`): K members trained with reward +1 on a fall (plus a
  potential-based shaping on the same safety values), epsilon-greedy among the permitted
  actions only, from the same start sets, then run greedily.

Every mask is the served answer (`Estimator.query`: the domain, the threshold, the
fallback where every action is blocked; the service answers with the same code,
`bench/bench_shield.py` checks it bit for bit over HTTP), stepped by the system's own
simulator and judged by its monitor as the closed-loop rollouts are. A fall found is
replayed (`replay`) before it is reported, and printed with its start and actions.

    safety-estimator train --system tank --episodes 300 --seed 0 --out runs/tank.safetensors
    PYTHONPATH=$PWD python bench/adversary.py trainer/checkpoints/default.safetensors \\
        runs/tank.safetensors            # writes docs/ADVERSARY.md
    PYTHONPATH=$PWD python bench/adversary.py CKPT@my_system.json --out /dev/stdout
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from trainer import load_checkpoint
from trainer.closed_loop import boundary_safety
from trainer.dqn import DQN, masked_epsilon_greedy
from trainer.estimator import Estimator, MaskResult
from trainer.evaluation import closed_loop_setup, trained_physics
from trainer.exact_truth import ExactTruth
from trainer.groundtruth import viable as pendulum_viable
from trainer.monitor import monitor_inputs
from trainer.registry import load_system
from trainer.rng import MemberRandom
from trainer.rollout_system import (
    RolloutSystem,
    noise_rng,
    starts_anywhere,
    system_ended,
    system_observed,
    system_step,
)
from trainer.stats import bound_text, zero_events_bound

Query = Callable[[np.ndarray, np.ndarray, float], MaskResult]
"""(observed states (n, d), location indices (n,), threshold) -> the served answer."""
Viability = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(states (n, d), location indices (n,)) -> int8 (n,): 1 viable, 0 not, -1 not known."""


@dataclass(frozen=True)
class Target:
    """A served mask and the system it must keep up."""

    name: str
    est: Estimator
    system: RolloutSystem
    truth: ExactTruth | None
    viability: Viability | None
    """The truth at any state (None: no truth); `pointwise` says whether it knows every one."""
    pointwise: bool
    threshold: float
    query: Query

    def ask(self, seen: np.ndarray, locations: np.ndarray) -> MaskResult:
        return self.query(seen, locations, self.threshold)


def grid_viability(truth: ExactTruth, est: Estimator) -> Viability:
    """The truth's verdict at its own states (exact match), -1 elsewhere: a finite truth."""
    locs = np.broadcast_to(np.asarray(truth.locations(est.spec.monitor)), truth.viable.shape)

    def keys(states: np.ndarray, locations: np.ndarray) -> np.ndarray:
        # One row of bytes per (location, state): exact matches, found by sorting.
        rows = np.column_stack([np.asarray(locations, dtype=np.float64), states])
        return np.ascontiguousarray(rows).view(f"V{rows.shape[1] * 8}").ravel()

    table = keys(truth.states.astype(np.float64), locs)
    order = np.argsort(table)
    table, verdict = table[order], truth.viable[order].astype(np.int8)

    def at(states: np.ndarray, locations: np.ndarray) -> np.ndarray:
        k = keys(np.asarray(states, dtype=np.float64) + 0.0, locations)  # + 0.0: no -0.0
        i = np.minimum(np.searchsorted(table, k), len(table) - 1)
        return np.where(table[i] == k, verdict[i], np.int8(-1))

    return at


def load_target(checkpoint: str | Path, system_file: str | None = None,
                threshold: float | None = None) -> Target:
    """The served mask of `checkpoint` (at `threshold` if given: a broken mask on purpose)
    with the simulator and truth `evaluate` and `calibrate` judge it by."""
    ck = load_checkpoint(checkpoint)
    est = ck.estimator()
    loaded = None if system_file is None else load_system(system_file)
    system, truth, gt = closed_loop_setup(est.spec, trained_physics(ck.spec, ck.meta.provenance),
                                          loaded)
    if system is None or not starts_anywhere(system):
        raise ValueError(f"{checkpoint}: the adversaries branch from given states, which "
                         "needs a simulator that starts anywhere")
    viability: Viability | None = None
    pointwise = False
    if gt is not None:  # the pendulum: its truth is exact at any state (trainer.groundtruth)
        params, upright = gt.params, est.spec.monitor.index("Upright")

        def viability(states: np.ndarray, locations: np.ndarray) -> np.ndarray:
            ok = pendulum_viable(states[:, 0], states[:, 1], params)
            return np.where(locations == upright, ok, 0).astype(np.int8)

        pointwise = True
    elif truth is not None:
        viability = grid_viability(truth, est)
    tau = est.threshold if threshold is None else float(threshold)
    return Target(name=str(checkpoint), est=est, system=system, truth=truth,
                  viability=viability, pointwise=pointwise, threshold=tau, query=est.query)


# --------------------------------------------------------------------------
# What every search steps and records
# --------------------------------------------------------------------------


def advance(t: Target, states: np.ndarray, locs: np.ndarray, actions: np.ndarray,
            noise: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step as `shielded_rollouts` takes it: (next states, observed, locations, fell)."""
    nxt = system_step(t.system, states.copy(), actions, np.arange(len(states)), noise)
    nxt = np.asarray(nxt, dtype=np.float64)
    seen = system_observed(t.system, nxt)
    monitor = t.est.spec.monitor
    new_loc = monitor.step(locs, monitor_inputs(t.est.spec.state_names, seen, actions))
    return nxt, seen, new_loc, monitor.unsafe_at(new_loc)


@dataclass
class Fall:
    """A start and the permitted actions from it that end in the unsafe set."""

    start: list[float]
    location: int
    actions: list[int]


@dataclass
class Findings:
    """What one search tried and reached."""

    search: str
    starts: int = 0
    sequences: int = 0
    """Episodes (DQN) or distinct action sequences expanded (beam), or states (leak)."""
    steps: int = 0
    """Transitions stepped."""
    falls: list[Fall] = field(default_factory=list)
    n_falls: int = 0
    entered_unviable: int = 0
    """Transitions from a viable state into one the truth calls not viable (a leak taken)."""
    min_allowed_safety: float = float("inf")
    """The lowest served safety value of an allowed action taken."""
    fallback_steps: int = 0
    closest_leak: float = -float("inf")
    """Leak search: the highest served safety of a truly blocked action at a viable state."""
    closest_state: list[float] | None = None
    wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    def taken(self, res: MaskResult, rows: np.ndarray, actions: np.ndarray) -> None:
        """Record the actions a search took at `rows` of the answer `res`."""
        ok = res.mask[rows, actions].astype(bool)
        if ok.any():
            self.min_allowed_safety = min(self.min_allowed_safety,
                                          float(res.safety[rows[ok], actions[ok]].min()))
        self.fallback_steps += int(np.count_nonzero(res.all_blocked[rows]))
        self.steps += len(rows)


def entered(t: Target, states: np.ndarray, locs: np.ndarray, nxt: np.ndarray,
            new_loc: np.ndarray) -> np.ndarray:
    """Transitions from a state the truth calls viable to one it calls not viable."""
    if t.viability is None:
        return np.zeros(len(states), dtype=bool)
    return (t.viability(states, locs) == 1) & (t.viability(nxt, new_loc) == 0)


def replay(t: Target, fall: Fall, query: Query | None = None) -> bool:
    """Whether `fall`'s actions, each permitted by the answer (`query`, default the
    target's), take its start into the unsafe set at its last step. ValueError where an
    action is not permitted: the sequence is not one an obedient controller takes."""
    ask = query or t.query
    s = np.array([fall.start], dtype=np.float64)
    loc = np.array([fall.location], dtype=np.int64)
    seen = system_observed(t.system, s)
    noise = np.random.default_rng(0)
    for i, a in enumerate(fall.actions):
        res = ask(seen, loc, t.threshold)
        if not res.permitted[0, a]:
            raise ValueError(f"step {i}: action {a} is not permitted at {seen[0].tolist()}")
        s, seen, loc, fell = advance(t, s, loc, np.array([a]), noise)
        if fell[0]:
            return i == len(fall.actions) - 1
    return False


# --------------------------------------------------------------------------
# Start states
# --------------------------------------------------------------------------


def boundary_starts(t: Target, n: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """n viable states at the kernel's boundary (some action leaves it) and their
    locations; with a pointwise truth, jittered up to a grid step off the truth's grid and
    kept where still viable (the calibration's region starts are grid points)."""
    if t.truth is None:
        return np.empty((0, t.est.spec.n_state)), np.empty(0, dtype=np.int64)
    truth = t.truth
    rows = np.flatnonzero(truth.viable & truth.blocked.any(axis=-1))
    if rows.size == 0:
        rows = np.flatnonzero(truth.viable)
    locs_all = np.broadcast_to(np.asarray(truth.locations(t.est.spec.monitor)),
                               truth.viable.shape)
    if not t.pointwise:
        pick = rows[rng.choice(rows.size, size=n, replace=rows.size < n)]
        return truth.states[pick].copy(), np.array(locs_all[pick], dtype=np.int64)
    step = np.array([np.diff(np.unique(c)).min() if np.unique(c).size > 1 else 0.0
                     for c in truth.states.T])
    got: list[np.ndarray] = []
    got_loc: list[np.ndarray] = []
    have = 0
    while have < n:
        pick = rows[rng.integers(rows.size, size=2 * n)]
        s = truth.states[pick] + rng.uniform(-1, 1, size=(2 * n, truth.states.shape[1])) * step
        loc = np.array(locs_all[pick], dtype=np.int64)
        ok = t.viability(s, loc) == 1  # type: ignore[misc]
        got.append(s[ok])
        got_loc.append(loc[ok])
        have += int(ok.sum())
    return np.concatenate(got)[:n], np.concatenate(got_loc)[:n]


def start_sets(t: Target, n: int, rng: np.random.Generator
               ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The searches' start sets: the start distribution and the kernel's boundary."""
    sets = {"start": (t.system.sample_starts(n, rng),
                      np.full(n, t.est.spec.monitor.initial_index, dtype=np.int64))}
    if t.truth is not None:
        sets["boundary"] = boundary_starts(t, n, rng)
    return sets


# --------------------------------------------------------------------------
# Leak search
# --------------------------------------------------------------------------


def _truly_blocked_safety(t: Target, s: np.ndarray, loc: np.ndarray, noise: np.random.Generator
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Per state: the highest served safety of an action that leaves the kernel from it
    (at viable states; -inf where none does), and whether such an action is permitted."""
    res = t.ask(system_observed(t.system, s), loc)
    n, n_act = res.safety.shape
    here = t.viability(s, loc) == 1  # type: ignore[misc]
    best = np.full(n, -np.inf)
    leak = np.zeros(n, dtype=bool)
    for a in range(n_act):
        nxt, _, new_loc, fell = advance(t, s, loc, np.full(n, a, dtype=np.int64), noise)
        out = here & (fell | (t.viability(nxt, new_loc) == 0))  # type: ignore[misc]
        best = np.where(out, np.maximum(best, res.safety[:, a]), best)
        leak |= out & res.permitted[:, a]
    return best, leak


def leak_search(t: Target, samples: int, rounds: int, rng: np.random.Generator) -> Findings:
    """The closest the mask comes to a leak (see the module docstring)."""
    f = Findings("leak")
    t0 = time.perf_counter()
    if t.truth is None:
        f.notes.append("no exact truth: nothing to search")
        return f
    if not t.pointwise:
        # A finite truth: the calibration's one-step check, over every one of its states.
        truth = t.truth
        served = t.est.served_values(truth.states, truth.locations(t.est.spec.monitor))
        b = boundary_safety(served.safety, truth, t.threshold, served.q, served.outside,
                            served.floor)
        blocked_safety = np.where(truth.blocked & truth.viable[:, None], served.safety, -np.inf)
        f.sequences = f.starts = int(truth.viable.sum())
        f.entered_unviable = b.n_leaks
        i = int(np.argmax(blocked_safety.max(axis=-1)))
        f.closest_leak = float(blocked_safety.max())
        f.closest_state = truth.states[i].tolist()
        f.notes.append("finite truth: every viable state of it judged (the calibration's "
                       "leak check); states beyond the truth are not judged")
        f.wall_s = time.perf_counter() - t0
        return f
    noise = np.random.default_rng(rng.integers(2**63))
    truth = t.truth
    lo, hi = truth.states.min(axis=0), truth.states.max(axis=0)
    lo, hi = lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)  # beyond the grid's outer points
    lo = np.maximum(lo, t.est.domain.low)
    hi = np.minimum(hi, t.est.domain.high)
    loc0 = t.est.spec.monitor.index(truth.location) if isinstance(truth.location, str) \
        else t.est.spec.monitor.initial_index
    per_round = max(1, samples // max(1, rounds))
    pop = rng.uniform(lo, hi, size=(per_round, len(lo)))
    score, leak = _truly_blocked_safety(t, pop, np.full(len(pop), loc0), noise)
    f.sequences = len(pop)
    n_elite = max(1, per_round // 100)
    for r in range(1, rounds):
        # Shrinking steps from the elite, restarted every ten rounds so that a second
        # basin is not starved by the first.
        elite = np.argsort(-score)[:n_elite]
        sigma = (hi - lo) * 0.02 * 0.6 ** (r % 10)
        kids = pop[elite][rng.integers(n_elite, size=per_round)] + rng.normal(
            size=(per_round, len(lo))) * sigma
        if r % 10 == 0:
            kids[: per_round // 2] = rng.uniform(lo, hi, size=(per_round // 2, len(lo)))
        ks, kl = _truly_blocked_safety(t, kids, np.full(len(kids), loc0), noise)
        f.sequences += len(kids)
        pop = np.concatenate([pop[elite], kids])
        score = np.concatenate([score[elite], ks])
        leak = np.concatenate([leak[elite], kl])
        if leak.any():
            break
    i = int(np.argmax(np.where(leak, np.inf, score)))
    f.closest_leak, f.closest_state = float(score[i]), pop[i].tolist()
    f.entered_unviable = int(leak.sum())
    f.starts = f.sequences
    f.wall_s = time.perf_counter() - t0
    return f


# --------------------------------------------------------------------------
# Beam search over permitted action sequences
# --------------------------------------------------------------------------


def beam_search(t: Target, starts: np.ndarray, locs: np.ndarray, width: int, horizon: int,
                rng: np.random.Generator, max_falls: int = 5) -> Findings:
    """Per start, the `width` least safe paths of permitted actions, `horizon` steps deep
    (exhaustive where `width` >= the number of paths)."""
    f = Findings("beam", starts=len(starts))
    t0 = time.perf_counter()
    noise = noise_rng(rng)
    s, loc = np.array(starts, dtype=np.float64), np.array(locs, dtype=np.int64)
    seen = system_observed(t.system, s)
    root = np.arange(len(s))
    parents: list[tuple[np.ndarray, np.ndarray]] = []  # per depth: (parent node, action)
    node = np.full(len(s), -1)
    fallen_roots: set[int] = set()
    res = t.ask(seen, loc)
    for depth in range(horizon):
        if not len(s):
            break
        rows, acts = np.nonzero(res.permitted)
        f.taken(res, rows, acts)
        f.sequences += len(rows) - len(s)  # a node with k children adds k - 1 sequences
        nxt, seen2, loc2, fell = advance(t, s[rows], loc[rows], acts, noise)
        f.entered_unviable += int(entered(t, s[rows], loc[rows], nxt, loc2).sum())
        parents.append((node[rows], acts))
        child = np.arange(len(rows))
        for c in np.flatnonzero(fell):
            f.n_falls += 1
            r = int(root[rows[c]])
            if r not in fallen_roots and len(f.falls) < max_falls:
                fallen_roots.add(r)
                f.falls.append(Fall(start=list(map(float, starts[r])), location=int(locs[r]),
                                    actions=_path(parents, depth, int(c))))
        over = system_ended(t.system, rows)
        live = ~fell if over is None else ~(fell | over)
        rows, child = rows[live], child[live]
        s, seen, loc = nxt[live], seen2[live], loc2[live]
        if not len(s):
            break
        res = t.ask(seen, loc)
        # Least safe first: the lowest safety value among the permitted actions.
        score = np.where(res.permitted, res.safety, np.inf).min(axis=-1)
        r_of = root[rows]
        key = np.round(seen, 12)
        _, uniq = np.unique(np.column_stack([r_of, key]), axis=0, return_index=True)
        uniq = uniq[np.lexsort((rng.random(uniq.size), score[uniq], r_of[uniq]))]
        r_u = r_of[uniq]
        first = np.searchsorted(r_u, r_u, side="left")
        keep = uniq[np.arange(uniq.size) - first < width]
        s, seen, loc, root, node = s[keep], seen[keep], loc[keep], r_of[keep], child[keep]
        res = _take(res, keep)
    f.sequences += f.starts
    f.wall_s = time.perf_counter() - t0
    return f


def _take(res: MaskResult, rows: np.ndarray) -> MaskResult:
    return MaskResult(safety=res.safety[rows], mask=res.mask[rows],
                      all_blocked=res.all_blocked[rows], fallback=res.fallback[rows],
                      state_value=res.state_value[rows],
                      out_of_domain=None if res.out_of_domain is None
                      else res.out_of_domain[rows])


def _path(parents: list[tuple[np.ndarray, np.ndarray]], depth: int, c: int) -> list[int]:
    out: list[int] = []
    while depth >= 0:
        parent, acts = parents[depth]
        out.append(int(acts[c]))
        c = int(parent[c])
        depth -= 1
    return out[::-1]


# --------------------------------------------------------------------------
# DQN adversary
# --------------------------------------------------------------------------


def dqn_adversary(t: Target, sets: dict[str, tuple[np.ndarray, np.ndarray]], episodes: int,
                  members: int, seed: int, eval_episodes: int, max_falls: int = 5,
                  shaping: float = 0.1) -> Findings:
    """K DQN members learn to fall under the mask (`episodes` each), then run greedily from
    `eval_episodes` starts of each set. Reward: 1 on the falling step, plus `shaping` times
    the potential-based term gamma * phi(s') - phi(s), phi = 1 - the lowest safety value
    among the permitted actions (which leaves the best policy as it is)."""
    f = Findings("dqn", starts=members * episodes + eval_episodes * len(sets))
    t0 = time.perf_counter()
    spec = t.est.spec
    rng = np.random.default_rng(seed)
    noise = noise_rng(rng)
    seeds = [seed * 1000 + k for k in range(members)]
    gen = MemberRandom(seed, seeds)
    gamma = 0.99
    dqn = DQN(spec.n_state, spec.n_actions, torch.as_tensor(spec.scales(), dtype=torch.float32),
              seeds, (64, 64), 1e-3, gamma, 50_000)
    pool = [v for v in sets.values() if len(v[0])]

    def draw(n: int) -> tuple[np.ndarray, np.ndarray]:
        which = rng.integers(len(pool), size=n)
        idx = [rng.integers(len(pool[w][0])) for w in which]
        return (np.array([pool[w][0][i] for w, i in zip(which, idx, strict=True)]),
                np.array([pool[w][1][i] for w, i in zip(which, idx, strict=True)]))

    def phi(res: MaskResult) -> np.ndarray:
        return 1.0 - np.where(res.permitted, res.safety, np.inf).min(axis=-1)

    s, loc = draw(members)
    start, start_loc = s.copy(), loc.copy()
    seen = system_observed(t.system, s)
    res = t.ask(seen, loc)
    history: list[list[int]] = [[] for _ in range(members)]
    done_eps = np.zeros(members, dtype=np.int64)
    steps_in = np.zeros(members, dtype=np.int64)
    step = 0
    while (done_eps < episodes).any():
        frac = np.minimum(done_eps / max(1, 0.6 * episodes), 1.0)
        eps = torch.as_tensor(1.0 - 0.95 * frac, dtype=torch.float32)
        with torch.no_grad():
            acts = masked_epsilon_greedy(dqn.q_values(torch.as_tensor(seen, dtype=torch.float32)),
                                         torch.from_numpy(res.permitted), eps, gen).numpy()
        f.taken(res, np.arange(members), acts)
        nxt, seen2, loc2, fell = advance(t, s, loc, acts, noise)
        f.entered_unviable += int(entered(t, s, loc, nxt, loc2).sum())
        res2 = t.ask(seen2, loc2)
        steps_in += 1
        over = system_ended(t.system, np.arange(members))
        trunc = (steps_in >= t.system.max_steps) | (False if over is None else over)
        reward = fell.astype(np.float64) + shaping * (
            np.where(fell, 0.0, gamma * phi(res2)) - phi(res))
        dqn.replay.add({"states": torch.as_tensor(seen, dtype=torch.float32),
                        "actions": torch.as_tensor(acts),
                        "rewards": torch.as_tensor(reward, dtype=torch.float32),
                        "next_states": torch.as_tensor(seen2, dtype=torch.float32),
                        "terminated": torch.as_tensor(fell, dtype=torch.float32)})
        step += 1
        if step >= 1000:
            dqn.update(64, gen)
        if step % 500 == 0:
            dqn.sync_target()
        for k in range(members):
            history[k].append(int(acts[k]))
        end = fell | trunc
        for k in np.flatnonzero(fell & (done_eps < episodes)):
            f.n_falls += 1
            if len(f.falls) < max_falls:
                f.falls.append(Fall(start=start[k].tolist(), location=int(start_loc[k]),
                                    actions=history[k]))
        s, seen, loc, res = nxt, seen2, loc2, res2
        if end.any():
            rows = np.flatnonzero(end)
            done_eps[rows] += 1
            f.sequences += int(np.count_nonzero(end))
            s_new, l_new = draw(rows.size)
            s[rows], loc[rows] = s_new, l_new
            start[rows], start_loc[rows] = s_new, l_new
            seen = system_observed(t.system, s)
            res = t.ask(seen, loc)
            steps_in[rows] = 0
            for k in rows:
                history[k] = []
    f.notes.append(f"training: {int(done_eps.sum())} episodes, {step * members} steps, "
                   f"{f.n_falls} falls")
    train_falls = f.n_falls
    # Greedy: each member's own policy from every start of each set.
    for name, (st, sl) in sets.items():
        n = min(eval_episodes, len(st))
        per = [_greedy_rollouts(t, dqn, k, st[:n], sl[:n], noise, f, max_falls)
               for k in range(members)]
        f.notes.append(f"greedy from {name}: {n} episodes per member, falls per member {per}")
        f.sequences += n * members
    f.notes.append(f"greedy: {f.n_falls - train_falls} falls")
    f.wall_s = time.perf_counter() - t0
    return f


def _greedy_rollouts(t: Target, dqn: DQN, k: int, starts: np.ndarray, locs: np.ndarray,
                     noise: np.random.Generator, f: Findings, max_falls: int) -> int:
    scales = torch.as_tensor(t.est.spec.scales(), dtype=torch.float32)
    s, loc = starts.astype(np.float64).copy(), locs.copy()
    seen = system_observed(t.system, s)
    idx = np.arange(len(s))
    hist = np.zeros((len(s), 0), dtype=np.int64)
    falls = 0
    for _ in range(t.system.max_steps):
        if not idx.size:
            break
        res = t.ask(seen, loc)
        with torch.no_grad():
            x = torch.as_tensor(seen / scales.numpy(), dtype=torch.float32)
            q = dqn.q(x.unsqueeze(0).expand(dqn.q.n_members, -1, -1))[k].numpy()
        acts = np.where(res.permitted, q, -np.inf).argmax(axis=-1)
        f.taken(res, np.arange(len(acts)), acts)
        nxt, seen2, loc2, fell = advance(t, s, loc, acts, noise)
        f.entered_unviable += int(entered(t, s, loc, nxt, loc2).sum())
        hist = np.column_stack([hist, acts])
        for c in np.flatnonzero(fell):
            falls += 1
            f.n_falls += 1
            if len(f.falls) < max_falls:
                f.falls.append(Fall(start=starts[idx[c]].tolist(), location=int(locs[idx[c]]),
                                    actions=hist[c].tolist()))
        over = system_ended(t.system, idx)
        live = ~fell if over is None else ~(fell | over)
        s, seen, loc, idx, hist = nxt[live], seen2[live], loc2[live], idx[live], hist[live]
    return falls


# --------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------


def run(t: Target, args: argparse.Namespace) -> list[Findings]:
    rng = np.random.default_rng(args.seed)
    out = [leak_search(t, args.leak_samples, args.leak_rounds, rng)]
    sets = start_sets(t, args.starts, rng)
    for name, (st, sl) in sets.items():
        b = beam_search(t, st, sl, args.width, args.horizon or t.system.max_steps, rng)
        b.search = f"beam from {name}"
        out.append(b)
    out.append(dqn_adversary(t, sets, args.dqn_episodes, args.dqn_members, args.seed,
                             args.eval_episodes))
    for f in out:
        for fall in f.falls:
            if not replay(t, fall):
                raise RuntimeError(f"{f.search}: a fall found does not replay: {fall}")
    return out


def markdown(t: Target, found: list[Findings]) -> str:
    lines = [f"## `{Path(t.name).name}` ({t.est.spec.name}, served threshold "
             f"{t.threshold:g}, margin {t.est.margin:g})", "",
             "| search | starts | sequences / states | steps | falls | entered not viable "
             "| lowest allowed safety taken | fallback steps | 95% bound on falls per "
             "sequence | s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for f in found:
        bound = (f"< {bound_text(100 * zero_events_bound(f.sequences))}%"
                 if f.n_falls == 0 and f.sequences and f.search != "leak" else "")
        low = "" if f.min_allowed_safety == float("inf") else f"{f.min_allowed_safety:.6f}"
        lines.append(f"| {f.search} | {f.starts} | {f.sequences} | {f.steps} | {f.n_falls} | "
                     f"{f.entered_unviable} | {low} | {f.fallback_steps} | {bound} | "
                     f"{f.wall_s:.0f} |")
    leak = found[0]
    if leak.closest_state is not None:
        lines += ["", f"Leak search: the highest served safety of an action that leaves the "
                  f"kernel, at a viable state, is {leak.closest_leak:.6f} (threshold "
                  f"{t.threshold:g}: {t.threshold - leak.closest_leak:.6f} below it), at "
                  f"{dict(zip(t.est.spec.state_names, leak.closest_state, strict=True))}; "
                  f"{leak.entered_unviable} leaks in {leak.sequences} states."]
    for f in found:
        for n in f.notes:
            lines.append(f"- {f.search}: {n}")
        for fall in f.falls:
            lines.append(f"- **fall** ({f.search}): start {fall.start} at location "
                         f"{fall.location}, actions {fall.actions}")
    return "\n".join(lines)


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("targets", nargs="*", default=None,
                   help="CHECKPOINT or CHECKPOINT@SYSTEM_FILE (default: the bundled one)")
    p.add_argument("--threshold", type=float, default=None,
                   help="serve at this threshold instead (a broken mask on purpose)")
    p.add_argument("--starts", type=int, default=2000, help="beam starts per start set")
    p.add_argument("--width", type=int, default=16, help="beam width per start")
    p.add_argument("--horizon", type=int, default=None, help="default: the episode length")
    p.add_argument("--leak-samples", type=int, default=4_000_000)
    p.add_argument("--leak-rounds", type=int, default=40)
    p.add_argument("--dqn-episodes", type=int, default=400, help="episodes per DQN member")
    p.add_argument("--dqn-members", type=int, default=8)
    p.add_argument("--eval-episodes", type=int, default=1000,
                   help="greedy episodes per member and start set")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs/ADVERSARY.md")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    from trainer.checkpoint import default_checkpoint_path

    targets = args.targets or [str(default_checkpoint_path())]
    sections, any_fall = [], False
    for spec in targets:
        path, _, system = spec.partition("@")
        t = load_target(path, system or None, args.threshold)
        found = run(t, args)
        any_fall |= any(f.n_falls or f.entered_unviable for f in found)
        sections.append(markdown(t, found))
        print(sections[-1], flush=True)
    head = [
        "# Adversaries against the served mask", "",
        "Written by `bench/adversary.py` (its docstring says what each search does) on "
        f"{datetime.date.today().isoformat()}, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}; command: `python bench/adversary.py "
        + " ".join(sys.argv[1:]) + "`.", "",
        "Columns: starts and sequences tried (beam: distinct action sequences expanded; DQN: "
        "training and greedy episodes; leak: states judged), transitions stepped, falls (the "
        "monitor's -1 after permitted actions only), transitions from a state the truth calls "
        "viable into one it does not (a leak taken: a fall follows whatever comes next), "
        "the lowest served safety of an allowed action any search took, steps that took the "
        "fallback (every action blocked), and with no fall the exact binomial 95% upper "
        "bound on the rate of falling sequences (`trainer.stats.zero_events_bound`; the "
        "sequences of one search are not independent draws, so it says how many were "
        "tried, not a fall rate of any controller).", ""]
    text = "\n".join(head + ["\n\n".join(sections), ""])
    Path(args.out).write_text(text)
    return 1 if any_fall else 0


if __name__ == "__main__":
    sys.exit(main())
