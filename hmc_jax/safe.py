"""Elementary functions whose forward-mode derivative stays finite where a mask drops
their value: the "double ``where``" pattern, in one place.

``jnp.where(ok, f(x), fill)`` is not enough for derivatives: ``f`` is still evaluated
(and differentiated) at the masked points, and a derivative that is infinite there
(``√x`` at 0: ``dx / (2·0)``) turns into NaN once it meets a zero tangent
(``∞ · 0``) or a max/min (whose JVP multiplies the tangents by 0/1 selectors). The
inner ``where`` gives ``f`` an argument where it is smooth; the outer one restores the
value. So the derivative of each function below is the true one wherever the function
is differentiable, and 0 (the value of the outer ``where``'s constant) at the points
it is not:

- :func:`sqrt`: ``√x`` for x > 0, 0 for x ≤ 0; derivative ``1/(2√x)`` for x > 0, else 0
  (at x = 0 the one-sided derivative is +∞: a flat zero is the choice that keeps a
  vanishing norm, ‖0‖, from poisoning the tangents of everything downstream).
- :func:`norm`: ``‖x‖₂`` over the last axes given; derivative ``xᵀdx/‖x‖``, 0 at x = 0.
- :func:`div`: ``n/d`` where ``ok`` (default d ≠ 0), else ``fill``.
- :func:`rsqrt`: ``1/√x`` for x > 0, else ``fill``.

Everything is plain ``jnp`` (jittable, vmappable, no custom rules), used by the models,
the LMI solver and the engine alike.
"""
from __future__ import annotations

import jax.numpy as jnp
from jax import lax


def sqrt(x):
    """``√x`` for ``x > 0``, 0 elsewhere; the derivative 0 where ``x ≤ 0``."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def norm(x, axis=None):
    """``‖x‖₂`` (over ``axis``; all axes by default) with a zero derivative at x = 0."""
    return sqrt(jnp.sum(x * x, axis=axis))


def div(num, den, ok=None, fill=0.0):
    """``num / den`` where ``ok`` (default ``den != 0``), else ``fill``; finite derivative."""
    ok = den != 0 if ok is None else ok
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), fill)


def rsqrt(x, fill=1.0):
    """``1/√x`` for ``x > 0``, else ``fill``; finite derivative."""
    pos = x > 0
    return jnp.where(pos, lax.rsqrt(jnp.where(pos, x, 1.0)), fill)


__all__ = ["sqrt", "norm", "div", "rsqrt"]
