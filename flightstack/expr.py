"""Safe, vectorised expressions in the time variable ``t`` for scenario files.

Scenario files (see ``docs/scenarios.md``) give time-varying signals -- the leader trajectory of
Huang et al. 2020 Section 5 (doi:10.1016/j.jfranklin.2020.01.014), the obstacle path, the
disturbances ``d_i(t)`` and ``tau_di(t)`` -- as short formula strings. This module turns such a
string into an :class:`Expr` that evaluates on a numpy array of times.

User text is never handed to Python's ``eval``/``exec``/``compile``: it is parsed with
``ast.parse(mode="eval")`` and every node is checked against a whitelist, then translated into a
tree of numpy closures. Grammar (anything else raises :class:`~flightstack.errors.ConfigError`
naming the offending construct):

- numbers (int or float literals), the names ``t`` (seconds), ``pi`` and ``e``;
- unary ``+ -``; binary ``+ - * / **``;
- comparisons ``< <= > >= == !=`` (chains such as ``0 < t < 5`` allowed), combined with
  ``and`` / ``or`` (elementwise); they give conditions, usable only as ``where``'s first argument
  or as operands of ``and`` / ``or``;
- calls ``sin cos tan exp log sqrt abs`` (one argument), ``minimum maximum`` (two) and
  ``where(cond, a, b)`` (``a`` where ``cond`` holds, else ``b``).

Symbols: paper ``t`` (time, s) -> code ``t``; ``pi``, ``e`` -> ``numpy.pi``, ``numpy.e``.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from flightstack.errors import ConfigError

#: Longest accepted expression text (characters); scenario formulas are one line.
MAX_TEXT_LEN = 2000
#: Largest accepted magnitude of a constant exponent: guards ``9**9**9``-style inputs (float64
#: overflows far earlier; this keeps the mistake a configuration error, not a silent ``inf``).
MAX_ABS_EXPONENT = 100.0
#: Deepest accepted expression tree (bounds the recursion of the translator).
MAX_DEPTH = 60

_CONSTANTS = {"pi": math.pi, "e": math.e}

_UNARY_FUNCS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "exp": np.exp,
    "log": np.log,
    "sqrt": np.sqrt,
    "abs": np.abs,
}
_BINARY_FUNCS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "minimum": np.minimum,
    "maximum": np.maximum,
}
_ALL_FUNCS = sorted([*_UNARY_FUNCS, *_BINARY_FUNCS, "where"])

_BINOPS: dict[type, Callable] = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.divide,
    ast.Pow: np.power,
}
_CMPOPS: dict[type, Callable] = {
    ast.Lt: np.less,
    ast.LtE: np.less_equal,
    ast.Gt: np.greater,
    ast.GtE: np.greater_equal,
    ast.Eq: np.equal,
    ast.NotEq: np.not_equal,
}

#: Human names of constructs that are rejected, for error messages.
_NODE_NAMES: dict[type, str] = {
    ast.Attribute: "attribute access",
    ast.Lambda: "lambda",
    ast.Subscript: "subscript",
    ast.List: "list",
    ast.Tuple: "tuple",
    ast.Dict: "dict",
    ast.Set: "set",
    ast.ListComp: "list comprehension",
    ast.SetComp: "set comprehension",
    ast.DictComp: "dict comprehension",
    ast.GeneratorExp: "generator expression",
    ast.IfExp: "conditional expression (use where(cond, a, b))",
    ast.JoinedStr: "f-string",
    ast.NamedExpr: "assignment expression",
    ast.Starred: "starred expression",
    ast.Await: "await",
    ast.Yield: "yield",
    ast.Slice: "slice",
    ast.Call: "call result",
}

# A translated node: (kind, function of t). kind is "num" or "bool".
_Fn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Expr:
    """A checked expression in ``t``; evaluate it with :meth:`evaluate`.

    ``text`` is the source string; ``file`` and ``key`` say where it came from (for messages).
    """

    text: str
    file: str = ""
    key: str = ""
    _fn: _Fn = field(default=None, repr=False, compare=False)  # type: ignore[assignment]
    #: The value when the expression does not depend on ``t``, else ``None``.
    constant: float | None = field(default=None, compare=False)

    def evaluate(self, t) -> np.ndarray:
        """Values at times ``t`` (s): a float64 array of ``t``'s shape (constants broadcast)."""
        t_arr = np.asarray(t, dtype=np.float64)
        with np.errstate(all="ignore"):
            out = self._fn(t_arr)
        return np.array(np.broadcast_to(out, t_arr.shape), dtype=np.float64)

    def __call__(self, t) -> np.ndarray:
        return self.evaluate(t)

    def __reduce__(self):
        # Closures do not pickle; rebuilding from the text does (for worker processes).
        return (compile_expr, (self.text, self.file, self.key))


