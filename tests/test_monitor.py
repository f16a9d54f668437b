"""Tests for trainer.guards and trainer.monitor: guards, Moore-machine stepping, JSON, products."""

from __future__ import annotations

import ast
import copy
import inspect
import json
import warnings

import numpy as np
import pytest

from trainer import guards as guards_module
from trainer import monitor as monitor_module
from trainer.monitor import (
    Guard,
    GuardError,
    Monitor,
    MonitorTransition,
    monitor_from_json,
    parse_guard,
    product,
    upright_fallen_monitor,
)

INPUTS = frozenset({"theta", "omega", "action"})


def omega_monitor() -> Monitor:
    """A second, recoverable monitor: Bad while |omega| is large, Ok again below 1."""
    return Monitor(
        locations=["Ok", "Bad"],
        initial="Ok",
        outputs={"Ok": 1, "Bad": -1},
        transitions=[
            MonitorTransition("Ok", "Bad", "abs(omega) > 2"),
            MonitorTransition("Bad", "Ok", "abs(omega) < 1"),
        ],
        inputs=["omega"],
    )


# --------------------------------------------------------------------------- paper monitor


def test_paper_monitor_structure() -> None:
    m = upright_fallen_monitor()
    assert m.locations == ("Upright", "Fallen")
    assert m.initial == "Upright" and m.initial_index == 0
    assert m.inputs == ("theta", "omega", "action")
    assert m.output_array.tolist() == [1, -1]
    assert m.output(m.index("Upright")) == 1 and m.output(m.index("Fallen")) == -1
    assert m.safe_locations == ("Upright",) and m.unsafe_locations == ("Fallen",)
    assert m.required_inputs == {"theta"}
    assert m.transitions == (MonitorTransition("Upright", "Fallen", "abs(theta) >= 0.35"),)


def test_paper_monitor_boundary_batch() -> None:
    m = upright_fallen_monitor()
    up, fallen = m.index("Upright"), m.index("Fallen")
    locs = np.array([up, up, up, up, fallen, fallen])
    theta = np.array([0.3499, 0.35, -0.35, -0.3499, 0.0, -0.1])
    inputs = {"theta": theta, "omega": np.zeros(6), "action": np.array([0, 1, 0, 1, 0, 1])}
    nxt = m.step(locs, inputs)
    assert nxt.tolist() == [up, fallen, fallen, up, fallen, fallen]
    # Fallen is absorbing: theta returning to 0 does not bring it back.
    assert m.step(nxt, {"theta": np.zeros(6)}).tolist() == nxt.tolist()
    assert m.outputs_of(nxt).tolist() == [1, -1, -1, 1, -1, -1]
    assert locs.tolist() == [up, up, up, up, fallen, fallen]  # input not mutated


def test_paper_monitor_custom_limit_and_bad_limit() -> None:
    m = upright_fallen_monitor(0.2)
    assert m.step(np.array([0, 0]), {"theta": np.array([0.19, 0.2])}).tolist() == [0, 1]
    for bad in (0, -1.0, float("nan"), float("inf"), True, "0.3"):
        with pytest.raises(ValueError, match="limit"):
            upright_fallen_monitor(bad)  # type: ignore[arg-type]


def test_step_broadcasts_scalar_inputs_and_preserves_shape() -> None:
    m = upright_fallen_monitor()
    out = m.step(np.zeros(4, dtype=np.int64), {"theta": 0.5})
    assert out.tolist() == [1, 1, 1, 1]
    grid = m.step(np.zeros((2, 3), dtype=np.int64), {"theta": np.array([0.0, 0.4, -0.4])})
    assert grid.shape == (2, 3) and grid.tolist() == [[0, 1, 1], [0, 1, 1]]
    assert m.step(np.zeros(0, dtype=np.int64), {"theta": np.zeros(0)}).shape == (0,)


def test_step_errors() -> None:
    m = upright_fallen_monitor()
    with pytest.raises(ValueError, match=r"missing input\(s\) \['theta'\]"):
        m.step(np.array([0]), {"omega": np.array([0.0])})
    with pytest.raises(ValueError, match="out of range"):
        m.step(np.array([2]), {"theta": np.array([0.0])})
    with pytest.raises(ValueError, match="out of range"):
        m.step(np.array([-1]), {"theta": np.array([0.0])})
    with pytest.raises(ValueError, match="integers"):
        m.step(np.array([0.0]), {"theta": np.array([0.0])})
    with pytest.raises(ValueError, match="'theta' must be numeric"):
        m.step(np.array([0]), {"theta": np.array(["x"])})
    with pytest.raises(ValueError, match="broadcast"):
        m.step(np.array([0, 0]), {"theta": np.zeros(3)})


