"""Turn request bytes into checked numpy arrays, or a 4xx that names the field.

Two stages. The pydantic schemas (`service.schemas`) fix the JSON shape and
types (finite numbers, strings, no extra keys); the `Validator` then checks
what only the system spec knows: the length of a state, the location names,
the action range. Nothing reaches the model or the log before both pass. On
both paths a body whose objects repeat a key is refused (`refuse_repeated_keys`):
the parsers keep one of the two, and another reader may keep the other.

Mask queries and transition batches take a fast path first (orjson, then
checks of the parsed object's types at C speed and one numpy conversion),
because a 1024-state query or a 1000-transition batch is mostly parsing. A
fast path accepts a strict subset of what the schema accepts; anything
unusual falls through to the pydantic validation, which then produces the
exact error location. Hypothesis tests hold both paths to the same verdicts
and arrays (tests/test_service_validation.py).
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import chain, islice, repeat
from operator import itemgetter
from typing import Any

import numpy as np
import orjson
from pydantic import TypeAdapter, ValidationError

from service import ENV_PREFIX, problems
from service.schemas import (
    BATCH_ID_PATTERN,
    REQUESTS,
    MaskQuery,
    MasksQuery,
    TransitionBatchIn,
    TransitionIn,
    UnionPath,
    union_fields,
)
from trainer.limits import F32_MAX, empty_batch_problem, is_threshold
from trainer.system import Domain, SystemSpec
from trainer.transitions import COLUMNS, KEYS, PLACES, Transitions

Loc = tuple[str | int, ...]


MAX_ERRORS = 20
"""Errors one answer lists at most (a batch of thousands can fail on every row): a
batch's refusal names every row it refuses in `refused_rows` all the same."""


class BadInput(Exception):
    """A request that fails validation; `errors` is FastAPI's error list shape.

    `refused_rows`: of a transition batch refused for what some of its rows hold (every
    error a row's), every such row, by its place in `loc` (the index in the batch, or
    NDJSON's line): `errors` names at most MAX_ERRORS of them. The system's checks name
    every row they refuse; the schema's come first, so where it refuses rows the others
    are checked against the system when they come again without them
    (`service.problems.document`)."""

    def __init__(self, errors: list[dict[str, Any]], status_code: int = 422,
                 refused_rows: list[int] | None = None) -> None:
        super().__init__(problems.summary(errors))
        self.errors = errors
        self.status_code = status_code
        self.refused_rows = refused_rows


def field_error(loc: Loc, msg: str, kind: str = "value_error") -> dict[str, Any]:
    return {"loc": list(loc), "msg": msg, "type": kind}


def bad(loc: Loc, msg: str, kind: str = "value_error") -> BadInput:
    return BadInput([field_error(loc, msg, kind)])


UNION_FIELDS = union_fields((*REQUESTS, list[TransitionIn]))
"""The request fields of several forms, by schema (the title of its validation errors) and
by path in it, with what they take (their description): every schema validated here (a
bare list of transitions too)."""
UNION_TYPE = "union_type"
"""The error type of a value that is none of a union field's forms."""


def _path(loc: Sequence[Any]) -> UnionPath:
    """`loc` as a path of `UnionPath`'s kind: an array's index is any index (None)."""
    return tuple(None if type(part) is int else part for part in loc)


def _untagged(loc: Sequence[Any], unions: Mapping[UnionPath, str]
              ) -> tuple[Loc, int | None, bool]:
    """`loc` less pydantic's union member tags (the string after a union field's path in
    `unions`: `0.action.int` is `0.action`), the length of the path to the last union field
    in it (None: none), and whether the error is of that field itself (its tag ended `loc`:
    the value has not that member's form) rather than of something in it
    (`location.list[str].1`)."""
    out: list[Any] = []
    union, whole, k = None, False, 0
    while k < len(loc):
        out.append(loc[k])
        if k + 1 < len(loc) and type(loc[k + 1]) is str and _path(out) in unions:
            union, whole = len(out), k + 2 == len(loc)
            k += 1  # the tag: no field of the request
        k += 1
    return tuple(out), union, whole


