"""The derivative of an LMI step's point with respect to its data, by the implicit
function theorem on the central-path equations (not through the solver's iterations).

The point ``v`` an LMI step returns (a converged solve's final iterate, or the tracking
iterate after its Newton steps) lies on, or next to, the central path of this step's
problem: with ``F(v; d) = F₀(d) + Σ_j v_j F_j(d)`` (the affine basis, ``d`` the
normalised data) and the barrier level ``μ = tr(S Z)/ν`` of the point,

    F(v; d) − S = 0,    𝒜*(Z; d) = c,    S Z = μ I      (HKM-symmetrised).

At a point ``w = (v, S, Z)`` that satisfies them, the implicit function theorem gives
``dv/dd = −J⁻¹ ∂r/∂d``, which is what the Newton direction ``Δv(w; d)`` of those
equations (the step :func:`hmc_jax.lmi._jax_track._newton` takes: Schur complement
``M dv = μ𝒜*(S⁻¹) − c − 𝒜*(S⁻¹ R_p Z)``) has as its derivative in ``d`` with ``w``
held fixed: ``∂Δv/∂d = −J⁻¹ ∂r/∂d − (∂J⁻¹/∂d)·r`` and ``r = 0``. So
:func:`implicit_point` returns ``v`` itself, and under ``jax.jvp`` the tangent
``∂Δv/∂d · ḋ`` (the tangents of ``v``, ``S``, ``Z`` coming in are ignored: the point is
a function of this step's data alone, not of where the solver started).

Why not differentiate the iterations (``tangent="iterations"``, kept for comparison and
tests): the iterates depend on the solver's start point (a warm start, the carried
tracking iterate) and on discrete choices (step lengths, iteration counts), and in the
closed loop those derivatives compound over steps. Measured on tests/data/mc_tiny.toml
under ``tracking`` (4 draws, tangent along kyy): the tangents of the carried duals grew
to 1e11 within 12 steps and d α-error/d kyy reached 1e5 rad per unit, where central
differences give 1e-4 (docs/derivatives.md). For one solve in isolation both agree with
finite differences to a few per cent (the table there); in the loop only this one is
stable.

At a point off the path (``r ≠ 0``, e.g. a solve stopped by its budget) the tangent is
that of the Newton direction there, an approximation of the nearby central point's; a
point whose blocks do not factor gets a zero tangent (its gain is not used: such a step
is not certified).
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from . import _jax_ipm as ipm
from ._jax_problem import affine_blocks

#: ``JaxConfig.tangent`` / ``TrackConfig.tangent``: how ``jax.jvp`` sees an LMI step.
TANGENTS = ("implicit", "iterations")


def check_tangent(tangent: str, where: str) -> None:
    if tangent not in TANGENTS:
        raise ValueError(f"{where} = {tangent!r}: must be one of {', '.join(TANGENTS)}")


def _factor(groups, S, Z, a_index: int, unroll: bool, rel: float):
    """``(solve, Sinv, ok)``: the solve with the HKM Schur complement M at ``(S, Z)``
    (``_jax_track._newton``'s system), and whether ``S`` and M factored.

    ``rel > 0``: the target moves with the point, μ = rel·ã/ν (the tracking step's
    relative gap target, ã = v_a): then dZ gains (rel/ν)·Δv_a·S⁻¹ and the Schur system
    becomes (M − (rel/ν)·u e_aᵀ) Δv = rhs with u = 𝒜*(S⁻¹), solved by Sherman-Morrison
    from two solves with M."""
    fac, okS = ipm._inv_factors(S, unroll)
    LiS = [f[0] for f in fac]
    Sinv = [f[1] for f in fac]
    solve_M, okM = ipm._chol_solver(ipm._schur(groups, LiS, Z), unroll)
    if rel <= 0.0:
        return solve_M, Sinv, okS & okM
    k = rel / sum(Si.shape[0] * Si.shape[1] for Si in S)
    z = solve_M(ipm._adj(groups, Sinv))
    den = 1.0 - k * z[a_index]
    ok = okS & okM & (jnp.abs(den) > 1e-12)
    den = jnp.where(ok, den, 1.0)

    def solve(b):
        y = solve_M(b)
        return y + z * (k * y[a_index] / den)

    return solve, Sinv, ok


def _rhs(groups, v, S, Z, Sinv, mu, a_index: int):
    """``μ𝒜*(S⁻¹) − c − 𝒜*(S⁻¹ R_p Z)``, R_p = F(v) − S: the Newton system's right side."""
    c = ipm._e(v.shape[0], a_index, v.dtype)
    Rp = tuple(Fi - Si for Fi, Si in zip(ipm._ev(groups, v), S))
    return (mu * ipm._adj(groups, Sinv) - c
            - ipm._adj(groups, tuple(Si @ R @ Zi for Si, R, Zi in zip(Sinv, Rp, Z))))


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3, 4))
def implicit_point(st, margin: float, a_index: int, unroll: bool, rel: float, data, v, S, Z):
    """``v`` (module docstring: its tangent is the central point's, by the implicit
    function theorem). ``data``: this step's normalised ``LMIData``; ``S``, ``Z``: the
    point's slack and dual blocks, per group of ``affine_blocks``. ``rel``: 0 for a
    converged solve (the point's own μ = tr(SZ)/ν held), the relative gap target for a
    tracking step (μ = rel·ã/ν, moving with the point: :func:`_factor`)."""
    return v


@implicit_point.defjvp
def _implicit_point_jvp(st, margin, a_index, unroll, rel, primals, tangents):
    # At the central point r(v; d) = 0, so d(Δv) = J⁻¹ ∂(rhs)/∂d · ḋ exactly: the
    # (∂J⁻¹/∂d)·r term vanishes, and the Schur complement is factored once, without
    # a tangent (its derivative in the data, the costly part, is not formed).
    data, v, S, Z = primals
    v, S, Z = jax.lax.stop_gradient((v, S, Z))
    nu = sum(Si.shape[0] * Si.shape[1] for Si in S)
    mu = rel * jnp.abs(v[a_index]) / nu if rel > 0.0 else ipm._tr(S, Z) / nu
    groups, _ = affine_blocks(st, jax.lax.stop_gradient(data), margin)
    # ``unroll`` as the primal's: the loop form would compile the derivative program
    # ~20 % faster but moves the tangents by up to 1.5e-4 of a requirement's scale
    # (the Schur system's conditioning amplifies another rounding order; measured,
    # docs/derivatives.md "Cost"), so it is the caller's choice, not this rule's
    solve, Sinv, ok = _factor(groups, S, Z, a_index, unroll, rel)

    def rhs_of(d):
        g, _ = affine_blocks(st, d, margin)
        return _rhs(g, v, S, Z, Sinv, mu, a_index)

    _, drhs = jax.jvp(rhs_of, (data,), (tangents[0],))
    t = solve(drhs)
    ok = ok & jnp.all(jnp.isfinite(t))
    return v, jnp.where(ok, t, 0.0)


__all__ = ["TANGENTS", "check_tangent", "implicit_point"]
