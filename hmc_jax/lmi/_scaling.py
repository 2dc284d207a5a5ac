"""Normalisation of the LMI problem, and its inverse. Each step is exact.

Each scaling below is a congruence ``M ↦ TᵀMT`` with ``T`` nonsingular (which keeps
``M ⪰ 0`` and, by Sylvester's law of inertia, the sign of every eigenvalue) or a change
of variables, so the normalised problem has the same feasible gains ``K`` and the same
optimum. docs/paper-reading.md, “Mixed H2/H∞ MPC” measured that without steps 1-3 Clarabel reports feasible
instances infeasible or fails numerically; the choices in steps 3-4 were measured here
(docs/lmi.md).

1. **Disturbance row.** The paper's dissipation LMI has ``aγ²I`` and ``aBd`` in its d
   row and column; ``T = diag(I, I/γ, I, I, I)`` turns them into ``aI`` and
   ``aBd/γ``. The H2 block ``[[1, γ²dmax, xᵀ], [γ²dmax, aγ²dmax, 0], [x, 0, Q]]``
   with ``T = diag(1, 1/(γ√dmax), I)`` becomes ``[[1, c, xᵀ], [c, a, 0], [x, 0, Q]]``,
   ``c = γ√dmax``.

2. **Weights**, ``w = max(‖Wx‖₂, ‖Wu‖₂)``. Dividing
   ``V(x⁺) − V(x) ≤ γ²dᵀd − zᵀz`` by ``w²`` gives the same inequality for
   ``Ṽ = V/w²``, ``z̃ = z/w`` (weights ``Wx/w, Wu/w``) and ``γ̃ = γ/w``; with
   ``V = a xᵀQ⁻¹x`` that is ``ã = a/w²`` with ``Q``, ``Y`` (hence ``K``) unchanged.
   In LMI terms, substitute ``a = w²ã, γ = wγ̃, Wx = wW̃x, Wu = wW̃u`` in the
   dissipation matrix of step 1 and apply ``T = diag(I, I/w, I, I/w, I/w)``: the d
   row becomes ``ãI, ãBd/γ̃`` and the z rows ``W̃xQ, W̃uY, ãI``, the same LMI with the
   scaled data. The H2 block with ``c = wc̃`` under ``T = diag(1, 1/w, I)`` likewise.
   The input and output LMIs contain neither ``a`` nor the weights. So ``a = w²ã``.

3. **State**, ``s = max(‖x‖₂, c̃, x_floor)`` with ``c̃ = γ̃√dmax`` (0 without a
   disturbance). Every LMI is homogeneous of degree one in ``(Q, Y, a, X)`` apart
   from its constant entries (``1``, ``c``, ``x``, ``umax²``, ``ymax²``).
   ``T = diag(1, 1/s, I/s)`` on the H2 block and division of the other LMIs by ``s²``
   give the same problem in ``Q̃ = Q/s², Ỹ = Y/s², ã = a/s², X̃ = X/s²`` with data
   ``x/s``, ``c̃/s``, ``umax/s``, ``ymax/s``. ``K = YQ⁻¹ = ỸQ̃⁻¹`` is unchanged;
   ``Q = s²Q̃``, ``Y = s²Ỹ``, ``a = s²ã``. Any ``s > 0`` is exact; this choice makes
   the larger of ``‖x/s‖`` and ``c̃/s`` equal to one, so the H2 block's constants are
   O(1) and ``ã = O(1)`` (``a ≥ γ̃²dmax + xᵀPx``). The brief (and docs/paper-reading.md, “Mixed H2/H∞ MPC”)
   proposed ``s = ‖x‖₂``; with ``‖x‖ ≪ c̃`` that makes ``c̃/s`` and ``ã`` large and,
   in α-channel closed loops, 18 % of steps came back violating an LMI, against none
   with this choice (docs/lmi.md).

4. **Input and output rows.** ``T = diag(S, I)`` with ``S = diag(1/umax)`` (bounds
   after step 3) turns Kothare's ``[[X₀, Y], [Yᵀ, Q]] ⪰ 0, (X₀)_ii ≤ umax_i²`` into
   ``[[X, SY], [(SY)ᵀ, Q]] ⪰ 0, X_ii ≤ 1`` with ``X = S X₀ S``;
   ``T = diag(1/ymax_r, I)`` turns ``[[ymax_r², C_rG], [*, Q]]`` into
   ``[[1, (C_r/ymax_r)G], [*, Q]]``. Without it a small state makes ``umax/s`` huge
   (4.5·10¹⁰ at ‖x‖ = 10⁻⁴ on the α channel) and Clarabel returned points violating the
   dissipation LMI; with it the bounds enter as small coefficients.

If ``x == 0`` exactly, the H2 block's state row is zero. With a disturbance
``s = c̃`` as usual and the optimum is ``a = γ²dmax``. Without one ``s = x_floor``
and the problem is degenerate (``a → 0``; any robustly stabilising ``K`` is optimal),
so the gain returned is the solver's choice; its certificate is still checked.

Combined: ``K = ỸQ̃⁻¹``, ``Q = s²Q̃``, ``Y = s²Ỹ``, ``a = w²s²ã``.
"""
from __future__ import annotations