def _union_errors(items: Iterable[Mapping[str, Any]], unions: Mapping[UnionPath, str]
                  ) -> Iterator[tuple[Loc, str, str]]:
    """(loc, msg, type) of each error item, a union field's named by its real path.

    pydantic says a union's failure once per member, one after the other. Where the value
    had a member's form and something in it is wrong (`["Upright", 3]` for a name or a
    list of names), that member's errors alone are kept: they name the item at fault.
    Where it had none of the forms, the members' errors become one at the field, saying
    what the field takes (its description), not half of it each."""
    group: list[tuple[Loc, str, str, bool]] = []
    at: Loc | None = None

    def said() -> Iterator[tuple[Loc, str, str]]:
        inner = [(loc, msg, kind) for loc, msg, kind, whole in group if not whole]
        if inner:
            yield from inner
        elif group and at is not None:
            yield at, f"expected {unions[_path(at)]}", UNION_TYPE

    for e in items:
        loc, union, whole = _untagged(tuple(e.get("loc", ())), unions)
        here = None if union is None else loc[:union]
        if here != at or here is None:
            yield from said()
            group, at = [], here
        item = (loc, str(e.get("msg", "")), str(e.get("type", "value_error")))
        if here is None:
            yield item
        else:
            group.append((*item, whole))
    yield from said()


def errors_from(items: Iterable[Mapping[str, Any]], prefix: Loc = (),
                schema: str | None = None) -> list[dict[str, Any]]:
    """Error items (pydantic's, FastAPI's) in the service's shape: the location prefixed and,
    for those of a request `schema` (their `ValidationError.title`), a union field's named
    by its real path (`_union_errors`, by `UNION_FIELDS`), the input dropped (it can be
    huge), at most MAX_ERRORS. Every error the schemas raise becomes a problem's here."""
    unions = UNION_FIELDS.get(schema, {}) if schema is not None else {}
    return [field_error((*prefix, *loc), msg, kind)
            for loc, msg, kind in islice(_union_errors(items, unions), MAX_ERRORS)]


def from_pydantic(exc: ValidationError, prefix: Loc = ("body",)) -> BadInput:
    """pydantic's errors with the location prefixed, as those of the schema they are of."""
    return BadInput(errors_from(exc.errors(include_url=False, include_input=False), prefix,
                                exc.title))


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')
"""A JSON string token. Scanned from the start of a valid JSON text, every match is one
whole string (a key or a value): outside strings a JSON text has no quote."""


def string_tokens(text: bytes) -> int:
    """How many strings (keys and values) a valid JSON text holds: its quotes halved where
    none is escaped, else counted token by token."""
    if b"\\" in text:
        return sum(1 for _ in _STRING.finditer(text))
    if len(text) < 4096:  # the cheaper count for each size (docs/DESIGN_NOTES.md)
        return text.count(b'"') // 2
    return int(np.count_nonzero(np.frombuffer(text, np.uint8) == ord('"'))) // 2


def strings_reading(text: bytes, word: str) -> int:
    """How many strings (keys and values) of a valid JSON text read `word`, however they
    spell it (an escape such as ``"i\\u0064"`` reads "id")."""
    if b"\\" not in text:
        return text.count(orjson.dumps(word))
    # json, not orjson: a lone surrogate (which the lenient parse takes) reads as itself.
    return sum(1 for m in _STRING.finditer(text) if json.loads(m.group()) == word)


def refuse_repeated_keys(body: bytes, strings: int, loc: Loc = ("body",)) -> None:
    """BadInput if the valid JSON `body` repeats a key within an object.

    `strings` is how many strings (object keys and string values) its parse holds. A
    parser keeps one of two equal keys (orjson and pydantic the last, another reader may
    keep the first), so {"location": "Fallen", "location": "Upright"} would be a query at
    one location to this service and at another to a proxy or an audit log. Every key the
    parse dropped leaves a string in the text that the parse does not hold.
    """
    if string_tokens(body) != strings:
        raise bad(loc, "an object repeats a key, which JSON leaves ambiguous (which one "
                       "counts?): send each key once", "duplicate_key")


