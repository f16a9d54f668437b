"""Algorithm 1 (safety estimator learning) for K members as one batched computation.

Every member is one (variant, seed) pair:

* ``dqn``: the plain controller (Mnih et al. 2015), no mask. It still feeds
  an estimator of its own (single buffer) that watches but never blocks, so
  that all members share one code path;
* ``single``: DQN masked by an estimator trained from one FIFO buffer;
* ``double``: DQN masked by an estimator trained from U_s / U_v sampled 1:1.

Per step, for all members at once (lines 5-31 of Algorithm 1): the estimator
gives M(s, l); the controller picks a masked epsilon-greedy action (eq. 10);
the vectorised pendulum and monitor step; the transition goes to the
controller's replay and to the estimator's replay (routed by G(l')); then one
estimator step on eq. 11-12 and one controller step on eq. 6-8.

Reproducibility: member k's network initialisation and start states come
from its own seed, and its minibatch, exploration and reservoir draws from
its own generator seeded by (`TrainConfig.seed`, its seed): `trainer.rng`.
A member's run is the same alone or batched with any others, so
`safety-estimator train --seed 7` trains the experiment's seed 7 (its calibration
draws the rule's own seeds, not the member's: docs/DESIGN_NOTES.md).
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from trainer.arguments import seed_problem
from trainer.buffers import (
    DEFAULT_BATCH,
    DEFAULT_CAPACITY,
    DEFAULT_CORE_SIZE,
    DEFAULT_RETENTION,
    RETENTIONS,
    SafetyReplay,
)
from trainer.checkpoint import (
    Checkpoint,
    Provenance,
    ReplayCore,
    TrainedRange,
    save_checkpoint,
    served_domain,
    trained_range_of,
)
from trainer.dqn import DQN, masked_epsilon_greedy
from trainer.envs.pendulum import PendulumParams, VectorPendulum
from trainer.estimator import (
    DEFAULT_MASK_THRESHOLD,
    DEFAULT_RULE,
    ESTIMATOR_LOSSES,
    Estimator,
    Served,
    UpdateRule,
    answer,
    encode_inputs_torch,
    estimator_update,
    neighbourhood,
    rule_for,
    snap_applies,
)
from trainer.limits import BLOCK_EVERY_ACTION, threshold_problem
from trainer.nets import (
    ACTIVATIONS,
    CONTROLLER_ACTIVATION,
    MemberMLP,
    hidden_sizes_problem,
    make_adam,
)
from trainer.registry import System
from trainer.rng import MemberRandom
from trainer.system import Domain, SystemSpec, pendulum_spec

log = logging.getLogger(__name__)

Variant = Literal["dqn", "single", "double"]
VARIANTS: tuple[Variant, ...] = ("dqn", "single", "double")


@dataclass(frozen=True)
class TrainConfig:
    """Every hyperparameter of Algorithm 1 in one place (the paper gives none of these).

    Defaults were chosen by measurement (docs/RESULTS.md): the smallest networks
    and batches with which the plain DQN reliably reaches the 200-step maximum
    within 500 episodes, since the batched run's cost is their compute.
    """

    episodes: int = 500
    """Episodes per member (the paper: 500)."""
    seed: int = 0
    """Run seed, mixed with each member's seed into its generator (minibatches, exploration)."""
    max_steps: int | None = None
    """Stop after this many environment steps even if episodes remain (benchmarks)."""
    max_episode_steps: int | None = None
    """Episode length of a system given to `train` (None: its own); the pendulum's is
    `pendulum.max_steps`."""
    # Controller (DQN)
    dqn_hidden: tuple[int, ...] = (32, 32)
    """Hidden layer sizes of the controller's Q-network."""
    dqn_lr: float = 1e-3
    """Adam learning rate of the controller."""
    gamma: float = 0.99
    """Discount of the controller's return."""
    dqn_buffer: int = 50_000
    """Capacity of the controller's replay U."""
    dqn_batch: int = 64
    """Controller minibatch size."""
    target_period: int = 500
    """k: copy the online Q-network to the target every k steps."""
    eps_start: float = 1.0
    """Initial exploration rate."""
    eps_end: float = 0.0
    """Final exploration rate. 0: with 0.02 the plain DQN plateaued near a return of 140, its
    random actions tipping a bar that it keeps near the edge of the viable band."""
    exploration_episodes: int = 150
    """Episodes over which epsilon decays linearly from eps_start to eps_end. Counted in
    episodes, not steps: early episodes last ~10 steps, late ones 200."""
    learning_starts: int = 500
    """Environment steps before the controller's first gradient step."""
    est_learning_starts: int = 100
    """Environment steps before the estimator's first gradient step: it needs only a few
    falls to start blocking, and every episode it shields early saves a violation."""
    train_every: int = 1
    """Gradient steps happen every this many environment steps (Algorithm 1: every step)."""
    huber: bool = True
    """Controller loss: Huber (Mnih et al.'s clipped error) or the squared error of eq. 6."""
    # Safety estimator
    est_hidden: tuple[int, ...] = (32, 32)
    """Hidden layer sizes of the bounded-Q network (tanh output)."""
    est_activation: str = "tanh"
    """Hidden activation of the estimator; smooth boundaries suit a classifier of states."""
    est_lr: float = 2e-3
    """Adam learning rate of the estimator."""
    est_buffer: int = DEFAULT_CAPACITY
    """N: capacity of U_s and of U_v (the single buffer holds 2N)."""
    est_batch: int = DEFAULT_BATCH
    """Estimator minibatch size (double buffer: half from U_s, half from U_v)."""
    est_updates: int = 3
    """Estimator gradient steps per training step (Algorithm 1: one). Three: the backward
    chain of Theorem 1 converges further per visit (docs/SHIELD.md)."""
    est_snap: float | None = DEFAULT_RULE.snap
    """Successor values <= this count as -1 in the eq. 11 target (None: the paper's target,
    which erodes the unsafe set; >= 0 collapsed everything to blocked: docs/SHIELD.md)."""
    est_unsafe_weight: float = DEFAULT_RULE.unsafe_weight
    """Loss weight of G(l') = -1 transitions relative to the others (1: unweighted)."""
    est_loss: Literal["mse", "logistic"] = DEFAULT_RULE.loss
    """The estimator's loss (`trainer.estimator.UpdateRule.loss`). "logistic": with MSE
    (Algorithm 1 as written) a region saturated at "safe" stayed stuck on some seeds
    (docs/SHIELD.md)."""
    est_retention: Literal["fifo", "reservoir"] = DEFAULT_RETENTION
    """How a full U_s of the double buffer retains: overwrite the oldest, or keep a uniform
    sample of all it saw (the paper's single buffer is always FIFO)."""
    all_blocked: Literal["controller", "fallback"] = "controller"
    """Where every action is blocked, the learning controller chooses among all actions
    ("controller", the paper's "maximum Q-value in Q^s") or takes the estimator's fallback
    (what a client of the service does; the deployed-shield runs). With "fallback" an
    immature estimator steers the learning controller into far more violation episodes
    (docs/SHIELD.md)."""
    mask_threshold: float = DEFAULT_MASK_THRESHOLD
    """Training threshold: tau of eq. 15 for the mask that guides exploration during
    Algorithm 1 (block when Q <= tau). The served threshold is calibrated afterwards."""
    # Environment
    pendulum: PendulumParams = field(default_factory=PendulumParams)
    """Physical parameters, time step, start range and episode length."""

    def __post_init__(self) -> None:
        # A config no run can use is refused when it is made (a flag, `--set`, a JSON
        # document), naming the field, not with an arithmetic error minutes into training.
        problems = [f"{name} must be >= {low}, got {getattr(self, name)!r}"
                    for name, low in (("episodes", 1), ("dqn_buffer", 1), ("dqn_batch", 1),
                                      ("target_period", 1), ("exploration_episodes", 0),
                                      ("learning_starts", 0), ("est_learning_starts", 0),
                                      ("train_every", 1), ("est_buffer", 1), ("est_batch", 2),
                                      ("est_updates", 0))
                    if not getattr(self, name) >= low]
        problems += [p for p in (hidden_sizes_problem(self.dqn_hidden, "dqn_hidden"),
                                 hidden_sizes_problem(self.est_hidden, "est_hidden")) if p]
        problems += [f"{name} must be a number > 0, got {getattr(self, name)!r}"
                     for name in ("dqn_lr", "est_lr", "est_unsafe_weight")
                     if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0)]
        problems += [f"{name} must be in [0, 1], got {getattr(self, name)!r}"
                     for name in ("gamma", "eps_start", "eps_end")
                     if not 0.0 <= getattr(self, name) <= 1.0]
        problems += [p for p in (threshold_problem(self.mask_threshold, "mask_threshold"),
                                 None if self.est_snap is None
                                 else threshold_problem(self.est_snap, "est_snap")) if p]
        problems += [p for p in (seed_problem(self.seed, "seed"),) if p]
        problems += [f"{name} must be a whole number >= 1, or None, got {value!r}"
                     for name in ("max_steps", "max_episode_steps")
                     if (value := getattr(self, name)) is not None
                     and not (isinstance(value, int | np.integer)
                              and not isinstance(value, bool) and value >= 1)]
        if self.est_activation not in ACTIVATIONS:
            problems.append(f"est_activation must be one of {sorted(ACTIVATIONS)}, got "
                            f"{self.est_activation!r}")
        problems += [f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}"
                     for name, allowed in (("est_loss", ESTIMATOR_LOSSES),
                                           ("est_retention", RETENTIONS),
                                           ("all_blocked", ("controller", "fallback")))
                     if getattr(self, name) not in allowed]
        if problems:
            raise ValueError("invalid training config: " + "; ".join(problems))

    def to_json(self) -> dict:
        return asdict(self)

    @property
    def rule(self) -> UpdateRule:
        """The estimator's eq. 11-12 update rule (before `rule_for` fits it to a system)."""
        return UpdateRule(snap=self.est_snap, unsafe_weight=self.est_unsafe_weight,
                          loss=self.est_loss)