import numpy as np

from .. import safe
from ._blocks import LMIData

#: Floor on the state scale ``s`` (used when ``x == 0`` and there is no disturbance).
X_FLOOR = 1e-12


def _spectral_norm_np(W):
    return np.linalg.norm(W, 2)


def scales(prob, x_floor: float = X_FLOOR, *, xp=np, spectral_norm=_spectral_norm_np):
    """``(s, w)``: the state and weight normalisations for ``prob`` (steps 2-3).

    ``xp``: the array module (numpy for the cvxpy backend, jax.numpy under ``jit``);
    ``spectral_norm(W) = ‖W‖₂`` (the JAX backend passes a plain-jnp Jacobi version).
    """
    w = xp.maximum(spectral_norm(prob.Wx), spectral_norm(prob.Wu))
    # ‖x‖ with a zero derivative at x = 0 under jnp (hmc_jax.safe): the state is
    # exactly 0 in a channel at rest (β at the start), where √ would give a NaN tangent
    norm = safe.norm(prob.x) if xp is not np else xp.sqrt(xp.sum(prob.x ** 2))
    s = xp.maximum(norm, x_floor)
    if prob.Bd is not None:
        s = xp.maximum(s, prob.gamma / w * xp.sqrt(prob.dmax))
    return s, w


def normalise(prob, x_floor: float = X_FLOOR, *, xp=np, spectral_norm=_spectral_norm_np):
    """The normalised problem data and the scales ``(s, w)`` used (steps 1-4), for a
    :class:`~hmc_jax.lmi._validate.Problem` of one instance; the one normalisation of
    both backends (``xp``, ``spectral_norm`` as in :func:`scales`)."""
    s, w = scales(prob, x_floor, xp=xp, spectral_norm=spectral_norm)
    Bd = c = Su = CA = CB = None
    if prob.Bd is not None:
        gamma_w = prob.gamma / w
        Bd = prob.Bd / gamma_w  # steps 1-2
        c = xp.asarray(gamma_w * xp.sqrt(prob.dmax) / s)  # steps 1-3, c ≤ 1
    if prob.umax is not None:
        Su = xp.diag(s / prob.umax)  # steps 3-4
    if prob.C is not None:
        Cbar = (s / prob.ymax)[:, None] * prob.C  # steps 3-4
        CA = xp.einsum("rn,lnk->lrk", Cbar, prob.A)
        CB = xp.einsum("rn,lnk->lrk", Cbar, prob.B)
    contiguous = np.ascontiguousarray if xp is np else (lambda a: a)
    data = LMIData(A=contiguous(prob.A), B=contiguous(prob.B), x=(prob.x / s)[:, None],
                   Wx=prob.Wx / w, Wu=prob.Wu / w, Bd=Bd, c=c, Su=Su, CA=CA, CB=CB)
    if xp is np:
        s, w = float(s), float(w)
    return data, s, w


def unscale(Qn, Yn, an, s: float, w: float):
    """``(K, Q, Y, a)`` in the caller's units from the normalised solution."""
    K = np.linalg.solve(Qn.T, Yn.T).T  # Y Q⁻¹ (Q symmetric)
    return K, s**2 * Qn, s**2 * Yn, float(w**2 * s**2 * an)
