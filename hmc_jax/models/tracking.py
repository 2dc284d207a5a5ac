"""Integral-augmented tracking model of one channel (docs/paper-reading.md, “Mixed H2/H∞ MPC”).

Deviation coordinates ỹ = y − y_c and the integral of the error e:

    x(k) = [e(k), ỹ(k−1), ỹ(k)],   e(k+1) = e(k) + T ỹ(k)
    x(k+1) = A x(k) + B δ1(k) + Bd d(k)
    A = [[1, 0, T], [0, 0, 1], [0, f2, f1]],  B = [0, 0, g]ᵀ,  Bd = [0, 0, 1]ᵀ

The third row is the characteristic model ỹ(k+1) = f1 ỹ(k) + f2 ỹ(k−1) + g δ1(k) + d(k)
once the feedforward uc has cancelled the identified lumped disturbance and the
command trim (f1 + f2 − 1) y_c (see :mod:`hmc_jax.models.compensation`); d is what is left.
The paper's own state [e, α(k), α(k+1)] with first row (0 1 0) does not integrate the
error; this one does and is all measured.

Constraint rows on the predicted state (Kothare's output form):
    angle  C1 = [0, 0, 1]        |ỹ(k+1)| ≤ y_max − |y_c|   (hence |y| ≤ y_max)
    rate   C2 = [0, −1, 1] / T   |ỹ(k+1) − ỹ(k)|/T ≈ |ẏ| ≤ ẏ_max
All functions are pure jax.numpy and broadcast over leading batch axes of the model.
"""
from __future__ import annotations

import jax.numpy as jnp


BD = jnp.array([[0.0], [0.0], [1.0]])  # the disturbance enters the ỹ(k+1) row


def augmented_system(f1, f2, g, dt):
    """(A, B, Bd) of the augmented channel; shapes (..., 3, 3), (..., 3, 1), (3, 1)."""
    f1, f2, g = jnp.asarray(f1), jnp.asarray(f2), jnp.asarray(g)
    z, o = jnp.zeros_like(f1), jnp.ones_like(f1)
    A = jnp.stack([
        jnp.stack([o, z, o * dt], -1),
        jnp.stack([z, z, o], -1),
        jnp.stack([z, f2, f1], -1),
    ], -2)
    B = jnp.stack([z, z, g], -1)[..., None]
    return A, B, BD


def constraint_rows(dt):
    """C (2, 3): the angle row and the rate row."""
    return jnp.array([[0.0, 0.0, 1.0], [0.0, -1.0 / dt, 1.0 / dt]])


def constraint_bounds(angle_max, rate_max, y_cmd):
    """Bounds (2,) of :func:`constraint_rows` in deviation coordinates."""
    return jnp.stack([angle_max - jnp.abs(y_cmd), jnp.asarray(rate_max, dtype=float)])


def tracking_state(e, y_prev, y, y_cmd):
    """x = [e, y(k−1) − y_c, y(k) − y_c]."""
    return jnp.stack([e, y_prev - y_cmd, y - y_cmd], -1)


def integrate_error(e, y, y_cmd, dt):
    """e(k+1) = e(k) + T (y(k) − y_c)."""
    return e + dt * (y - y_cmd)