@dataclass(frozen=True)
class Member:
    """One (variant, seed) of a batched run; `threshold` overrides the config's tau."""

    variant: Variant
    seed: int
    threshold: float | None = None
    margin: float = 0.0
    """Served margin of the member's mask (see `trainer.estimator.Estimator`)."""
    frozen: bool = False
    """The estimator masks but never learns (a deployed fixed shield)."""


@dataclass
class EpisodeRecord:
    member: int
    variant: str
    seed: int
    episode: int
    reward: float
    violated: bool
    steps: int
    epsilon: float
    global_step: int


Layers = list[tuple[np.ndarray, np.ndarray]]


@dataclass
class TrainResult:
    """What a run leaves behind, as plain arrays (it crosses process boundaries as files)."""

    config: TrainConfig
    members: list[Member]
    spec: SystemSpec
    records: list[EpisodeRecord]
    snapshots: dict[tuple[int, int], Layers]
    """(member, episode) -> estimator weights at the start of that episode."""
    final_layers: list[Layers]
    """Each member's estimator weights when it finished its last episode."""
    replay_cores: list[ReplayCore]
    """Each member's newest U_s / U_v transitions at the end (for checkpoints)."""
    controller_layers: list[Layers]
    """Each member's controller Q-network (input state / scale) when it finished."""
    trained_ranges: np.ndarray
    """(K, 2, n_state): per member, the lowest and highest value of each state dimension
    among the states (s and s') its training put into the estimator's buffers until the
    run ended for it, at its last episode's end or where it was stopped (a seeded core's
    included; a network it started from counts only through that core), as `_as_trained`
    records them; low above high where there were none."""
    steps: int
    """Environment steps of the longest-running member (= batched iterations)."""
    wall_s: float
    updates: int
    partial_steps: list[int]
    """Per member, the steps of the episode it was in when the run ended before it had
    finished (stopped, or cut by `max_steps`; 0 for a member that finished): no episode
    record counts them, yet its final weights, replay core, trained range and the
    updates learned from them (`member_steps`)."""
    stopped: bool = False
    """The run was stopped (the `stop` of `train`, a signal) before every member finished."""
    lost: list[str] = field(default_factory=list)
    """The workers that ended without a result during a stop, each with how it failed
    ("worker 1 (exit 1: MemoryError)", `trainer.parallel.train_parallel`): their members
    are not in this result."""

    def member_records(self, k: int) -> list[EpisodeRecord]:
        return [r for r in self.records if r.member == k]

    def member_steps(self, k: int) -> int:
        """Member k's environment steps until its run ended, an unfinished episode's
        included: every transition its final weights and replay core learned from."""
        return int(sum(r.steps for r in self.member_records(k))) + self.partial_steps[k]

    def finished(self, k: int) -> bool:
        """Whether member k ran all of its episodes."""
        return len(self.member_records(k)) >= self.config.episodes

    def basic_metrics(self, k: int) -> dict[str, Any]:
        """Member k's violation episodes and mean return of its last 50 episodes (None: it
        was stopped before its first episode ended): what a checkpoint records of its
        training before a calibration adds what it judged."""
        records = self.member_records(k)
        return {"violation_episodes": int(sum(r.violated for r in records)),
                "mean_return_last50": (float(np.mean([r.reward for r in records[-50:]]))
                                       if records else None)}

    def save_member(self, k: int, path: Path, command: str, threshold: float, margin: float,
                    metrics: dict[str, Any], calibration: dict[str, Any] | None) -> Checkpoint:
        """Member k as a checkpoint: its final estimator served at (threshold, margin), its
        controller and replay core, its calibration record and where it came from."""
        m, records = self.members[k], self.member_records(k)
        # An unfinished episode's steps too: its weights, core and updates hold them.
        steps = self.member_steps(k)
        provenance = Provenance(
            command=command, variant=m.variant, seed=m.seed, episodes=len(records),
            steps=steps, updates=self.updates, transitions_seen=steps,
            config=self.config.to_json(), env_id=self.spec.env_id)
        return save_checkpoint(
            path, self.spec, self.final_layers[k], self.config.est_activation, threshold,
            provenance, metrics, self.replay_cores[k], calibration=calibration,
            controller=(self.controller_layers[k], CONTROLLER_ACTIVATION), mask_margin=margin,
            trained_range=self.trained_range(k))

    def save_uncalibrated(self, k: int, path: Path, command: str) -> Checkpoint:
        """Member k as a checkpoint nothing vouches for yet (a training stopped by a signal,
        or one whose calibration failed or was cut): every action blocked until
        `calibrate` judges it, with its `basic_metrics` and no calibration record."""
        return self.save_member(k, path, command, BLOCK_EVERY_ACTION, 0.0,
                                self.basic_metrics(k), None)

    def estimator(self, k: int, threshold: float) -> Estimator:
        """Member k's final estimator as its checkpoint serves it (`save_member`): on the
        system's domain within the range of the states it learned from."""
        return Estimator(self.spec, self.final_layers[k], self.config.est_activation, threshold,
                         domain=served_domain(self.spec, self.trained_range(k)))

    def trained_range(self, k: int) -> TrainedRange | None:
        """Member k's `trained_ranges` as a checkpoint records it (None: learned from none)."""
        return trained_range_of(*self.trained_ranges[k])