def test_first_matching_transition_wins_in_declaration_order() -> None:
    m = Monitor(
        locations=["A", "B", "C"],
        initial="A",
        outputs={"A": 1, "B": -1, "C": -1},
        transitions=[
            MonitorTransition("A", "B", "x > 1"),
            MonitorTransition("A", "C", "x > 0"),  # overlaps; only used when x in (0, 1]
        ],
        inputs=["x"],
    )
    out = m.step(np.zeros(3, dtype=np.int64), {"x": np.array([2.0, 0.5, -1.0])})
    assert out.tolist() == [1, 2, 0]


def test_exits_is_next_from_leaving_the_location() -> None:
    # A self-loop that shadows later rules, overlapping guards, a guard on the action
    # alone and one on the state alone: `exits` (the domain check's question) must be
    # exactly "the step rule goes elsewhere".
    m = Monitor(
        locations=["A", "B", "C"], initial="A", outputs={"A": 1, "B": -1, "C": -1},
        transitions=[
            MonitorTransition("A", "A", "x > 5"),
            MonitorTransition("A", "B", "x > 1"),
            MonitorTransition("A", "C", "action >= 2"),
            MonitorTransition("B", "C", "x < 0"),
        ],
        inputs=["x", "action"],
    )
    env = {"x": np.array([[6.0], [2.0], [0.5], [-1.0]]), "action": np.arange(3.0)[None, :]}
    shape = (4, 3)
    for loc in range(3):
        expected = m.next_from(loc, env, shape) != loc
        got = np.broadcast_to(m.exits(loc, env, shape), shape)
        assert got.tolist() == expected.tolist(), m.locations[loc]
    assert m.next_from(0, env, shape).tolist() == [[0, 0, 0], [1, 1, 1], [0, 0, 2], [0, 0, 2]]
    # A guard that reads only the state is not broadcast over the actions.
    assert m.exits(1, env, shape).shape == (4, 1)


def test_the_domain_judges_a_guard_on_the_action_under_every_action() -> None:
    # A guard may read the action that led to the state, which a query does not know: a
    # state leaves its location only when every action moves it out (the trainer steps
    # the monitor on (s', a), so x = 0.9 at A is a state it trains on after a0 or a1).
    # A query at an unsafe location is out of domain; a transition's state may be there.
    from trainer.system import Domain, StateDim, SystemSpec

    m = Monitor(locations=["A", "B", "C"], initial="A", outputs={"A": 1, "B": -1, "C": 1},
                transitions=[MonitorTransition("A", "B", "action >= 2 and x > 0.5"),
                             MonitorTransition("A", "C", "x < -0.5"),
                             MonitorTransition("C", "B", "action >= 0")],
                inputs=["x", "action"])
    spec = SystemSpec.from_monitor("act", [StateDim(name="x", scale=1.0, low=-1.0, high=1.0)],
                                   ["a0", "a1", "a2"], m)
    domain = spec.domain
    assert domain.outside(np.zeros((0, 1)), 0) is None
    for n in (1, 3):
        x = np.full((n, 1), 0.9)
        assert domain.outside(x, 0) is None  # a0 and a1 keep it in A
        assert domain.outside(x, 2).tolist() == [True] * n  # every action leaves C
        assert domain.outside(x, 1).tolist() == [True] * n  # B is unsafe
        assert domain.outside(x, 1, at_unsafe=False) is None  # U_v is made of such states
        assert domain.outside(x, np.zeros(n, dtype=np.int64)) is None
    x = np.full((3, 1), 0.9)
    where = np.array([0, 1, 2])
    out = domain.outside(x, where)
    assert out is not None and out.tolist() == [False, True, True]
    reasons = domain.reasons(x, where, out)
    assert reasons[0] is None
    assert reasons[1] is not None and reasons[1].startswith(Domain.UNSAFE_LOCATION) \
        and "'B'" in reasons[1]
    assert reasons[2] is not None and reasons[2].startswith(Domain.LEFT_LOCATION) \
        and "'C'" in reasons[2]
    transition_out = domain.outside(x, where, at_unsafe=False)
    assert transition_out is not None and transition_out.tolist() == [False, False, True]
    assert domain.outside(np.zeros((0, 1)), np.zeros(0, dtype=np.int64)) is None


