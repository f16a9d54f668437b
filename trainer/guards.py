"""The guard language of the safety monitors: a small, safe expression compiler.

A guard is the condition of a monitor transition, a boolean expression over
named inputs such as ``abs(theta) >= 0.35`` (`trainer.monitor`).

Why guards are parsed, not ``eval``'d
-------------------------------------
Monitors travel as JSON inside checkpoints and service requests, so a guard is
untrusted text. ``eval`` of such text runs arbitrary code
(``__import__('os').system(...)``), and no amount of stripping builtins makes
it safe. Instead a guard is parsed with ``ast.parse(text, mode="eval")`` and
only a small whitelist of node types is compiled -- numbers, declared input
names, unary ``-``/``+``/``not``, ``+ - * /``, comparisons (chained too),
``and``/``or`` and calls to ``abs``/``min``/``max`` -- into a tree of closures
over numpy ufuncs. Anything else is refused with a :class:`GuardError` (a
``ValueError``) naming the offending token and the guard. The closures are
vectorised, so one call evaluates a guard for a whole batch of states, and
the compiler also checks types (numeric vs boolean) so that e.g. ``theta + 1``
is rejected as a guard instead of being silently truthy.
"""

from __future__ import annotations

import ast
import functools
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

__all__ = [
    "GUARD_FUNCTIONS",
    "MAX_GUARD_DEPTH",
    "MAX_GUARD_LENGTH",
    "Guard",
    "GuardError",
    "numeric_input",
    "parse_guard",
]

MAX_GUARD_LENGTH = 20_000
"""Longest guard text accepted; bounds parse time and recursion depth on untrusted input."""

MAX_GUARD_DEPTH = 100
"""Deepest expression nesting accepted; keeps evaluation far from Python's recursion limit."""


class GuardError(ValueError):
    """A guard text that is not a valid, whitelisted boolean expression."""


