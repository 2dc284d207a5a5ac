"""Infeasible-start primal-dual interior-point method for the normalised LMI problem.

For LMIs ``i`` (``_jax_problem.affine_blocks``) and the decision vector ``v``::

    minimise cᵀv   subject to   S_i = F_i0 + Σ_j v_j F_ij ⪰ 0          (c = e_a)

``F_i0`` already contains ``−margin·I``. The dual is ``maximise −Σ_i tr(F_i0 Z_i)``
subject to ``𝒜*(Z) = c``, ``Z_i ⪰ 0``, where ``𝒜(Δv) = Σ_j Δv_j F_ij`` and
``𝒜*(Z)_j = Σ_i tr(F_ij Z_i)``; for feasible pairs the gap is ``Σ_i tr(S_i Z_i)``.
The iterates ``(v, S ≻ 0, Z ≻ 0)`` may violate ``R_p = F(v) − S = 0`` and
``R_d = c − 𝒜*(Z) = 0`` (an infeasible start: no phase I). Each iteration solves the
Newton equations of ``S Z = σμI, R_p = R_d = 0`` in the HKM form::

    M Δv = σμ 𝒜*(S⁻¹) − c − 𝒜*(S⁻¹R_pZ) − 𝒜*(S⁻¹D),   M_jk = Σ_i tr(F_ij S_i⁻¹ F_ik Z_i)
    ΔS = 𝒜(Δv) + R_p,        ΔZ = sym(σμS⁻¹ − Z − S⁻¹D − S⁻¹ΔS Z)

with Mehrotra's predictor-corrector: the predictor has ``σ = 0, D = 0``; the corrector
``σ = (μ_aff/μ)³`` and ``D = ΔS_aff ΔZ_aff``. Everything is closed form (the LMIs are
affine in ``v``): per LMI one Cholesky of ``S_i = L_iL_iᵀ``, the Schur complement ``M``
from the products ``L_i⁻¹F_ij`` and ``L_i⁻¹F_ijZ_i`` (:func:`_schur`) and an ``N×N``
Cholesky, with iterative refinement. Step lengths: the largest ``α ≤ 1`` keeping
``S + αΔS`` (``Z + αΔZ``) positive definite, times ``step_frac``, found by log-scale
bisection between the always-feasible Frobenius bound ``1/‖D‖_F`` and ``1/step_frac``,
each test a pivot check of ``I + αD`` for ``D = L⁻¹ΔL⁻ᵀ`` (``S = LLᵀ``) on every LMI at
once. A full primal step zeroes
``R_p`` for good: from then on ``F(v) = S ≻ 0``.

Termination (per instance, inside a fixed budget): converged when ``R_p``, ``R_d`` and
the relative gap ``Σ tr(SZ)/ã`` are below their tolerances; infeasible when ``Z`` is a
Farkas certificate, ``−tr(F₀Z) > 0`` with ``‖𝒜*(Z)‖ ≤ inf_tol·(−tr(F₀Z))``: then
``tr(F(v)Z) < 0`` — no feasible point — for every ``‖v‖ < 1/inf_tol``.

Start points. Cold (the rule of SDPT3, Toh, Todd & Tütüncü 1999): ``v₀ = 0``,
``S₀ = ζI``, ``Z₀ = ξI``. Warm (``v₀`` of a previous solve): ``S₀ = F(v₀)``, shifted
by a multiple of ``I`` if that is not positive definite; ``Z₀`` the previous dual
blocks when given, else ``S₀⁻¹/t`` with ``ν/t = warm_gap·ã₀``. A warm start
whose gap is already within 10× of ``warm_gap`` begins with one pure centring step
(``σ = 1``). The first primal-feasible iterate with relative gap ``≤ warm_gap`` (after
at least one step of a warm start) is kept as the next warm start: a point near the
central path, well inside the feasible set, rather than the final nearly-boundary one.
"""
from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _jax_basis, _kernel