def parsed_strings(value: Any) -> int:
    """How many strings (object keys and string values) a parsed JSON value holds, at any
    depth (a walk, not a recursion): for small bodies; the mask and transition paths count
    from what their checks already know."""
    count, stack = 0, [value]
    while stack:
        v = stack.pop()
        if type(v) is str:
            count += 1
        elif type(v) is dict:
            count += len(v)
            stack.extend(v.values())
        elif type(v) is list:
            stack.extend(v)
    return count


TOO_DEEP = "nested too deeply"
"""Why a JSON text deeper than the parsers (or the writers) go is refused."""


def invalid_json(why: str, loc: Loc = ("body",)) -> BadInput:
    """The error of a text that is not JSON this service can read, saying why."""
    return bad(loc, f"invalid JSON: {why}", "json_invalid")


def loads_any(body: bytes, loc: Loc = ("body",)) -> Any:
    """A JSON text's value as orjson reads it, else as Python's json reads it (integers
    beyond 64 bits, NaN); BadInput naming why where neither can."""
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError:
        pass
    try:
        return json.loads(body.decode("utf-8"))
    except UnicodeDecodeError:
        why = "not UTF-8"
    except RecursionError:
        why = TOO_DEEP
    except ValueError as e:
        # Python's own limit on an integer's digits names a setting of this process.
        why = ("a number with more digits than any value here can have" if "digits" in str(e)
               else str(e))
    raise invalid_json(why, loc)


_MASK = TypeAdapter(MaskQuery)
_MASKS = TypeAdapter(MasksQuery)
_TRANSITION = TypeAdapter(TransitionIn)
_BATCH = TypeAdapter(TransitionBatchIn)
_TRANSITIONS = TypeAdapter(list[TransitionIn])


def _strict_pass(adapter: TypeAdapter[Any], body: bytes, rows_at: Loc | None = None) -> Any:
    """Validate with pydantic (JSON mode); raise BadInput naming the field.

    `rows_at`: where a transition batch's rows are in its value (`()` for a bare list): a
    refusal whose every error is of a row (its `loc` goes on with the row's index) names
    every such row (`BadInput.refused_rows`), not only those of its first MAX_ERRORS."""
    try:
        return adapter.validate_json(body)
    except ValidationError as e:
        if rows_at is None:
            raise from_pydantic(e) from None
        items = e.errors(include_url=False, include_input=False)
        n = len(rows_at)
        locs = [tuple(item["loc"]) for item in items]
        rows = {loc[n] for loc in locs
                if loc[:n] == rows_at and len(loc) > n and type(loc[n]) is int}
        whole = bool(rows) and all(loc[:n] == rows_at and len(loc) > n
                                   and type(loc[n]) is int for loc in locs)
        raise BadInput(errors_from(items, ("body",), e.title),
                       refused_rows=sorted(rows) if whole else None) from None


_MASK_KEYS = frozenset(MaskQuery.__annotations__)  # the schema's keys, for the fast check
_MASKS_KEYS = frozenset(MasksQuery.__annotations__)
_NUMBER = (int, float)  # exact types: bool (a subclass of int) is not a number here
_NUMBER_TYPES = frozenset(_NUMBER)


def _finite_threshold(value: Any) -> bool:
    return value is None or (  # orjson never yields nan/inf
        type(value) in _NUMBER and is_threshold(value))


@dataclass(frozen=True)
class MaskInput:
    """Checked mask query: states (n, S) float64, a location index or one per state."""

    states: np.ndarray
    locations: int | np.ndarray
    threshold: float | None


