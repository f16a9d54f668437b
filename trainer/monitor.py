"""Safety monitors as data: deterministic Moore machines over named inputs.

The paper (section "Safety Monitors", Definition 2) defines a safety monitor
as a deterministic Moore machine ``A = <L, l0, I, delta, G>``:

* ``L`` -- a finite set of named locations (here an ordered tuple, so that a
  location also has an integer *index*: the estimator one-hot encodes it);
* ``l0`` -- the initial location;
* ``I`` -- the input variables: the MDP state variables and the action, by
  name (e.g. ``theta``, ``omega``, ``action``);
* ``delta`` -- the transition function. We write it as a list of transitions
  ``source --guard--> target`` whose guards are boolean expressions over the
  inputs, such as ``abs(theta) >= 0.35``. The transitions leaving a location
  are tried in declaration order and the first whose guard holds fires; if
  none holds the monitor stays where it is. That priority rule is what makes
  the machine deterministic even when guards overlap;
* ``G`` -- the output, ``G(l) in {+1, -1}``: +1 marks a safe location, -1 an
  unsafe one.

Several monitors are combined with :func:`product` into a single one whose
output is +1 exactly when every component outputs +1, as the paper does.

The guard language (parsing, type checks, evaluation) is `trainer.guards`.
"""

from __future__ import annotations

import keyword
import math
import unicodedata
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from trainer.guards import (
    GUARD_FUNCTIONS,
    MAX_GUARD_DEPTH,
    MAX_GUARD_LENGTH,
    Guard,
    GuardError,
    numeric_input,
    parse_guard,
)
from trainer.transitions import routes_to_unsafe

__all__ = [
    "ACTION_INPUT",
    "GUARD_FUNCTIONS",
    "MAX_GUARD_DEPTH",
    "MAX_GUARD_LENGTH",
    "MAX_PRODUCT_GUARD_TEXT",
    "MAX_PRODUCT_LOCATIONS",
    "MAX_PRODUCT_TRANSITIONS",
    "Guard",
    "GuardError",
    "Monitor",
    "MonitorTransition",
    "monitor_from_json",
    "parse_guard",
    "product",
    "upright_fallen_monitor",
]

MAX_PRODUCT_LOCATIONS = 4096
"""Largest product :func:`product` will expand (locations grow multiplicatively)."""

MAX_PRODUCT_TRANSITIONS = 50_000
"""Most transitions :func:`product` will expand. Transitions grow faster than locations
(three fully connected 16-location components: 4096 locations, 16.8 million transitions),
and each is a guard to parse and, at every step, to evaluate; a fully connected product of
three 6-location monitors has 46,440 (docs/SYSTEMS.md, the domain check's cost)."""

MAX_PRODUCT_GUARD_TEXT = 10_000_000
"""Most characters the guards of a product :func:`product` expands may have in all: each
product guard repeats its components' earlier guards (the priority rule), so long ones
multiply the parsing even where the transitions are few (46,440 take some 7.6 million)."""

ACTION_INPUT = "action"
"""The monitor input that carries the action taken (its index); no state dimension may
have this name, or the action would silently stand in for it (`monitor_inputs`)."""


# --------------------------------------------------------------------------- monitors


def check_guard_spelling(name: str, what: str) -> None:
    """ValueError where a guard could never name `name`: Python reads identifiers
    NFKC-normalised (the micro sign as a Greek mu), so the name must be spelled so."""
    normal = unicodedata.normalize("NFKC", name)
    if normal != name:
        raise ValueError(f"{what} {name!r} reads as {normal!r} in a guard (identifiers are "
                         "NFKC-normalised); spell it that way, in the state names too")