from ._jax_linalg import cholesky, is_pd, min_eig, pd_verdict, tril_inverse


class IPMConfig(NamedTuple):
    """Static settings of the primal-dual method (hashable: a static jit argument).

    Attributes:
        max_iter: iteration budget (each iteration: one Schur complement, a predictor
            and a corrector solve); the loop never runs longer.
        margin: each LMI is imposed as ``F ⪰ margin·I`` (normalised coordinates), as in
            the cvxpy backend.
        gap_tol: converged needs ``Σ tr(SZ) ≤ gap_tol·ã``.
        feas_tol: ... and ``‖R_p‖_F/(1 + ‖F₀‖_F) ≤ feas_tol``.
        dual_tol: ... and ``‖R_d‖/2 ≤ dual_tol`` (``‖c‖ = 1``). Looser than ``feas_tol``:
            the normal equations lose dual feasibility to ~1e-7 at small ``μ``, and it
            only affects the optimality bound, not the certificate.
        inf_tol: Farkas test (module docstring): stop as infeasible when
            ``‖𝒜*(Z)‖ ≤ inf_tol·(−tr(F₀Z))``.
        step_frac: fraction of the step to the boundary that is taken.
        bisect: bisection steps of the corrector's step-length search.
        bisect_pred: the same for the predictor (only used to pick ``σ``).
        warm_gap: the first primal-feasible iterate with relative gap ``≤ warm_gap``
            (after at least one step of a warm start) is kept as the next warm start.
        start_delta: shift of a not strictly feasible warm start,
            ``S₀ = F(v₀) + (1 + start_delta)|λ|·I`` with ``λ ≈ λ_min(F(v₀)) < 0``.
        start_sweeps: Jacobi sweeps for that ``λ`` (5: about 1e-11 relative).
        jacobi_sweeps: Jacobi sweeps of the final eigenvalue certificate (8: converged
            to ~1e-15·‖M‖ for 11×11 matrices of condition number 1e12; 6 leave
            ~5e-12·‖M‖).
        loop: ``"while"`` (a bounded ``lax.while_loop``: stops when every element of a
            vmapped batch is done) or ``"fori"`` (always ``max_iter`` iterations).
        unroll: the small Cholesky, triangular-inverse and pivot routines as Python
            loops over the static size (True: about 1.5× faster to run, for long
            campaigns) or as ``lax.fori_loop`` (False, the default: compiles about 3×
            faster, ~8 s instead of ~25 s here; docs/lmi.md).
        cold_iter: budget of a cold start with ``loop="while"`` (0: ``max_iter``), so a
            small warm budget ``max_iter`` still lets the first solve converge. Under
            ``vmap`` each element stops on its own budget and convergence; the batch
            runs while any element does.
        kernel: who runs the iteration loop of ``loop="while"``: ``"jax"`` (this
            module, any backend), ``"ffi"`` (the C++ CPU kernel of ``lmi._kernel``, the
            same iteration to rounding; an error if it cannot be built) or ``"auto"``
            (the kernel when the default backend is the CPU and it is available). The
            derivative (``jax.jvp``) is always this module's.
        threads: the kernel's threads (0: as many as XLA's intra-op pool).
    """

    max_iter: int = 30
    margin: float = 1e-7
    gap_tol: float = 1e-8
    feas_tol: float = 1e-10
    dual_tol: float = 1e-5
    inf_tol: float = 1e-6
    step_frac: float = 0.95
    bisect: int = 6
    bisect_pred: int = 3
    warm_gap: float = 1e-4
    start_delta: float = 0.1
    start_sweeps: int = 5
    jacobi_sweeps: int = 8
    loop: str = "while"
    unroll: bool = False
    cold_iter: int = 0
    kernel: str = "auto"
    threads: int = 0