@dataclass(frozen=True)
class TransitionBatch(Transitions):
    """Checked transitions (the record of trainer.transitions: states float64 as sent,
    indices int64), with the batch id they came with, ready for the log."""

    batch_id: str | None = None
    checked_by: Domain | None = field(default=None, compare=False, repr=False)
    """The domain whose checks every row passed (`Validator.transitions`: what
    `Domain.outside_transitions` refuses), so the learner need not make them again."""


class Validator:
    """Checks requests against one system layout (state dims, locations, actions)."""

    def __init__(self, spec: SystemSpec, max_batch: int, max_transitions: int) -> None:
        self.spec = spec
        self.n_state = spec.n_state
        self.state_names = spec.state_names
        self.locations = list(spec.monitor.locations)
        self.actions = list(spec.actions)
        self.location_index = {name: i for i, name in enumerate(self.locations)}
        self.action_index = {name: i for i, name in enumerate(self.actions)}
        self.max_batch = max_batch
        self.max_transitions = max_transitions
        self.domain = spec.domain

    # -- shared checks (each rule's words once: the raising checks of a query and the
    # row-by-row checks of a batch say them alike)
    def _state_problem(self, got: int) -> str:
        return f"expected {self.n_state} values ({', '.join(self.state_names)}), got {got}"

    def _state(self, values: Sequence[float], loc: Loc) -> None:
        if len(values) != self.n_state:
            raise bad(loc, self._state_problem(len(values)))

    @staticmethod
    def _beyond_f32(arr: np.ndarray) -> np.ndarray | None:
        """(n,) bool, True where a row of `arr` (n, k) holds a value beyond float32; None
        where none does."""
        # ufunc reductions: ndarray.max/min go through numpy's Python-level wrappers
        if arr.size == 0 or (np.maximum.reduce(arr, axis=None) <= F32_MAX
                             and np.minimum.reduce(arr, axis=None) >= -F32_MAX):
            return None  # two flat reductions; the rows of the culprits only on failure
        beyond = ~(np.abs(arr) <= F32_MAX).all(axis=1)
        return beyond if beyond.any() else None

    _F32_PROBLEM = f"values must lie within +-{F32_MAX:.4g} (float32)"

    @classmethod
    def _range(cls, arr: np.ndarray, loc_of_row: Callable[[int], Loc]) -> None:
        beyond = cls._beyond_f32(arr)
        if beyond is not None:
            raise bad(loc_of_row(int(np.flatnonzero(beyond)[0])), cls._F32_PROBLEM)

    def _location_problem(self, name: object) -> str:
        return f"unknown location {problems.quoted(name)}; known: {self.locations}"

    def _location(self, name: str, loc: Loc) -> int:
        try:
            return self.location_index[name]
        except KeyError:
            raise bad(loc, self._location_problem(name)) from None

    # -- mask queries
    def mask(self, body: bytes) -> MaskInput:
        """POST /v1/mask and the WebSocket 'mask' message."""
        obj = _loads_or_none(body)
        if type(obj) is dict and obj.keys() <= _MASK_KEYS:
            state, location, threshold = obj.get("state"), obj.get("location"), obj.get("threshold")
            if (
                type(state) is list
                and len(state) == self.n_state
                and type(location) is str
                and _finite_threshold(threshold)
                and all(type(v) in _NUMBER and -F32_MAX <= v <= F32_MAX for v in state)
            ):
                refuse_repeated_keys(body, len(obj) + 1)  # the keys and the location
                arr = np.array(state, dtype=np.float64).reshape(1, -1)
                return MaskInput(arr, self._location(location, ("body", "location")), threshold)
        return self.mask_strict(body)

    def mask_strict(self, body: bytes) -> MaskInput:
        """`mask` by the pydantic schema alone: what names the field of a bad query."""
        checked = _strict_pass(_MASK, body)
        refuse_repeated_keys(body, len(checked) + 1)
        self._state(checked["state"], ("body", "state"))
        arr = np.asarray([checked["state"]], dtype=np.float64)
        self._range(arr, lambda _: ("body", "state"))
        return MaskInput(arr, self._location(checked["location"], ("body", "location")),
                         checked.get("threshold"))

    def masks(self, body: bytes) -> MaskInput:
        """POST /v1/masks and the WebSocket 'masks' message."""
        obj = _loads_or_none(body)
        if (
            type(obj) is dict
            and obj.keys() <= _MASKS_KEYS
            and type(obj.get("states")) is list
            and type(obj.get("location")) in (str, list)
            and _finite_threshold(obj.get("threshold"))
        ):
            self._batch_size(len(obj["states"]))
            arr = _float_rows(obj["states"], self.n_state)
            if arr is not None:
                return self._masks_checked(obj, arr, body)
        return self.masks_strict(body)

    def masks_strict(self, body: bytes) -> MaskInput:
        """`masks` by the pydantic schema alone: what names the field of a bad query."""
        checked = _strict_pass(_MASKS, body)
        self._batch_size(len(checked["states"]))
        for i, row in enumerate(checked["states"]):
            self._state(row, ("body", "states", i))
        return self._masks_checked(checked, np.asarray(checked["states"], dtype=np.float64),
                                   body)

    def _batch_size(self, n: int) -> None:
        problem = empty_batch_problem(n)  # the estimator's words, not the schema's
        if problem:
            raise bad(("body", "states"), problem, "too_short")
        if n > self.max_batch:
            raise bad(("body", "states"), f"at most {self.max_batch} states per request, got "
                      f"{n} (setting {ENV_PREFIX}MAX_BATCH)", "too_long")

    def _masks_checked(self, obj: dict[str, Any], arr: np.ndarray, body: bytes) -> MaskInput:
        n = arr.shape[0]  # (n, n_state): both callers checked every row's width
        where = obj["location"]
        self._range(arr, lambda i: ("body", "states", i))
        if type(where) is str:
            refuse_repeated_keys(body, len(obj) + 1)  # the keys and the location
            return MaskInput(arr, self._location(where, ("body", "location")), obj.get("threshold"))
        if len(where) != n:
            raise bad(("body", "location"),
                      f"give one location for all states or one per state: {n} states, "
                      f"{len(where)} locations")
        idx = np.fromiter((self.location_index.get(w, -1) if type(w) is str else -2
                           for w in where), dtype=np.int64, count=n)
        if (idx == -2).any():  # before counting strings: only names are strings here
            i = int(np.flatnonzero(idx == -2)[0])
            raise bad(("body", "location", i), "location must be a string", "string_type")
        refuse_repeated_keys(body, len(obj) + n)  # the keys and the n locations
        if (idx < 0).any():
            i = int(np.flatnonzero(idx < 0)[0])
            self._location(where[i], ("body", "location", i))
        return MaskInput(arr, idx, obj.get("threshold"))

    # -- transitions
    def transitions_json(self, body: bytes, batch_id: str | None) -> TransitionBatch:
        """A JSON array of transitions, or {"batch_id": ..., "transitions": [...]}."""
        head = body.lstrip()[:1]
        if head == b"[":
            items = _loads_or_none(body)
            columns = _plain_columns(items)
            if columns is None:
                items = _strict_pass(_TRANSITIONS, body, ())
            prefix: Loc = ("body",)
        elif head == b"{":
            obj = _loads_or_none(body)
            batch, columns = None, None
            if type(obj) is dict and obj.keys() <= _BATCH_KEYS and _plain_batch_id(obj):
                columns = _plain_columns(obj.get("transitions"))
                batch = obj if columns is not None else None
            if batch is None:
                batch = _strict_pass(_BATCH, body, ("transitions",))
            items = batch["transitions"]
            prefix = ("body", "transitions")
            inner = batch.get("batch_id")
            if inner is not None and batch_id is not None and inner != batch_id:
                raise bad(("body", "batch_id"),
                          f"differs from the batch_id query parameter ({batch_id!r})")
            batch_id = inner if inner is not None else batch_id
        else:
            raise bad(("body",), "expected a JSON array of transitions or an object "
                                 '{"batch_id": ..., "transitions": [...]}', "json_invalid")
        strings = _transition_strings(items, columns)
        if head == b"{":  # the object's own keys and its batch id
            strings += len(batch) + (type(batch.get("batch_id")) is str)
        refuse_repeated_keys(body, strings)
        return self.transitions(items, prefix, batch_id, columns=columns)

    def transition_lines(self, lines: list[tuple[int, bytes]]) -> list[TransitionIn]:
        """NDJSON: each (line number, text) holds one transition object; BadInput naming
        every line that does not (`refused_rows`), as `transitions` names every row."""
        out: list[TransitionIn] = []
        errors: list[dict[str, Any]] = []
        refused: list[int] = []
        for number, text in lines:
            try:
                try:
                    item = _TRANSITION.validate_json(text)
                except ValidationError as e:
                    raise from_pydantic(e, ("body", "line", number)) from None
                refuse_repeated_keys(text, _transition_strings([item], None),
                                     ("body", "line", number))
            except BadInput as e:
                errors += e.errors[:MAX_ERRORS - len(errors)]
                refused.append(number)
                continue
            out.append(item)
        if refused:
            raise BadInput(errors, refused_rows=refused)
        return out

    def too_many_transitions(self, loc: Loc, got: str) -> BadInput:
        """The refusal of a batch over MAX_TRANSITIONS_PER_BATCH (`got`: how many it holds,
        as far as it was read), for JSON and NDJSON alike: its `too_long` type is what tells
        a sink to split the batch rather than drop it (`trainer.outbox.too_large`)."""
        return bad(loc, f"at most {self.max_transitions} transitions per batch, got {got} "
                        f"(setting {ENV_PREFIX}MAX_TRANSITIONS_PER_BATCH)", "too_long")

    def transitions(
        self, items: list[TransitionIn], prefix: Loc, batch_id: str | None,
        numbers: list[int] | None = None, columns: dict[str, list[Any]] | None = None,
    ) -> TransitionBatch:
        """Spec checks over schema-valid transitions; builds the arrays.

        `numbers` (NDJSON) gives the line number of each item, for error locations;
        `columns` are the items' values by key, when the fast check already built them.
        """
        n = len(items)

        def at(i: int) -> int:
            return numbers[i] if numbers is not None else i

        if n == 0:
            raise bad(prefix, "a batch needs at least one transition", "too_short")
        if n > self.max_transitions:
            raise self.too_many_transitions(prefix, str(n))
        s = self.n_state
        col = columns if columns is not None else _columns(items)
        # Every row is checked, and every row refused is named (`refused_rows`; `errors` the
        # first MAX_ERRORS), so that a client leaves them all out at once: before, a check
        # named its first culprit only, and a batch with many rows of the wrong shape took
        # a post per row. A row refused by one check stands in for valid values in the
        # later ones (its verdicts there are not kept): those need whole rows.
        refused: list[dict[str, Any]] = []
        bad_rows = np.zeros(n, dtype=bool)

        def refuse(rows: np.ndarray, key: str, why: Callable[[int], str],
                   kind: str = "value_error") -> None:
            """Rows `rows` ((n,) bool) refused at their `key`, `why(i)` saying why."""
            bad_rows[rows] = True
            refused.extend({"loc": (at(i), key), "msg": why(i), "type": kind}
                           for i in np.flatnonzero(rows)[:MAX_ERRORS].tolist())

        out: dict[str, np.ndarray] = {}
        for key in (c.key for c in COLUMNS if c.is_state):
            lengths = np.fromiter(map(len, col[key]), dtype=np.int64, count=n)
            if (lengths != s).any():
                refuse(lengths != s, key, lambda i, k=key: self._state_problem(len(col[k][i])))
        for c in (c for c in COLUMNS if c.kind == "location"):
            idx = np.fromiter(map(self.location_index.get, col[c.key], repeat(-1, n)),
                              dtype=np.int64, count=n)
            if (idx < 0).any():
                refuse(idx < 0, c.key, lambda i, k=c.key: self._location_problem(col[k][i]))
                idx[idx < 0] = 0
            out[c.name] = idx
        n_act = len(self.actions)
        actions = self._action_indices(col["action"])
        out_of_range = (actions < 0) | (actions >= n_act)
        if out_of_range.any():
            refuse(out_of_range, "action", lambda i: (
                f"action {problems.quoted(col['action'][i])} out of range: an index "
                f"0..{n_act - 1} or a name in {self.actions}"))
            actions[out_of_range] = 0
        out["actions"] = actions
        # Every row has length s now (a refused one stands in as zeros), so the values
        # flatten into (n, s) in order.
        for c in (c for c in COLUMNS if c.is_state):
            rows = col[c.key] if not bad_rows.any() else [
                v if len(v) == s else repeat(0.0, s) for v in col[c.key]]
            arr = np.fromiter(chain.from_iterable(rows), np.float64, n * s).reshape(n, s)
            beyond = self._beyond_f32(arr)
            if beyond is not None:
                refuse(beyond & ~bad_rows, c.key, lambda _: self._F32_PROBLEM)
            out[c.name] = arr
        earlier = bad_rows.copy() if bad_rows.any() else None
        # Out of the model's domain: refused at ingest, so it never reaches the log or the
        # learner (a sensor glitch of 1e38 would make the online loss non-finite).
        verdicts: dict[str, np.ndarray | None] = {}
        for (state, place), at_unsafe in zip(PLACES, self.domain.TRANSITION_AT_UNSAFE,
                                             strict=True):
            arr, where = out[state.name], out[place.name]
            outside = self.domain.outside(arr, where, at_unsafe)
            if outside is not None and earlier is not None:
                outside = outside & ~earlier
            if outside is not None and outside.any():
                refuse(outside, state.key, lambda i, a=arr, w=where, u=at_unsafe:
                       self.domain.reason(a[i], int(w[i]), u), "out_of_domain")
            verdicts[state.name] = outside
        # A next location the monitor would not step to: a fall labelled safe would be
        # routed to U_s and teach the estimator that a failing action is safe.
        (_, here), (there_state, there) = PLACES
        loc, nxt, nxt_loc = out[here.name], out[there_state.name], out[there.name]
        wrong = self.domain.mislabelled(loc, actions, nxt, nxt_loc)
        outside_next = verdicts[there_state.name]
        if wrong is not None and outside_next is not None:
            wrong = wrong & ~outside_next  # a row whose next state is refused is named once
        if wrong is not None and earlier is not None:
            wrong = wrong & ~earlier
        if wrong is not None and wrong.any():
            refuse(wrong, there.key, lambda i: self.domain.mislabel_reason(
                int(loc[i]), int(actions[i]), int(nxt_loc[i]), nxt[i]), self.domain.MISLABELLED)
        if refused:
            refused.sort(key=lambda e: e["loc"][0])  # by row; within one, as checked
            raise BadInput(errors_from(refused, prefix),
                           refused_rows=[at(i) for i in np.flatnonzero(bad_rows).tolist()])
        return TransitionBatch.from_columns(out, batch_id=batch_id, checked_by=self.domain)

    def _action_indices(self, actions: list[int | str]) -> np.ndarray:
        """Indices for ints and names; anything out of range or unknown becomes -1.

        Only a column of plain ints takes numpy's conversion: it would also
        read the string "1" as 1, and a string is a name here, never an index.
        """
        n_act = len(self.actions)
        if set(map(type, actions)) == {int}:
            try:
                idx = np.fromiter(actions, dtype=np.int64, count=len(actions))
            except OverflowError:  # an int beyond int64: out of range, named below
                pass
            else:
                idx[(idx < 0) | (idx >= n_act)] = -1
                return idx
        return np.fromiter(
            ((a if 0 <= a < n_act else -1) if type(a) is int else self.action_index.get(a, -1)
             for a in actions), dtype=np.int64, count=len(actions))


