"""Tests of flightstack.expr: the safe expression evaluator of scenario files."""

from __future__ import annotations

import ast
import builtins
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.errors import ConfigError
from flightstack.expr import MAX_ABS_EXPONENT, Expr, compile_expr

# Tolerance of comparisons with hand-computed values: float64 evaluation of a handful of
# elementary functions is accurate to a few ulp; 1e-12 absolute is far above that and far below
# any mistake (a wrong branch or operator moves values by O(1)).
TOL = 1e-12


def ev(text: str, t) -> np.ndarray:
    return compile_expr(text, "test.toml", "k").evaluate(np.asarray(t, dtype=float))


def test_arithmetic_matches_hand_computation():
    """GIVEN polynomial and trigonometric texts WHEN evaluated THEN they equal hand values."""
    t = np.array([0.0, 1.0, 2.5])
    np.testing.assert_allclose(ev("2*t + 1", t), [1.0, 3.0, 6.0], atol=TOL)
    np.testing.assert_allclose(ev("t**2 - 3*t / 2", t), [0.0, -0.5, 2.5], atol=TOL)
    np.testing.assert_allclose(ev("-t + +4", t), [4.0, 3.0, 1.5], atol=TOL)
    np.testing.assert_allclose(ev("sqrt(16) + abs(-t)", t), [4.0, 5.0, 6.5], atol=TOL)
    np.testing.assert_allclose(ev("sin(pi/2) + cos(0) + exp(0) + log(e)", t), 4.0, atol=TOL)
    np.testing.assert_allclose(ev("tan(pi/4)", t), 1.0, atol=TOL)
    np.testing.assert_allclose(ev("minimum(t, 2) + maximum(t, 1)", t), [1.0, 2.0, 4.5],
                               atol=TOL)


def test_paper_disturbance_matches_numpy():
    """GIVEN the paper's d_i,x WHEN evaluated on a grid THEN it equals the numpy formula."""
    t = np.linspace(0.0, 90.0, 901)
    want = np.sin(t) + 0.5 * np.cos(0.5 * t) + 0.5 * np.sin(0.7 * t)
    np.testing.assert_allclose(ev("sin(t) + 0.5*cos(0.5*t) + 0.5*sin(0.7*t)", t), want, atol=TOL)


def test_piecewise_where_matches_printed_leader():
    """GIVEN the printed leader x(t) WHEN evaluated around the 40 s switch THEN each branch holds.

    Hand values: x(40) = 8 - 8 cos(pi) = 16; x(60) = 16 - 4 cos(pi/2) = 16; x(80) = 16 - 4 cos(pi)
    = 20; just after 40 s the printed branch gives 16 - 4 = 12 (the printed 4 m jump).
    """
    text = "where(t <= 40, 8 - 8*cos(0.025*pi*t), 16 - 4*cos(0.025*pi*(t - 40)))"
    got = ev(text, [0.0, 20.0, 40.0, 40.0 + 1e-9, 60.0, 80.0])
    np.testing.assert_allclose(got, [0.0, 8.0, 16.0, 12.0, 16.0, 20.0], atol=1e-6)