def compile_expr(text: str, file: str = "", key: str = "") -> Expr:
    """Parse and check ``text``; return an :class:`Expr` or raise ``ConfigError(file, key, ...)``.

    A number is accepted as well as a string (``0`` means the constant 0).
    """
    if isinstance(text, bool) or not isinstance(text, (str, int, float)):
        raise ConfigError(file, key, text, "an expression must be a string (or a number)")
    src = text if isinstance(text, str) else repr(float(text))
    if len(src) > MAX_TEXT_LEN:
        raise ConfigError(file, key, src[:60] + "...", f"expression longer than {MAX_TEXT_LEN}")
    if not src.strip():
        raise ConfigError(file, key, src, "empty expression")
    try:
        tree = ast.parse(src.strip(), mode="eval")
    except SyntaxError as exc:
        raise ConfigError(file, key, src, f"syntax error: {exc.msg}") from None
    except (ValueError, RecursionError, MemoryError, OverflowError) as exc:
        raise ConfigError(file, key, src, f"cannot parse: {exc}") from None
    tr = _Translator(src.strip(), file, key)
    kind, fn, const = tr.visit(tree.body, 0)
    if kind != "num":
        raise ConfigError(file, key, src, "the expression is a condition; it must give a number "
                          "(use where(cond, a, b))")
    if const is not None:
        value = float(const)
        return Expr(src, str(file), key, lambda t, v=value: np.float64(v), value)
    return Expr(src, str(file), key, fn, None)


