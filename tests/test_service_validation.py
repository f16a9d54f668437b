"""service.validation and service.engine: bad input is named, good input agrees with trainer."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from typing import Annotated, Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pydantic import Field
from typing_extensions import TypedDict

from service.engine import QueryEngine
from service.testing import random_layers
from service.validation import BadInput, TransitionBatch, Validator
from trainer.estimator import Estimator
from trainer.system import pendulum_spec
from trainer.transitions import NAMES

SPEC = pendulum_spec()


@pytest.fixture(scope="module")
def v() -> Validator:
    return Validator(SPEC, max_batch=8, max_transitions=5)


def body(doc: object) -> bytes:
    return json.dumps(doc).encode()


def error_of(fn, *args) -> dict:
    with pytest.raises(BadInput) as info:
        fn(*args)
    assert info.value.status_code == 422
    return info.value.errors[0]


def transition(**kw: object) -> dict:
    t = {"state": [0.1, 0.2], "location": "Upright", "action": 1,
         "next_state": [0.12, 0.3], "next_location": "Upright"}
    t.update(kw)
    return t


# --------------------------------------------------------------------------- mask


def test_mask_fast_path(v: Validator) -> None:
    q = v.mask(body({"state": [0.1, -2], "location": "Fallen", "threshold": -0.5}))
    assert q.states.shape == (1, 2) and q.states.dtype == np.float64
    assert q.locations == 1 and q.threshold == -0.5


@pytest.mark.parametrize(
    ("raw", "loc", "needle"),
    [
        (b'{"state": [0.1, NaN], "location": "Upright"}', ["body", "state", 1], "finite"),
        (b'{"state": [0.1, Infinity], "location": "Upright"}', ["body", "state", 1], "finite"),
        (b'{"state": [0.1, 1e400], "location": "Upright"}', ["body", "state", 1], "finite"),
        (b'{"state": [0.1, 1e300], "location": "Upright"}', ["body", "state"], "float32"),
        (b'{"state": [0.1], "location": "Upright"}', ["body", "state"], "theta, omega"),
        (b'{"state": [0.1, 0.2, 0.3], "location": "Upright"}', ["body", "state"], "got 3"),
        (b'{"state": [0.1, true], "location": "Upright"}', ["body", "state", 1], "number"),
        (b'{"state": [0.1, "0.2"], "location": "Upright"}', ["body", "state", 1], "number"),
        (b'{"state": [0.1, 0.2], "location": "Up"}', ["body", "location"], "Upright"),
        (b'{"state": [0.1, 0.2]}', ["body", "location"], "required"),
        (b'{"state": [0.1, 0.2], "location": "Upright", "x": 1}', ["body", "x"], "Extra"),
        (b'{"state": [0.1, 0.2], "location": "Upright", "threshold": 2}',
         ["body", "threshold"], "1"),
        (b'{"state": [0.1, 0.2], "location": "Upright"', ["body"], "JSON"),
        (b'[1, 2]', ["body"], "object"),
    ],
)
def test_mask_errors_name_the_field(v: Validator, raw: bytes, loc: list, needle: str) -> None:
    err = error_of(v.mask, raw)
    assert err["loc"] == loc, err
    assert needle.lower() in err["msg"].lower(), err


def test_masks_single_and_per_state_locations(v: Validator) -> None:
    q = v.masks(body({"states": [[0.1, 0.2], [0.3, 1.0]], "location": "Upright"}))
    assert q.states.shape == (2, 2) and q.locations == 0
    q = v.masks(body({"states": [[0.1, 0.2], [0.3, 1.0]], "location": ["Upright", "Fallen"]}))
    assert q.locations.tolist() == [0, 1]


@pytest.mark.parametrize(
    ("doc", "loc", "needle"),
    [
        ({"states": [[0.1, 0.2]] * 9, "location": "Upright"}, ["body", "states"], "at most 8"),
        ({"states": [[0.1, 0.2], [0.1]], "location": "Upright"}, ["body", "states", 1], "got 1"),
        ({"states": [[0.1, 0.2, 3]], "location": "Upright"}, ["body", "states", 0], "got 3"),
        ({"states": [], "location": "Upright"}, ["body", "states"], "at least 1"),
        ({"states": [[0.1, 0.2]] * 2, "location": ["Upright"]}, ["body", "location"], "one per"),
        ({"states": [[0.1, 0.2]] * 2, "location": ["Upright", "Gone"]},
         ["body", "location", 1], "unknown location"),
        ({"states": [[0.1, 0.2], [None, 0]], "location": "Upright"},
         ["body", "states", 1, 0], "number"),
        ({"states": [[0.1, 0.2], [1e39, 0]], "location": "Upright"},
         ["body", "states", 1], "float32"),
        # What numpy would silently convert must not slip through the fast path:
        ({"states": [[0.1, 0.2], [True, 0]], "location": "Upright"},
         ["body", "states", 1, 0], "number"),
        ({"states": [[0.1, 0.2], ["1.5", 0]], "location": "Upright"},
         ["body", "states", 1, 0], "number"),
        ({"states": [[0.1, 0.2], "12"], "location": "Upright"}, ["body", "states", 1], "array"),
        ({"states": [[0.1, 0.2], {}], "location": "Upright"}, ["body", "states", 1], "array"),
        ({"states": [[0.1, [0.2]]], "location": "Upright"}, ["body", "states", 0, 1], "number"),
        ({"states": [[0.1, 0.2], 7], "location": "Upright"}, ["body", "states", 1], "array"),
        ({"states": [[0.1, 0.2], ["2", 0]], "location": ["Upright", 5]},
         ["body", "states", 1, 0], "number"),
        ({"states": [[0.1, 0.2]], "location": 'Up"right'}, ["body", "location"], "unknown"),
    ],
)
def test_masks_errors_name_the_field(v: Validator, doc: dict, loc: list, needle: str) -> None:
    err = error_of(v.masks, body(doc))
    assert err["loc"] == loc, err
    assert needle.lower() in err["msg"].lower(), err


def test_an_empty_batch_is_refused_in_the_words_of_the_estimator(v: Validator) -> None:
    # One rule for the service and the library: the same question gets the same refusal.
    with pytest.raises(ValueError) as lib:
        Estimator(SPEC, random_layers(SPEC), "tanh").mask([], "Upright")
    for raw in (body({"states": [], "location": "Upright"}),
                body({"states": [], "location": []}), b'{"states": [], "location": "Upright"}'):
        err = error_of(v.masks, raw)
        assert err["loc"] == ["body", "states"] and err["msg"] == str(lib.value), err


def test_an_error_quotes_a_long_name_cut_short(v: Validator) -> None:
    # A megabyte of location name must not come back as a megabyte (twice: detail, msg).
    name = "x" * 1_000_000
    with pytest.raises(BadInput) as info:
        v.mask(body({"state": [0.1, 0.2], "location": name}))
    assert len(str(info.value)) < 300 and "1000000 characters" in str(info.value)
    with pytest.raises(BadInput) as info:
        v.transitions_json(body([transition(action=name)]), None)
    assert len(str(info.value)) < 300


def test_masks_fast_path_agrees_with_strict_path(v: Validator) -> None:
    # Whitespace, exponents, integers and a threshold: the fast path's byte check must not
    # send ordinary bodies to the strict path, and both paths must give the same arrays.
    raw = b'{ "states" : [ [1e-05, -2] ,\n[0.25,\t3E-1] ], "location":"Upright", "threshold": 0 }'
    q = v.masks(raw)
    assert q.states.tolist() == [[1e-05, -2.0], [0.25, 0.3]] and q.threshold == 0
    assert q.states.dtype == np.float64 and q.locations == 0
    from service import validation

    rows = json.loads(raw)["states"]
    assert validation._float_rows(rows, 2) is not None  # took the fast path
    strict = v.masks_strict(raw)
    assert strict.states.tolist() == q.states.tolist()


def test_masks_nan_named(v: Validator) -> None:
    err = error_of(v.masks, b'{"states": [[0.1, 0.2], [0.3, NaN]], "location": "Upright"}')
    assert err["loc"] == ["body", "states", 1, 1] and "finite" in err["msg"]


# --------------------------------------------------------------------------- transitions


def test_transitions_array_object_and_names(v: Validator) -> None:
    b = v.transitions_json(body([transition(), transition(action="push_left")]), None)
    assert len(b) == 2 and b.actions.tolist() == [1, 0] and b.batch_id is None
    b = v.transitions_json(body({"batch_id": "abc-1", "transitions": [transition()]}), None)
    assert b.batch_id == "abc-1"
    b = v.transitions_json(body([transition()]), "from-query")
    assert b.batch_id == "from-query"


def test_every_out_of_domain_state_of_a_batch_is_named(v: Validator) -> None:
    # So that a client can drop them all at once, not learn of them one refusal at a time.
    items = [transition(), transition(state=[9.0, 0.0]), transition(),
             transition(next_state=[0.5, 0.0]), transition(state=[0.0, 99.0],
                                                          next_state=[0.0, 99.0])]
    with pytest.raises(BadInput) as info:
        v.transitions_json(body(items), None)
    locs = [e["loc"] for e in info.value.errors]
    # Row 3's next state is where the monitor is Fallen: out of Upright (and so its label is
    # wrong too, which is not said again: a row's next state is named once).
    assert locs == [["body", 1, "state"], ["body", 3, "next_state"], ["body", 4, "state"],
                    ["body", 4, "next_state"]]
    assert {e["type"] for e in info.value.errors} == {"out_of_domain"}
    assert "theta" in info.value.errors[0]["msg"] and "Upright" in info.value.errors[1]["msg"]


def test_transitions_into_the_unsafe_location_are_taken_and_none_from_it(v: Validator
                                                                         ) -> None:
    # A query at Fallen is out of domain (the system has failed there). Transitions into
    # it are what U_v is made of: ingest takes them. None starts there: the episode ended
    # at the fall, and rows stepped on after it would crowd the falls out of U_v.
    fell = transition(state=[0.3, 1.0], next_state=[0.4, 1.0], next_location="Fallen")
    b = v.transitions_json(body([fell, fell]), None)
    assert b.next_locations.tolist() == [1, 1] and b.locations.tolist() == [0, 0]
    after = transition(state=[0.4, 1.0], location="Fallen", next_state=[0.5, 1.0],
                       next_location="Fallen")
    with pytest.raises(BadInput) as info:
        v.transitions_json(body([fell, after]), None)
    (err,) = info.value.errors
    assert err["loc"] == ["body", 1, "state"] and err["type"] == "out_of_domain", err
    assert err["msg"].startswith("location_unsafe: the monitor's output at 'Fallen' is -1")
    assert "no transition starts there" in err["msg"]


@pytest.mark.parametrize(
    ("items", "loc", "needle"),
    [
        ([transition(), transition(state=[0.1])], ["body", 1, "state"], "got 1"),
        ([transition(next_state=[0.1, 0.2, 0.3])], ["body", 0, "next_state"], "got 3"),
        ([transition(location="Nowhere")], ["body", 0, "location"], "unknown location"),
        ([transition(), transition(next_location="X")], ["body", 1, "next_location"], "known"),
        ([transition(action=2)], ["body", 0, "action"], "out of range"),
        ([transition(action=-1)], ["body", 0, "action"], "out of range"),
        ([transition(action=2**63)], ["body", 0, "action"], "out of range"),  # beyond int64
        ([transition(action=2**70)], ["body", 0, "action"], "out of range"),
        ([transition(action="jump")], ["body", 0, "action"], "out of range"),
        ([transition(action="1")], ["body", 0, "action"], "out of range"),  # a name, not 1
        ([transition(action=0), transition(action="0")], ["body", 1, "action"], "out of range"),
        # Named by the field, not by pydantic's tag of a member of `int | str`:
        ([transition(action=1.5)], ["body", 0, "action"], "an action index"),  # 1.0 is 1
        ([transition(action=True)], ["body", 0, "action"], "or an action name"),
        ([transition(state=[0.1, 1e39])], ["body", 0, "state"], "float32"),
        ([transition()] * 6, ["body"], "at most 5"),
        ([], ["body"], "at least one"),
    ],
)
def test_transition_errors_name_the_field(v: Validator, items: list, loc: list,
                                          needle: str) -> None:
    err = error_of(v.transitions_json, body(items), None)
    assert err["loc"] == loc, err
    assert needle.lower() in err["msg"].lower(), err


def _strict_transitions(v: Validator, raw: bytes):
    """The pydantic-only route through validation, as the reference for the fast path."""
    from service import validation

    def run():
        if raw.lstrip().startswith(b"["):
            return v.transitions(validation._strict_pass(validation._TRANSITIONS, raw), ("body",),
                                 None)
        batch = validation._strict_pass(validation._BATCH, raw)
        return v.transitions(batch["transitions"], ("body", "transitions"),
                             batch.get("batch_id"))
    return run


TRICKY = [
    [transition(), transition(state=[True, 0.2])],
    [transition(state=["0.5", 0.2])],
    [transition(state=[None, 0.2])],
    [transition(state=[[0.1], 0.2])],
    [transition(state=[{}, 0.2])],
    [transition(next_state="ab")],
    [transition(next_state={"a": 1, "b": 2})],
    [transition(location=5)],
    [transition(location=["Upright"])],
    [transition(next_location=None)],
    [transition(action=False)],
    [transition(action=None)],
    [transition(action=[1])],
    [transition(action="push_left"), transition(action=1)],
    [transition(action="1")],
    [transition(action=" 1 ")],
    [{k: val for k, val in transition().items() if k != "action"} | {"acton": 1}],
    [{k: val for k, val in transition().items() if k != "action"}],
    [transition(), [1, 2]],
    [transition(state=[1, 2**64])],
    [transition(state=[0, -0.0], next_state=[1e-300, 5])],
    {"transitions": [transition()], "batch_id": None},
    {"transitions": [transition()], "batch_id": 7},
    {"transitions": [transition()], "batch_id": "ok-1\n"},
    {"transitions": [transition()], "batch_id": "ok-1"},
    {"transitions": [transition(state=[False, 1])]},
    {"transitions": "nope"},
]


@pytest.mark.parametrize("doc", TRICKY)
def test_transition_fast_path_agrees_with_pydantic(v: Validator, doc: object) -> None:
    # The orjson fast path must accept exactly what the schema accepts, with the same arrays,
    # and leave every error to the strict path (same location, same message).
    raw = body(doc)
    try:
        ref = _strict_transitions(v, raw)()
    except BadInput as e:
        with pytest.raises(BadInput) as info:
            v.transitions_json(raw, None)
        assert info.value.errors == e.errors
        return
    got = v.transitions_json(raw, None)
    for name in ("states", "locations", "actions", "next_states", "next_locations"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))
        assert getattr(got, name).dtype == getattr(ref, name).dtype
    assert got.batch_id == ref.batch_id


def test_transition_nan_and_extra_keys(v: Validator) -> None:
    raw = body([transition()])[:-1] + b', {"state": [0, NaN], "location": "Upright", ' \
        b'"action": 0, "next_state": [0, 0], "next_location": "Upright"}]'
    err = error_of(v.transitions_json, raw, None)
    assert err["loc"] == ["body", 1, "state", 1] and "finite" in err["msg"]
    err = error_of(v.transitions_json, body([transition(reward=1)]), None)
    assert err["loc"] == ["body", 0, "reward"]


def test_batch_id_rules(v: Validator) -> None:
    err = error_of(v.transitions_json, body({"batch_id": "a", "transitions": [transition()]}),
                   "b")
    assert err["loc"] == ["body", "batch_id"]
    err = error_of(v.transitions_json, body({"batch_id": "bad id!", "transitions": []}), None)
    assert err["loc"] == ["body", "batch_id"]
    err = error_of(v.transitions_json, b'"hello"', None)
    assert err["loc"] == ["body"]


def test_ndjson_lines_are_named(v: Validator) -> None:
    lines = [(1, body(transition())), (3, body(transition(action=7)))]
    items = v.transition_lines(lines)
    err = error_of(v.transitions, items, ("body", "line"), None, [1, 3])
    assert err["loc"] == ["body", "line", 3, "action"]
    err = error_of(v.transition_lines, [(1, body(transition())), (2, b"{not json")])
    assert err["loc"][:3] == ["body", "line", 2]


def test_digest_depends_on_content(v: Validator) -> None:
    a = v.transitions_json(body([transition()]), "x")
    b = v.transitions_json(body([transition()]), "x")
    c = v.transitions_json(body([transition(action=0)]), "x")
    assert a.digest() == b.digest() != c.digest()


# --------------------------------------------------------------------------- engine


def _bits(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).view(np.uint32)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("hidden", [(), (16,), (32, 32)])
@pytest.mark.parametrize("margin", [0.0, 0.02])
def test_engine_answers_what_the_estimator_answers_bit_for_bit(
        activation: str, hidden: tuple[int, ...], margin: float) -> None:
    # The forward pass is batch-invariant, so the answers agree exactly whatever the
    # batches: a mixed-location batch, one location at a time, and single-state rows
    # coalesced with per-query thresholds (the /v1/mask path) against each state alone.
    est = Estimator(SPEC, random_layers(SPEC, hidden, seed=3), activation, threshold=-0.1,
                    margin=margin)
    engine = QueryEngine(est)
    assert engine.batch_invariant
    rng = np.random.default_rng(0)
    states = np.stack([rng.uniform(-0.5, 0.5, 300), rng.uniform(-3, 3, 300)], axis=1)
    locs = rng.integers(0, 2, 300)
    for threshold in (-0.1, 0.0, 0.05):
        many = engine.many(states, locs, threshold)
        for loc in (0, 1):
            sel = locs == loc
            ref = est.query(states[sel], loc, threshold)
            np.testing.assert_array_equal(_bits(many["safety"][sel]), _bits(ref.safety))
            np.testing.assert_array_equal(_bits(many["state_value"][sel]),
                                          _bits(ref.state_value))
            np.testing.assert_array_equal(many["mask"][sel], ref.mask)
            np.testing.assert_array_equal(many["fallback"][sel], ref.fallback)
    taus = rng.choice([-0.1, 0.0, 0.05], 37).tolist()
    rows = engine.rows(states[:37], locs[:37], taus)
    for i, row in enumerate(rows):
        ref = est.query(states[i:i + 1], int(locs[i]), taus[i])
        assert _bits(row["safety"]).tolist() == _bits(ref.safety[0]).tolist()
        assert row["mask"] == ref.mask[0].tolist()
        assert row["all_blocked"] == bool(ref.all_blocked[0])
        assert row["fallback"] == int(ref.fallback[0])
        assert _bits(row["state_value"]) == _bits(ref.state_value[0])
        assert row["threshold"] == taus[i] and row["out_of_domain"] is bool(
            ref.out_of_domain is not None)


# --------------------------------------------------------------------------- fast vs strict
# Every request type has a fast check (orjson + type checks at C speed) and the pydantic
# schema that /docs shows. These properties hold the two together on arbitrary documents:
# the same verdict, and when accepted, the same arrays.

NUMBER = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=False, allow_infinity=False),
                   st.sampled_from([0, 1, 0.0, 1.0, -0.0, 1e39, -1e39, 2**70, 3.4e38,
                                   2**53 + 3, 2**64 - 1, -(2**63) - 1]))
VALUE = st.one_of(NUMBER, st.booleans(), st.booleans(), st.none(), st.text(max_size=3),
                  st.lists(NUMBER, max_size=2), st.just({}), st.just({"a": 1, "b": 2}))
NAME = st.sampled_from(["Upright", "Fallen"])
LOCATION = st.one_of(NAME, NAME, NAME, NAME, NAME, NAME,
                     st.one_of(st.text(max_size=4), st.integers(0, 2), st.none(), st.booleans()))
ROWS = st.lists(st.lists(NUMBER, min_size=2, max_size=2), min_size=1, max_size=9)
THRESHOLD = st.one_of(st.none(), st.floats(-1, 1), st.floats(-1, 1), NUMBER, st.booleans(),
                      st.text(max_size=2))


@st.composite
def spoiled(draw: st.DrawFn, plain: st.SearchStrategy[Any]) -> Any:
    """A plain document with one value somewhere in it replaced by any JSON value."""
    doc = copy.deepcopy(draw(plain))  # drawn values may be shared (st.just): never edit them
    paths: list[tuple[Any, ...]] = []

    def walk(node: Any, path: tuple[Any, ...]) -> None:
        paths.append(path)
        items = node.items() if isinstance(node, dict) else enumerate(node) \
            if isinstance(node, list) else ()
        for key, child in items:
            walk(child, (*path, key))

    walk(doc, ())
    path = draw(st.sampled_from(paths))
    new = draw(st.one_of(VALUE, st.sampled_from(["drop", "extra"])))
    if not path:
        return new
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if new == "drop":
        del parent[path[-1]]
    elif new == "extra" and isinstance(parent, dict):
        parent["x"] = 1
    else:
        parent[path[-1]] = new
    return doc


def near_valid(plain: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.one_of(plain, spoiled(plain), spoiled(spoiled(plain)))


MASK_DOCS = near_valid(st.fixed_dictionaries(
    {"state": st.lists(NUMBER, min_size=2, max_size=2), "location": LOCATION},
    optional={"threshold": THRESHOLD}))
MASKS_DOCS = near_valid(st.fixed_dictionaries(
    {"states": ROWS, "location": st.one_of(LOCATION, st.lists(NAME, min_size=1, max_size=9))},
    optional={"threshold": THRESHOLD}))
TRANSITION = st.fixed_dictionaries(
    {"state": st.lists(NUMBER, min_size=2, max_size=2), "location": LOCATION,
     "action": st.one_of(st.integers(-1, 2), st.sampled_from(["push_left", "push_right", "up"])),
     "next_state": st.lists(NUMBER, min_size=2, max_size=2), "next_location": LOCATION})
TRANSITION_DOCS = near_valid(st.one_of(
    st.lists(TRANSITION, max_size=6),
    st.fixed_dictionaries({"transitions": st.lists(TRANSITION, max_size=6)},
                          optional={"batch_id": st.one_of(st.none(), st.just("b-1"),
                                                          st.text(max_size=3))})))


def _verdict(check: Callable[[bytes], Any], raw: bytes) -> tuple[Any, ...]:
    try:
        out = check(raw)
    except BadInput as e:
        return ("refused", e.status_code)
    if isinstance(out, TransitionBatch):
        return ("accepted", *(getattr(out, name).tolist() for name in NAMES),
                out.batch_id)
    locations = out.locations if isinstance(out.locations, int) else out.locations.tolist()
    return ("accepted", out.states.dtype.str, out.states.tolist(), locations, out.threshold)


EXAMPLES = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@EXAMPLES
@given(st.one_of(MASK_DOCS.map(lambda d: ("mask", d)), MASKS_DOCS.map(lambda d: ("masks", d))))
@example(("mask", {"state": [False, 0.5], "location": "Upright"}))
@example(("masks", {"states": [[True, 0.5]], "location": "Upright"}))  # numpy would take 1.0
@example(("masks", {"states": [[0.5, "1.5"]], "location": "Upright"}))
@example(("masks", {"states": ["12"], "location": "Upright"}))
def test_mask_fast_checks_agree_with_the_schema(query: tuple[str, dict]) -> None:
    kind, doc = query
    v = Validator(SPEC, max_batch=8, max_transitions=5)
    raw = body(doc)
    assert _verdict(getattr(v, kind), raw) == _verdict(getattr(v, f"{kind}_strict"), raw)


@EXAMPLES
@given(TRANSITION_DOCS)
@example([{"state": [True, 0], "location": "Upright", "action": 1, "next_state": [0, 0],
           "next_location": "Upright"}])
@example([{"state": [0, 0], "location": "Upright", "action": True, "next_state": [0, 0],
           "next_location": "Upright"}])
def test_transitions_fast_check_agrees_with_the_schema(doc: Any) -> None:
    from service import validation

    v = Validator(SPEC, max_batch=8, max_transitions=5)
    raw = body(doc)
    fast = _verdict(lambda b: v.transitions_json(b, None), raw), _named(v, raw)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(validation, "_plain_columns", lambda items: None)  # strict path only
        strict = _verdict(lambda b: v.transitions_json(b, None), raw), _named(v, raw)
    assert fast == strict


def _named(v: Validator, raw: bytes) -> tuple[Any, ...]:
    """What a refusal of a batch names (its errors, and every row refused: a client leaves
    those out), the same whichever path read the batch; () where it was taken."""
    try:
        v.transitions_json(raw, None)
    except BadInput as e:
        return e.errors, e.refused_rows
    return ()


def _error_types(check: Callable[[bytes], Any], raw: bytes) -> list[str]:
    try:
        check(raw)
    except BadInput as e:
        return [err["type"] for err in e.errors]
    return []


@EXAMPLES
@given(st.one_of(MASK_DOCS.map(lambda d: ("mask", d)), MASKS_DOCS.map(lambda d: ("masks", d)),
                 TRANSITION_DOCS.map(lambda d: ("transitions", d))))
@example(("mask", {"state": [0, 0], "location": 'a"b\\"c\\'}))  # quotes and backslashes
@example(("transitions", [transition(action='push"\\', location='\\"')]))
def test_a_body_without_repeated_keys_is_never_refused_for_one(query: tuple[str, Any]) -> None:
    # Every body json.dumps writes has each key once (a dict has no two): whatever else is
    # wrong with it, the count of its strings must never call it a repeated key.
    kind, doc = query
    v = Validator(SPEC, max_batch=8, max_transitions=5)
    raw = body(doc)
    checks = {"mask": (v.mask, v.mask_strict), "masks": (v.masks, v.masks_strict),
              "transitions": (lambda b: v.transitions_json(b, None),)}[kind]
    for check in checks:
        assert "duplicate_key" not in _error_types(check, raw), raw


@pytest.mark.parametrize("raw", [
    b'{"state": [0, 0], "location": "Fallen", "location": "Upright"}',
    b'{"state": [0.3, 0], "state": [0, 0], "location": "Upright"}',
    rb'{"state": [0, 0], "location": "Upright", "loc\u0061tion": "Fallen"}',  # escaped key
    rb'{"state": [0, 0], "location": "Up\"x", "location": "Upright"}',  # a quote inside
])
def test_a_mask_query_that_repeats_a_key_is_refused(v: Validator, raw: bytes) -> None:
    # A proxy or an audit log that keeps the first of two keys would see another query
    # than the one answered (orjson and pydantic keep the last).
    for check in (v.mask, v.mask_strict):
        assert _error_types(check, raw) == ["duplicate_key"], raw
    masks = raw.replace(b'"state"', b'"states"').replace(b"[0, 0]", b"[[0, 0]]").replace(
        b"[0.3, 0]", b"[[0.3, 0]]")
    for check in (v.masks, v.masks_strict):
        assert _error_types(check, masks) == ["duplicate_key"], masks


@pytest.mark.parametrize("where", [[["Upright"]], [{"a": "b"}], ["Upright", ["x", "y"]]])
def test_a_location_list_with_a_non_string_is_named_so(v: Validator, where: list) -> None:
    # Its strings are not locations: the item is named, not taken for a repeated key.
    doc = {"states": [[0, 0]] * len(where), "location": where}
    for check in (v.masks, v.masks_strict):
        with pytest.raises(BadInput) as info:
            check(body(doc))
        err = info.value.errors[0]
        assert err["type"] != "duplicate_key" and err["loc"][:2] == ["body", "location"], err


def test_transitions_that_repeat_a_key_are_refused(v: Validator) -> None:
    one = body(transition())[:-1]
    for raw in (b"[" + one + b', "next_state": [0.9, 0]}]',
                b'{"batch_id": "a", "batch_id": "b", "transitions": [' + one + b"}]}",
                b'{"transitions": [], "transitions": [' + one + b"}]}"):
        assert _error_types(lambda b: v.transitions_json(b, None), raw) == ["duplicate_key"]
    lines = [(1, body(transition())), (2, one + b', "action": 0}')]
    with pytest.raises(BadInput) as info:
        v.transition_lines(lines)
    assert info.value.errors[0]["loc"] == ["body", "line", 2]
    assert info.value.errors[0]["type"] == "duplicate_key"


def test_the_store_checks_batch_invariance_once_per_layout(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The learner publishes a network of one layout again and again; the check (some
    # hundred small forward passes from the learner's thread) runs for the first only,
    # and its verdict, whatever it is, holds for the rest.
    from service.model_store import ModelStore
    from trainer.checkpoint import default_checkpoint_path, load_checkpoint

    calls: list[tuple[object, ...]] = []

    def counted(self: Estimator, seed: int = 0) -> bool:
        calls.append(self.kernel_layout)
        return False

    monkeypatch.setattr(Estimator, "batch_invariant", counted)
    store = ModelStore()
    meta = load_checkpoint(default_checkpoint_path()).meta  # the store only carries it
    for seed in range(3):
        for hidden in ((16,), (16, 16)):
            est = Estimator(SPEC, random_layers(SPEC, hidden, seed=seed), "tanh")
            snap = store.publish(est, meta, None, "", seed, 0, True)
            assert snap.engine.batch_invariant is False and snap.version == 2 * seed + (
                len(hidden))
    est = Estimator(SPEC, random_layers(SPEC, (16,), seed=9), "tanh", margin=0.02)
    store.publish(est, meta, None, "", 9, 0, True)
    assert len(calls) == 3 and len(set(calls)) == 3  # two layouts, and one with a margin


@pytest.mark.parametrize("where", ["array", "object", "ndjson"])
def test_a_refusal_of_many_rows_names_every_one_whichever_check_refuses_them(
        where: str) -> None:
    # `errors` lists at most MAX_ERRORS; `refused_rows` every row refused (by its place in
    # `loc`: NDJSON's lines count from 1), so that a client leaves them all out at once.
    # Before, a system check named its first culprit only (a post per row of the wrong
    # shape), the schema's and the domain's at most 20.
    from service.validation import MAX_ERRORS

    v = Validator(SPEC, max_batch=8, max_transitions=100)
    bad = {"schema": transition(action=True), "shape": transition(state=[0.1, 0.2, 0.3]),
           "location": transition(next_location="Nowhere"), "action": transition(action=9),
           "float32": transition(state=[0.1, 1e39]), "domain": transition(state=[0.1, 50.0])}
    for kinds in (["schema"], ["shape", "location", "action", "float32", "domain"]):
        rows = [transition() if i % 4 == 0 else bad[kinds[i % len(kinds)]] for i in range(60)]
        refused = [i for i in range(60) if i % 4]
        first = 1 if where == "ndjson" else 0
        with pytest.raises(BadInput) as info:
            if where == "ndjson":
                lines = [(i + 1, body(t)) for i, t in enumerate(rows)]
                v.transitions(v.transition_lines(lines), ("body", "line"), None,
                              numbers=[n for n, _ in lines])
            else:
                v.transitions_json(body(rows if where == "array" else {"transitions": rows}),
                                   None)
        assert info.value.refused_rows == [i + first for i in refused], kinds
        assert len(info.value.errors) == MAX_ERRORS
        at = 1 if where == "array" else 2  # body, (transitions | line,) the row
        assert {e["loc"][at] for e in info.value.errors} <= {i + first for i in refused}
    # A refusal of the batch itself names no rows.
    with pytest.raises(BadInput) as info:
        v.transitions_json(body({"batch_id": "", "transitions": [transition()] * 3}), None)
    assert info.value.refused_rows is None


# --------------------------------------------------------------------------- union fields


class _Place(TypedDict):
    name: str


class _Leg(TypedDict):
    location: _Place  # a field named as a union field elsewhere, that is one object here


class _Route(TypedDict):
    location: Annotated[str | list[str], Field(description="a name, or one per leg")]
    legs: list[_Leg]


def test_a_union_field_is_known_by_its_path_in_its_schema_not_by_its_name(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # f2eea84 found the union fields by their bare name, so every field called `location`
    # was taken for one: an error in a nested `location` object (`legs.0.location.name`)
    # lost its last segment, as if it were a union member's tag, and was said as "expected
    # a name, or one per leg". Each is known by its path in its own schema now.
    from pydantic import TypeAdapter, ValidationError

    from service import validation
    from service.schemas import union_fields

    monkeypatch.setattr(validation, "UNION_FIELDS", union_fields((_Route,)))
    with pytest.raises(ValidationError) as info:
        TypeAdapter(_Route).validate_json(
            b'{"location": 3, "legs": [{"location": {"name": 5}}, {"location": {"name": "x"}}]}')
    errors = validation.from_pydantic(info.value).errors
    assert [(e["loc"], e["type"]) for e in errors] == [
        (["body", "location"], "union_type"),
        (["body", "legs", 0, "location", "name"], "string_type")], errors
    assert "a name, or one per leg" in errors[0]["msg"], errors


def test_every_schema_validated_has_its_union_fields_known_by_path() -> None:
    # A schema validated without an entry would have its union fields named by pydantic's
    # member tags again (`action.int`); and `location` is a union in one request alone.
    from pydantic import TypeAdapter

    from service import validation
    from service.schemas import REQUESTS

    titles = {a.validator.title for a in vars(validation).values() if isinstance(a, TypeAdapter)}
    titles |= {TypeAdapter(t).validator.title for t in REQUESTS}
    assert titles <= validation.UNION_FIELDS.keys(), titles - validation.UNION_FIELDS.keys()
    located = {title for title, paths in validation.UNION_FIELDS.items()
               if ("location",) in paths}
    assert located == {"MasksQuery"}, located
    assert validation.UNION_FIELDS["list[TransitionIn]"].keys() == {(None, "action")}