class IPMState(NamedTuple):
    """Per-instance state (no batch axes); ``S``, ``Z`` are tuples over the groups."""

    v: Any  # (N,)
    S: Any  # tuple of (nb, k, k)
    Z: Any  # tuple of (nb, k, k)
    done: Any  # () bool: converged, infeasible or stopped on a numerical failure
    converged: Any  # () bool
    infeasible: Any  # () bool: Farkas certificate found
    warm: Any  # () bool: warm start (may begin with a centring step)
    it: Any  # () int: iterations taken
    info: Any  # (3,) last (α_p, α_d, σ), for diagnostics
    snap_v: Any  # (N,) the next warm start
    snap_Z: Any  # tuple of (nb, k, k)
    snap_ok: Any  # () bool


#: A warm start whose relative gap is within this factor of ``warm_gap`` begins with a
#: pure centring step.
CENTRE_FACTOR = 10.0
#: Ridge on the diagonally scaled Schur complement when its Cholesky factorisation fails.
RIDGE = 1e-12

# ----------------------------------------------------------------------------- helpers


def _ev(groups, v):
    return tuple(g.F0 + jnp.einsum("j,bjkl->bkl", v, g.Fz) for g in groups)


def _lin(groups, dv):
    return tuple(jnp.einsum("j,bjkl->bkl", dv, g.Fz) for g in groups)


def _adj(groups, X):
    """``𝒜*(X)_j = Σ_i tr(F_ij X_i)`` (``X`` may be nonsymmetric: ``F_ij`` is symmetric)."""
    return sum(jnp.einsum("bjkl,bkl->j", g.Fz, Xi) for g, Xi in zip(groups, X))


def _tr(X, Y):
    return sum(jnp.einsum("bkl,blk->", Xi, Yi) for Xi, Yi in zip(X, Y))


def _sym(X):
    return (X + jnp.swapaxes(X, -1, -2)) / 2.0


def _inv_factors(S, unroll: bool):
    """Per group ``(L⁻¹, S⁻¹)`` with ``S = LLᵀ``, and whether all factorisations succeeded."""
    out, ok = [], True
    for Si in S:
        L, oki = cholesky(Si, unroll)
        Li = tril_inverse(L, unroll)
        out.append((Li, jnp.swapaxes(Li, -1, -2) @ Li))
        ok = ok & jnp.all(oki)
    return out, ok


def _schur(groups, LiS, Z):
    """``M_jk = Σ_i tr(F_ij S_i⁻¹ F_ik Z_i)`` as ``Σ_i ⟨U_ij, U_ik Z_i⟩_F``, ``U_ij = L_i⁻¹F_ij``.

    With ``S = LLᵀ``: ``tr(F_j S⁻¹ F_k Z) = tr((L⁻¹F_j)ᵀ L⁻¹F_k Z)`` (``F_j`` symmetric), so
    ``M = Σ_i U_i W_iᵀ`` with the rows ``U_ij = vec(L⁻¹F_ij)``, ``W_ij = vec(L⁻¹F_ij Z_i)``
    (``LiS``: the ``L⁻¹``), symmetrised. Every product has the batch axes (instances,
    LMIs) leading: ``L⁻¹F_j`` and ``· Z`` as batched ``k × k`` products, then one
    ``N × k² · k² × N`` product per block (3·N·k³ flops per block, as the three-product
    ``S⁻¹F_jZ`` form, 2.6× faster measured at 750 instances; docs/engine.md). ``Z`` enters
    as it is, not through a factor: the Gram form ``⟨L⁻¹F_jR, L⁻¹F_kR⟩`` (``Z = RRᵀ``)
    broke down where a converging dual block is numerically singular and its Cholesky
    fails (measured: a draw of ``tests/data/rare_tiny.toml`` never certified).
    """
    M = 0.0
    for g, Li, Zi in zip(groups, LiS, Z):
        U = jnp.einsum("bkl,bjlm->bjkm", Li, g.Fz)  # L⁻¹ F_j
        W = jnp.einsum("bjkm,bmn->bjkn", U, Zi)  # L⁻¹ F_j Z
        U = U.reshape(U.shape[:2] + (-1,))
        W = W.reshape(W.shape[:2] + (-1,))
        M = M + jnp.sum(jnp.einsum("bjx,bix->bji", U, W), axis=0)
    return (M + M.T) / 2.0