def test_a_guard_on_an_input_a_query_lacks_leaves_the_other_locations_checked() -> None:
    # W's guard reads an alarm line that a query does not carry: W cannot be checked,
    # but A's guard reads only the state and still puts x = 0.9 at A out of domain.
    from trainer.system import StateDim, SystemSpec

    m = Monitor(locations=["A", "W", "F"], initial="A", outputs={"A": 1, "W": 1, "F": -1},
                transitions=[MonitorTransition("A", "F", "x > 0.5"),
                             MonitorTransition("A", "W", "x > 0.3"),
                             MonitorTransition("W", "F", "alarm > 0")],
                inputs=["x", "alarm"])
    spec = SystemSpec.from_monitor("alarm", [StateDim(name="x", scale=1.0, low=-1.0,
                                                      high=1.0)], ["a0", "a1"], m)
    domain = spec.domain
    x = np.array([[0.9], [0.9], [0.4], [0.1]])
    assert domain.outside(x[:1], 0).tolist() == [True]
    assert domain.outside(x[:1], 1) is None
    out = domain.outside(x, np.array([0, 1, 0, 0]))
    assert out is not None and out.tolist() == [True, False, True, False]  # 0.4 leaves A for W


def test_the_domain_is_the_states_some_step_of_the_monitor_ends_in() -> None:
    # Random monitors (chains, cycles, self-loops, guards on the action, unsafe locations
    # with ways out) against the rule by brute force: (s, l) is reachable iff
    # next_from(p, s, a) == l for some action a and some location p an episode can be at
    # (reached from the initial one without passing an unsafe one) that is l itself or a
    # safe location. A location no episode reaches has no state in domain.
    from trainer.system import StateDim, SystemSpec

    rng = np.random.default_rng(3)
    names = ["A", "B", "C", "D"]
    for trial in range(80):
        n_loc = int(rng.integers(2, 5))
        guards = ["x > {:.2f}", "x < {:.2f}", "action == 1 and x > {:.2f}",
                  "abs(x) >= {:.2f}", "action >= 1"]
        transitions = [MonitorTransition(names[int(rng.integers(n_loc))],
                                         names[int(rng.integers(n_loc))],
                                         str(rng.choice(guards)).format(rng.uniform(-1, 1)))
                       for _ in range(int(rng.integers(1, 7)))]
        outputs = {n: 1 if n == "A" else int(rng.choice([1, -1])) for n in names[:n_loc]}
        m = Monitor(locations=names[:n_loc], initial="A", outputs=outputs,
                    transitions=transitions, inputs=["x", "action"])
        spec = SystemSpec.from_monitor("random", [StateDim(name="x", scale=1.0, low=-2.0,
                                                           high=2.0)], ["a0", "a1", "a2"], m)
        reached, frontier = {0}, [0]
        while frontier:
            here = frontier.pop()
            if outputs[names[here]] > 0:
                for t in transitions:
                    there = m.index(t.target)
                    if t.source == names[here] and there not in reached:
                        reached.add(there)
                        frontier.append(there)
        x = rng.uniform(-1.5, 1.5, size=(40, 1))
        env = {"x": x, "action": np.arange(3.0)[None, :]}
        ends = np.stack([m.next_from(p, env, (40, 3)) for p in range(n_loc)])  # (p, n, a)
        for at in range(n_loc):
            sources = [p for p in range(n_loc) if p in reached and
                       (p == at or outputs[names[p]] > 0)]
            expected = ~(ends[sources] == at).any(axis=(0, 2)) if at in reached else \
                np.ones(40, dtype=bool)
            for where in (at, np.full(40, at)):  # one location, and one per state
                got = spec.domain.outside(x, where, at_unsafe=False)
                got = np.zeros(40, dtype=bool) if got is None else got
                assert got.tolist() == expected.tolist(), (trial, at, outputs, transitions)


