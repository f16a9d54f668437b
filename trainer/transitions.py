"""The transition record (s, l, a, s', l'): one table of named, typed columns.

Every place that holds transitions uses it: the replay buffers and the replay
core of a checkpoint (trainer), and the service's validation, log, learner and
client. A column has two names: the plural one of an array of many
transitions (`states`), and the singular key of one transition on the wire
and in the log (`state`). G(l') is not a column: it follows from l' and the
system's monitor (`g_next`), and so does the double buffer's routing
(`routes_to_unsafe`).

numpy only, so that the client SDK and the log can use it without torch
(`trainer` imports its API lazily).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    from trainer.monitor import Monitor
    from trainer.system import SystemSpec


@dataclass(frozen=True)
class Column:
    """One field of a transition."""

    name: str
    """Array name (many transitions): `states`."""
    key: str
    """Key of one transition on the wire and in the log: `state`."""
    kind: Literal["state", "location", "action"]
    """A state vector (n, n_state) float, or an index (n,) int64 into locations or actions."""

    @property
    def is_state(self) -> bool:
        return self.kind == "state"


COLUMNS: tuple[Column, ...] = (
    Column("states", "state", "state"),
    Column("locations", "location", "location"),
    Column("actions", "action", "action"),
    Column("next_states", "next_state", "state"),
    Column("next_locations", "next_location", "location"),
)
PLACES: tuple[tuple[Column, Column], ...] = ((COLUMNS[0], COLUMNS[1]), (COLUMNS[3], COLUMNS[4]))
"""Each state column with the column of the location it is in: (s, l) and (s', l')."""
NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
"""Array names, in record order."""
KEYS: tuple[str, ...] = tuple(c.key for c in COLUMNS)
"""Wire / log keys, in record order."""
STATE_KEYS: tuple[str, ...] = tuple(c.key for c in COLUMNS if c.is_state)
"""The keys of the state vectors (s, s'), in record order."""
LOCATION_KEYS: tuple[str, ...] = tuple(c.key for c in COLUMNS if c.kind == "location")
"""The keys of the locations (l, l'), in record order."""
STATE_DTYPE = np.float32
"""Stored dtype of state columns in buffers and checkpoints (the log keeps what came in)."""


def wire_record(state: Sequence[float], location: str, action: int | str,
                next_state: Sequence[float], next_location: str) -> dict[str, Any]:
    """One transition on the wire (`POST /v1/transitions`, the WebSocket) and in the log:
    the `KEYS` in record order, locations by name, the action by index or name."""
    return dict(zip(KEYS, (state, location, action, next_state, next_location), strict=True))


def routes_to_unsafe(g_next: Any) -> Any:
    """The double buffer's routing rule: a transition goes to U_v iff G(l') = -1.

    Works on numpy arrays and torch tensors alike. The one spelling in Python; the
    transition log selects the same rows by the monitor's unsafe locations
    (`Monitor.unsafe_locations`), which is this rule on l'.
    """
    return g_next < 0


@dataclass(frozen=True)
class Transitions:
    """n transitions as one array per column (see `COLUMNS`)."""

    states: np.ndarray
    """(n, n_state) float."""
    locations: np.ndarray
    """(n,) int64 location indices."""
    actions: np.ndarray
    """(n,) int64 action indices."""
    next_states: np.ndarray
    """(n, n_state) float."""
    next_locations: np.ndarray
    """(n,) int64 location indices."""

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    # -- construction
    @classmethod
    def from_columns(cls, columns: Mapping[str, Any], **extra: Any) -> Any:
        """From a mapping of array names (extra keys are ignored), as numpy arrays."""
        return cls(**{n: np.asarray(columns[n]) for n in NAMES}, **extra)

    @classmethod
    def empty(cls, n_state: int, **extra: Any) -> Any:
        idx = np.zeros(0, dtype=np.int64)
        st = np.zeros((0, n_state), dtype=STATE_DTYPE)
        return cls(states=st, locations=idx, actions=idx, next_states=st, next_locations=idx,
                   **extra)

    @classmethod
    def concat(cls, parts: Sequence[Transitions]) -> Transitions:
        """The transitions of `parts` in order, as one record of the base type."""
        if len(parts) == 1 and type(parts[0]) is Transitions:
            return parts[0]
        return Transitions(**{n: np.concatenate([getattr(p, n) for p in parts])
                              for n in NAMES})

    # -- views
    def columns(self) -> dict[str, np.ndarray]:
        """Array name -> array, in record order."""
        return {n: getattr(self, n) for n in NAMES}

    def record(self) -> Transitions:
        """Only the record's columns (drops what a subclass adds: seqs, a batch id)."""
        if type(self) is Transitions:
            return self
        return Transitions(**self.columns())

    def take(self, index: np.ndarray) -> Transitions:
        """The rows selected by an index or boolean array, as a plain record."""
        return Transitions(**{n: a[index] for n, a in self.columns().items()})

    def stored(self) -> Transitions:
        """The record with the stored dtypes: states float32, indices int64, contiguous."""
        return Transitions(**{
            c.name: np.ascontiguousarray(getattr(self, c.name),
                                         dtype=STATE_DTYPE if c.is_state else np.int64)
            for c in COLUMNS})

    def digest(self) -> str:
        """SHA-256 of the content (a retried batch id must carry the same transitions)."""
        h = hashlib.sha256()
        for n in NAMES:
            h.update(np.ascontiguousarray(getattr(self, n)).tobytes())
        return h.hexdigest()

    # -- what follows from the monitor
    def g_next(self, monitor: Monitor) -> np.ndarray:
        """G(l') of every transition, (n,) float32 in {-1, +1}."""
        return monitor.outputs_of(self.next_locations).astype(np.float32)

    def to_unsafe(self, monitor: Monitor) -> np.ndarray:
        """(n,) bool: the transitions a double buffer routes to U_v."""
        return routes_to_unsafe(self.g_next(monitor))

    # -- checks
    def problems(self, spec: SystemSpec) -> list[str]:
        """What is wrong with this record for `spec` (shapes, finiteness, index ranges);
        empty when nothing is. Each entry names the column."""
        n = len(self)
        bounds = {"location": spec.n_locations, "action": spec.n_actions}
        out: list[str] = []
        for c in COLUMNS:
            a = getattr(self, c.name)
            want = (n, spec.n_state) if c.is_state else (n,)
            if a.shape != want:
                out.append(f"{c.name} has shape {a.shape}, expected {want}")
            elif c.is_state:
                if not np.issubdtype(a.dtype, np.floating):
                    out.append(f"{c.name} has dtype {a.dtype}, expected a float")
                elif not np.isfinite(a).all():
                    out.append(f"{c.name} holds non-finite values")
            elif not np.issubdtype(a.dtype, np.integer):
                out.append(f"{c.name} has dtype {a.dtype}, expected an integer")
            elif n and (a.min() < 0 or a.max() >= bounds[c.kind]):
                out.append(f"{c.name} out of range (0..{bounds[c.kind] - 1})")
        return out
