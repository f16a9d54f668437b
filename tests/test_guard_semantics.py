"""Differential test of the guard language: the compiled, vectorised evaluation of a guard
against a plain scalar reference of its meaning, row by row.

The reference reads the text with Python's own parser (so precedence, chained comparisons
and `not`/`and`/`or` are Python's) and evaluates each node on Python floats with Python's
builtins, but for the one rule docs/SYSTEMS.md gives where Python raises: IEEE division by
zero. It shares no code with `trainer.guards`.
"""

from __future__ import annotations

import ast
import math
import operator
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from trainer.guards import Guard, GuardError

NAMES = ("x", "y", "z")

_CMP: dict[type[ast.cmpop], Callable[[float, float], bool]] = {
    ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge,
    ast.Eq: operator.eq, ast.NotEq: operator.ne,
}


def _divide(a: float, b: float) -> float:
    if b != 0:
        return a / b
    if a == 0 or math.isnan(a):
        return math.nan
    return math.copysign(math.inf, a) * math.copysign(1.0, b)


_BIN: dict[type[ast.operator], Callable[[float, float], float]] = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: _divide,
}


_CALLS: dict[str, Callable[..., float]] = {"abs": abs, "min": min, "max": max}


def reference(node: ast.AST, row: dict[str, float]) -> Any:
    """One row's value of a guard's expression, as Python evaluates it on floats."""
    if isinstance(node, ast.Expression):
        return reference(node.body, row)
    if isinstance(node, ast.Constant):
        return node.value if isinstance(node.value, bool) else float(node.value)
    if isinstance(node, ast.Name):
        return row[node.id]
    if isinstance(node, ast.UnaryOp):
        value = reference(node.operand, row)
        return {ast.Not: operator.not_, ast.USub: operator.neg,
                ast.UAdd: operator.pos}[type(node.op)](value)
    if isinstance(node, ast.BinOp):
        return _BIN[type(node.op)](reference(node.left, row), reference(node.right, row))
    if isinstance(node, ast.BoolOp):  # short-circuit, as Python
        if isinstance(node.op, ast.And):
            return all(reference(v, row) for v in node.values)
        return any(reference(v, row) for v in node.values)
    if isinstance(node, ast.Compare):  # a < b < c: (a < b) and (b < c), b once
        left = reference(node.left, row)
        for op, comparator in zip(node.ops, node.comparators, strict=True):
            right = reference(comparator, row)
            if not _CMP[type(op)](left, right):
                return False
            left = right
        return True
    if isinstance(node, ast.Call):
        assert isinstance(node.func, ast.Name)
        return _CALLS[node.func.id](*(reference(a, row) for a in node.args))
    raise AssertionError(f"not in the guard language: {ast.dump(node)}")


# Texts drawn from the grammar docs/SYSTEMS.md allows, parenthesised at random: where the
# parentheses are left out, Python's precedence decides, and both sides must read it so.
def _wrap(text: str, parens: bool) -> str:
    return f"({text})" if parens else text