def test_steps_no_episode_takes_vouch_for_nothing() -> None:
    # The ways into a location count only from where an episode can be: not from an
    # unsafe location (an episode ends there), not from one nothing leads to, and not from
    # one whose step rule reads an input a query lacks (it cannot say where it leads).
    from trainer.system import Domain, StateDim, SystemSpec

    def domain(transitions: list[MonitorTransition], inputs: list[str] | None = None
               ) -> Domain:
        m = Monitor(locations=["N", "S", "F"], initial="N",
                    outputs={"N": 1, "S": 1, "F": -1}, transitions=transitions,
                    inputs=inputs or ["x", "action"])
        return SystemSpec.from_monitor("d", [StateDim(name="x", scale=1.0, low=-20.0,
                                                      high=20.0)], ["a0", "a1"], m).domain

    falls = MonitorTransition("N", "F", "x >= 8")
    x = np.array([[19.0]])
    # A way back from the failure: no episode takes it.
    d = domain([falls, MonitorTransition("F", "N", "action == 0")])
    assert d.outside(x, 0) is not None
    # A way in from S, which no transition reaches: S is out of domain altogether.
    d = domain([falls, MonitorTransition("S", "N", "True")])
    assert d.outside(x, 0) is not None
    out = d.outside(np.array([[0.0]]), 1)
    assert out is not None and out.tolist() == [True]
    assert d.reasons(np.array([[0.0]]), 1, out)[0].startswith(Domain.UNREACHED_LOCATION)
    # A way in that reads an alarm line: N keeps its own check (old behaviour).
    d = domain([falls, MonitorTransition("N", "S", "x < -5"),
                MonitorTransition("S", "N", "alarm > 0 and abs(x) < 0.1")],
               ["x", "action", "alarm"])
    assert d.outside(x, 0) is not None
    assert d.outside(x, 1) is None  # S's own rule reads the alarm: no check there


def test_one_location_in_an_array_is_for_every_state() -> None:
    # As in the forward pass, which broadcasts a (1,) location array over the batch.
    from trainer.system import pendulum_spec

    domain = pendulum_spec().domain
    states = np.array([[0.0, 0.0], [0.9, 0.0], [3.0, 7.0]])  # the last two left Upright
    for loc in (0, 1):
        one, each = domain.outside(states, loc), domain.outside(states, np.array([loc]))
        assert one is not None and each is not None and one.tolist() == each.tolist()
    assert domain.outside(states, np.array([0])).tolist() == [False, True, True]


def test_index_and_output_errors_name_the_problem() -> None:
    m = upright_fallen_monitor()
    with pytest.raises(ValueError, match=r"'Sideways'.*\['Upright', 'Fallen'\]"):
        m.index("Sideways")
    with pytest.raises(ValueError, match="out of range"):
        m.output(5)
    with pytest.raises(ValueError, match="out of range"):
        m.outputs_of(np.array([0, 7]))
    with pytest.raises(ValueError):
        m.output_array[0] = 5  # read-only: G is part of the monitor's identity


# --------------------------------------------------------------------------- guards


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("theta + omega > 1", [False, False, False, True]),
        ("theta + omega >= 1", [False, True, True, True]),
        ("theta - omega * 2 < 0", [False, True, False, True]),
        ("theta / 2 >= 0.5", [False, False, True, True]),
        ("-theta < -0.5", [False, False, True, True]),
        ("not theta > 0.5", [True, True, False, False]),
        ("theta > 0.5 and omega > 0.5", [False, False, False, True]),
        ("theta > 0.5 or omega > 0.5", [False, True, True, True]),
        ("0 <= theta < 1", [True, True, False, False]),
        ("0 < theta <= 1 < 2", [False, False, True, True]),
        ("theta == omega", [True, False, False, True]),
        ("theta != omega", [False, True, True, False]),
        ("max(theta, omega) >= 1", [False, True, True, True]),
        ("min(theta, omega, 0.5) < 0.5", [True, True, True, False]),
        ("abs(theta - omega) == 1", [False, True, True, False]),
        ("not (theta > 0.5 or omega > 0.5) and True", [True, False, False, False]),
        ("False or action == 1", [False, True, False, True]),
    ],
)
def test_guard_evaluates_vectorised(text: str, expected: list[bool]) -> None:
    inputs = {
        "theta": np.array([0.0, 0.0, 1.0, 1.0]),
        "omega": np.array([0.0, 1.0, 0.0, 1.0]),
        "action": np.array([0, 1, 0, 1]),
    }
    guard = Guard(text, INPUTS)
    result = guard.evaluate(inputs)
    assert result.dtype == np.bool_
    assert result.tolist() == expected


def test_guard_names_equality_and_broadcasting() -> None:
    g = parse_guard("abs(theta) >= 0.35 and action == 1", INPUTS)
    assert g.names == {"theta", "action"}
    assert g == Guard("abs(theta) >= 0.35 and action == 1")
    assert Guard("abs(theta)>=0.35").canonical == Guard("(abs(theta) >= 0.35)").canonical
    out = g.evaluate({"theta": np.array([0.4, 0.1, 0.4]), "action": 1})
    assert out.tolist() == [True, False, True]
    assert Guard("True").evaluate({}).tolist() is True
    with pytest.raises(ValueError, match=r"missing input\(s\) \['action'\]"):
        g.evaluate({"theta": np.array([0.4])})


