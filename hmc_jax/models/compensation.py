"""Feedforward compensation of the identified lumped disturbance (paper eq. 12).

With θ̂ = [f1, f2, g, m1, m2, Δ] identified on raw angles,

    y(k+1) = f1 y(k) + f2 y(k−1) + g u(k) + m1 c1(k) + m2 c2(k) + Δ,

the paper's compensation uc = −g⁻¹ (m1 c1 + m2 c2 + Δ) leaves, in deviation
coordinates ỹ = y − y_c, a constant term (f1 + f2 − 1) y_c. With ``trim`` it is
cancelled too (it is known exactly from θ̂; otherwise the integral state removes it):

    uc = −g⁻¹ (m1 c1 + m2 c2 + Δ + trim·(f1 + f2 − 1) y_c)

Total input u = δ1 + uc, so the MPC part may use only what uc leaves of the bound:

    umax = min(δmax − uc, δmax + uc) = δmax − |uc|      (≤ 0: infeasible)
"""
from __future__ import annotations

import jax.numpy as jnp


def feedforward(theta, c1, c2, y_cmd, trim=True):
    """uc for θ̂ (..., 6); broadcasts over leading axes."""
    f1, f2, g, m1, m2, d = (theta[..., i] for i in range(6))
    lumped = m1 * c1 + m2 * c2 + d + jnp.where(trim, (f1 + f2 - 1.0) * y_cmd, 0.0)
    return -lumped / g


def tightened_bound(delta_max, uc):
    """umax = δmax − |uc|, the bound left for δ1 = Kx."""
    return delta_max - jnp.abs(uc)