def monitor_inputs(names: Sequence[str], states: np.ndarray, actions: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """The monitor's inputs for a batch: each state dimension by its name (column i of
    `states`, shape (n, S) or (n, S, 1)) and the action taken, `actions`."""
    inputs = {name: states[:, i] for i, name in enumerate(names)}
    inputs[ACTION_INPUT] = actions
    return inputs


@dataclass(frozen=True)
class MonitorTransition:
    """``source --guard--> target``; ``guard`` is the expression text."""

    source: str
    target: str
    guard: str

    def to_json(self) -> dict[str, str]:
        return {"source": self.source, "target": self.target, "guard": self.guard}


_TRANSITION_KEYS = frozenset({"source", "target", "guard"})
_MOORE_KEYS = frozenset({"type", "locations", "initial", "outputs", "inputs", "transitions"})


def _str_list(value: Any, what: str) -> list[str]:
    # A bare string is a Sequence[str] too; accepting it would split "Upright" into letters.
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ValueError(f"{what} must be a list of strings, got {type(value).__name__} {value!r}")
    bad = [v for v in value if not isinstance(v, str)]
    if bad:
        raise ValueError(f"{what} must be strings, got {bad!r}")
    return list(value)


class Monitor:
    """A safety monitor: deterministic Moore machine ``<L, l0, I, delta, G>``.

    Locations are addressed by name or by index into :attr:`locations`.
    Instances are immutable by convention (attributes are not to be assigned;
    :attr:`output_array` is read-only).
    """

    def __init__(
        self,
        locations: Sequence[str],
        initial: str,
        outputs: Mapping[str, int],
        transitions: Sequence[MonitorTransition],
        inputs: Sequence[str],
    ) -> None:
        locs = _str_list(locations, "locations")
        if not locs:
            raise ValueError("a monitor needs at least one location")
        seen: set[str] = set()
        for name in locs:
            if not name:
                raise ValueError("location names must be non-empty strings")
            if name in seen:
                raise ValueError(f"duplicate location {name!r} in {locs}")
            seen.add(name)
        self.locations: tuple[str, ...] = tuple(locs)
        self._index: dict[str, int] = {name: i for i, name in enumerate(locs)}

        names = _str_list(inputs, "inputs")
        for name in names:
            if not name.isidentifier() or keyword.iskeyword(name) or name in GUARD_FUNCTIONS:
                raise ValueError(
                    f"input name {name!r} must be an identifier that is not a keyword "
                    f"or a guard function ({', '.join(sorted(GUARD_FUNCTIONS))})"
                )
            if name.startswith("__"):
                raise ValueError(f"input name {name!r} must not start with '__'")
            check_guard_spelling(name, "input name")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"duplicate input name(s) {dup} in {names}")
        self.inputs: tuple[str, ...] = tuple(names)

        if not isinstance(initial, str):
            raise ValueError(f"initial location must be a string, got {initial!r}")
        self.initial: str = initial
        self.initial_index: int = self._known(initial, "initial location")

        if not isinstance(outputs, Mapping):
            raise ValueError(f"outputs must map location names to +1/-1, got {outputs!r}")
        extra = sorted(str(k) for k in outputs if k not in self._index)
        if extra:
            raise ValueError(
                f"outputs given for unknown location(s) {extra}; known: {list(self.locations)}"
            )
        missing = [name for name in self.locations if name not in outputs]
        if missing:
            raise ValueError(f"no output G(l) for location(s) {missing}")
        out = []
        for name in self.locations:
            g = outputs[name]
            # bool is an int subclass and 1.0 == 1; G is exactly the integers +1/-1.
            integral = isinstance(g, (int, np.integer)) and not isinstance(g, (bool, np.bool_))
            if not integral or g not in (1, -1):
                raise ValueError(f"output of location {name!r} must be +1 or -1, got {g!r}")
            out.append(int(g))
        self.output_array: np.ndarray = np.array(out, dtype=np.int64)
        self.output_array.setflags(write=False)

        declared = frozenset(self.inputs)
        trans: list[MonitorTransition] = []
        guards: list[Guard] = []
        outgoing: list[list[tuple[Guard, int]]] = [[] for _ in self.locations]
        for k, t in enumerate(transitions):
            if not isinstance(t, MonitorTransition):
                raise ValueError(f"transition {k} must be a MonitorTransition, got {t!r}")
            src = self._known(t.source, f"source of transition {k}")
            tgt = self._known(t.target, f"target of transition {k}")
            try:
                guard = Guard(t.guard, declared)
            except GuardError as exc:
                raise GuardError(f"transition {k} ({t.source} -> {t.target}): {exc}") from None
            trans.append(t)
            guards.append(guard)
            outgoing[src].append((guard, tgt))
        self.transitions: tuple[MonitorTransition, ...] = tuple(trans)
        self.guards: tuple[Guard, ...] = tuple(guards)
        self._outgoing: tuple[tuple[tuple[Guard, int], ...], ...] = tuple(map(tuple, outgoing))
        self.required_inputs: frozenset[str] = frozenset().union(*(g.names for g in guards))
        """Inputs that :meth:`step` needs (those some guard reads)."""

    def inputs_from(self, loc: int) -> frozenset[str]:
        """Inputs that the guards of the transitions leaving location `loc` read."""
        return frozenset().union(*(g.names for g, _ in self._outgoing[loc]))

    # -- lookups
    def _known(self, name: Any, what: str) -> int:
        if not isinstance(name, str) or name not in self._index:
            raise ValueError(
                f"unknown {what} {name!r}; known locations: {list(self.locations)}"
            )
        return self._index[name]

    def index(self, name: str) -> int:
        """Index of location ``name``; ``ValueError`` lists the known ones."""
        return self._known(name, "location")

    def indices(self, names: Sequence[str] | np.ndarray) -> np.ndarray:
        """(n,) int64 indices of n location names (a list or a 1-d array of str);
        ``ValueError`` names the first that is unknown or no name at all."""
        return np.fromiter((self._known(name, "location") for name in names), dtype=np.int64,
                           count=len(names))

    def _check_indices(self, indices: np.ndarray) -> np.ndarray:
        arr = np.asarray(indices)
        if arr.dtype.kind not in "iu":
            raise ValueError(f"location indices must be integers, got dtype {arr.dtype}")
        n = len(self.locations)
        if arr.size and (arr.min() < 0 or arr.max() >= n):
            # Negative indices are refused: numpy would wrap them silently.
            bad = arr[(arr < 0) | (arr >= n)][:5]
            raise ValueError(f"location index out of range 0..{n - 1}: {bad.tolist()}")
        return arr

    def output(self, index: int) -> int:
        """G(l) of one location index: +1 safe, -1 unsafe."""
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
            raise ValueError(f"location index must be an integer, got {index!r}")
        if not 0 <= index < len(self.locations):
            raise ValueError(f"location index {index} out of range 0..{len(self.locations) - 1}")
        return int(self.output_array[index])

    def outputs_of(self, indices: np.ndarray) -> np.ndarray:
        """Vectorised G: the outputs of an array of location indices."""
        return self.output_array[self._check_indices(indices)]

    def unsafe_at(self, indices: np.ndarray) -> np.ndarray:
        """Vectorised G(l) = -1 (`unsafe_mask`): whether each location index is unsafe."""
        return self.unsafe_mask[self._check_indices(indices)]

    @property
    def safe_locations(self) -> tuple[str, ...]:
        """L_safe = {l | G(l) = 1}."""
        return tuple(n for n, bad in zip(self.locations, self.unsafe_mask, strict=True)
                     if not bad)

    @property
    def unsafe_mask(self) -> np.ndarray:
        """(n_locations,) bool: G(l) = -1, the monitor's trusted unsafe signal (the routing
        rule `trainer.transitions.routes_to_unsafe` on each location's output)."""
        return routes_to_unsafe(self.output_array)

    @property
    def unsafe_locations(self) -> tuple[str, ...]:
        """L_unsafe = {l | G(l) = -1}."""
        return tuple(n for n, bad in zip(self.locations, self.unsafe_mask, strict=True) if bad)

    # -- dynamics
    def step(self, locations: np.ndarray, inputs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Next location indices for a batch.

        ``locations`` is an integer array of location indices, ``inputs`` maps
        input names to arrays broadcastable against it. Per element, the
        transitions leaving its location are tried in declaration order and the
        first true guard gives the next location; if none is true it stays.
        Only :attr:`required_inputs` must be present; others are ignored.
        """
        locs = self._check_indices(locations)
        missing = sorted(self.required_inputs - set(inputs))
        if missing:
            raise ValueError(
                f"monitor step is missing input(s) {missing}; "
                f"it needs {sorted(self.required_inputs)}"
            )
        env = {name: numeric_input(name, inputs[name]) for name in self.required_inputs}
        try:
            shape = np.broadcast_shapes(locs.shape, *(a.shape for a in env.values()))
        except ValueError:
            shapes = {"locations": locs.shape, **{n: a.shape for n, a in env.items()}}
            raise ValueError(f"monitor step inputs do not broadcast: {shapes}") from None
        if locs.ndim == 0:  # one location for the whole batch (a query, one env)
            return self.next_from(int(locs), env, shape)
        # Several: each location's sub-batch is gathered with one fancy index, so each
        # guard is evaluated only where it matters.
        flat_locs = np.broadcast_to(locs, shape).ravel()
        flat_env = {n: np.broadcast_to(a, shape).ravel() for n, a in env.items()}
        nxt = flat_locs.astype(np.int64, copy=True)
        for loc in np.unique(flat_locs):
            if not self._outgoing[int(loc)]:
                continue  # absorbing (or simply no way out): stays put
            idx = np.flatnonzero(flat_locs == loc)
            nxt[idx] = self.next_from(int(loc), {n: a[idx] for n, a in flat_env.items()},
                                      (idx.size,))
        return nxt.reshape(shape)

    def _first_true(self, loc: int, env: Mapping[str, np.ndarray]
                    ) -> Iterator[tuple[np.ndarray, int]]:
        """The step rule from `loc`, the one place of it: per transition leaving `loc`
        in declaration order, (where its guard is the first true one, its target).

        The masks may be smaller than the batch (a guard reading only the state is
        not broadcast over the actions); where none is true the location stays.
        """
        outgoing = self._outgoing[loc]
        undecided: np.ndarray | None = None
        for k, (guard, target) in enumerate(outgoing):
            fire = guard._eval(env)
            if undecided is not None:
                fire = fire & undecided
            yield fire, target
            if k + 1 == len(outgoing):
                return
            undecided = ~fire if undecided is None else undecided & ~fire
            if not undecided.any():
                return

    def next_from(self, loc: int, env: Mapping[str, np.ndarray], shape: tuple[int, ...]
                  ) -> np.ndarray:
        """The next location indices from one location (`_first_true`'s rule). `env`
        holds every required input as float64 arrays that broadcast to `shape` (`step`
        checks and converts them; a caller with inputs it has already checked may come
        here directly)."""
        nxt = np.full(shape, loc, dtype=np.int64)
        for fire, target in self._first_true(loc, env):
            np.copyto(nxt, target, where=fire)  # `where` broadcasts
        return nxt

    def exits(self, loc: int, env: Mapping[str, np.ndarray], shape: tuple[int, ...]
              ) -> np.ndarray:
        """Where the step from `loc` leads elsewhere: ``next_from(loc, env, shape) != loc``
        without building the next locations (the state-domain check asks this of every
        query). A bool array that broadcasts to `shape`; it is not broadcast here, since
        a guard that reads only the state gives the same answer for every action."""
        out: np.ndarray | None = None
        for fire, target in self._first_true(loc, env):
            if target != loc:
                out = fire if out is None else out | fire
        return np.zeros(shape, dtype=bool) if out is None else out

    # -- serialisation and identity
    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able description (``type: "moore"``)."""
        return {
            "type": "moore",
            "locations": list(self.locations),
            "initial": self.initial,
            "outputs": {n: int(g) for n, g in zip(self.locations, self.output_array, strict=True)},
            "inputs": list(self.inputs),
            "transitions": [t.to_json() for t in self.transitions],
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> Monitor:
        """Build and validate a monitor from :meth:`to_json` output.

        A ``{"type": "product", "components": [...]}`` document is accepted
        too (see :func:`monitor_from_json`); errors name what is wrong.
        """
        if not isinstance(doc, Mapping):
            raise ValueError(f"a monitor document must be a JSON object, got {type(doc).__name__}")
        kind = doc.get("type")
        if kind == "product":
            return monitor_from_json(doc)
        if kind != "moore":
            raise ValueError(
                f"unknown monitor type {kind!r}; known types: {sorted(_MONITOR_TYPES)}"
            )
        missing = sorted(_MOORE_KEYS - set(doc))
        if missing:
            raise ValueError(f"moore monitor document lacks field(s) {missing}")
        extra = sorted(str(k) for k in set(doc) - _MOORE_KEYS)
        if extra:
            raise ValueError(f"moore monitor document has unknown field(s) {extra}")
        raw = doc["transitions"]
        if isinstance(raw, (str, bytes)) or not isinstance(raw, Sequence):
            raise ValueError(f"transitions must be a list, got {type(raw).__name__}")
        transitions = []
        for k, t in enumerate(raw):
            if not isinstance(t, Mapping) or set(t) != _TRANSITION_KEYS:
                got = sorted(t) if isinstance(t, Mapping) else type(t).__name__
                raise ValueError(
                    f"transition {k} must be an object with fields "
                    f"{sorted(_TRANSITION_KEYS)}, got {got}"
                )
            for key in sorted(_TRANSITION_KEYS):
                if not isinstance(t[key], str):
                    raise ValueError(f"transition {k}: {key} must be a string, got {t[key]!r}")
            transitions.append(MonitorTransition(t["source"], t["target"], t["guard"]))
        return cls(
            locations=_str_list(doc["locations"], "locations"),
            initial=doc["initial"],
            outputs=doc["outputs"],
            transitions=transitions,
            inputs=_str_list(doc["inputs"], "inputs"),
        )

    def _key(self) -> tuple[Any, ...]:
        return (
            self.locations,
            self.initial,
            tuple(int(g) for g in self.output_array),
            self.inputs,
            tuple(
                (t.source, t.target, g.canonical)
                for t, g in zip(self.transitions, self.guards, strict=True)
            ),
        )

    def __eq__(self, other: object) -> bool:
        """Structural: same locations, initial, G, inputs and ordered transitions.

        Guards compare by parsed form, so ``abs(theta)>=0.35`` equals
        ``abs(theta) >= 0.35``; semantically equal but different guards do not.
        """
        if not isinstance(other, Monitor):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        return (
            f"Monitor(locations={list(self.locations)}, initial={self.initial!r}, "
            f"inputs={list(self.inputs)}, transitions={len(self.transitions)})"
        )


# --------------------------------------------------------------------------- product


def _component_moves(m: Monitor, loc: int) -> list[tuple[int, str | None]]:
    """Where component ``m`` goes from ``loc``: (target, condition text) pairs.

    Conditions are mutually exclusive and exhaustive and encode the first-match
    priority rule explicitly (transition j fires iff its guard holds and no
    earlier one does), so that the product's transitions can be tried in any
    order. ``None`` means "always" (no transitions leave ``loc``).
    """
    rules = [(g.text, target) for g, target in m._outgoing[loc]]
    if not rules:
        return [(loc, None)]
    by_target: dict[int, list[str]] = {}
    for j, (guard, target) in enumerate(rules):
        earlier = [f"not ({g})" for g, _ in rules[:j]]
        cond = " and ".join([*earlier, f"({guard})"])
        if len(cond) > MAX_GUARD_LENGTH:
            # Every product guard holding it would be refused as too long; said here, the
            # conditions of many transitions out of one location are not built at all (they
            # grow with the square of their number).
            raise ValueError(
                f"location {m.locations[loc]!r} has {len(rules)} transitions, whose guards "
                f"with 'not' of every earlier one (the priority rule, spelt out in a product) "
                f"are more than {MAX_GUARD_LENGTH:,} characters from its transition {j + 1} "
                f"(a product's guards are at most that long): give {m.locations[loc]!r} "
                "fewer transitions or shorter guards")
        by_target.setdefault(target, []).append(cond)
    # Staying: no guard holds (merged with self-loops, which also stay).
    by_target.setdefault(loc, []).append(" and ".join(f"not ({g})" for g, _ in rules))
    # Each condition is returned ready to be joined with "and" (an "or" is
    # parenthesised, an "and" chain needs nothing since "and" is associative).
    return [
        (target, conds[0] if len(conds) == 1 else "(" + " or ".join(f"({c})" for c in conds) + ")")
        for target, conds in by_target.items()
    ]


def _refuse_large_expansion(moves: Sequence[Sequence[list[tuple[int, str | None]]]],
                            combos: Sequence[tuple[int, ...]]) -> None:
    """ValueError where :func:`product` would expand more than `MAX_PRODUCT_TRANSITIONS`
    transitions or `MAX_PRODUCT_GUARD_TEXT` characters of guards, said from the components'
    moves (`_component_moves`) before any text is built: a few kB of components can ask
    for hours of parsing and more memory than the machine has."""
    count = chars = 0
    for combo in combos:
        options = [moves[k][i] for k, i in enumerate(combo)]
        sizes = [len(o) for o in options]
        choices = math.prod(sizes)
        count += choices - 1  # every choice of moves is a transition, but "everyone stays"
        # Each move's condition is in choices / size of them, joined by " and ": an upper
        # bound (the stay left out is counted too), which is all a limit needs.
        chars += sum(sum(len(c or "") for _, c in o) * (choices // n)
                     for o, n in zip(options, sizes, strict=True))
        chars += 5 * len(options) * choices
    if count > MAX_PRODUCT_TRANSITIONS or chars > MAX_PRODUCT_GUARD_TEXT:
        raise ValueError(
            f"product would have {count:,} transitions with guards of about {chars:,} "
            f"characters in all; a product expands at most {MAX_PRODUCT_TRANSITIONS:,} "
            f"transitions and {MAX_PRODUCT_GUARD_TEXT:,} characters (each is a guard to "
            "parse, and to evaluate at every step): make the components' transitions fewer "
            "or their guards shorter")


def product(*monitors: Monitor) -> Monitor:
    """Synchronous product of monitors as one Moore machine (paper, Definition 2).

    Each component steps independently on the same inputs; the product's
    location ``"A|B"`` pairs their locations and its output is +1 iff every
    component's is +1, else -1. The result is an expanded, ordinary
    :class:`Monitor` (so it serialises as ``type: "moore"`` and every consumer
    handles it); its guards are conjunctions of the components' guards.
    Product locations are ordered lexicographically by component index, the
    initial one pairs the initial locations and inputs are the union in order.
    """
    if not monitors:
        raise ValueError("product() needs at least one monitor")
    for k, m in enumerate(monitors):
        if not isinstance(m, Monitor):
            raise ValueError(f"product() argument {k} is not a Monitor: {m!r}")
    if len(monitors) == 1:
        return monitors[0]
    size = math.prod(len(m.locations) for m in monitors)
    if size > MAX_PRODUCT_LOCATIONS:
        raise ValueError(f"product would have {size} locations, more than {MAX_PRODUCT_LOCATIONS}")

    inputs: list[str] = []
    for m in monitors:
        inputs.extend(n for n in m.inputs if n not in inputs)
    shape = tuple(len(m.locations) for m in monitors)
    combos = list(np.ndindex(*shape))

    def name(combo: Sequence[int]) -> str:
        return "|".join(m.locations[i] for m, i in zip(monitors, combo, strict=True))

    locations = [name(c) for c in combos]
    named: dict[str, Sequence[int]] = {}
    for combo, loc in zip(combos, locations, strict=True):
        other = named.setdefault(loc, combo)
        if other is not combo:  # a "|" inside a component's names makes the join ambiguous
            pairs = [tuple(m.locations[i] for m, i in zip(monitors, c, strict=True))
                     for c in (other, combo)]
            raise ValueError(f"product location {loc!r} would name both {pairs[0]} and "
                             f"{pairs[1]}: rename the components' locations so that their "
                             "names joined by '|' tell them apart")
    outputs = {
        name(c): 1 if all(m.output(i) == 1 for m, i in zip(monitors, c, strict=True)) else -1
        for c in combos
    }
    moves = [[_component_moves(m, i) for i in range(len(m.locations))] for m in monitors]
    _refuse_large_expansion(moves, combos)
    transitions: list[MonitorTransition] = []
    for combo in combos:
        options = [moves[k][i] for k, i in enumerate(combo)]
        for choice in np.ndindex(*(len(o) for o in options)):
            picked = [options[k][j] for k, j in enumerate(choice)]
            targets = tuple(t for t, _ in picked)
            if targets == tuple(combo):
                continue  # everyone stays: the default, no transition needed
            conds = [c for _, c in picked if c is not None]
            guard = " and ".join(conds) if conds else "True"
            transitions.append(MonitorTransition(name(combo), name(targets), guard))
    initial = name([m.initial_index for m in monitors])
    return Monitor(locations, initial, outputs, transitions, inputs)


def _product_from_json(doc: Mapping[str, Any]) -> Monitor:
    extra = sorted(str(k) for k in set(doc) - {"type", "components"})
    if extra:
        raise ValueError(f"product monitor document has unknown field(s) {extra}")
    comps = doc.get("components")
    if isinstance(comps, (str, bytes)) or not isinstance(comps, Sequence) or not comps:
        raise ValueError("product monitor document needs a non-empty list 'components'")
    parts = []
    for k, c in enumerate(comps):
        try:
            parts.append(monitor_from_json(c))
        except ValueError as exc:
            raise type(exc)(f"product component {k}: {exc}") from None
    return product(*parts)


_MONITOR_TYPES: dict[str, Callable[[Mapping[str, Any]], Monitor]] = {
    "moore": Monitor.from_json,
    "product": _product_from_json,
}


def monitor_from_json(doc: Mapping[str, Any]) -> Monitor:
    """Load any monitor document, dispatching on its ``type``.

    ``"moore"``: the :meth:`Monitor.to_json` form. ``"product"``:
    ``{"type": "product", "components": [doc, ...]}``, loaded as
    :func:`product` of the components (and saved back as its expansion).
    """
    if not isinstance(doc, Mapping):
        raise ValueError(f"a monitor document must be a JSON object, got {type(doc).__name__}")
    kind = doc.get("type")
    loader = _MONITOR_TYPES.get(kind) if isinstance(kind, str) else None
    if loader is None:
        raise ValueError(f"unknown monitor type {kind!r}; known types: {sorted(_MONITOR_TYPES)}")
    return loader(doc)


# --------------------------------------------------------------------------- the paper's monitor


def upright_fallen_monitor(limit: float = 0.35) -> Monitor:
    """The paper's Figure 2a monitor for the inverse pendulum.

    ``Upright`` (G = +1, initial) goes to ``Fallen`` (G = -1) when
    ``abs(theta) >= limit``; ``Fallen`` has no way out, since a fall is final.
    """
    numeric = isinstance(limit, (int, float, np.integer, np.floating)) and not isinstance(
        limit, (bool, np.bool_)
    )
    if not numeric or not math.isfinite(limit) or limit <= 0:
        raise ValueError(f"limit must be a positive finite number, got {limit!r}")
    return Monitor(
        locations=("Upright", "Fallen"),
        initial="Upright",
        outputs={"Upright": 1, "Fallen": -1},
        # repr(float) round-trips exactly, so the guard compares at exactly `limit`.
        transitions=(MonitorTransition("Upright", "Fallen", f"abs(theta) >= {float(limit)!r}"),),
        inputs=("theta", "omega", ACTION_INPUT),
    )