def test_guard_division_by_zero_is_quiet_and_false() -> None:
    g = Guard("theta / omega > 1", INPUTS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = g.evaluate({"theta": np.array([1.0, 0.0, 3.0]), "omega": np.array([0.0, 0.0, 1.0])})
    assert out.tolist() == [True, False, True]  # 1/0 = inf > 1; 0/0 = nan compares False


@pytest.mark.parametrize("text", ["abs(theta) >= 0.35 and not omega < -1",
                                  "min(theta, omega) < max(-theta, 2) or -theta > 0",
                                  "theta * 1e308 > omega - 1e308",
                                  "theta * omega != 0 or theta / 1e300 != 0"])
def test_guards_are_quiet_on_nan_inf_and_overflow_under_any_error_state(text: str) -> None:
    # Only arithmetic enters np.errstate (the others cannot warn): both must stay quiet
    # even where a caller made numpy raise on every floating-point error, underflow of
    # tiny values (1e-200 squared, a subnormal divided) included.
    g = Guard(text, INPUTS)
    values = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, 1e-200, 5e-324])
    with np.errstate(all="raise"), warnings.catch_warnings():
        warnings.simplefilter("error")
        out = g.evaluate({"theta": values, "omega": values[::-1]})
    assert out.dtype == bool and out.shape == values.shape


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("__import__('os')", r"function '__import__' is not allowed"),
        ("__import__('os').system('echo hi') == 0", r"call of .__import__\('os'\).system. is not"),
        ("theta.real > 0", r"attribute access 'theta.real' is not allowed"),
        ("os.system('ls')", r"call of 'os.system' is not allowed"),
        ("(1).__class__ == 1", r"attribute access '\(1\).__class__' is not allowed"),
        ("foo > 1", r"unknown name 'foo' \(declared inputs: action, omega, theta\)"),
        ("lambda: theta > 0", r"lambda 'lambda: theta > 0' is not allowed"),
        ("theta[0] > 0", r"subscript 'theta\[0\]' is not allowed"),
        ("theta ** 2 > 1", r"operator '\*\*' is not allowed"),
        ("(theta > 0) & (omega > 0)", r"operator '&' \(use 'and'\) is not allowed"),
        ("theta in (1, 2)", r"comparison 'in' is not allowed"),
        ("theta is None", r"comparison 'is' is not allowed"),
        ("'a' == theta", r"constant \"'a'\" is not allowed"),
        ("1 if theta > 0 else 0", r"conditional expression .* is not allowed"),
        ("[x for x in theta] == 1", r"comprehension .* is not allowed"),
        ("theta + 1", r"not a boolean expression: 'theta \+ 1' is numeric"),
        ("abs(theta)", r"not a boolean expression"),
        ("theta", r"not a boolean expression"),
        ("theta and omega > 0", r"'theta' \(operand of 'and'\) is numeric"),
        ("not theta", r"'theta' \(operand of 'not'\) is numeric"),
        ("(theta > 0) + 1 > 0", r"'theta > 0' \(left operand of '\+'\) is boolean"),
        ("min(theta) > 0", r"min\(\) takes at least 2 argument"),
        ("abs(theta, omega) > 0", r"abs\(\) takes 1 argument"),
        ("abs(x=theta) > 0", r"keyword arguments"),
        ("abs > 0", r"function 'abs' must be called"),
        ("theta >", r"not a valid expression"),
        ("", r"not a valid expression"),
        ("x := 1", r"not a valid expression"),
        ("-" * 200 + "theta > 0", r"nested more than 100 levels"),
        ("theta >= 1e400", r"number '1e400' is out of range"),  # reads as inf: never fires
        ("theta / 0 >= 1", r"division by zero in 'theta / 0'"),
        ("theta / 0.0 >= 1", r"division by zero"),
        # Compared as float64 this is 2**53, so x = 2**53 would be >= it, which Python's
        # exact int/float comparison denies: such an integer cannot mean what it says.
        ("theta >= 9007199254740993", r"integer '9007199254740993' is not exactly a float64"),
        ("theta < -0x20000000000001", r"integer '-?0x20000000000001' is not exactly"),
    ],
)
def test_guard_parser_refuses_with_clear_message(text: str, message: str) -> None:
    with pytest.raises(GuardError, match=message) as info:
        Guard(text, INPUTS)
    assert isinstance(info.value, ValueError)
    if len(text) < 100:
        assert repr(text) in str(info.value)  # the guard text is always named