class _Translator:
    """Checks an AST against the whitelist and builds numpy closures (with constant folding)."""

    def __init__(self, src: str, file: str, key: str) -> None:
        self.src = src
        self.file = file
        self.key = key

    def fail(self, node: ast.AST, reason: str):
        seg = ast.get_source_segment(self.src, node) or self.src
        col = getattr(node, "col_offset", None)
        where = f" at column {col + 1}" if col is not None else ""
        raise ConfigError(self.file, self.key, self.src, f"{reason}{where}: `{seg}`")

    def const_result(self, node: ast.AST, kind: str, value):
        with np.errstate(all="ignore"):
            arr = np.asarray(value)
        if kind == "num" and not np.all(np.isfinite(arr)):
            self.fail(node, "constant sub-expression is not finite")
        v = arr.item()
        return kind, (lambda t, v=v: v), v

    def visit(self, node: ast.AST, depth: int):
        """Return ``(kind, fn, const)``; ``const`` is the folded value or ``None``."""
        if depth > MAX_DEPTH:
            self.fail(node, f"expression nested deeper than {MAX_DEPTH}")
        d = depth + 1
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.fail(node, f"literal of type {type(v).__name__} is not allowed")
            try:
                fv = float(v)
            except OverflowError:
                self.fail(node, "number too large")
            if not math.isfinite(fv):
                self.fail(node, "number is not finite")
            return "num", (lambda t, v=fv: v), fv
        if isinstance(node, ast.Name):
            if node.id == "t":
                return "num", (lambda t: t), None
            if node.id in _CONSTANTS:
                v = _CONSTANTS[node.id]
                return "num", (lambda t, v=v: v), v
            if node.id in _ALL_FUNCS:
                self.fail(node, f"function {node.id!r} used without a call")
            self.fail(node, f"name {node.id!r} is not allowed (only t, pi, e)")
        if isinstance(node, ast.UnaryOp):
            if not isinstance(node.op, (ast.UAdd, ast.USub)):
                self.fail(node, f"unary operator {type(node.op).__name__} is not allowed")
            kind, fn, c = self.visit(node.operand, d)
            self.need(node.operand, kind, "num")
            if isinstance(node.op, ast.UAdd):
                return kind, fn, c
            if c is not None:
                return self.const_result(node, "num", -c)
            return "num", (lambda t, f=fn: np.negative(f(t))), None
        if isinstance(node, ast.BinOp):
            op = _BINOPS.get(type(node.op))
            if op is None:
                self.fail(node, f"binary operator {type(node.op).__name__} is not allowed")
            lk, lf, lc = self.visit(node.left, d)
            rk, rf, rc = self.visit(node.right, d)
            self.need(node.left, lk, "num")
            self.need(node.right, rk, "num")
            if isinstance(node.op, ast.Pow) and rc is not None and abs(rc) > MAX_ABS_EXPONENT:
                self.fail(node, f"exponent {rc:g} exceeds the guard |exponent| <= "
                          f"{MAX_ABS_EXPONENT:g}")
            if lc is not None and rc is not None:
                with np.errstate(all="ignore"):
                    val = op(np.float64(lc), np.float64(rc))
                return self.const_result(node, "num", val)
            return "num", (lambda t, a=lf, b=rf, o=op: o(a(t), b(t))), None
        if isinstance(node, ast.Compare):
            parts = [self.visit(node.left, d)]
            self.need(node.left, parts[0][0], "num")
            for cmp_node, op in zip(node.comparators, node.ops, strict=True):
                if type(op) not in _CMPOPS:
                    self.fail(node, f"comparison {type(op).__name__} is not allowed")
                p = self.visit(cmp_node, d)
                self.need(cmp_node, p[0], "num")
                parts.append(p)
            fns = [p[1] for p in parts]
            ops = [_CMPOPS[type(op)] for op in node.ops]

            def compare(t, fns=fns, ops=ops):
                vals = [f(t) for f in fns]
                out = ops[0](vals[0], vals[1])
                for i in range(1, len(ops)):
                    out = np.logical_and(out, ops[i](vals[i], vals[i + 1]))
                return out

            if all(p[2] is not None for p in parts):
                return self.const_result(node, "bool", compare(np.float64(0.0)))
            return "bool", compare, None
        if isinstance(node, ast.BoolOp):
            comb = np.logical_and if isinstance(node.op, ast.And) else np.logical_or
            subs = []
            for v in node.values:
                k, f, _ = self.visit(v, d)
                self.need(v, k, "bool")
                subs.append(f)

            def boolop(t, subs=subs, comb=comb):
                out = subs[0](t)
                for f in subs[1:]:
                    out = comb(out, f(t))
                return out

            return "bool", boolop, None
        if isinstance(node, ast.Call):
            return self.visit_call(node, d)
        name = _NODE_NAMES.get(type(node), type(node).__name__)
        self.fail(node, f"{name} is not allowed")
        raise AssertionError("unreachable")  # pragma: no cover

    def need(self, node: ast.AST, kind: str, want: str) -> None:
        if kind != want:
            if want == "num":
                self.fail(node, "a condition is used where a number is needed "
                          "(use where(cond, a, b))")
            self.fail(node, "a number is used where a condition is needed (compare it: x > 0)")

    def visit_call(self, node: ast.Call, d: int):
        if not isinstance(node.func, ast.Name):
            what = _NODE_NAMES.get(type(node.func), type(node.func).__name__)
            self.fail(node, f"call of a {what} is not allowed (only {', '.join(_ALL_FUNCS)})")
        name = node.func.id
        if name not in _ALL_FUNCS:
            self.fail(node, f"function {name!r} is not allowed (only {', '.join(_ALL_FUNCS)})")
        if node.keywords:
            self.fail(node, f"{name}() takes no keyword arguments")
        if any(isinstance(a, ast.Starred) for a in node.args):
            self.fail(node, "starred arguments are not allowed")
        arity = 1 if name in _UNARY_FUNCS else 2 if name in _BINARY_FUNCS else 3
        if len(node.args) != arity:
            self.fail(node, f"{name}() takes {arity} argument(s), got {len(node.args)}")
        args = [self.visit(a, d) for a in node.args]
        if name == "where":
            self.need(node.args[0], args[0][0], "bool")
            self.need(node.args[1], args[1][0], "num")
            self.need(node.args[2], args[2][0], "num")
            (_, cf, cc), (_, af, ac), (_, bf, bc) = args
            if cc is not None and ac is not None and bc is not None:
                return self.const_result(node, "num", ac if cc else bc)
            return "num", (lambda t, c=cf, a=af, b=bf: np.where(c(t), a(t), b(t))), None
        for a, (k, _, _) in zip(node.args, args, strict=True):
            self.need(a, k, "num")
        if name in _UNARY_FUNCS:
            fn = _UNARY_FUNCS[name]
            (_, af, ac), = args
            if ac is not None:
                with np.errstate(all="ignore"):
                    return self.const_result(node, "num", fn(np.float64(ac)))
            return "num", (lambda t, f=fn, a=af: f(a(t))), None
        fn2 = _BINARY_FUNCS[name]
        (_, af, ac), (_, bf, bc) = args
        if ac is not None and bc is not None:
            return self.const_result(node, "num", fn2(np.float64(ac), np.float64(bc)))
        return "num", (lambda t, f=fn2, a=af, b=bf: f(a(t), b(t))), None
