"""SystemSpec: what a checkpoint is about (state dimensions, actions, monitor).

The spec travels inside every checkpoint so that a consumer (the service, a
controller using `load_estimator`) can validate queries without knowing the
simulator: state names and scales, action names, and the monitor whose
outputs G(l) define the trusted unsafe signal.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import warnings
from collections.abc import Mapping, Sequence
from functools import cached_property
from typing import Annotated, Any

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    field_validator,
    model_serializer,
    model_validator,
)

from trainer.limits import F32_MAX, F32_TINY, OPEN_SIDE
from trainer.monitor import (
    ACTION_INPUT,
    Monitor,
    check_guard_spelling,
    monitor_from_json,
    monitor_inputs,
)


class RepeatedKeyError(ValueError):
    """A key twice in one JSON object (`unique_keys`): its own class, since json.loads
    raises a plain ValueError for other things too (a number over Python's digit limit)."""


def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """`json.loads`'s `object_pairs_hook` for a document that carries a spec (a system file,
    a checkpoint's metadata): an object is refused where a key repeats. json keeps the last,
    so a second "Failed": 1 in the outputs would silently make the failure safe, unseen by
    whoever reads the first."""
    doc = dict(pairs)
    if len(doc) != len(pairs):
        seen: set[str] = set()
        again = next(k for k, _ in pairs if k in seen or seen.add(k))  # type: ignore[func-returns-value]
        raise RepeatedKeyError(f"the key {again!r} appears twice in one object")
    return doc


class StateDim(BaseModel):
    """One named state dimension; the network sees value / scale."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(min_length=1)
    scale: float = Field(strict=True, allow_inf_nan=False, ge=F32_TINY, le=F32_MAX,
                         description="typical magnitude; the network input is value/scale "
                                     "(a positive float32: a number, not a string)")
    low: float | None = Field(
        None, allow_inf_nan=False,
        description="lowest value of the domain (the states the estimator vouches for); "
                    "None: an open side (specs from before domains), which reaches "
                    "OPEN_SIDE scales")
    high: float | None = Field(None, allow_inf_nan=False, description="highest value of the domain")

    @model_validator(mode="after")
    def _ordered(self) -> StateDim:
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"state {self.name!r}: low {self.low} must be below high {self.high}")
        return self

    @model_serializer(mode="wrap")
    def _omit_unbounded(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # A spec without a domain serialises exactly as before domains existed, so that
        # documents (and the hashes over them) of older specs do not change.
        doc = handler(self)
        for side in ("low", "high"):
            if doc.get(side) is None:
                doc.pop(side, None)
        return doc


class SystemSpec(BaseModel):
    """State names and scales, action names and the safety monitor of one system."""

    model_config = ConfigDict(frozen=True, extra="forbid", ignored_types=(cached_property,))

    name: str = Field(min_length=1)
    env_id: str | None = None
    state: list[StateDim] = Field(min_length=1)
    actions: list[Annotated[str, Field(min_length=1)]] = Field(min_length=2)
    monitor_doc: dict[str, Any] = Field(alias="monitor")

    @field_validator("env_id")
    @classmethod
    def _env_id_form(cls, v: str | None) -> str | None:
        if v is not None:
            module, sep, name = v.partition(":")
            if not v.strip() or (sep and not (module.strip() and name.strip())):
                raise ValueError(f"env_id must be a Gymnasium id, 'Name-v0' or "
                                 f"'module:Name-v0', got {v!r}")
        return v

    @field_validator("actions")
    @classmethod
    def _unique_actions(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"action names must be unique, got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> SystemSpec:
        names = [d.name for d in self.state]
        if len(set(names)) != len(names):
            raise ValueError(f"state names must be unique, got {names}")
        if ACTION_INPUT in names:
            raise ValueError(f"no state dimension may be named {ACTION_INPUT!r}: the monitor "
                             "reads the action taken under that name")
        for name in names:
            check_guard_spelling(name, "state name")
        self.monitor  # noqa: B018  (parse now so a bad monitor fails validation)
        return self

    def learnable_problem(self) -> str | None:
        """Why no estimator can be learned and judged on this system (None if one can): the
        estimator learns from the monitor's -1 signals, so a monitor that starts failed, or
        whose failure no episode can reach, gives none, and every mask would pass
        calibration without a fall, vouched for by nothing."""
        monitor = self.monitor
        initial = monitor.locations[monitor.initial_index]
        if monitor.unsafe_mask[monitor.initial_index]:
            return (f"the monitor's initial location {initial!r} is unsafe (output -1): every "
                    "episode would have failed at its start")
        if not self.domain.failure_reachable:
            return (f"the monitor has no unsafe location (output -1) that an episode can reach "
                    f"from {initial!r}: there is no failure to learn from")
        return None

    @cached_property
    def monitor(self) -> Monitor:
        return monitor_from_json(self.monitor_doc)

    def model_copy(self, *, update: Mapping[str, Any] | None = None,
                   deep: bool = False) -> SystemSpec:
        """A copy, with what this spec derived from its fields (`monitor`, `domain`)
        derived again: pydantic copies the instance's dict, cached values included, so a
        copy with other bounds would otherwise judge states by the original's domain."""
        out = super().model_copy(update=update, deep=deep)
        for name, attr in vars(SystemSpec).items():
            if isinstance(attr, cached_property):
                out.__dict__.pop(name, None)
        return out

    @property
    def state_names(self) -> list[str]:
        return [d.name for d in self.state]

    @property
    def external_inputs(self) -> list[str]:
        """Monitor inputs that are neither a state dimension nor the action: alarm lines
        only a client sees (or a misspelt state name). Where a location's guards read
        one, its states and transitions cannot be checked against the monitor."""
        return [n for n in self.monitor.inputs if n not in {*self.state_names, ACTION_INPUT}]

    @property
    def n_state(self) -> int:
        return len(self.state)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def n_locations(self) -> int:
        return len(self.monitor.locations)

    @property
    def input_dim(self) -> int:
        """Estimator input: scaled state followed by a one-hot location."""
        return self.n_state + self.n_locations

    def scales(self) -> np.ndarray:
        return np.array([d.scale for d in self.state], dtype=np.float64)

    @cached_property
    def domain(self) -> Domain:
        """The states this system's estimators vouch for (see `Domain`)."""
        return Domain(self)

    @classmethod
    def from_monitor(
        cls, name: str, state: list[StateDim], actions: list[str], monitor: Monitor,
        env_id: str | None = None,
    ) -> SystemSpec:
        return cls(name=name, env_id=env_id, state=state, actions=actions,
                   monitor=monitor.to_json())

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json", by_alias=True)


def _bound(value: float, low: bool) -> str:
    """A range's bound in few digits that still judge as it does. A trained range comes
    from float32 states, whose float64 repr reads 21.000001907348633 for 21.000002: where
    the bound is a float32, the fewest digits that read back as that float32 and lie on the
    bound's inner side (a low bound's not below it, a high one's not above), so that a
    state the domain refuses never reads as inside the range said; the shortest float64
    repr otherwise."""
    value = float(value)
    if not abs(value) <= float(np.finfo(np.float32).max):
        return repr(value)
    single = np.float32(value)
    if float(single) != value:
        return repr(value)
    for precision in range(1, 18):
        digits = f"{value:.{precision}g}"
        back = float(digits)
        if back == value:
            return repr(value)  # as the domain's own bounds read (3.0, not 3)
        if np.float32(back) == single and (back >= value if low else back <= value):
            return digits
    return repr(value)


class Domain:
    """The states an estimator vouches for; outside them the answer is "all blocked".

    A state is out of domain when
    * a value lies outside its dimension's `low`/`high` (inclusive; a dimension
      without them, in specs from before domains, is unbounded on that side);
    * the monitor cannot be at that location with that state: no step of the
      monitor ends there. The trainer steps the monitor on the state reached and
      the action that led to it, l' = delta(l, s', a), so (s, l) is reachable
      exactly when delta(p, s, a) = l for some action a and some location p: l
      itself (its guards keep s there) or one with a transition into l that an
      episode can be at (safe, and reached from the initial location without
      passing an unsafe one: an episode ends at a failure). A location no episode
      reaches has no state in domain (`location_unreached`). For the
      pendulum, |theta| >= 0.35 at "Upright" is unreachable (Upright's guard
      leaves for Fallen, and nothing leads into Upright): a sensor glitch must not
      read as "everything allowed". Some action, not every: a guard may read the
      action (``action == 2 and x > 0.8``), which a query does not know. Some p,
      not only l: in a chained monitor (Normal -> Warning at temp >= 4, Warning
      -> Failed at temp >= 8) temp 9 at Warning is where a jump from Normal lands,
      though Warning's own guard fires there;
    * for a query, the location is one the monitor calls unsafe (G(l) = -1): the
      system has already failed there, and the network was never trained at such a
      location (eq. 12 stops the bootstrap at it), so its values mean nothing.
      Transitions do reach such locations (U_v is made of them), so the check of a
      transition's next state leaves this rule out (``at_unsafe=False``); its state
      keeps it: no transition starts where the episode has ended
      (`TRANSITION_AT_UNSAFE`).

    A transition is refused also when its next location is not where the monitor
    steps from its location on its next state and action (`mislabelled`).

    States are checked as float64, the values as they were sent, both by
    `Estimator.query` and by the service, so both give the same verdicts.
    """

    TRANSITION_AT_UNSAFE: tuple[bool, bool] = (True, False)
    """Per state of a transition, (s at l, s' at l'): whether an unsafe location puts it
    out of domain (`outside`'s `at_unsafe`). A transition may end at an unsafe location
    (the falls U_v is made of) but not start at one: an episode ends at its failure, and
    rows after it (the system stepped on where it has failed) would crowd the falls out
    of U_v while teaching values at a location no query is answered at."""

    OUT_OF_BOUNDS = "state_out_of_bounds"
    UNTRAINED = "state_not_trained_on"
    LEFT_LOCATION = "monitor_leaves_location"
    UNREACHED_LOCATION = "location_unreached"
    UNSAFE_LOCATION = "location_unsafe"
    MISLABELLED = "monitor_disagrees"

    def __init__(self, spec: SystemSpec) -> None:
        self.names = spec.state_names
        self.low = np.array([-np.inf if d.low is None else d.low for d in spec.state])
        self.high = np.array([np.inf if d.high is None else d.high for d in spec.state])
        # What every state value is compared with: an open side reaches OPEN_SIDE scales
        # (within float32; from the other side's bound where that is given, so the domain
        # is never empty), and a comparison with NaN is False, so NaN and infinities are
        # outside on every dimension (the network could not answer them), whatever the
        # caller checked first.
        reach = OPEN_SIDE * spec.scales()
        low_known, high_known = np.isfinite(self.low), np.isfinite(self.high)
        self._lo = np.where(low_known, self.low, np.maximum(
            np.where(high_known, self.high, 0.0) - reach, -F32_MAX))
        self._hi = np.where(high_known, self.high, np.minimum(
            np.where(low_known, self.low, 0.0) + reach, F32_MAX))
        self._declared = (self._lo, self._hi)
        """The system's own bounds (`within` narrows `_lo`, `_hi` inside them)."""
        self.trained: tuple[np.ndarray, np.ndarray] | None = None
        """The range of the states an estimator learned from, where `within` set one."""
        self._fingerprint(spec.monitor)
        monitor = spec.monitor
        self._monitor = monitor
        self._actions = np.arange(spec.n_actions, dtype=np.float64)[None, :]
        self._action_names = tuple(spec.actions)
        self._unsafe = monitor.unsafe_mask
        """Per location: the monitor's output there is -1."""
        known = {*self.names, ACTION_INPUT}
        n_loc = len(monitor.locations)
        evaluable = [monitor.inputs_from(at) <= known for at in range(n_loc)]
        """Per location: its step rule reads only the state and the action, so a query
        or a transition can be put through it."""
        self._evaluable = np.array(evaluable, dtype=bool)
        edges = [(monitor.index(t.source), monitor.index(t.target))
                 for t in monitor.transitions if t.source != t.target]
        # Where an episode can be: the initial location and whatever its transitions lead
        # to, never on from an unsafe one (an episode ends when the output turns -1).
        onward: list[list[int]] = [[] for _ in range(n_loc)]
        for src, tgt in edges:
            onward[src].append(tgt)
        reached = {monitor.initial_index}
        frontier = [monitor.initial_index]
        while frontier:
            at = frontier.pop()
            for nxt in () if self._unsafe[at] else onward[at]:
                if nxt not in reached:
                    reached.add(nxt)
                    frontier.append(nxt)
        self._never = np.array([at not in reached for at in range(n_loc)], dtype=bool)
        """Per location: no episode ever reaches it, so no state there is one."""
        self.failure_reachable = bool((self._unsafe & ~self._never).any())
        """Whether an episode can reach an unsafe location (G = -1) at all."""
        # The steps that can end at each location besides staying there: from each
        # location an episode can be at, safe, with a transition into it and a step rule
        # that can be evaluated (one reading an alarm line cannot say where it leads, so
        # it vouches for nothing; `_unreached`).
        into: list[set[int]] = [set() for _ in range(n_loc)]
        for src, tgt in edges:
            if not (self._never[src] or self._unsafe[src]) and evaluable[src]:
                into[tgt].add(src)
        self._arrivals: tuple[tuple[int, ...], ...] = tuple(tuple(sorted(s)) for s in into)
        leaves = {src for src, _ in edges}
        # A location's reachability is checked when its guards can take a state away from
        # it and read only the state and the action: a guard reading another input (an
        # alarm line the client sees) cannot be evaluated from a query, so its location
        # has no such check (bounds still apply), while every other location keeps its own.
        self._checked = np.array([at in leaves and evaluable[at] for at in range(n_loc)],
                                 dtype=bool)

    def _fingerprint(self, monitor: Monitor) -> None:
        doc: dict[str, Any] = {"low": self._lo.tolist(), "high": self._hi.tolist(),
                               "monitor": monitor.to_json()}
        if self.trained is not None:  # bounds alone do not say which rule refuses
            doc["trained"] = [a.tolist() for a in self.trained]
        self.fingerprint = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:32]
        """What decides this domain's verdicts (bounds, monitor): two domains with the same
        fingerprint refuse the same states and transitions."""

    def within(self, low: Sequence[float], high: Sequence[float]) -> Domain:
        """This domain narrowed to the range of the states an estimator learned from.

        Training fed the network nothing outside that range: its answers there are
        extrapolation, which no training vouches for, so a state beyond it on any
        dimension is out of domain (`UNTRAINED`), inside the system's bounds or not.
        """
        lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        if lo.shape != self._lo.shape or hi.shape != self._lo.shape or not (
                np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all()):
            raise ValueError(f"a trained range is finite low <= high for each of {self.names}")
        out = copy.copy(self)
        out.trained = (lo, hi)
        out._lo, out._hi = np.maximum(self._lo, lo), np.minimum(self._hi, hi)
        # Finite on every side now: an out-of-domain state's fallback is judged at the
        # nearest trained point, not at the untrained state itself (`stand_in`).
        out.low, out.high = out._lo.copy(), out._hi.copy()
        out._fingerprint(self._monitor)
        return out

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) as every state is compared with them: finite, an open side at
        `OPEN_SIDE` scales, narrowed by `within` where it was."""
        return self._lo.copy(), self._hi.copy()

    def outside(self, states: np.ndarray, locations: int | np.ndarray, at_unsafe: bool = True
                ) -> np.ndarray | None:
        """(n,) bool, True where out of domain; None when every state is inside.

        `states` (n, n_state), `locations` one index or one per state; NaN, infinities
        and values beyond float32 are outside on every dimension.
        `at_unsafe`: whether a state at an unsafe location is out of domain (True
        for a query; False for a state of a transition). None is the common answer
        and costs two comparisons when no guard leaves the locations asked about.
        """
        states = np.asarray(states, dtype=np.float64)
        n = states.shape[0]
        if n == 0:  # nothing to be outside (a guard may not read the state)
            return None
        if self._one(locations) is None:  # one per state; a (1,) array is for all of them
            locations = np.broadcast_to(np.asarray(locations, dtype=np.int64), (n,))
        if at_unsafe:
            unsafe = self._at_unsafe(locations, n)
            if unsafe is not None:
                rest = self.outside(states, locations, at_unsafe=False)
                return unsafe if rest is None else unsafe | rest
        bad = None
        inside = self._inside(states)
        if not inside.all():  # the common answer is "all inside": one reduction for it
            bad = ~inside.all(axis=1)
        unreached = self._unreached(states, locations)
        if unreached is not None:
            bad = unreached if bad is None else bad | unreached
        return bad

    def stand_in(self, states: np.ndarray, outside: np.ndarray) -> np.ndarray:
        """The network's input for states answered out of domain (`outside`, (n,) bool):
        each such row becomes the nearest in-bounds point (0 on an unbounded dimension or
        for NaN), the others stay; float32. The network never sees an out-of-domain value
        (it may overflow float32); what it answers there serves only the fallback."""
        bounded = np.isfinite(self.low) & np.isfinite(self.high)
        near = np.where(bounded & ~np.isnan(states), np.clip(states, self.low, self.high), 0.0)
        return np.where(outside[:, None], near, states).astype(np.float32)

    def outside_transitions(self, states: np.ndarray, locations: np.ndarray,
                            actions: np.ndarray, next_states: np.ndarray,
                            next_locations: np.ndarray) -> np.ndarray | None:
        """(n,) bool, True where a transition's state or next state is not finite, beyond
        float32 or out of domain (`outside`, with `at_unsafe` as `TRANSITION_AT_UNSAFE`
        says: one that starts at an unsafe location is refused, one that ends there is
        not), or where its next location is not the monitor's (`mislabelled`); None where
        every one is fine. What the service's ingest refuses, as a mask."""
        bad = None
        cleaned = []
        for s, where, at_unsafe in zip((states, next_states), (locations, next_locations),
                                       self.TRANSITION_AT_UNSAFE, strict=True):
            s = np.asarray(s, dtype=np.float64)
            out = self.outside(s, where, at_unsafe)  # not finite, beyond float32 too
            if out is not None:
                bad = out if bad is None else bad | out
                s = np.where(out[:, None], 0.0, s)  # the monitor steps on values it can read
            cleaned.append(s)
        wrong = self.mislabelled(locations, actions, cleaned[1], next_locations)
        if wrong is not None:
            bad = wrong if bad is None else bad | wrong
        return bad if bad is not None and bad.any() else None

    def mislabelled(self, locations: np.ndarray, actions: np.ndarray,
                    next_states: np.ndarray, next_locations: np.ndarray
                    ) -> np.ndarray | None:
        """(n,) bool, True where the monitor stepped from a transition's location on its
        next state and action, l' = delta(l, s', a) as every rollout steps it, does not
        end at the transition's next location; None where every one agrees.

        The learner routes a transition by G(l'), so a fall labelled safe would teach
        the estimator that a failing action is safe. A location whose step rule reads
        another input than the state and the action cannot be put through it: its
        transitions are taken as labelled.
        """
        states = np.asarray(next_states, dtype=np.float64)
        n = states.shape[0]
        loc = np.broadcast_to(np.asarray(locations, dtype=np.int64), (n,))
        nxt = np.broadcast_to(np.asarray(next_locations, dtype=np.int64), (n,))
        acts = np.broadcast_to(np.asarray(actions, dtype=np.float64), (n,))
        wrong = np.zeros(n, dtype=bool)
        for at in np.unique(loc[self._evaluable[loc]]).tolist():  # location by location
            rows = np.flatnonzero(loc == at)
            ends = self._monitor.next_from(
                at, monitor_inputs(self.names, states[rows], acts[rows]), (rows.size,))
            wrong[rows] = ends != nxt[rows]
        return wrong if wrong.any() else None

    @staticmethod
    def _one(locations: int | np.ndarray) -> int | None:
        """The location index when one location is asked for all states, else None."""
        if isinstance(locations, (int, np.integer)) or (
                isinstance(locations, np.ndarray) and locations.ndim == 0):
            return int(locations)
        return None

    def _at_unsafe(self, locations: int | np.ndarray, n: int) -> np.ndarray | None:
        """(n,) bool, True where the location is unsafe; None where none is."""
        at = self._one(locations)
        if at is not None:
            return np.ones(n, dtype=bool) if self._unsafe[at] else None
        rows = self._unsafe[np.asarray(locations, dtype=np.int64)]
        return rows if rows.any() else None

    def _unreached(self, states: np.ndarray, locations: int | np.ndarray
                   ) -> np.ndarray | None:
        """(n,) bool, True where no step of the monitor ends at the location with the
        state (see the class docstring); None where every state is reachable."""
        at = self._one(locations)
        if at is not None:
            if self._never[at]:
                return np.ones(states.shape[0], dtype=bool)
            if not self._checked[at]:
                return None
            shape = (states.shape[0], self._actions.shape[1])
            exits = self._monitor.exits(at, self._inputs(states), shape)
            if not exits.any():  # the common answer: one reduction, nothing broadcast
                return None
            if exits.ndim != 2 or exits.shape[0] != shape[0]:  # a guard without the state
                exits = np.broadcast_to(exits, shape)
            unreached = exits.all(axis=1)  # no action keeps the state at `at`
            for source in self._arrivals[at]:  # nor leads to it from another location
                if not unreached.any():
                    return None
                rows = np.flatnonzero(unreached)
                ends = self._monitor.next_from(source, self._inputs(states[rows]),
                                               (rows.size, shape[1]))
                unreached[rows[(ends == at).any(axis=1)]] = False
            return unreached if unreached.any() else None
        loc = np.asarray(locations, dtype=np.int64)
        decided = self._checked | self._never
        if not decided[loc].any():
            return None
        unreached = np.zeros(loc.shape[0], dtype=bool)
        for at in np.unique(loc[decided[loc]]).tolist():  # location by location
            rows = np.flatnonzero(loc == at)
            part = self._unreached(states[rows], at)
            if part is not None:
                unreached[rows] = part
        return unreached if unreached.any() else None

    def _inputs(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """The monitor's inputs for (state, action) pairs: a guard may read the action (a
        state is reachable when some action's step ends at its location, `_unreached`)."""
        return monitor_inputs(self.names, states[:, :, None], self._actions)

    def reasons(self, states: np.ndarray, locations: int | np.ndarray, rows: np.ndarray
                ) -> list[str | None]:
        """Per queried state (`outside` with `at_unsafe`): None inside the domain, else why
        not (names the unsafe location, the dimension or the guard)."""
        states = np.asarray(states, dtype=np.float64)
        locs = np.broadcast_to(np.asarray(locations, dtype=np.int64), (states.shape[0],))
        out: list[str | None] = [None] * states.shape[0]
        idx = np.flatnonzero(rows)
        bounds = self._out_of_bounds(states[idx])
        by_location: dict[int, str] = {}  # these reasons name only the location: once each
        for i, why in zip(idx.tolist(), bounds, strict=True):
            loc = int(locs[i])
            if self._unsafe[loc] or not why:
                out[i] = by_location.get(loc) or by_location.setdefault(
                    loc, self._unsafe_location(loc) if self._unsafe[loc] else self._left(loc))
            else:
                out[i] = why
        return out

    def reason(self, state: np.ndarray, location: int, at_unsafe: bool) -> str:
        """Why one state (n_state,) of a transition at a location index is out of domain
        (`outside`; `at_unsafe` as `TRANSITION_AT_UNSAFE` says for its place)."""
        if at_unsafe and self._unsafe[location]:
            return self._unsafe_location(location, transition=True)
        return self._out_of_bounds(np.asarray(state, np.float64)[None, :])[0] or self._left(
            location)

    def mislabel_reason(self, location: int, action: int, next_location: int,
                        next_state: np.ndarray) -> str:
        """Why a transition is `mislabelled`: where the monitor goes instead."""
        names = self._monitor.locations
        inputs = monitor_inputs(self.names, np.asarray(next_state, np.float64)[None, :],
                                np.array([float(action)]))
        ends = int(self._monitor.next_from(location, inputs, (1,))[0])
        return (f"{self.MISLABELLED}: from {names[location]!r} under action "
                f"{self._action_names[action]!r} ({action}) the monitor goes to "
                f"{names[ends]!r} with this next state, not {names[next_location]!r}")

    def excursions(self, states: np.ndarray) -> tuple[int, list[str]]:
        """How many of `states` (n, n_state) leave the bounds, and each dimension they
        leave, as 'name in [min, max], domain [low, high]' ((0, []) when all lie inside)."""
        states = np.asarray(states, dtype=np.float64)
        out = ~self._inside(states)
        finite = np.where(np.isfinite(states), states, np.nan)
        with warnings.catch_warnings():  # a column of NaN alone has no range: nan, said so
            warnings.simplefilter("ignore", RuntimeWarning)
            low, high = np.nanmin(finite, axis=0), np.nanmax(finite, axis=0)
        return int(np.count_nonzero(out.any(axis=1))), [
            f"{name} in [{low[j]:.6g}, {high[j]:.6g}]"
            f"{' and not finite' if not np.isfinite(states[:, j]).all() else ''}, "
            f"domain [{self._lo[j]:.6g}, {self._hi[j]:.6g}]"
            for j, name in enumerate(self.names) if out[:, j].any()]

    def spans(self, sets: Mapping[str, np.ndarray]) -> list[str]:
        """Per dimension, 'name: domain [low, high]; label [min, max]; ...' for each named
        (n, n_state) set of states (an empty one is left out): how far a truth and the
        training data reach, beside this domain's bounds."""
        ranges = {label: (np.min(s, axis=0), np.max(s, axis=0))
                  for label, s in sets.items() if len(s)}
        return [f"{name}: domain [{self._lo[j]:.6g}, {self._hi[j]:.6g}]" + "".join(
                    f"; {label} [{lo[j]:.6g}, {hi[j]:.6g}]" for label, (lo, hi) in ranges.items())
                for j, name in enumerate(self.names)]

    def outside_bounds(self, states: np.ndarray) -> np.ndarray:
        """(n,) bool: some value of the state lies beyond its dimension's bounds (or is not
        finite): the first rule of `outside`, without the monitor's."""
        return ~self._inside(np.asarray(states, dtype=np.float64)).all(axis=1)

    def _inside(self, states: np.ndarray) -> np.ndarray:
        """(n, n_state) bool: each value within its dimension's bounds (`_lo`, `_hi`)."""
        return (states >= self._lo) & (states <= self._hi)

    def _out_of_bounds(self, states: np.ndarray) -> list[str]:
        """Per state (n, n_state), its first dimension outside the bounds, as a reason (''
        where none is). Spelled dimension by dimension: one template each, the value put
        in per state (a query of thousands of states outside names each one's value)."""
        out = [""] * states.shape[0]
        outside = ~self._inside(states)
        first = np.where(outside.any(axis=1), outside.argmax(axis=1), -1)
        for j, name in enumerate(self.names):
            rows = np.flatnonzero(first == j)
            if not rows.size:
                continue
            values = states[rows, j]
            lo, hi = float(self._declared[0][j]), float(self._declared[1][j])
            untrained = (values >= lo) & (values <= hi) if self.trained is not None else \
                np.zeros(rows.size, dtype=bool)
            finite = np.isfinite(values)
            # Shortest round-trip digits (repr): 4.0000001 must not read as 4 beside [-4, 4].
            head = (f"{self.UNTRAINED}: {name} = ", f"{self.OUT_OF_BOUNDS}: {name} = ")
            tail = (f" is outside the states the estimator learned from, {name} in "
                    f"[{_bound(self.trained[0][j], True)}, "
                    f"{_bound(self.trained[1][j], False)}] (the "
                    f"system's domain is [{lo!r}, {hi!r}])" if self.trained is not None else "",
                    f" is outside the domain [{lo!r}, {hi!r}]")
            for r, v, t, f in zip(rows.tolist(), values.tolist(), untrained.tolist(),
                                  finite.tolist(), strict=True):
                out[r] = (head[0] + repr(v) + tail[0] if t else
                          head[1] + repr(v) + tail[1] + ("" if f else " (not a finite number)"))
        return out

    def _left(self, location: int) -> str:
        where = self._monitor.locations[location]
        if self._never[location]:
            return (f"{self.UNREACHED_LOCATION}: no episode reaches {where!r}: no "
                    f"transition leads there from {self._monitor.initial!r} without passing "
                    "an unsafe location, so the estimator never learned there")
        return (f"{self.LEFT_LOCATION}: the monitor cannot be at {where!r} with this "
                f"state: under every action its guards move the state out of {where!r}, "
                "and no transition into it ends there")

    def _unsafe_location(self, location: int, transition: bool = False) -> str:
        where = self._monitor.locations[location]
        said = (f"{self.UNSAFE_LOCATION}: the monitor's output at {where!r} is -1: the "
                "system has already failed there")
        if transition:
            return (f"{said} and its episode has ended, so no transition starts there (send "
                    "none after a failure)")
        return f"{said}, and the estimator answers only for safe locations"


def pendulum_spec(limit: float = 0.35) -> SystemSpec:
    """The paper's inverse pendulum with its Upright/Fallen monitor."""
    from trainer.envs.pendulum import ACTION_NAMES, ENV_ID, STATE_NAMES, PendulumParams
    from trainer.monitor import upright_fallen_monitor

    # Scales bring the region of interest (|theta| < 0.35, |omega| <= 2) to about [-1, 1].
    # The domain is the env's observation space (theta in [-pi, pi], omega within
    # max_speed); the monitor's region (|theta| < limit while Upright) is its guard,
    # which `Domain` checks per location (docs/SERVICE.md, "Fail closed").
    speed = PendulumParams().max_speed
    return SystemSpec.from_monitor(
        name="inverse_pendulum",
        env_id=ENV_ID,
        state=[StateDim(name=STATE_NAMES[0], scale=limit, low=-math.pi, high=math.pi),
               StateDim(name=STATE_NAMES[1], scale=2.0, low=-speed, high=speed)],
        actions=list(ACTION_NAMES),
        monitor=upright_fallen_monitor(limit),
    )