def test_guard_refuses_non_string_and_huge_text() -> None:
    with pytest.raises(GuardError, match="must be a string"):
        Guard(42)  # type: ignore[arg-type]
    with pytest.raises(GuardError, match="characters long"):
        Guard("theta > 0 and " * 5000 + "True")


@pytest.mark.parametrize("module", [guards_module, monitor_module], ids=["guards", "monitor"])
def test_module_never_calls_eval_or_exec(module: object) -> None:
    tree = ast.parse(inspect.getsource(module))  # type: ignore[arg-type]
    called = {
        node.func.id
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
    }
    assert called  # the walk sees the module's calls
    assert not called & {"eval", "exec", "compile", "__import__"}


# --------------------------------------------------------------------------- JSON


def test_json_round_trip_equal_and_steps_identically() -> None:
    m = upright_fallen_monitor()
    doc = json.loads(json.dumps(m.to_json()))  # truly plain JSON
    assert doc["type"] == "moore"
    back = monitor_from_json(doc)
    assert back == m and hash(back) == hash(m)
    assert Monitor.from_json(doc) == m

    rng = np.random.default_rng(0)
    locs = rng.integers(0, 2, size=200)
    inputs = {"theta": rng.uniform(-0.5, 0.5, 200), "omega": rng.normal(size=200)}
    assert np.array_equal(m.step(locs, inputs), back.step(locs, inputs))


def test_equality_is_structural() -> None:
    m = upright_fallen_monitor()
    doc = m.to_json()
    doc["transitions"][0]["guard"] = "abs(theta)>=0.35"  # only whitespace differs
    assert monitor_from_json(doc) == m
    assert upright_fallen_monitor(0.3) != m
    other = copy.deepcopy(m.to_json())
    other["outputs"]["Fallen"] = 1
    assert monitor_from_json(other) != m
    assert m != "not a monitor"