_BATCH_KEYS = frozenset(TransitionBatchIn.__annotations__)
_TRANSITION_KEYS = frozenset(KEYS)
_WIRE_TYPES: dict[str, frozenset[type]] = {
    "state": frozenset({list}), "location": frozenset({str}), "action": frozenset({int, str})}
"""The JSON value types of each column kind (`trainer.transitions.Column.kind`) that the
fast check takes: a state is a list, a location a name, an action an index or a name."""
_BATCH_ID = re.compile(BATCH_ID_PATTERN)


def _plain_batch_id(obj: dict[str, Any]) -> bool:
    """No batch id, or a string of the schema's pattern (null goes to the strict path)."""
    if "batch_id" not in obj:
        return True
    value = obj["batch_id"]
    return type(value) is str and _BATCH_ID.fullmatch(value) is not None


def _columns(items: list[Any]) -> dict[str, list[Any]]:
    """The values of each transition key, in item order (KeyError if one is missing)."""
    return {key: list(map(itemgetter(key), items)) for key in _TRANSITION_KEYS}


_ROW_STRINGS = len(KEYS) + sum(1 for c in COLUMNS if c.kind == "location")
"""The strings every schema-valid transition holds: each of its keys, and its locations
(names; an action may be a name too)."""


def _transition_strings(items: list[Any], columns: dict[str, list[Any]] | None) -> int:
    """The strings that schema-valid transitions hold (`columns`: their values by key,
    where already built)."""
    actions = columns["action"] if columns is not None else [t["action"] for t in items]
    return len(items) * _ROW_STRINGS + list(map(type, actions)).count(str)