def _chol_solver(M, unroll: bool, refine: int = 2):
    """Factor ``M`` once (diagonal scaling); ``solve(rhs)`` with iterative refinement."""
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.diagonal(M), 1e-300))
    Ms = M * d[:, None] * d[None, :]
    L, ok = cholesky(Ms, unroll)
    # near convergence M is so ill-conditioned that a pivot can round to ≤ 0: then
    # factor Ms + ridge·I instead and let the refinement (with M itself) correct it
    L2, ok2 = cholesky(Ms + RIDGE * jnp.eye(M.shape[0]), unroll)
    L = jnp.where(ok, L, L2)
    ok = ok | ok2
    Li = tril_inverse(L, unroll)

    def solve0(rhs):
        return d * (Li.T @ (Li @ (d * rhs)))

    def solve(rhs):
        x = solve0(rhs)
        for _ in range(refine):
            x = x + solve0(rhs - M @ x)
        return x

    return solve, ok


def _max_step(Lis, dX, frac: float, bisect: int, unroll: bool):
    """``min(1, frac·α*)``, ``α*`` ≈ the largest ``α ≤ 1/frac`` with ``X + αΔX ≻ 0``.

    ``Lis``: per group ``L⁻¹`` for ``X = LLᵀ``. ``α = 1/frac`` if it passes, else
    ``bisect`` steps of log-scale bisection between the Frobenius bound (feasible) and
    ``1/frac``; each test checks the pivots of ``I + αD``, ``D = L⁻¹ΔXL⁻ᵀ``, for every
    LMI (``bisect + 1`` tests in all, in one loop).
    """
    Ds = [_sym(Li @ dXi @ jnp.swapaxes(Li, -1, -2)) for Li, dXi in zip(Lis, dX)]
    nrm = jnp.sqrt(sum(jnp.sum(D * D) for D in Ds))
    hi = 1.0 / frac
    lo = jnp.minimum(0.999 / jnp.maximum(nrm, 1e-300), hi)

    def feasible(alpha):
        ok = True
        for D in Ds:
            ok = ok & jnp.all(is_pd(jnp.eye(D.shape[-1]) + alpha * D, unroll))
        return ok

    def body(i, carry):
        # Iteration 0 tests α = hi, the others bisect [lo, hi] unless hi passed (the
        # result is that of bisecting first and testing hi last). The test at hi is in
        # the loop so that its verdict is a loop-carried value: computed after the
        # loop, XLA fused the whole pivot chain into each consumer of α (S + αΔS, ...)
        # and recomputed it for every element of every block (docs/engine.md, "Where
        # a tracking step's time went").
        lo_, hi_, ok_hi = carry
        first = i == 0
        mid = jnp.where(first, hi_, jnp.sqrt(lo_ * hi_))
        f = feasible(mid)
        ok_hi = jnp.where(first, f, ok_hi)
        search = ~first & ~ok_hi
        return (jnp.where(search & f, mid, lo_), jnp.where(search & ~f, mid, hi_), ok_hi)

    lo, _, ok_hi = jax.lax.fori_loop(0, bisect + 1, body, (lo, hi, jnp.asarray(False)))
    return jnp.minimum(1.0, frac * jnp.where(ok_hi, hi, lo))


def _e(N: int, index: int, dtype):
    return (jnp.arange(N) == index).astype(dtype)


# ------------------------------------------------------------------------------ method