def _doc(**changes: object) -> dict:
    doc = upright_fallen_monitor().to_json()
    doc.update(changes)
    return doc


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        (_doc(outputs={"Upright": 1, "Fallen": 0}), r"location 'Fallen' must be \+1 or -1, got 0"),
        (_doc(outputs={"Upright": 1, "Fallen": 2}), r"'Fallen' must be \+1 or -1, got 2"),
        (_doc(outputs={"Upright": True, "Fallen": -1}), r"'Upright' must be \+1 or -1, got True"),
        (_doc(outputs={"Upright": 1.0, "Fallen": -1}), r"'Upright' must be \+1 or -1, got 1.0"),
        (_doc(outputs={"Upright": 1}), r"no output G\(l\) for location\(s\) \['Fallen'\]"),
        (
            _doc(outputs={"Upright": 1, "Fallen": -1, "Flying": 1}),
            r"unknown location\(s\) \['Flying'\]",
        ),
        (_doc(initial="Sideways"), r"unknown initial location 'Sideways'"),
        (_doc(locations=["Upright", "Fallen", "Upright"]), r"duplicate location 'Upright'"),
        (_doc(locations=[]), r"at least one location"),
        (_doc(locations="Upright"), r"locations must be a list of strings"),
        (
            _doc(transitions=[{"source": "Upright", "target": "Gone", "guard": "theta > 0"}]),
            r"unknown target of transition 0 'Gone'",
        ),
        (
            _doc(transitions=[{"source": "Up", "target": "Fallen", "guard": "theta > 0"}]),
            r"unknown source of transition 0 'Up'",
        ),
        (
            _doc(transitions=[{"source": "Upright", "target": "Fallen", "guard": "phi > 0"}]),
            r"transition 0 \(Upright -> Fallen\): unknown name 'phi'",
        ),
        (
            _doc(transitions=[{"source": "Upright", "target": "Fallen"}]),
            r"transition 0 must be an object with fields",
        ),
        (
            _doc(transitions=[{"source": "Upright", "target": "Fallen", "guard": 1}]),
            r"transition 0: guard must be a string",
        ),
        (_doc(inputs=["theta", "theta"]), r"duplicate input name"),
        (_doc(inputs=["theta", "abs"]), r"input name 'abs'"),
        (_doc(inputs=["theta", "not"]), r"input name 'not'"),
        (_doc(type="mealy"), r"unknown monitor type 'mealy'; known types: \['moore', 'product'\]"),
        (_doc(extra=1), r"unknown field\(s\) \['extra'\]"),
        ({"type": "moore", "locations": ["A"]}, r"lacks field\(s\)"),
        ([1, 2], r"must be a JSON object"),
    ],
)
def test_from_json_errors_name_what_is_wrong(doc: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        monitor_from_json(doc)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- product


def test_product_output_is_safe_only_when_all_components_are() -> None:
    p = product(upright_fallen_monitor(), omega_monitor())
    assert p.locations == ("Upright|Ok", "Upright|Bad", "Fallen|Ok", "Fallen|Bad")
    assert p.initial == "Upright|Ok"
    assert p.inputs == ("theta", "omega", "action")
    assert {n: p.output(p.index(n)) for n in p.locations} == {
        "Upright|Ok": 1,
        "Upright|Bad": -1,
        "Fallen|Ok": -1,
        "Fallen|Bad": -1,
    }


def test_product_components_step_independently() -> None:
    a, b = upright_fallen_monitor(), omega_monitor()
    p = product(a, b)
    rng = np.random.default_rng(1)
    n = 500
    la, lb = rng.integers(0, 2, n), rng.integers(0, 2, n)
    def pair(la: np.ndarray, lb: np.ndarray) -> list[int]:
        names = (f"{a.locations[i]}|{b.locations[j]}" for i, j in zip(la, lb, strict=True))
        return [p.index(name) for name in names]

    combined = np.array(pair(la, lb))
    for _ in range(5):
        inputs = {"theta": rng.uniform(-0.5, 0.5, n), "omega": rng.uniform(-3, 3, n)}
        la, lb = a.step(la, inputs), b.step(lb, inputs)
        combined = p.step(combined, inputs)
        assert combined.tolist() == pair(la, lb)
        assert np.array_equal(
            p.outputs_of(combined), np.minimum(a.outputs_of(la), b.outputs_of(lb))
        )


def test_product_respects_component_priority_and_self_loops() -> None:
    prio = Monitor(
        ["A", "B", "C"],
        "A",
        {"A": 1, "B": -1, "C": 1},
        [
            MonitorTransition("A", "A", "x > 5"),  # self-loop shadows the next rule
            MonitorTransition("A", "B", "x > 1"),
            MonitorTransition("A", "C", "x > 0"),
        ],
        ["x"],
    )
    p = product(prio, omega_monitor())
    xs = np.array([6.0, 2.0, 0.5, -1.0, 6.0])
    omegas = np.array([0.0, 0.0, 0.0, 0.0, 3.0])
    out = p.step(np.zeros(5, dtype=np.int64), {"x": xs, "omega": omegas})
    assert [p.locations[i] for i in out] == ["A|Ok", "B|Ok", "C|Ok", "A|Ok", "A|Bad"]


def test_product_json_round_trips_both_forms() -> None:
    p = product(upright_fallen_monitor(), omega_monitor())
    assert monitor_from_json(json.loads(json.dumps(p.to_json()))) == p
    doc = {
        "type": "product",
        "components": [upright_fallen_monitor().to_json(), omega_monitor().to_json()],
    }
    assert monitor_from_json(doc) == p
    assert Monitor.from_json(doc) == p
    triple = product(p, upright_fallen_monitor(0.2))
    assert len(triple.locations) == 8 and triple.initial == "Upright|Ok|Upright"
    assert monitor_from_json(triple.to_json()) == triple
    assert product(p) is p
    with pytest.raises(ValueError, match="at least one monitor"):
        product()
    with pytest.raises(ValueError, match="product component 1: .*must be \\+1 or -1"):
        bad = omega_monitor().to_json()
        bad["outputs"]["Ok"] = 0
        monitor_from_json({"type": "product", "components": [doc["components"][0], bad]})
    with pytest.raises(ValueError, match="non-empty list 'components'"):
        monitor_from_json({"type": "product", "components": []})


def test_product_names_that_collide_are_refused_naming_both_pairs() -> None:
    # Product locations are named "A|B": components whose names hold "|" can name two
    # pairs alike, which was refused only as "duplicate location" of names nobody wrote.
    a = Monitor(["a|b", "a"], "a", {"a|b": -1, "a": 1}, [MonitorTransition("a", "a|b", "x > 1")],
                ["x"])
    b = Monitor(["b|c", "c"], "c", {"b|c": -1, "c": 1}, [MonitorTransition("c", "b|c", "x > 2")],
                ["x"])
    with pytest.raises(ValueError, match=r"product location 'a\|b\|c' would name both "
                                         r"\('a\|b', 'c'\) and \('a', 'b\|c'\)"):
        product(a, b)
    assert len(product(product(a, omega_monitor()), b).locations) == 8  # "|" alone is fine


def _fully_connected(n: int, var: str, tag: str) -> Monitor:
    """n locations, a guard from each to every other; the last one unsafe."""
    locs = [f"{tag}{i}" for i in range(n)]
    return Monitor(locs, locs[0], {name: 1 if i < n - 1 else -1 for i, name in enumerate(locs)},
                   [MonitorTransition(a, b, f"{var} >= {j}") for a in locs
                    for j, b in enumerate(locs) if a != b], [var])


def test_a_product_too_large_to_expand_is_refused_before_its_guards_are_parsed(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Three 16-location components (720 transitions, a few kB of JSON) are 4096 product
    # locations, within MAX_PRODUCT_LOCATIONS, but 4096 x 4095 transitions: expanded, hours
    # of parsing and far more memory than a machine has, from a file an operator loads.
    parts = [_fully_connected(16, f"x{k}", "ABC"[k]) for k in range(3)]
    doc = {"type": "product", "components": [m.to_json() for m in parts]}
    parsed = []
    real = monitor_module.Guard

    def counted(text: str, inputs: frozenset[str] | None = None) -> Guard:
        parsed.append(text)
        if len(parsed) > 1000:
            raise AssertionError("the product is being expanded guard by guard")
        return real(text, inputs)

    monkeypatch.setattr(monitor_module, "Guard", counted)
    with pytest.raises(ValueError, match=r"product would have 16,773,120 transitions with "
                                         r"guards of about [\d,]+ characters in all; a "
                                         r"product expands at most 50,000 transitions"):
        product(*parts)
    assert not parsed  # refused from the components' sizes alone
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"would have 16,773,120 transitions") as info:
        monitor_from_json(doc)
    assert "make the components' transitions fewer" in str(info.value)
    # Long guards count too: 2 x 8 locations is 4,032 transitions, but each product guard
    # repeats its components' earlier guards, here some 400 characters each.
    padded = []
    for k in range(2):
        m = _fully_connected(8, f"x{k}", "AB"[k])
        pad = " and ".join([f"x{k} > -1"] * 40)
        padded.append(Monitor(m.locations, m.initial,
                              {n: m.output(m.index(n)) for n in m.locations},
                              [MonitorTransition(t.source, t.target, f"{t.guard} and {pad}")
                               for t in m.transitions], m.inputs))
    with pytest.raises(ValueError, match=r"would have 4,032 transitions with guards of about "
                                         r"[\d,]+ characters in all; .* 10,000,000 characters"):
        product(*padded)
    # Many transitions out of one location: each product guard says 'not' of the earlier
    # ones, so 3000 of them would be some 70 million characters of conditions to build;
    # refused naming the location, from the transition whose condition grows too long.
    many = Monitor(["A", "B"], "A", {"A": 1, "B": -1},
                   [MonitorTransition("A", "B", f"x0 >= {j}") for j in range(3000)], ["x0"])
    with pytest.raises(ValueError, match=r"location 'A' has 3000 transitions, whose guards "
                                         r"with 'not' of every earlier one .* more than "
                                         r"20,000 characters from its transition 1\d\d\d\b"
                                         r".*: give 'A' fewer transitions or shorter guards"):
        product(many, omega_monitor())
    # The product docs/SYSTEMS.md measures (three fully connected 6-location monitors,
    # 46,440 transitions) is within both bounds.
    assert monitor_module.MAX_PRODUCT_TRANSITIONS >= 46_440


def test_a_guard_parse_that_another_threads_parse_interleaved_is_asked_again(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # CPython 3.11 counts the AST constructor's depth per interpreter (gh-106905): a parse
    # interleaved with another thread's raised SystemError, and a reload failed with it.
    real, calls = guards_module.ast.parse, []

    def interleaved(text: str, mode: str = "exec") -> object:
        calls.append(text)
        if len(calls) == 1:
            raise SystemError("AST constructor recursion depth mismatch (before=147, after=63)")
        return real(text, mode=mode)

    monkeypatch.setattr(guards_module.ast, "parse", interleaved)
    assert parse_guard("abs(theta) >= 0.35", INPUTS).names == {"theta"}
    assert len(calls) == 2
    calls.clear()

    def broken(text: str, mode: str = "exec") -> object:
        calls.append(text)
        raise SystemError("something else")

    monkeypatch.setattr(guards_module.ast, "parse", broken)
    with pytest.raises(SystemError, match="something else"):
        parse_guard("abs(theta) >= 0.35", INPUTS)
    assert len(calls) == 1  # only the known interleaving is asked again
