"""One estimator trained online from streamed transitions (what the service's learner drives).

It is Algorithm 1's estimator half for a single member: a double buffer
(U_s / U_v sampled 1:1, seeded from the checkpoint's replay core so that a
stream of only-safe transitions cannot erase the unsafe set learned
offline), and the same eq. 11-12 update (`trainer.estimator.estimator_update`)
the offline loop calls, with the rule the checkpoint was trained with
(`trained_rule`). Not thread-safe: one owner (the learner) calls it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import torch

from trainer.buffers import (
    DEFAULT_BATCH,
    DEFAULT_CAPACITY,
    DEFAULT_CORE_SIZE,
    SafetyReplay,
    safety_batch,
)
from trainer.checkpoint import Checkpoint, ReplayCore
from trainer.estimator import (
    UpdateRule,
    estimator_loss,
    estimator_update,
    rule_for,
)
from trainer.nets import MemberMLP, make_adam
from trainer.rng import MemberRandom
from trainer.system import Domain, SystemSpec
from trainer.transitions import Transitions

DEFAULT_UPDATES_PER_TRANSITION = 1
"""Gradient steps owed per logged transition by default: the service's setting, whose
learner pays them, and the deployed-shield experiment's online runs."""


@dataclass(frozen=True)
class OnlineConfig:
    """Hyperparameters of online learning."""

    buffer_capacity: int = DEFAULT_CAPACITY
    """N: capacity of U_s and of U_v."""
    batch_size: int = DEFAULT_BATCH
    """Minibatch size (half U_s, half U_v)."""
    lr: float = 1e-3
    """Adam learning rate."""
    seed: int = 0
    """Seed of the minibatch generator."""
    rule: UpdateRule | None = None
    """The eq. 11-12 update rule; None: the one the checkpoint was trained with
    (`trained_rule`)."""
    reservoir: bool | None = None
    """Whether a full U_s keeps a uniform sample of all it saw; None: as the checkpoint's
    training did (`trained_rule`)."""


RULE_FIELDS = ("est_snap", "est_unsafe_weight", "est_loss", "est_retention")
"""The `TrainConfig` fields that make the estimator's update rule and U_s's retention."""


def trained_rule(checkpoint: Checkpoint) -> tuple[UpdateRule, bool]:
    """The update rule and U_s retention (reservoir or not) that `checkpoint`'s estimator
    was trained with, so that online learning goes on with the same eq. 11-12 update: the
    fields of `RULE_FIELDS` its provenance's training config records (an online version
    carries its base's), the trainer's defaults for those it does not. ValueError naming
    the field where the record is no rule this trainer has.

    Every file `train` writes records all four. One that records none goes on with the
    defaults: an `init` or hand-written file, and one trained before the fields were
    recorded, such as the bundled default, which the paper's rule trained (README). The
    defaults are what the deployed-shield experiment measured online from it (the
    paper's target erodes the unsafe set it learns: `TrainConfig.est_snap`)."""
    from trainer.loop import TrainConfig  # the loop imports what this module is made of

    recorded = checkpoint.meta.provenance.config or {}
    fields = {name: recorded[name] for name in RULE_FIELDS if name in recorded}

    def problem(**values: object) -> str | None:
        try:
            replace(TrainConfig(), **values)
        except (TypeError, ValueError) as e:  # TypeError: a value of another type
            return str(e)
        return None

    if problem(**fields) is not None:
        # Each field alone, so that the message names the one that is wrong.
        said = "; ".join(f"{name} {value!r}: {why}" for name, value in fields.items()
                         if (why := problem(**{name: value})) is not None)
        raise ValueError("the checkpoint's training config records no update rule this "
                         f"trainer has ({said or problem(**fields)})")
    cfg = replace(TrainConfig(), **fields)
    return cfg.rule, cfg.est_retention == "reservoir"


log = logging.getLogger(__name__)

OUT_OF_DOMAIN = ("out of the model's domain (a state beyond it, or a step from an unsafe "
                 "location), or labelled with a next location the monitor does not step to")
LOSS_NOT_FINITE = ("the network's eq. 11 loss on it is not finite (its weights overflow "
                   "float32 there): other networks may learn from it")


class Refusal(NamedTuple):
    """Transitions `OnlineEstimator.screen` refuses, why, and for which models."""

    rows: np.ndarray
    """(n,) bool: the transitions refused."""
    reason: str
    scope: str
    """The models it holds for: a domain's fingerprint (`Domain.fingerprint`), or one
    network (`OnlineEstimator.model_scope`)."""