def _show(text: str, limit: int = 200) -> str:
    """repr of a guard for error messages, shortened so huge inputs stay readable."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + f"... ({len(text)} chars)"


_Kind = Literal["num", "bool"]
_Fn = Callable[[Mapping[str, np.ndarray]], Any]


# Python's min and max, elementwise: each argument in turn replaces the one kept only where
# it is strictly less (more), so a tie keeps the first (min(0.0, -0.0) is 0.0, whose sign a
# division then reads) and a NaN is kept or passed over by its place, as the builtins do.
# np.minimum would keep the second of a tie and make any NaN the answer.
def _min(*xs: np.ndarray) -> np.ndarray:
    return functools.reduce(lambda kept, x: np.where(x < kept, x, kept), xs)


def _max(*xs: np.ndarray) -> np.ndarray:
    return functools.reduce(lambda kept, x: np.where(x > kept, x, kept), xs)


# name -> (implementation, minimum arity, maximum arity or None for unbounded).
# min/max need two arguments: with one, Python's meaning (reduce over an
# iterable) differs from the elementwise one and would surprise.
_FUNCTIONS: dict[str, tuple[Callable[..., np.ndarray], int, int | None]] = {
    "abs": (np.abs, 1, 1),
    "min": (_min, 2, None),
    "max": (_max, 2, None),
}
GUARD_FUNCTIONS: frozenset[str] = frozenset(_FUNCTIONS)
"""Function names a guard may call."""

_BINOPS: dict[type[ast.operator], tuple[str, Callable[..., np.ndarray]]] = {
    ast.Add: ("+", np.add),
    ast.Sub: ("-", np.subtract),
    ast.Mult: ("*", np.multiply),
    ast.Div: ("/", np.true_divide),
}
_CMPOPS: dict[type[ast.cmpop], tuple[str, Callable[..., np.ndarray]]] = {
    ast.Lt: ("<", np.less),
    ast.LtE: ("<=", np.less_equal),
    ast.Gt: (">", np.greater),
    ast.GtE: (">=", np.greater_equal),
    ast.Eq: ("==", np.equal),
    ast.NotEq: ("!=", np.not_equal),
}
# Symbols of refused operators, so the error can name the token the user typed.
_REFUSED_OPS: dict[type[ast.AST], str] = {
    ast.Pow: "**",
    ast.FloorDiv: "//",
    ast.Mod: "%",
    ast.MatMult: "@",
    ast.LShift: "<<",
    ast.RShift: ">>",
    ast.BitAnd: "&",
    ast.BitOr: "|",
    ast.BitXor: "^",
    ast.Invert: "~",
    ast.Is: "is",
    ast.IsNot: "is not",
    ast.In: "in",
    ast.NotIn: "not in",
}
_OP_HINTS: dict[str, str] = {"&": " (use 'and')", "|": " (use 'or')", "~": " (use 'not')"}
# Friendly names of refused node types; the rest fall back to the class name.
_NODE_NAMES: dict[type[ast.AST], str] = {
    ast.Attribute: "attribute access",
    ast.Subscript: "subscript",
    ast.Lambda: "lambda",
    ast.IfExp: "conditional expression",
    ast.NamedExpr: "assignment expression",
    ast.ListComp: "comprehension",
    ast.SetComp: "comprehension",
    ast.DictComp: "comprehension",
    ast.GeneratorExp: "generator expression",
    ast.List: "list",
    ast.Tuple: "tuple",
    ast.Set: "set",
    ast.Dict: "dict",
    ast.JoinedStr: "f-string",
    ast.Starred: "starred expression",
    ast.Await: "await",
    ast.Yield: "yield",
    ast.YieldFrom: "yield",
    ast.Slice: "slice",
}


class _Compiler:
    """Compiles a whitelisted expression AST into (kind, closure) pairs.

    ``kind`` is ``"num"`` or ``"bool"``; tracking it lets us refuse mixing
    (``theta and 1``, ``(theta > 0) + 1``) at parse time, where the error can
    still point at the text, rather than produce odd numpy results later.
    """

    def __init__(self, text: str, allowed: frozenset[str] | None) -> None:
        self.text = text
        self.allowed = allowed
        self.arithmetic = False
        """Whether the expression has a + - * /: the only operations that can overflow,
        underflow or divide by zero (comparisons, abs, min, max, negation and logic never
        warn)."""
        self.names: set[str] = set()
        self.depth = 0

    # -- error helpers
    def _token(self, node: ast.AST) -> str:
        seg = ast.get_source_segment(self.text, node)
        return seg if seg else type(node).__name__

    def _fail(self, message: str) -> GuardError:
        return GuardError(f"{message} in guard {_show(self.text)}")

    def _refuse(self, node: ast.AST) -> GuardError:
        what = _NODE_NAMES.get(type(node), f"syntax '{type(node).__name__}'")
        return self._fail(f"{what} {self._token(node)!r} is not allowed")

    def _expect(self, kind: _Kind, want: _Kind, node: ast.AST, role: str) -> None:
        if kind != want:
            have = "numeric" if kind == "num" else "boolean"
            need = "a number" if want == "num" else "a boolean (a comparison)"
            raise self._fail(f"{self._token(node)!r} ({role}) is {have}, expected {need}")

    # -- compilation
    def compile(self, node: ast.AST) -> tuple[_Kind, _Fn]:
        # The closures nest as deeply as the tree; bounding it here means
        # evaluation can never hit RecursionError later, mid-training.
        if self.depth >= MAX_GUARD_DEPTH:
            raise self._fail(f"expression is nested more than {MAX_GUARD_DEPTH} levels deep")
        self.depth += 1
        try:
            return self._compile(node)
        finally:
            self.depth -= 1

    def _compile(self, node: ast.AST) -> tuple[_Kind, _Fn]:
        if isinstance(node, ast.Constant):
            return self._constant(node)
        if isinstance(node, ast.Name):
            return self._name(node)
        if isinstance(node, ast.UnaryOp):
            return self._unary(node)
        if isinstance(node, ast.BinOp):
            return self._binop(node)
        if isinstance(node, ast.BoolOp):
            return self._boolop(node)
        if isinstance(node, ast.Compare):
            return self._compare(node)
        if isinstance(node, ast.Call):
            return self._call(node)
        raise self._refuse(node)

    def _constant(self, node: ast.Constant) -> tuple[_Kind, _Fn]:
        value = node.value
        # bool before int: True is an int in Python but a boolean here.
        if isinstance(value, bool):
            b = np.bool_(value)
            return "bool", lambda env: b
        if isinstance(value, (int, float)):
            # Inputs are evaluated as float64, so constants are too; this also
            # avoids OverflowError for huge integer literals against int arrays.
            try:
                f = np.float64(float(value))
            except OverflowError:
                raise self._fail(f"number {self._token(node)!r} is out of range") from None
            if not np.isfinite(f):  # 1e400 reads as inf: a comparison that cannot mean it
                raise self._fail(f"number {self._token(node)!r} is out of range")
            if isinstance(value, int) and float(f) != value:
                # Python compares an int with a float exactly: x >= 2**53 + 1 is False at
                # x = 2**53, which the rounded constant would call True. A float literal
                # rounds the same way in both, so only such integers mean something else.
                raise self._fail(
                    f"integer {self._token(node)!r} is not exactly a float64 (guards compare "
                    f"as float64, where it reads as {float(f)!r}); write that value")
            return "num", lambda env: f
        raise self._fail(
            f"constant {self._token(node)!r} is not allowed (only numbers and True/False)"
        )

    def _name(self, node: ast.Name) -> tuple[_Kind, _Fn]:
        name = node.id
        if name in _FUNCTIONS:
            raise self._fail(f"function {name!r} must be called, e.g. '{name}(x)'")
        if self.allowed is not None and name not in self.allowed:
            known = ", ".join(sorted(self.allowed)) or "(none)"
            raise self._fail(f"unknown name {name!r} (declared inputs: {known})")
        if name.startswith("__"):
            # Never a legitimate input; refusing it keeps dunder tricks out even
            # when no input list was given.
            raise self._fail(f"name {name!r} is not allowed")
        self.names.add(name)
        return "num", lambda env: env[name]

    def _unary(self, node: ast.UnaryOp) -> tuple[_Kind, _Fn]:
        kind, fn = self.compile(node.operand)
        if isinstance(node.op, ast.Not):
            self._expect(kind, "bool", node.operand, "operand of 'not'")
            return "bool", lambda env: np.logical_not(fn(env))
        if isinstance(node.op, (ast.USub, ast.UAdd)):
            sym = "-" if isinstance(node.op, ast.USub) else "+"
            self._expect(kind, "num", node.operand, f"operand of unary '{sym}'")
            if isinstance(node.op, ast.UAdd):
                return "num", fn
            return "num", lambda env: np.negative(fn(env))
        sym = _REFUSED_OPS.get(type(node.op), type(node.op).__name__)
        raise self._fail(f"operator {sym!r}{_OP_HINTS.get(sym, '')} is not allowed")

    def _binop(self, node: ast.BinOp) -> tuple[_Kind, _Fn]:
        entry = _BINOPS.get(type(node.op))
        if entry is None:
            sym = _REFUSED_OPS.get(type(node.op), type(node.op).__name__)
            raise self._fail(f"operator {sym!r}{_OP_HINTS.get(sym, '')} is not allowed")
        sym, op = entry
        self.arithmetic = True
        lk, lf = self.compile(node.left)
        rk, rf = self.compile(node.right)
        self._expect(lk, "num", node.left, f"left operand of '{sym}'")
        self._expect(rk, "num", node.right, f"right operand of '{sym}'")
        if sym == "/" and isinstance(node.right, ast.Constant) and node.right.value == 0:
            raise self._fail(f"division by zero in {self._token(node)!r}")
        return "num", lambda env: op(lf(env), rf(env))

    def _boolop(self, node: ast.BoolOp) -> tuple[_Kind, _Fn]:
        word = "and" if isinstance(node.op, ast.And) else "or"
        op = np.logical_and if word == "and" else np.logical_or
        fns = []
        for value in node.values:
            kind, fn = self.compile(value)
            self._expect(kind, "bool", value, f"operand of '{word}'")
            fns.append(fn)
        # Vectorised: both sides are evaluated for the whole batch (no short
        # circuit), which is harmless because guards have no side effects.
        return "bool", lambda env: functools.reduce(op, (f(env) for f in fns))

    def _compare(self, node: ast.Compare) -> tuple[_Kind, _Fn]:
        ops = []
        for cmp in node.ops:
            entry = _CMPOPS.get(type(cmp))
            if entry is None:
                sym = _REFUSED_OPS.get(type(cmp), type(cmp).__name__)
                raise self._fail(f"comparison {sym!r} is not allowed")
            ops.append(entry)
        operands = [node.left, *node.comparators]
        fns = []
        for i, operand in enumerate(operands):
            kind, fn = self.compile(operand)
            role = "left operand" if i == 0 else f"operand of '{ops[i - 1][0]}'"
            self._expect(kind, "num", operand, role)
            fns.append(fn)
        ufuncs = [op for _, op in ops]

        def compare(env: Mapping[str, np.ndarray]) -> np.ndarray:
            # a < b < c means (a < b) and (b < c), each operand evaluated once.
            values = [f(env) for f in fns]
            out = ufuncs[0](values[0], values[1])
            for k in range(1, len(ufuncs)):
                out = np.logical_and(out, ufuncs[k](values[k], values[k + 1]))
            return out

        return "bool", compare

    def _call(self, node: ast.Call) -> tuple[_Kind, _Fn]:
        allowed = ", ".join(sorted(_FUNCTIONS))
        if not isinstance(node.func, ast.Name):
            raise self._fail(
                f"call of {self._token(node.func)!r} is not allowed (allowed functions: {allowed})"
            )
        name = node.func.id
        if name not in _FUNCTIONS:
            raise self._fail(f"function {name!r} is not allowed (allowed functions: {allowed})")
        if node.keywords:
            raise self._fail(f"keyword arguments in {self._token(node)!r} are not allowed")
        impl, lo, hi = _FUNCTIONS[name]
        n = len(node.args)
        if n < lo or (hi is not None and n > hi):
            want = str(lo) if hi == lo else f"at least {lo}"
            raise self._fail(f"{name}() takes {want} argument(s), got {n} in {self._token(node)!r}")
        fns = []
        for arg in node.args:
            if isinstance(arg, ast.Starred):
                raise self._refuse(arg)
            kind, fn = self.compile(arg)
            self._expect(kind, "num", arg, f"argument of {name}()")
            fns.append(fn)
        return "num", lambda env: impl(*(f(env) for f in fns))


def numeric_input(name: str, value: Any) -> np.ndarray:
    """Input value as float64; refuses non-numeric data with the input's name."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"input {name!r} must be numeric, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