def _plain_columns(items: Any) -> dict[str, list[Any]] | None:
    """The columns of `items` (orjson's parse of a body) if plainly schema-valid, else None.

    pydantic validation of a large batch costs several times its parsing;
    these type checks run at C speed (`map`, `set`) and accept only
    what the schema accepts: exactly the five keys, string locations, an int
    (not a bool) or a name as the action, states as flat lists of JSON
    numbers. Everything else, valid or not, goes to the strict path, which
    then names the field.
    """
    if type(items) is not list or not items:
        return None
    if set(map(type, items)) != {dict} or set(map(len, items)) != {len(_TRANSITION_KEYS)}:
        return None
    try:
        col = _columns(items)
    except KeyError:  # five keys, but not these five
        return None
    for column in COLUMNS:
        values = col[column.key]
        if not set(map(type, values)) <= _WIRE_TYPES[column.kind]:
            return None
        if column.is_state and not set(map(type, chain.from_iterable(values))) <= _NUMBER_TYPES:
            return None  # a bool, a string, null or a nested value inside a state
    return col


def _loads_or_none(body: bytes) -> Any:
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError:
        return None  # the strict path reports where and why


def _float_rows(rows: Any, width: int) -> np.ndarray | None:
    """A (n, width) float64 array if `rows` (parsed JSON) is a list of `width`-long lists of
    JSON numbers, else None.

    `struct.pack_into("nd", ...)` converts the values at C speed (faster than
    `array("d", ...)` or `np.fromiter`, which would also read a string such as "1.5")
    and refuses strings, null, lists and objects; a row that is a string or an
    object of the right length yields strings, so it is refused too. The one thing
    it takes that the schema does not is a boolean (True is 1), which can only have
    become 0.0 or 1.0: only when such a value occurs are the types looked at one by one.
    """
    if not rows:
        return None
    try:
        if set(map(len, rows)) != {width}:
            return None  # ragged, or the state length is wrong: the strict path names it
        arr = np.empty((len(rows), width), dtype=np.float64)
        struct.pack_into(f"{arr.size}d", arr, 0, *chain.from_iterable(rows))
    except (TypeError, OverflowError, struct.error):
        return None  # a number or a null where a row belongs, or a value that is no number
    if ((arr == 0.0) | (arr == 1.0)).any() and not set(
            map(type, chain.from_iterable(rows))) <= _NUMBER_TYPES:
        return None  # a boolean
    return arr