CONSTANTS = st.one_of(
    st.integers(-3, 3).map(str),
    st.sampled_from(["0.0", "0.5", "1e-310", "5e-324", "1e308", "1.7976931348623157e308",
                     "9007199254740992", "9007199254740993", "0x20000000000001", "1_000",
                     "0.1"]),
    st.floats(allow_nan=False, allow_infinity=False, min_value=0).map(repr),
)
NUMERIC = st.deferred(lambda: st.one_of(
    CONSTANTS,
    st.sampled_from(NAMES),
    st.builds(lambda s, t, p: f"{s}{_wrap(t, p)}", st.sampled_from(["-", "+", "- "]), NUMERIC,
              st.booleans()),
    st.builds(lambda a, op, b, pa, pb: f"{_wrap(a, pa)} {op} {_wrap(b, pb)}", NUMERIC,
              st.sampled_from("+-*/"), NUMERIC, st.booleans(), st.booleans()),
    st.builds(lambda f, args: f"{f}({', '.join(args)})", st.just("abs"),
              st.lists(NUMERIC, min_size=1, max_size=1)),
    st.builds(lambda f, args: f"{f}({', '.join(args)})", st.sampled_from(["min", "max"]),
              st.lists(NUMERIC, min_size=2, max_size=3)),
))
BOOLEAN = st.deferred(lambda: st.one_of(
    st.builds(lambda first, rest, ps: " ".join([_wrap(first, ps[0])] + [
        f"{op} {_wrap(t, p)}" for (op, t), p in zip(rest, ps[1:], strict=False)]),
        NUMERIC, st.lists(st.tuples(st.sampled_from(["<", "<=", ">", ">=", "==", "!="]),
                                    NUMERIC), min_size=1, max_size=3),
        st.lists(st.booleans(), min_size=4, max_size=4)),
    st.builds(lambda t, p: f"not {_wrap(t, p)}", BOOLEAN, st.booleans()),
    st.builds(lambda ts, op, ps: f" {op} ".join(_wrap(t, p) for t, p in zip(ts, ps,
                                                                            strict=False)),
              st.lists(BOOLEAN, min_size=2, max_size=3), st.sampled_from(["and", "or"]),
              st.lists(st.booleans(), min_size=3, max_size=3)),
    st.sampled_from(["True", "False"]),
))
VALUES = st.one_of(
    st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e-310, 1e-200, 1.0, -1.0, 0.5, 1e308,
                     -1e308, 1.7976931348623157e308, math.inf, -math.inf, math.nan,
                     2.0**53, 2.0**53 + 2]),
    st.floats(),
)


def _inexact_integer(tree: ast.AST) -> bool:
    return any(isinstance(n, ast.Constant) and type(n.value) is int
               and float(n.value) != n.value for n in ast.walk(tree))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(BOOLEAN, st.lists(st.tuples(VALUES, VALUES, VALUES), min_size=1, max_size=6))
@example("x >= 9007199254740993", [(2.0**53, 0.0, 0.0)])
@example("not -x ** 2 < 0 or x", [(1.0, 0.0, 0.0)])  # ** and a bare number: refused
@example("1 / min(x, y) < 0 < max(x, y) / z", [(-0.0, 0.0, 0.0), (0.0, -0.0, -1e-310)])
@example("min(1, x / y, z) < 2 or max(x - x, y) > 0", [(0.0, 0.0, math.nan), (math.inf, 1.0, 3.0)])
@example("not x / y <= 1 and x / y > 1 or x - x == 0", [(0.0, 0.0, 1.0), (math.inf, 1.0, 0.0)])
@example("x * y != 0 or x / 1e300 == 0 < z - 1e308 - 1e308", [(1e-200, 1e-200, 1e308)])
def test_a_compiled_guard_evaluates_as_python_on_floats(text: str, rows: list) -> None:
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError:  # only the explicit examples: the strategies draw valid Python
        tree = None
    try:
        guard = Guard(text, frozenset(NAMES))
    except GuardError as e:
        # What a guard may refuse, though Python would evaluate it: constants beyond
        # float64 (1e400, an integer float64 does not hold), a literal x / 0, deep nesting.
        assert tree is None or "**" in text or _inexact_integer(tree) or any(
            why in str(e) for why in ("out of range", "division by zero", "nested",
                                      "is numeric")), e
        return
    assert tree is not None and not _inexact_integer(tree)
    batch = {n: np.array([r[i] for r in rows], dtype=np.float64) for i, n in enumerate(NAMES)}
    # Quiet and unchanged whatever numpy was told to do on floating-point errors.
    with np.errstate(all="raise"), warnings.catch_warnings():
        warnings.simplefilter("error")
        got = guard.evaluate(batch)
    got = np.broadcast_to(got, (len(rows),)).tolist()
    want = [bool(reference(tree, dict(zip(NAMES, r, strict=True)))) for r in rows]
    assert got == want, (text, rows)