def epsilon_at(episode: np.ndarray, cfg: TrainConfig) -> np.ndarray:
    """Per-member exploration rate at the given episode index: eps_end from episode
    `exploration_episodes` on (from the first where it is 0: no exploration)."""
    if cfg.exploration_episodes == 0:
        frac = np.ones(np.shape(episode))
    else:
        frac = np.minimum(1.0, np.asarray(episode) / cfg.exploration_episodes)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def served_values(est: MemberMLP, floor: MemberMLP | None, x: torch.Tensor,
                  around: torch.Tensor | None
                  ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
    """(served safety values, Q at the states, the floor's own pair or None), each (K, A),
    for one encoded input per member `x` (K, D): `Estimator.forward_checked`'s rule in
    torch, for the batched members (the floor's pair bounds the fallback, `answer`).

    Q at the state and at its margin's neighbours (`around`, (K, rows, S) scaled offsets;
    None: no margin), each the minimum with the floor's Q there, then the minimum over
    the neighbourhood. A test holds it to `Estimator.values`.
    """
    x = x.unsqueeze(1)
    if around is not None:
        x = x.repeat(1, around.shape[1], 1)
        x[..., : around.shape[-1]] += around  # the state columns come first

    def served(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = values[:, 0]
        return (q if around is None else values.min(dim=1).values), q

    values = est(x)  # (K, rows, A): the state itself, then any neighbours
    if floor is None:
        return (*served(values), None)
    own_floor = floor(x)
    return (*served(torch.minimum(values, own_floor)), served(own_floor))


# Inference mode throughout: every gradient here is written by hand, so autograd's state
# (version counters, view tracking) on the networks, the buffers and the many small
# tensor ops per iteration is pure overhead (docs/DESIGN_NOTES.md has the measurement).
@torch.inference_mode()
def train(
    cfg: TrainConfig,
    members: Sequence[Member],
    snapshot_episodes: Sequence[int] = (),
    progress: Callable[[int, int], None] | None = None,
    core_size: int = DEFAULT_CORE_SIZE,
    est_init: Sequence[Layers | None] | None = None,
    core_init: Sequence[ReplayCore | None] | None = None,
    system: System | None = None,
    floor_init: Sequence[Layers] | None = None,
    domains: Sequence[Domain | None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Run Algorithm 1 for all members until each has finished `cfg.episodes` episodes.

    `snapshot_episodes`: episodes at whose start each member's estimator is
    saved (0 = initialisation); `cfg.episodes` itself saves the final one.
    `progress(episodes_done_min, episodes_total)` is called when it changes.
    `core_size`: transitions per buffer kept in each member's replay core.
    `est_init` / `core_init`: per member, estimator weights and a replay core to start
    from (a deployed checkpoint) instead of a fresh initialisation and empty buffers.
    `system`: what to train on (`trainer.registry`); None is the paper's pendulum with
    `cfg.pendulum`. Its vectorised twin if it has one, else one env copy per member.
    `floor_init`: per member, fixed weights the served values never exceed (the
    service's tighten-only online publishing, `Estimator.tightened`), served at the
    member's own margin.
    `domains`: per member, the states its mask vouches for (a deployed checkpoint's
    `Checkpoint.domain`): a state outside is answered all blocked, the fallback judged at
    its stand-in (`Domain.stand_in`), as the service answers it. None: every state (a
    member that is learning its estimator from scratch has no trained range yet).
    `stop`: asked before each step; True ends every member where it is, as `max_steps`
    does (a Ctrl-C that keeps what was learned: `trainer.cli`), between two steps, never
    inside an update.
    """
    members = list(members)
    refuse_episode_length(cfg, system is None)
    for m in members:
        if m.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {m.variant!r}")
    k_n = len(members)
    spec = pendulum_spec() if system is None else system.spec
    monitor = spec.monitor
    seeds = [m.seed for m in members]
    gen = MemberRandom(cfg.seed, seeds)
    scales = torch.as_tensor(spec.scales(), dtype=torch.float32)
    n_loc = spec.n_locations

    env = (VectorPendulum(seeds, cfg.pendulum, monitor) if system is None
           else system.vector(seeds, cfg.max_episode_steps))
    dqn = DQN(spec.n_state, spec.n_actions, scales, seeds, cfg.dqn_hidden, cfg.dqn_lr,
              cfg.gamma, cfg.dqn_buffer, cfg.huber)
    est = MemberMLP(k_n, spec.input_dim, cfg.est_hidden, spec.n_actions,
                    activation=cfg.est_activation, out_tanh=True, seeds=seeds)
    floor = None
    if floor_init is not None:
        floor = MemberMLP(k_n, spec.input_dim, cfg.est_hidden, spec.n_actions,
                          activation=cfg.est_activation, out_tanh=True, seeds=seeds)
        for k, layers in enumerate(floor_init):
            floor.load_member_arrays(k, layers)
    for k, layers in enumerate(est_init or []):
        if layers is not None:
            est.load_member_arrays(k, layers)
    est_opt = make_adam(est, cfg.est_lr)
    rule = rule_for(cfg.rule, spec.n_actions)
    replay = SafetyReplay([m.variant == "double" for m in members], cfg.est_buffer, spec,
                          reservoir=cfg.est_retention == "reservoir")
    # What each member's estimator learns from, s and s' (`TrainResult.trained_ranges`).
    seen = _unseen(k_n, spec.n_state)
    for k, core in enumerate(core_init or []):
        if core is not None and len(core):
            replay.seed_member(k, core.merged())
            both = _core_states(core)
            seen[k] = _widened(seen[k:k + 1], both[None], both[None])[0]
    learns = torch.tensor([not m.frozen for m in members])
    # The served margin's neighbourhood per member, in scaled units: (K, 1 + 2S, S).
    # None without margins: the state itself, no extra rows to build or evaluate.
    around = torch.from_numpy(neighbourhood(spec.n_state, np.array(
        [m.margin for m in members]))) if any(m.margin for m in members) else None
    masked = torch.tensor([m.variant != "dqn" for m in members])
    tau = np.array([[cfg.mask_threshold if m.threshold is None else m.threshold]
                    for m in members], dtype=np.float32)

    if domains is not None and len(domains) != k_n:
        raise ValueError(f"domains: one per member ({k_n}), got {len(domains)}")
    if domains is not None and cfg.all_blocked != "fallback":
        # "controller" lets a learning controller choose among all actions where every one
        # is blocked: out of domain, that is every action the service blocks.
        raise ValueError("domains answer as the service does, so they need "
                         "all_blocked='fallback'")
    # Members sharing one Domain object are checked together, one call per step (pass the
    # same object, e.g. `[ck.domain] * k`: `Checkpoint.domain` builds a new one per call).
    by_domain: dict[int, tuple[Domain, list[int]]] = {}
    for k, d in enumerate(domains or []):
        if d is not None:
            by_domain.setdefault(id(d), (d, []))[1].append(k)
    domain_groups = [(d, np.array(rows)) for d, rows in by_domain.values()]

    snap_at = set(snapshot_episodes) | {cfg.episodes}
    snapshots: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
    if 0 in snap_at:
        for k in range(k_n):
            snapshots[(k, 0)] = est.member_arrays(k)

    records: list[EpisodeRecord] = []
    cores: list[ReplayCore | None] = [None] * k_n
    controllers: list[Layers | None] = [None] * k_n
    episode = np.zeros(k_n, dtype=np.int64)
    ep_return = np.zeros(k_n)
    finished = np.zeros(k_n, dtype=bool)
    step = updates = 0
    last_progress = -1
    t0 = time.perf_counter()

    stopped = False
    while not finished.all() and (cfg.max_steps is None or step < cfg.max_steps):
        if stop is not None and stop():
            stopped = True
            break
        eps = epsilon_at(episode, cfg)
        env_states = np.array(env.states, dtype=np.float64)  # a copy: step may write in place
        _refuse_nonfinite(spec, env_states, ~finished, "a start (reset)", episode)
        s = torch.as_tensor(env_states, dtype=torch.float32)
        loc = torch.as_tensor(env.locations)
        # Lines 6-13: Q^s from the controller, M(s, l) from the estimator, masked eps-greedy.
        outside, x = _domain_inputs(domain_groups, env_states, env.locations, s)
        with torch.no_grad():
            safety, q, under = served_values(est, floor, encode_inputs_torch(
                x, loc, scales, n_loc), around)
        # Eq. 15 and the fallback by the one answer rule; unmasked members may take anything.
        res = answer(safety.numpy(), tau, outside, q=q.numpy(), floor=None if under is None
                     else Served(under[0].numpy(), under[1].numpy(), outside))
        ok = (res.permitted if cfg.all_blocked == "fallback"
              else res.mask.astype(bool) | res.all_blocked[:, None])
        permitted = torch.from_numpy(ok) | ~masked.unsqueeze(-1)
        actions = masked_epsilon_greedy(dqn.q_values(s), permitted, torch.from_numpy(eps), gen)

        # Lines 14-20: execute, read G(l'), store into the buffers.
        out = env.step(actions.numpy())
        live = ~finished  # a member past its last episode keeps stepping, learning nothing kept
        _refuse_nonfinite(spec, np.asarray(out["next_states"], dtype=np.float64), live,
                          "a step", episode, env_states, actions.numpy(),
                          np.asarray(out["rewards"], dtype=np.float64))
        seen[live] = _widened(seen[live], env_states[live],
                              np.asarray(out["next_states"])[live])
        s_next = torch.as_tensor(out["next_states"], dtype=torch.float32)
        dqn.replay.add({
            "states": s, "actions": actions, "rewards": torch.as_tensor(out["rewards"]),
            "next_states": s_next, "terminated": torch.as_tensor(out["terminated"]),
        })
        replay.add({
            "states": s, "locations": loc, "actions": actions,
            "g_next": torch.as_tensor(out["g_next"]), "next_states": s_next,
            "next_locations": torch.as_tensor(out["next_locations"]),
        }, generator=gen)
        step += 1

        # Lines 21-30: one estimator step on eq. 11-12 and one controller step on eq. 6-8.
        if step % cfg.train_every == 0:
            if step >= cfg.est_learning_starts:
                for _ in range(cfg.est_updates):
                    batch = replay.sample(cfg.est_batch, gen)
                    estimator_update(est, est_opt, batch, active=(replay.size() > 0) & learns,
                                     rule=rule, report=False)
                    updates += 1
            if step >= cfg.learning_starts:
                dqn.update(cfg.dqn_batch, gen)
        if step % cfg.target_period == 0:
            dqn.sync_target()

        # Episode bookkeeping; finished members keep stepping but record nothing more.
        ep_return += out["rewards"]
        done = out["terminated"] | out["truncated"]
        for k in np.flatnonzero(done & ~finished):
            records.append(EpisodeRecord(
                member=int(k), variant=members[k].variant, seed=members[k].seed,
                episode=int(episode[k]), reward=float(ep_return[k]),
                violated=bool(out.get("fell", out["terminated"])[k]), steps=int(env.steps[k]),
                epsilon=float(eps[k]), global_step=step,
            ))
            episode[k] += 1
            if int(episode[k]) in snap_at:
                snapshots[(int(k), int(episode[k]))] = est.member_arrays(k)
            if episode[k] >= cfg.episodes:
                finished[k] = True
                cores[k] = replay.core(k, core_size)
                controllers[k] = dqn.q.member_arrays(int(k))
        if done.any():
            ep_return[done] = 0.0
            env.reset(done)
            low = int(episode.min())
            if progress is not None and low != last_progress:
                progress(low, cfg.episodes)
                last_progress = low

    wall = time.perf_counter() - t0
    log.info("trained %d members for %d steps in %.1f s", k_n, step, wall)
    # Members cut short by max_steps or stop end where they are.
    final = [snapshots.get((k, cfg.episodes)) or est.member_arrays(k) for k in range(k_n)]
    cores_done = [c if c is not None else replay.core(k, core_size) for k, c in enumerate(cores)]
    ctrl_done = [c if c is not None else dqn.q.member_arrays(k) for k, c in enumerate(controllers)]
    # env.steps: the steps of an unfinished member's current episode (a finished one steps on).
    partial = [0 if finished[k] else int(env.steps[k]) for k in range(k_n)]
    return TrainResult(cfg, members, spec, records, snapshots, final, cores_done, ctrl_done,
                       _as_trained(seen, spec), step, wall, updates, partial, stopped)


def _as_trained(seen: np.ndarray, spec: SystemSpec) -> np.ndarray:
    """Ranges of values seen as the ranges a checkpoint records: widened by one float32
    step each way, since the network saw the states in float32 and a client may send
    them so (a core stores them so; any decimal that reads back as a float32 lies within
    half a step of it), then kept within the system's bounds, finite (a state beyond
    them, an infinity included, is refused by those anyway)."""
    with np.errstate(over="ignore"):
        low32, high32 = seen[:, 0].astype(np.float32), seen[:, 1].astype(np.float32)
        low = np.minimum(seen[:, 0], np.nextafter(low32, np.float32(-np.inf)))
        high = np.maximum(seen[:, 1], np.nextafter(high32, np.float32(np.inf)))
    bound_low, bound_high = spec.domain.bounds
    # A member that saw nothing keeps low above high (`trained_range_of`: no range).
    return np.stack([np.clip(low, bound_low, bound_high), np.clip(high, bound_low, bound_high)],
                    axis=1)


def _domain_inputs(groups: Iterable[tuple[Domain, np.ndarray]], states: np.ndarray,
                   locations: np.ndarray, x: torch.Tensor
                   ) -> tuple[np.ndarray | None, torch.Tensor]:
    """((K,) bool where a member's state is outside its domain, or None; the network's
    input `x` with those rows at their stand-ins), for members grouped by domain."""
    outside: np.ndarray | None = None
    for domain, rows in groups:
        out = domain.outside(states[rows], np.asarray(locations)[rows])
        if out is None:
            continue
        if outside is None:
            outside, x = np.zeros(states.shape[0], dtype=bool), x.clone()
        outside[rows[out]] = True
        x[rows[out]] = torch.from_numpy(domain.stand_in(x[rows[out]].numpy(),
                                                        np.ones(int(out.sum()), dtype=bool)))
    return outside, x


def _unseen(k_n: int, n_state: int) -> np.ndarray:
    """(K, 2, S) [low, high] ranges of nothing seen yet (low above high)."""
    return np.stack([np.full((k_n, n_state), np.inf), np.full((k_n, n_state), -np.inf)], axis=1)


def _core_states(core: ReplayCore) -> np.ndarray:
    """Every state of a replay core, s and s' (what its estimator learned from)."""
    merged = core.merged()
    return np.concatenate([merged.states, merged.next_states])


def core_range(core: ReplayCore, spec: SystemSpec) -> TrainedRange | None:
    """The span of a replay core's states as a checkpoint records a trained range: for a
    file trained before ranges were recorded (`calibrate --range-from-core`). A core is a
    sample of what its estimator learned from, so this is never wider than the range
    `train` records, and may be narrower: it refuses more, never less."""
    if not len(core):
        return None
    both = _core_states(core)
    seen = _widened(_unseen(1, spec.n_state), both[None], both[None])
    return trained_range_of(*_as_trained(seen, spec)[0])


def _widened(seen: np.ndarray, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
    """(K, 2, S) [low, high] ranges widened by each member's (K, n, S) or (K, S) states."""
    if states.ndim == 2:
        states, next_states = states[:, None], next_states[:, None]
    # fmin/fmax: a NaN value (an env's glitch, never learned from as a state) is skipped.
    low = np.fmin(np.fmin.reduce(states, axis=1), np.fmin.reduce(next_states, axis=1))
    high = np.fmax(np.fmax.reduce(states, axis=1), np.fmax.reduce(next_states, axis=1))
    return np.stack([np.fmin(seen[:, 0], low), np.fmax(seen[:, 1], high)], axis=1)


# --set KEY=VALUE on a TrainConfig: train, experiment and the training bench


def _parse_value(text: str, current: Any) -> Any:
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"not a boolean: {text!r}")
    if isinstance(current, tuple):
        return tuple(int(p) for p in text.split(",") if p.strip())
    if current is None:  # an optional number: max_steps (int), start_omega_range (float)
        if text.lower() == "none":
            return None
        return int(text) if text.lstrip("+-").isdigit() else float(text)
    return type(current)(text)


def _refuse_nonfinite(spec: SystemSpec, states: np.ndarray, live: np.ndarray, what: str,
                      episode: np.ndarray, before: np.ndarray | None = None,
                      actions: np.ndarray | None = None, rewards: np.ndarray | None = None,
                      ) -> None:
    """ValueError at the first state (or reward) of a live member that is NaN or inf: one
    such transition makes the networks' weights NaN, and the run would go on to its end
    to fail there, on the weights, without naming the env."""
    bad = live & ~np.isfinite(states).all(axis=1)
    if rewards is not None:
        bad |= live & ~np.isfinite(rewards)
    if not bad.any():
        return
    k = int(np.flatnonzero(bad)[0])
    came = ("" if before is None or actions is None else
            f" from {spec.state_names} = {before[k].tolist()} by action "
            f"{spec.actions[int(actions[k])]!r}")
    reward = "" if rewards is None else f", reward {float(rewards[k])!r}"
    raise ValueError(f"system {spec.name} (env {spec.env_id or 'its vector hook'}): {what} in "
                     f"episode {int(episode[k])} gave the state {spec.state_names} = "
                     f"{states[k].tolist()}{reward}{came}; a state or reward that is not "
                     "finite (NaN or inf) makes the networks learn NaN: check the env's "
                     "dynamics (clip them into the domain)")


def refuse_episode_length(cfg: TrainConfig, pendulum: bool) -> None:
    """ValueError when `max_episode_steps` is set for the pendulum (`pendulum` True), whose
    episodes last `pendulum.max_steps`: the setting would be ignored without a word."""
    if pendulum and cfg.max_episode_steps is not None:
        raise ValueError(f"max_episode_steps={cfg.max_episode_steps}: the episode length of "
                         "a system given to train; the pendulum's episodes last "
                         f"pendulum.max_steps ({cfg.pendulum.max_steps}): --set "
                         "pendulum.max_steps=N")


def refuse_pendulum_flags(system: str, overrides: Sequence[str],
                          flags: Sequence[str] = ()) -> None:
    """ValueError when the pendulum's physics or start box is set (`flags` given, such as
    --start-range, or a `--set pendulum.KEY=...` among `overrides`) for another system:
    it has its own env, and the setting would be ignored without a word."""
    given = [*flags, *(f"--set {o}" for o in overrides if o.startswith("pendulum."))]
    if given:
        raise ValueError(f"{', '.join(given)}: the pendulum's physics and start box; system "
                         f"{system} has its own env and starts")


def refuse_snap_without_effect(n_actions: int, overrides: Sequence[str]) -> None:
    """ValueError when `--set est_snap=...` (a value, not none) is given for a system of
    more than two actions: there the paper's target applies whatever the snap says
    (`trainer.estimator.rule_for`), and the setting would be ignored without a word."""
    given = [o for o in overrides if o.partition("=")[0].strip() == "est_snap"
             and _apply_override(TrainConfig(), o).est_snap is not None]
    if given and not snap_applies(n_actions):
        raise ValueError(f"--set {given[-1]}: the snap applies to systems of two actions "
                         f"only; with {n_actions} it would read a value eq. 11 takes at "
                         "viable states as -1, so they train with the paper's target "
                         "(trainer.estimator.rule_for)")


def apply_overrides(cfg: TrainConfig, items: Sequence[str]) -> TrainConfig:
    """`--set KEY=VALUE` (repeatable; `pendulum.dt=0.05` for the environment) on a TrainConfig."""
    for item in items:
        try:
            cfg = _apply_override(cfg, item)
        except (ValueError, TypeError) as e:  # named by the flag: "abc" alone says little
            text = str(e)
            raise ValueError(text if text.startswith("--set") else f"--set {item}: {text}"
                             ) from None
    return cfg


def _apply_override(cfg: TrainConfig, item: str) -> TrainConfig:
    """One `--set KEY=VALUE` on `cfg`."""
    key, sep, text = item.partition("=")
    if not sep:
        raise ValueError(f"--set needs KEY=VALUE, got {item!r}")
    key = key.strip()
    if key.startswith("pendulum."):
        sub = key.split(".", 1)[1]
        known = [f.name for f in dataclasses.fields(cfg.pendulum)]
        if sub not in known:  # a field: not any attribute (a method such as start_high)
            near = difflib.get_close_matches(sub, known, n=1)
            raise ValueError(f"unknown pendulum parameter {sub!r}"
                             + (f" (did you mean {near[0]!r}?)" if near else "")
                             + f"; they are: {', '.join(known)}")
        value = _parse_value(text, getattr(cfg.pendulum, sub))
        cfg = replace(cfg, pendulum=replace(cfg.pendulum, **{sub: value}))
    else:
        fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
        if key not in fields or key == "pendulum":
            known = [name for name in fields if name != "pendulum"]
            near = difflib.get_close_matches(key, known, n=1)
            raise ValueError(f"unknown TrainConfig field {key!r}"
                             + (f" (did you mean {near[0]!r}?)" if near else "")
                             + f"; the fields are: {', '.join(known)}, and pendulum.<name> "
                             "(trainer.loop.TrainConfig documents each; docs/RESULTS.md "
                             "lists them)")
        optional = "None" in str(fields[key].type)
        value = (None if optional and text.strip().lower() == "none"
                 else _parse_value(text, getattr(cfg, key)))
        cfg = replace(cfg, **{key: value})
    return cfg
