"""A whitelisted arithmetic expression language for mission files.

Allowed: numbers, the variable ``t`` (when the caller allows it), ``pi``, the operators
``+ - * / **``, unary ``+``/``-``, parentheses, and the functions
``sin cos tan exp sqrt abs``. The text is parsed with :mod:`ast` and every node is checked
against that list before anything is evaluated; nothing is ever passed to ``eval``.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

_FUNCS: dict[str, Callable[[float], float]] = {
    "sin": math.sin,
    "cos": math.cos,
    "tan": math.tan,
    "exp": math.exp,
    "sqrt": math.sqrt,
    "abs": abs,
}
_CONSTS = {"pi": math.pi}


def _real_power(a: float, b: float) -> float:
    r: float | complex = a**b
    if isinstance(r, complex):  # a negative number to a fractional power
        raise ValueError(f"({a:g}) ** {b:g} is not a real number")
    return r


_BINOPS: dict[type[ast.operator], Callable[[float, float], float]] = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: _real_power,
}
MAX_LENGTH = 500


class ExpressionError(ValueError):
    """An expression uses something outside the whitelist, or cannot be evaluated."""


def _check(node: ast.AST, allow_t: bool) -> None:
    if isinstance(node, ast.Expression):
        _check(node.body, allow_t)
    elif isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, int | float):
            raise ExpressionError(f"only numbers are allowed, not {node.value!r}")
    elif isinstance(node, ast.Name):
        if node.id == "t" and allow_t:
            return
        if node.id not in _CONSTS:
            allowed = "t, pi" if allow_t else "pi"
            raise ExpressionError(f"unknown name {node.id!r} (allowed: {allowed})")
    elif isinstance(node, ast.BinOp):
        if type(node.op) not in _BINOPS:
            raise ExpressionError(f"operator {type(node.op).__name__} is not allowed")
        _check(node.left, allow_t)
        _check(node.right, allow_t)
    elif isinstance(node, ast.UnaryOp):
        if not isinstance(node.op, ast.UAdd | ast.USub):
            raise ExpressionError(f"operator {type(node.op).__name__} is not allowed")
        _check(node.operand, allow_t)
    elif isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in _FUNCS:
            raise ExpressionError("only the functions sin cos tan exp sqrt abs may be called")
        if len(node.args) != 1 or node.keywords:
            raise ExpressionError(f"{node.func.id}() takes exactly one argument")
        _check(node.args[0], allow_t)
    else:
        raise ExpressionError(f"{type(node).__name__} is not allowed in an expression")


def _walk(node: ast.AST, t: Any, funcs: dict[str, Callable[[Any], Any]], power: Any) -> Any:
    """Evaluate a checked tree at ``t`` (a number, or an array with numpy's ``funcs``)."""
    if isinstance(node, ast.Constant):
        assert isinstance(node.value, int | float)  # checked by _check
        return float(node.value)
    if isinstance(node, ast.Name):
        return t if node.id == "t" else _CONSTS[node.id]
    if isinstance(node, ast.BinOp):
        a, b = _walk(node.left, t, funcs, power), _walk(node.right, t, funcs, power)
        return power(a, b) if isinstance(node.op, ast.Pow) else _BINOPS[type(node.op)](a, b)
    if isinstance(node, ast.UnaryOp):
        v = _walk(node.operand, t, funcs, power)
        return -v if isinstance(node.op, ast.USub) else v
    assert isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
    return funcs[node.func.id](_walk(node.args[0], t, funcs, power))


def _eval(node: ast.AST, t: float) -> float:
    return float(_walk(node, t, _FUNCS, _BINOPS[ast.Pow]))


_UFUNCS: dict[str, Callable[[Any], Any]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "exp": np.exp,
    "sqrt": np.sqrt,
    "abs": np.abs,
}


def _eval_array(node: ast.AST, t: npt.NDArray[np.float64]) -> Any:
    """The same walk over an array of ``t`` at once (numpy's functions)."""
    return _walk(node, t, _UFUNCS, lambda a, b: np.power(np.asarray(a, dtype=float), b))


@dataclass(frozen=True)
class Expression:
    """A checked expression of ``t``; call it to evaluate."""

    text: str
    _tree: ast.expr

    def __call__(self, t: float) -> float:
        try:
            value = _eval(self._tree, t)
        except (ArithmeticError, ValueError) as exc:
            raise ExpressionError(f"{self.text!r} cannot be evaluated at t={t}: {exc}") from exc
        if not math.isfinite(value):
            raise ExpressionError(f"{self.text!r} is not finite at t={t}")
        return value

    def array(self, t: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """The expression at every ``t`` (a trajectory's samples) in one pass; where that
        does not give finite numbers, each sample is evaluated alone, which names the first
        one that cannot be."""
        with np.errstate(all="ignore"):
            try:
                values = np.broadcast_to(
                    np.asarray(_eval_array(self._tree, t), dtype=float), t.shape
                )
            except (ArithmeticError, ValueError, TypeError):
                values = np.full(t.shape, np.nan)
        if not np.all(np.isfinite(values)):
            return np.array([self(float(x)) for x in t])
        return np.array(values)


def parse(text: str, allow_t: bool = True) -> Expression:
    """Parse and check ``text``; raise :class:`ExpressionError` naming what is not allowed."""
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"expression longer than {MAX_LENGTH} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"{text!r} is not a valid expression ({exc.msg})") from None
    _check(tree, allow_t)
    expression = Expression(text, tree.body)
    if not allow_t:
        expression(0.0)  # constants are checked for finiteness now
    return expression


def constant(text: str) -> float:
    """Evaluate a constant expression such as ``2*sqrt(0.1)``."""
    return parse(text, allow_t=False)(0.0)
