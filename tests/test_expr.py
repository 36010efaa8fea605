"""The expression whitelist: what is allowed evaluates, everything else is refused."""

from __future__ import annotations

import math

import pytest

from vfmav.expr import ExpressionError, constant, parse


def test_allowed_expressions_evaluate() -> None:
    e = parse("-0.1*sin(pi*t/30)")
    assert e(15.0) == pytest.approx(-0.1)
    # eq. 20 as reconstructed is continuous: 0.1 at t = 60 and 0.2 at t = 80
    assert parse("0.1 + 0.1*sin(2*pi*(t - 60)/80)")(60.0) == pytest.approx(0.1)
    assert parse("0.1 + 0.1*sin(2*pi*(t - 60)/80)")(80.0) == pytest.approx(0.2)
    assert constant("2*sqrt(0.1)") == pytest.approx(2 * math.sqrt(0.1))
    assert parse("abs(-t)**2 + exp(0) + cos(0) + tan(0)")(3.0) == pytest.approx(11.0)


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os')",
        "__import__('os').system('true')",
        "open('/etc/passwd')",
        "t.__class__",
        "(lambda: 1)()",
        "[1, 2]",
        "'text'",
        "t if t else 1",
        "t % 2",
        "t // 2",
        "x + 1",
        "sin(t, t)",
        "sin(x=t)",
        "t > 1",
        "1; 2",
        "True",
    ],
)
def test_anything_else_is_refused(text: str) -> None:
    with pytest.raises(ExpressionError):
        parse(text)


def test_t_is_refused_where_a_constant_is_wanted() -> None:
    with pytest.raises(ExpressionError, match="unknown name 't'"):
        constant("2*t")


def test_non_finite_values_are_errors() -> None:
    with pytest.raises(ExpressionError):
        parse("1/t")(0.0)
    with pytest.raises(ExpressionError):
        constant("sqrt(-1)")