def init_state(groups, v0, warm, Z_warm, Z_ok, cfg: IPMConfig, a_index: int) -> IPMState:
    """Start point (module docstring); ``warm``, ``Z_ok``: traced booleans.

    Cold: ``ζ = max(10, ‖F₀‖_F, max_j ‖F_j‖_F)``, ``ξ = max(10, ν·max_j (1+|c_j|)/
    (1+‖F_j‖_F))``. Warm without ``Z``: ``Z₀ = S₀⁻¹/t`` with ``t = ν/(warm_gap·ã₀)``
    (a central pair whose relative gap is ``warm_gap``).
    """
    N = v0.shape[0]
    c = _e(N, a_index, v0.dtype)
    nu = sum(g.F0.shape[0] * g.F0.shape[1] for g in groups)
    fn = jnp.sqrt(sum(jnp.sum(g.Fz ** 2, axis=(0, 2, 3)) for g in groups))  # (N,)
    f0 = jnp.sqrt(sum(jnp.sum(g.F0 ** 2) for g in groups))
    xi = jnp.maximum(10.0, nu * jnp.max((1.0 + jnp.abs(c)) / (1.0 + fn)))
    zeta = jnp.maximum(jnp.maximum(10.0, jnp.max(fn)), f0)
    eyes = [jnp.broadcast_to(jnp.eye(g.F0.shape[-1]), g.F0.shape) for g in groups]

    F = _ev(groups, v0)
    u = cfg.unroll
    pd = jnp.all(jnp.stack([jnp.all(pd_verdict(Fi)) for Fi in F]))
    lam = jnp.min(jnp.stack([jnp.min(min_eig(Fi, cfg.start_sweeps)) for Fi in F]))
    shift = jnp.where(pd, 0.0, (1.0 + cfg.start_delta) * jnp.maximum(-lam, 1e-12))
    Sw = tuple(Fi + shift * E for Fi, E in zip(F, eyes))
    # a rough λ can be too optimistic: fall back on the Gershgorin bound
    gersh = jnp.min(jnp.stack([
        jnp.min(2.0 * jnp.diagonal(Fi, axis1=-2, axis2=-1) - jnp.sum(jnp.abs(Fi), -1))
        for Fi in F]))
    shift_g = cfg.start_delta * (1.0 + jnp.abs(gersh)) - jnp.minimum(gersh, 0.0)
    pd_w = jnp.all(jnp.stack([jnp.all(pd_verdict(Si)) for Si in Sw]))
    Sw = tuple(jnp.where(pd_w, Si, Fi + shift_g * E) for Si, Fi, E in zip(Sw, F, eyes))

    fac, _ = _inv_factors(Sw, u)
    Sinv = [f[1] for f in fac]
    # no dual blocks given: Z₀ = S₀⁻¹/t puts (S₀, Z₀) on the central path (S Z = I/t);
    # t makes the gap ν/t equal to warm_gap·ã₀, where a warm start is taken (closed
    # form, no Schur complement: the engine always hands Z on, this is the rare rest)
    t = nu / jnp.maximum(cfg.warm_gap * jnp.abs(v0[a_index]), 1e-300)
    t = jnp.clip(t, 1e-8, 1e12)
    Zw = tuple(jnp.where(Z_ok, Zo, Si / t) for Si, Zo in zip(Sinv, Z_warm))

    v = jnp.where(warm, v0, jnp.zeros_like(v0))
    S = tuple(jnp.where(warm, a, zeta * E) for a, E in zip(Sw, eyes))
    Z = tuple(jnp.where(warm, a, xi * E) for a, E in zip(Zw, eyes))
    false = jnp.asarray(False)
    return IPMState(v=v, S=S, Z=Z, done=false, converged=false, infeasible=false,
                    warm=jnp.asarray(warm), it=jnp.asarray(0), info=jnp.zeros(3, v0.dtype),
                    snap_v=v, snap_Z=Z, snap_ok=false)