class OnlineEstimator:
    """A private, trainable copy of a checkpoint's estimator with its double buffer.

    Every method runs in inference mode (as `trainer.loop.train` does): the
    gradient is written by hand, and tensors without autograd state make each
    small op cheaper. All its tensors are made and changed inside it.
    """

    @torch.inference_mode()
    def __init__(self, checkpoint: Checkpoint, config: OnlineConfig | None = None) -> None:
        self.config = config or OnlineConfig()
        rule, reservoir = self.config.rule, self.config.reservoir
        if rule is None or reservoir is None:
            recorded = trained_rule(checkpoint)
            rule = recorded[0] if rule is None else rule
            reservoir = recorded[1] if reservoir is None else reservoir
        self.rule = rule_for(rule, checkpoint.spec.n_actions)
        """The update rule as it applies to this system (`trainer.estimator.rule_for`)."""
        self.reservoir = reservoir
        """Whether a full U_s keeps a uniform sample of all it saw."""
        self.spec: SystemSpec = checkpoint.spec
        shape = checkpoint.meta.network
        self.activation = shape.activation
        self.net = MemberMLP(1, shape.input_dim, shape.hidden, shape.output_dim,
                             activation=shape.activation, out_tanh=True)
        self.net.load_member_arrays(0, checkpoint.layers)
        self.optimizer = make_adam(self.net, self.config.lr)
        self.replay = SafetyReplay([True], self.config.buffer_capacity, self.spec,
                                   reservoir=reservoir)
        self.generator = MemberRandom(self.config.seed, [0])
        self.updates = 0
        self._checkpoint_sha256 = checkpoint.sha256
        core = checkpoint.replay_core
        if core is not None and len(core):
            # Screened as the log's rows are (a core written before a rule came may hold
            # rows it refuses, such as steps that start at an unsafe location).
            rows = core.merged()
            keep, refusals = self.screen(rows)
            for r in refusals:
                log.warning("%d of the checkpoint's %d replay-core transitions are left "
                            "out: %s", int(r.rows.sum()), len(rows), r.reason)
            self.replay.seed_member(0, rows if keep.all() else rows.take(keep),
                                    self.generator)

    @property
    def model_scope(self) -> str:
        """The network that judges rows now, as a quarantine scope (`screen`): the
        checkpoint's, which every learner from it starts with, or its online weights after
        so many updates, which no later learner has (a replay judges such rows again)."""
        base = f"network of checkpoint {self._checkpoint_sha256}"
        return base if self.updates == 0 else f"{base} after {self.updates} online updates"

    @torch.inference_mode()
    def add_transitions(self, t: Transitions) -> None:
        """Store checked transitions (see `screen`); G(l') comes from the monitor."""
        self.replay.seed_member(0, t, self.generator)

    @torch.inference_mode()
    def finite(self) -> bool:
        """Whether every weight is finite (a diverged update can leave NaN behind)."""
        return bool(torch.isfinite(self.net.flat).all())

    @torch.inference_mode()
    def screen(self, t: Transitions, checked_by: Domain | None = None
               ) -> tuple[np.ndarray, list[Refusal]]:
        """Which transitions may be trained on: (n,) bool, and why the others may not,
        each `Refusal` with the models it holds for.

        A transition is refused when a state of it is not finite or lies outside
        the model's domain, or when its next location is not the monitor's step
        (`Domain.outside_transitions`; logs from before the ingest check may hold such rows),
        for every model of this domain (`Domain.fingerprint`): a reload to a wider one may
        take it. `checked_by`: the domain whose `outside_transitions` every row has
        already passed (the service's ingest); when it is this model's, it is not asked
        again.

        Of the rest, those on which the current network's eq. 11 loss is not finite are
        refused for that network (`model_scope`): their states are in the domain, so the
        network is at fault (weights that overflow float32), not the rows, which another
        may learn from; one such row in a minibatch would turn the weights into NaN for
        good.
        """
        n = len(t)
        refusals: list[Refusal] = []
        bad = None if checked_by is self.spec.domain else self.spec.domain.outside_transitions(
            t.states, t.locations, t.actions, t.next_states, t.next_locations)
        keep = np.ones(n, dtype=bool) if bad is None else ~bad
        if bad is not None:
            refusals.append(Refusal(bad, OUT_OF_DOMAIN, self.spec.domain.fingerprint))
        if keep.any():
            kept = np.flatnonzero(keep)
            lost = self._unlearnable(t if bad is None else t.take(keep))
            if lost is not None:
                rows = np.zeros(n, dtype=bool)
                rows[kept[lost]] = True
                keep &= ~rows
                refusals.append(Refusal(rows, LOSS_NOT_FINITE, self.model_scope))
        return keep, refusals

    def _unlearnable(self, t: Transitions) -> np.ndarray | None:
        """(n,) bool where the network's loss on a row is not finite (every row where only
        the batch's loss is), None where it is finite."""
        batch = safety_batch(t, self.spec)
        if bool(torch.isfinite(estimator_loss(self.net, batch, self.rule)).all()):
            return None
        q = torch.cat([self.net(batch.inputs), self.net(batch.next_inputs)], dim=-1)[0]
        lost = ~torch.isfinite(q).all(dim=-1).numpy()
        return lost if lost.any() else np.ones(len(t), dtype=bool)

    @property
    def buffer_sizes(self) -> tuple[int, int]:
        """(|U_s|, |U_v|)."""
        return int(self.replay.safe.size[0]), int(self.replay.unsafe.size[0])

    @torch.inference_mode()
    def update(self, n_steps: int = 1, stop: Callable[[], bool] | None = None) -> float:
        """Run n gradient steps on eq. 11-12; returns the last loss (nan if no data).

        `stop`, asked before each step, ends the run early where it says so (the loss is
        then nan: the last step made did not compute it). A service that stops waits for
        its learner, and a run of many steps on a large minibatch took minutes."""
        if int(self.replay.size()[0]) == 0:
            return float("nan")
        loss: torch.Tensor | None = None
        for k in range(n_steps):
            if stop is not None and stop():
                return float("nan")
            batch = self.replay.sample(self.config.batch_size, self.generator)
            # Only the last step's loss is returned: the others need not be computed.
            loss = estimator_update(self.net, self.optimizer, batch, rule=self.rule,
                                    report=k == n_steps - 1)
            self.updates += 1
        return float("nan") if loss is None else float(loss[0])

    @torch.inference_mode()
    def layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """A copy of the current weights (numpy), for publishing an immutable snapshot."""
        return self.net.member_arrays(0)

    @torch.inference_mode()
    def replay_core(self, max_per_buffer: int = DEFAULT_CORE_SIZE) -> ReplayCore:
        """The newest transitions of U_s and U_v, for a checkpoint's replay core."""
        return self.replay.core(0, max_per_buffer)