@dataclass(frozen=True)
class Guard:
    """A parsed transition guard: a boolean expression over named inputs.

    ``Guard(text, inputs)`` parses ``text``; with ``inputs`` given, every name
    must be one of them. Parsing never executes the text (see module docstring).
    Equality is by ``text``; :attr:`canonical` ignores whitespace/parentheses.
    """

    text: str
    inputs: frozenset[str] | None = field(default=None, compare=False, repr=False)
    names: frozenset[str] = field(init=False, compare=False)
    """Input names the guard reads."""
    canonical: str = field(init=False, compare=False, repr=False)
    """Normalised text (``ast.unparse``), used for structural monitor equality."""
    _fn: _Fn = field(init=False, compare=False, repr=False)
    _arithmetic: bool = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        text = self.text
        if not isinstance(text, str):
            raise GuardError(f"guard must be a string, got {type(text).__name__} {text!r}")
        allowed = None if self.inputs is None else frozenset(self.inputs)
        object.__setattr__(self, "inputs", allowed)
        if len(text) > MAX_GUARD_LENGTH:
            raise GuardError(
                f"guard is {len(text)} characters long, more than {MAX_GUARD_LENGTH}: "
                f"{_show(text, 60)}"
            )
        try:
            tree = _parsed(text.strip())
        except SyntaxError as exc:
            raise GuardError(f"guard {_show(text)} is not a valid expression: {exc.msg}") from None
        except (ValueError, RecursionError, MemoryError) as exc:  # null bytes, deep nesting
            raise GuardError(f"guard {_show(text)} cannot be parsed: {exc}") from None
        # Source segments are looked up in the stripped text the tree was built from.
        compiler = _Compiler(text.strip(), allowed)
        try:
            kind, fn = compiler.compile(tree.body)
        except RecursionError:
            raise GuardError(f"guard {_show(text, 60)} is nested too deeply") from None
        if kind != "bool":
            raise GuardError(
                f"guard {_show(text)} is not a boolean expression: {compiler._token(tree.body)!r} "
                "is numeric; write a comparison such as 'abs(theta) >= 0.35'"
            )
        object.__setattr__(self, "names", frozenset(compiler.names))
        object.__setattr__(self, "canonical", ast.unparse(tree))
        object.__setattr__(self, "_fn", fn)
        object.__setattr__(self, "_arithmetic", compiler.arithmetic)

    def evaluate(self, inputs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Boolean array: the guard for every element of the (broadcast) batch.

        ``inputs`` maps names to arrays (or scalars); only :attr:`names` are
        read, extra entries are ignored. Missing names raise ``ValueError``.
        """
        missing = sorted(self.names - set(inputs))
        if missing:
            raise ValueError(f"guard {self.text!r} needs missing input(s) {missing}")
        env = {name: numeric_input(name, inputs[name]) for name in self.names}
        return self._eval(env)

    def _eval(self, env: Mapping[str, np.ndarray]) -> np.ndarray:
        if not self._arithmetic:  # nothing that can warn: no error-state context to enter
            return np.asarray(self._fn(env), dtype=bool)
        # Division by zero gives inf/nan (nan compares False); that is a
        # well-defined outcome for a guard, not worth a warning per step. Underflow
        # (1e-200 squared) is 0 or a subnormal, as in Python: quiet whatever numpy was told.
        with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
            return np.asarray(self._fn(env), dtype=bool)


_PARSING = threading.Lock()
"""Held around every `ast.parse` of a guard (`_parsed`)."""


def _parsed(text: str) -> ast.Expression:
    """`ast.parse(text, mode="eval")`, one thread at a time, asked again where CPython says
    "AST constructor recursion depth mismatch".

    CPython 3.11 keeps the AST constructor's depth count per interpreter, not per thread
    (gh-106905, not backported to 3.11): a parse that another thread's parse interleaves
    with (a collection during the conversion can switch threads) raises that SystemError.
    The service parses guards in several threads (a request's checkpoint check, the
    learner's load); the lock keeps those apart, and the retry covers a parse of another
    library (a traceback's caret positions) that no lock of ours holds."""
    tries = 0
    while True:
        try:
            with _PARSING:
                return ast.parse(text, mode="eval")
        except SystemError as exc:
            tries += 1
            if "recursion depth mismatch" not in str(exc) or tries == 3:
                raise


def parse_guard(text: str, inputs: Iterable[str] | None = None) -> Guard:
    """Parse ``text`` as a guard over ``inputs`` (any name if ``None``)."""
    return Guard(text, None if inputs is None else frozenset(inputs))