def residuals(groups, st: IPMState, a_index: int):
    """``(R_p, R_d, gap, rel_p, rel_d, rel_gap)`` at the state."""
    c = _e(st.v.shape[0], a_index, st.v.dtype)
    Rp = tuple(Fi - Si for Fi, Si in zip(_ev(groups, st.v), st.S))
    Rd = c - _adj(groups, st.Z)
    gap = _tr(st.S, st.Z)
    f0 = jnp.sqrt(sum(jnp.sum(g.F0 ** 2) for g in groups))
    rel_p = jnp.sqrt(sum(jnp.sum(R ** 2) for R in Rp)) / (1.0 + f0)
    rel_d = jnp.sqrt(jnp.sum(Rd ** 2)) / 2.0
    rel_gap = gap / jnp.maximum(jnp.abs(st.v[a_index]), 1e-12)
    return Rp, Rd, gap, rel_p, rel_d, rel_gap


def step(groups, st: IPMState, cfg: IPMConfig, nu: int, a_index: int) -> IPMState:
    """One predictor-corrector iteration (a no-op once ``st.done``)."""
    c = _e(st.v.shape[0], a_index, st.v.dtype)
    Rp, Rd, gap, rel_p, rel_d, rel_gap = residuals(groups, st, a_index)
    mu = gap / nu
    converged = (rel_p <= cfg.feas_tol) & (rel_d <= cfg.dual_tol) & (rel_gap <= cfg.gap_tol)
    dual_obj = -sum(jnp.sum(g.F0 * Zi) for g, Zi in zip(groups, st.Z))
    farkas = (rel_p > cfg.feas_tol) & (dual_obj > 0.0) & (
        jnp.sqrt(jnp.sum((c - Rd) ** 2)) <= cfg.inf_tol * dual_obj)
    # next warm start: the first primal-feasible iterate with a relative gap below
    # warm_gap (after the first step of a warm start, which is a centring step when the
    # start is already that close: then the kept gap neither creeps down nor up)
    take_snap = ~st.snap_ok & (rel_p <= cfg.feas_tol) & (rel_gap <= cfg.warm_gap) & (
        ~st.warm | (st.it >= 1))

    u = cfg.unroll
    fac, okS = _inv_factors(st.S, u)
    LiS = [f[0] for f in fac]
    Sinv = [f[1] for f in fac]
    LiZ = [tril_inverse(cholesky(Zi, u)[0], u) for Zi in st.Z]
    solve, okM = _chol_solver(_schur(groups, LiS, st.Z), u)
    base = -c - _adj(groups, tuple(Si @ R @ Zi for Si, R, Zi in zip(Sinv, Rp, st.Z)))
    adj_Sinv = _adj(groups, Sinv)

    def direction(sigma_mu, D):
        """HKM direction for the target σμ and the second-order term D."""
        rhs = base + sigma_mu * adj_Sinv - _adj(groups, tuple(Si @ Di for Si, Di in zip(Sinv, D)))
        dv = solve(rhs)
        dS = tuple(A + R for A, R in zip(_lin(groups, dv), Rp))
        dZ = tuple(_sym(sigma_mu * Si - Zi - Si @ dSi @ Zi - Si @ Di)
                   for Si, Zi, dSi, Di in zip(Sinv, st.Z, dS, D))
        return dv, dS, dZ

    centre = st.warm & (st.it == 0) & (rel_gap <= CENTRE_FACTOR * cfg.warm_gap)

    def half(i, carry):
        """i = 0: predictor (σ = 0, D = 0), which sets σ and D; i = 1: corrector."""
        sigma_mu, D, _, _, _, _, _, sigma = carry
        dv, dS, dZ = direction(sigma_mu, D)
        nb = jnp.where(i == 0, cfg.bisect_pred, cfg.bisect)
        ap = _max_step(LiS, dS, cfg.step_frac, nb, u)
        ad = _max_step(LiZ, dZ, cfg.step_frac, nb, u)
        mu_aff = _tr(tuple(S + ap * d for S, d in zip(st.S, dS)),
                     tuple(Z + ad * d for Z, d in zip(st.Z, dZ))) / nu
        sig = jnp.clip((mu_aff / jnp.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
        sig = jnp.where(centre, 1.0, sig)  # a warm start close to warm_gap centres first
        first = i == 0
        return (jnp.where(first, sig * mu, sigma_mu),
                tuple(jnp.where(first, a @ b, Di) for a, b, Di in zip(dS, dZ, D)),
                dv, dS, dZ, ap, ad, jnp.where(first, sig, sigma))

    zeros = tuple(jnp.zeros_like(Si) for Si in st.S)
    init = (jnp.zeros_like(mu), zeros, jnp.zeros_like(st.v), zeros, zeros,
            jnp.zeros_like(mu), jnp.zeros_like(mu), jnp.zeros_like(mu))
    _, _, dv, dS, dZ, ap, ad, sigma = jax.lax.fori_loop(0, 2, half, init)

    healthy = okS & okM & jnp.all(jnp.isfinite(dv)) & jnp.isfinite(ap) & jnp.isfinite(ad)
    move = ~st.done & ~converged & ~farkas & healthy
    ap = jnp.where(move, ap, 0.0)
    ad = jnp.where(move, ad, 0.0)
    return IPMState(
        v=st.v + ap * dv,
        S=tuple(Si + ap * d for Si, d in zip(st.S, dS)),
        Z=tuple(_sym(Zi + ad * d) for Zi, d in zip(st.Z, dZ)),
        done=st.done | converged | farkas | ~healthy,
        converged=st.converged | (~st.done & converged),
        infeasible=st.infeasible | (~st.done & farkas),
        warm=st.warm,
        it=st.it + move.astype(st.it.dtype),
        info=jnp.where(move, jnp.stack([ap, ad, sigma]), st.info),
        snap_v=jnp.where(take_snap, st.v, st.snap_v),
        snap_Z=tuple(jnp.where(take_snap, a, b) for a, b in zip(st.Z, st.snap_Z)),
        snap_ok=st.snap_ok | take_snap,
    )


def run(groups, st: IPMState, cfg: IPMConfig, nu: int, a_index: int, plan=None) -> IPMState:
    """The iteration loop: a bounded ``lax.while_loop`` or a ``lax.fori_loop``; with
    ``loop="while"`` in the CPU kernel where ``cfg.kernel`` says so (``plan``: the
    structure's ``_jax_basis.FlatPlan``, the kernel's layout of ``groups``; without
    it, the JAX loop)."""
    if plan is not None and cfg.loop == "while" and _kernel.use(cfg.kernel, "IPMConfig.kernel"):
        return _run_ffi(groups, st, cfg, a_index, plan)
    return _run_jax(groups, st, cfg, nu, a_index)


class _Static(NamedTuple):
    """The non-differentiable arguments of the kernel call (hashable)."""

    shapes: Any  # per group (F0.shape, Fz.shape)
    sizes: tuple
    nz: tuple  # the basis' structural nonzeros j·T + t (``_jax_basis.FlatPlan``)
    a_index: int
    cfg: IPMConfig


def _flat_state(st: IPMState):
    f = _kernel.flatten_blocks
    return (st.v, f(st.S), f(st.Z), st.info, st.snap_v, f(st.snap_Z), st.done,
            st.converged, st.infeasible, st.warm, st.it, st.snap_ok)


def _state_of(flat, shapes) -> IPMState:
    like = tuple(jnp.zeros(s0) for s0, _ in shapes)
    u = lambda x: _kernel.unflatten_blocks(x, like)  # noqa: E731
    v, S, Z, info, snap_v, snap_Z, done, conv, inf, warm, it, snap_ok = flat
    return IPMState(v=v, S=u(S), Z=u(Z), done=done, converged=conv, infeasible=inf,
                    warm=warm, it=it, info=info, snap_v=snap_v, snap_Z=u(snap_Z),
                    snap_ok=snap_ok)


def _run_ffi(groups, st: IPMState, cfg: IPMConfig, a_index: int, plan) -> IPMState:
    """:func:`_run_jax` (``loop="while"``) in the CPU kernel: flat F0 and blocks, the
    basis as its values at the plan's structural nonzeros."""
    F0 = _kernel.flatten_blocks(tuple(g.F0 for g in groups))
    vals = _jax_basis.values_from_groups(groups, plan)
    static = _Static(plan.shapes, plan.sizes, plan.nz, a_index, cfg)
    flat = _flat_state(st)
    floats, flags = flat[:6], tuple(jnp.asarray(x) for x in flat[6:])
    return _state_of(_ffi_run(F0, vals, floats, flags, static), plan.shapes)


def _jax_on_flat(F0, vals, floats, flags, static):
    """:func:`_run_jax` on the kernel's layout (the kernel's JVP reference)."""
    Fz = _kernel.dense_basis(vals, static.nz, floats[0].shape[-1], F0.shape[-1])
    groups = _kernel.groups_of_flat(F0, Fz, static.shapes)
    st = _state_of(floats + flags, static.shapes)
    nu = int(sum(g.F0.shape[0] * g.F0.shape[1] for g in groups))  # ν = Σ k
    return _flat_state(_run_jax(groups, st, static.cfg, nu, static.a_index))


@partial(jax.custom_jvp, nondiff_argnums=(4,))
def _ffi_run(F0, vals, floats, flags, static):
    _kernel.require()  # builds and registers the target before any lowering
    cfg = static.cfg
    i32 = jnp.int32
    out = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in floats) + tuple(
        jax.ShapeDtypeStruct(x.shape, i32) for x in flags)
    budget = cfg.cold_iter if cfg.cold_iter > 0 else cfg.max_iter
    res = jax.ffi.ffi_call(_kernel.IPM_TARGET, out, vmap_method="broadcast_all")(
        F0, vals, *floats, *(x.astype(i32) for x in flags),
        sizes=np.asarray(static.sizes, np.int64),
        nz_j=np.asarray(static.nz, np.int64) // F0.shape[-1],
        nz_t=np.asarray(static.nz, np.int64) % F0.shape[-1], max_iter=np.int64(cfg.max_iter),
        budget=np.int64(budget), a_index=np.int64(static.a_index),
        bisect=np.int64(cfg.bisect), bisect_pred=np.int64(cfg.bisect_pred),
        gap_tol=np.float64(cfg.gap_tol), feas_tol=np.float64(cfg.feas_tol),
        dual_tol=np.float64(cfg.dual_tol), inf_tol=np.float64(cfg.inf_tol),
        step_frac=np.float64(cfg.step_frac), warm_gap=np.float64(cfg.warm_gap),
        threads=np.int64(cfg.threads))
    res_f, res_i = res[:6], res[6:]
    return res_f + tuple(r.astype(x.dtype) if x.dtype != jnp.bool_ else r != 0
                         for r, x in zip(res_i, flags))


@_ffi_run.defjvp
def _ffi_run_jvp(static, primals, tangents):
    # the derivative is the JAX loop's (forward mode through lax.while_loop), with its
    # own primal so that the pair is consistent; the kernel's agrees to rounding
    return jax.jvp(lambda *p: _jax_on_flat(*p, static), primals, tangents)


def _run_jax(groups, st: IPMState, cfg: IPMConfig, nu: int, a_index: int) -> IPMState:
    """The iteration loop in JAX: a bounded ``lax.while_loop`` or a ``lax.fori_loop``."""
    body = lambda s: step(groups, s, cfg, nu, a_index)  # noqa: E731
    if cfg.loop == "fori":
        return jax.lax.fori_loop(0, cfg.max_iter, lambda _, s: body(s), st)
    if cfg.loop != "while":
        raise ValueError(f"loop: got {cfg.loop!r}, allowed 'while' or 'fori'")

    budget = cfg.cold_iter if cfg.cold_iter > 0 else cfg.max_iter

    def cond(carry):
        k, s = carry
        return (k < jnp.where(s.warm, cfg.max_iter, budget)) & ~s.done

    return jax.lax.while_loop(cond, lambda cr: (cr[0] + 1, body(cr[1])), (0, st))[1]