def test_nested_where_and_boolean_operators():
    """GIVEN nested where, chained comparisons, and/or WHEN evaluated THEN elementwise results."""
    t = np.array([10.0, 32.0, 40.0, 48.0, 50.0])
    obstacle_z = "where(t <= 32, 78, where(t <= 48, 78 + 0.25*(t - 32), 120))"
    np.testing.assert_allclose(ev(obstacle_z, t), [78.0, 78.0, 80.0, 82.0, 120.0], atol=TOL)
    np.testing.assert_array_equal(ev("where(30 < t < 45, 1, 0)", t), [0, 1, 1, 0, 0])
    np.testing.assert_array_equal(ev("where(t < 20 or t >= 48, 1, 0)", t), [1, 0, 0, 1, 1])
    np.testing.assert_array_equal(ev("where(t > 20 and t != 40, 1, 0)", t), [0, 1, 0, 1, 1])
    np.testing.assert_array_equal(ev("where(t == 40, 1, 0)", t), [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(ev("where(t >= 40 and t <= 40, 1, 0)", t), [0, 0, 1, 0, 0])


def test_constants_broadcast_to_the_shape_of_t():
    """GIVEN constant texts WHEN evaluated on arrays of several shapes THEN t's shape, float64."""
    for t in (np.zeros(5), np.zeros((2, 3)), np.float64(7.0)):
        for text in ("0", "2*pi", "where(1 < 2, 3, 4)"):
            out = ev(text, t)
            assert out.shape == np.shape(t)
            assert out.dtype == np.float64
    assert compile_expr("2*pi").constant == pytest.approx(2 * math.pi, abs=TOL)
    assert compile_expr("2*t").constant is None


def test_numbers_are_accepted_in_place_of_text():
    """GIVEN a TOML number instead of a string WHEN compiled THEN it is that constant."""
    np.testing.assert_allclose(compile_expr(3).evaluate(np.zeros(2)), [3.0, 3.0])
    np.testing.assert_allclose(compile_expr(-0.5).evaluate(1.0), -0.5)


def test_expr_pickles_by_its_text():
    """GIVEN a compiled Expr WHEN pickled and unpickled THEN it evaluates the same."""
    e = compile_expr("where(t < 1, t, 2*t)", "f.toml", "leader.position_m[0]")
    e2 = pickle.loads(pickle.dumps(e))
    assert isinstance(e2, Expr) and e2 == e and e2.key == e.key
    t = np.linspace(0, 2, 9)
    np.testing.assert_array_equal(e2.evaluate(t), e.evaluate(t))


REJECTED = [
    ("__import__('os')", "'__import__' is not allowed"),
    ("__import__('os').system('true')", "attribute access"),
    ("t.real", "attribute access"),
    ("np.sin(t)", "attribute access"),
    ("(lambda: 1)()", "lambda"),
    ("lambda t: t", "lambda"),
    ("x + 1", "name 'x' is not allowed"),
    ("T", "name 'T' is not allowed"),
    ("sin", "used without a call"),
    ("eval('1')", "'eval' is not allowed"),
    ("9**9**9", "exponent"),
    ("2**100000", "exponent"),
    ("t**1e6", "exponent"),
    ("1e400", "not finite"),
    ("1e300 * 1e300", "not finite"),
    ("'a'", "literal of type str"),
    ("True", "literal of type bool"),
    ("1j", "literal of type complex"),
    ("[1, 2]", "list"),
    ("(t, t)", "tuple"),
    ("t[0]", "subscript"),
    ("t if t > 0 else 0", "conditional expression"),
    ("[x for x in t]", "list comprehension"),
    ("sin(t, t)", "takes 1 argument"),
    ("where(t > 1, 1)", "takes 3 argument"),
    ("sin(x=t)", "keyword"),
    ("sin(*t)", "starred"),
    ("t > 1", "condition"),
    ("where(t, 1, 0)", "a number is used where a condition is needed"),
    ("1 + (t > 1)", "a condition is used where a number is needed"),
    ("t and 1", "a number is used where a condition is needed"),
    ("not t > 1", "unary operator Not"),
    ("t // 2", "binary operator FloorDiv"),
    ("t % 2", "binary operator Mod"),
    ("t @ t", "binary operator MatMult"),
    ("t in t", "comparison In"),
    ("t is t", "comparison Is"),
    ("f'{t}'", "f-string"),
    ("(y := 1)", "assignment expression"),
    ("sin(", "syntax error"),
    ("1; 2", "syntax error"),
    ("", "empty"),
    ("   ", "empty"),
    ("t" + " + t" * 2000, "longer than"),
]


@pytest.mark.parametrize(("text", "reason"), REJECTED)
def test_rejected_constructs_raise_config_error_naming_them(text, reason):
    """GIVEN a text outside the grammar WHEN compiled THEN ConfigError names file, key, what."""
    with pytest.raises(ConfigError) as info:
        compile_expr(text, "scen.toml", "leader.position_m[0]")
    err = info.value
    assert err.file == "scen.toml"
    assert err.key == "leader.position_m[0]"
    assert reason in err.reason
    assert str(err).startswith("scen.toml: leader.position_m[0] = ")


@pytest.mark.parametrize("value", [None, True, [1, 2], {"a": 1}])
def test_non_text_values_are_rejected(value):
    """GIVEN a TOML value that is no string or number WHEN compiled THEN ConfigError."""
    with pytest.raises(ConfigError, match="must be a string"):
        compile_expr(value, "f.toml", "k")


def test_exponent_guard_allows_moderate_constant_exponents():
    """GIVEN exponents at and inside the guard WHEN compiled THEN accepted and correct."""
    np.testing.assert_allclose(ev(f"2**{MAX_ABS_EXPONENT:g}", 0.0), 2.0**MAX_ABS_EXPONENT)
    np.testing.assert_allclose(ev("t**0.5", [4.0, 9.0]), [2.0, 3.0], atol=TOL)
    np.testing.assert_allclose(ev("2**t", [0.0, 3.0]), [1.0, 8.0], atol=TOL)


def test_evaluation_never_uses_eval_or_exec(monkeypatch):
    """GIVEN eval/exec made to fail and compile() limited to AST-only parsing
    WHEN an expression is compiled and evaluated THEN it still works (no code is generated)."""
    real_compile = builtins.compile

    def ast_only_compile(source, filename, mode, flags=0, *args, **kwargs):
        assert flags & ast.PyCF_ONLY_AST, "compile() was asked for code, not an AST"
        return real_compile(source, filename, mode, flags, *args, **kwargs)

    def forbidden(*_a, **_k):
        raise AssertionError("eval/exec called")

    monkeypatch.setattr(builtins, "eval", forbidden)
    monkeypatch.setattr(builtins, "exec", forbidden)
    monkeypatch.setattr(builtins, "compile", ast_only_compile)
    e = compile_expr("where(t < 1, sin(t), 2**t)", "f.toml", "k")
    np.testing.assert_allclose(e.evaluate(np.array([0.0, 2.0])), [0.0, 4.0], atol=TOL)


finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(a=finite, b=finite, c=finite, t=st.lists(finite, min_size=1, max_size=8))
def test_quadratic_text_equals_numpy(a, b, c, t):
    """GIVEN a*t**2 + b*t + c printed with repr'd floats WHEN evaluated THEN it equals numpy's.

    Tolerance: both sides do the same float64 operations in the same order; equality is exact
    except for the sign of zero, so compare with a 1e-9 relative/absolute margin.
    """
    text = f"({a!r})*t**2 + ({b!r})*t + ({c!r})"
    tt = np.array(t)
    want = a * tt**2 + b * tt + c
    np.testing.assert_allclose(ev(text, tt), want, rtol=1e-12, atol=1e-9)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="t0123456789.e+-*/()<>=!, sincoxplqrtabwhmiu_'[]:", max_size=40))
def test_any_text_gives_expr_or_config_error(text):
    """GIVEN arbitrary short text from the grammar's alphabet WHEN compiled THEN the result is an
    Expr that evaluates to a float array, or a ConfigError -- never another exception."""
    try:
        e = compile_expr(text, "f.toml", "k")
    except ConfigError:
        return
    out = e.evaluate(np.linspace(0.0, 3.0, 4))
    assert out.shape == (4,) and out.dtype == np.float64
