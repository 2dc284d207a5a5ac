"""Path-following across control steps: the LMI step as a real-time iteration.

The closed loop solves, at every control period ``k``, the LMI problem

    minimise ã   subject to   F_i(v; d_k) ⪰ 0     (i = h2, dissipation, input, output)

whose data ``d_k = (x(k), θ̂(k), umax(k))`` move little from one 0.01 s step to the
next. Instead of solving each step to convergence (``every_step``), the primal-dual
iterate ``(v, S, Z)`` of the previous step is carried over and ``iterations`` Newton
steps are taken on the *new* step's data (the real-time iteration of nonlinear MPC,
Diehl, Bock & Schlöder 2005; acados' ``SQP_RTI``). A change of data shows up as the
residuals ``R_p = F(v; d_k) − S`` and ``R_d = c − 𝒜*_k(Z)``, which the infeasible-start
Newton step removes (``_jax_ipm``'s HKM equations).

**Fixed barrier parameter.** Each step targets the point of the central path whose
relative duality gap is ``gap_target``:

    S Z = μ_t I,     μ_t = gap_target · ã / ν      (ν = Σ_i k_i)

so ``Σ tr(SZ) = gap_target·ã``: the iterate stays a fixed relative distance inside the
feasible set, which is what lets it remain strictly feasible when the data move
(a converged iterate sits on the boundary, where the next step's data push it out).
No predictor is needed: σμ is fixed, so one iteration is one Schur complement, one
solve (with refinement) and two step lengths. The price is sub-optimality: ``ã``
exceeds the optimum by about ``gap_target·ã`` when the iterate is centred
(``benchmarks/tracking_fidelity.py`` measures ``a_tracking / a_converged``).

**Certificate.** The gain ``K = ỸQ̃⁻¹`` of the iterate is usable only if ``v`` strictly
satisfies every LMI of *this* step's data: the Cholesky pivots of ``F_i(v) + margin·I``
(i.e. without the margin of the solver's basis) are all positive and everything is
finite (Sylvester's criterion: exactly positive definiteness). Otherwise the engine
keeps the last certified gain (Theorem 2) and counts the step. A full primal step
(``α_p = 1``) gives ``F(v) = S ≻ 0``: certified by construction.

**State.** The primal point is carried in the caller's units (as ``WarmStart``), so it
survives a change of the state scale ``s`` and of ``umax``; ``S`` and ``Z`` are carried in
the normalised coordinates of scale ``s`` and mapped by the congruence of a scale change
(``T = diag(t)``, ``t = ρ = s_old/s_new`` on the rows whose diagonal depends on ``v``):
``S' = T S T`` and ``Z' = ρ² T⁻¹ Z T⁻¹`` (then ``F'(v') − S' = T(F(v) − S)T``).
An iterate whose factorisations fail or that becomes non-finite is marked invalid; the
engine then re-solves that channel to convergence (``solve``) and restarts from there.
"""
from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _jax_basis
from . import _jax_ipm as ipm
from . import _kernel
from ._jax_api import (WarmStart, _dep_rows, _normalised_point, _rescale_dual_by,
                       _scales_of)
from ._jax_implicit import check_tangent, implicit_point
from ._jax_linalg import cholesky, pd_verdict, spd_solve, tril_inverse
from ._jax_problem import (JaxProblem, affine_blocks, barrier_parameter, evaluate,
                           structure, unpack, normalise)
from ._scaling import X_FLOOR


class TrackConfig(NamedTuple):
    """Static settings of the path-following step (hashable).

    Attributes:
        iterations: Newton steps per control step.
        gap_target: relative duality gap ``Σ tr(SZ)/ã`` each step aims at.
        step_frac: fraction of the step to the boundary of ``S ≻ 0`` (``Z ≻ 0``) taken.
        bisect: bisection steps of the step-length search (``_jax_ipm._max_step``).
        margin: each LMI is imposed as ``F ⪰ margin·I`` in the solver (as in ``solve``);
            the certificate tests ``F ≻ 0`` itself.
        x_floor: floor on the state scale ``s``.
        unroll: the small factorisations as Python loops over the static size.
        recentre: Newton steps on the same data after a restart (``from_warm``): a
            solve's kept iterate is primal feasible but may sit far below the gap
            target, close to the boundary, where the next step's data push it out.
        min_step: the iterate is *on the path* when the primal and dual step lengths
            of its last Newton step are both at least this: the step reached (most of)
            its target. A shorter step means the data moved farther than one Newton
            step can follow (the opening transient); the engine then re-solves.
        kernel: who runs the Newton steps: ``"jax"`` (the pure-JAX step, any backend),
            ``"ffi"`` (the C++ CPU kernel of ``lmi._kernel``; an error if it cannot be
            built) or ``"auto"`` (the kernel when the default backend is the CPU and the
            kernel is available, else JAX). Both compute the same step to rounding; the
            derivative (``jax.jvp``) is always the JAX step's.
        threads: the kernel's threads (0: as many as XLA's intra-op pool).
        tangent: what ``jax.jvp`` differentiates: ``"implicit"`` (the iterate as the
            central point of this step's data, :mod:`hmc_jax.lmi._jax_implicit`; the
            carried state and the Newton steps see no tangent, so neither the kernel
            nor the steps are differentiated) or ``"iterations"`` (the Newton steps
            themselves, from the carried iterate).
    """

    iterations: int = 1
    gap_target: float = 1e-3
    step_frac: float = 0.95
    bisect: int = 3
    margin: float = 1e-7
    x_floor: float = X_FLOOR
    unroll: bool = True
    recentre: int = 4
    min_step: float = 0.5
    kernel: str = "auto"
    threads: int = 0
    tangent: str = "implicit"


class TrackState(NamedTuple):
    """The carried iterate of one channel (a PyTree; batch axes lead every field)."""

    Q: Any  # (n, n) caller's units
    Y: Any  # (m, n)
    a: Any  # ()
    X0: Any  # (m, m) Kothare's X₀; zeros without an input bound
    S: Any  # tuple over LMI groups of (nb, k, k), normalised at scale s
    Z: Any  # tuple over LMI groups of (nb, k, k), normalised at scale s
    s: Any  # () state scale of S, Z
    valid: Any  # () bool; False: the engine re-solves to convergence first


class TrackResult(NamedTuple):
    """One path-following step in the caller's units (batch axes lead every field)."""

    K: Any  # (m, n) gain of the iterate (use it only if ``certified``)
    Q: Any  # (n, n)
    Y: Any  # (m, n)
    a: Any  # () bound a of the iterate
    X0: Any  # (m, m)
    certified: Any  # () bool: every LMI of this step strictly satisfied at the iterate
    rel_gap: Any  # () Σ tr(SZ)/ã after the step
    rel_p: Any  # () ‖F(v) − S‖_F/(1 + ‖F₀‖_F) after the step (0 after a full step)
    healthy: Any  # () bool: factorisations succeeded and everything is finite
    steps: Any  # (2,) the last primal and dual step lengths (diagnostics)
    on_path: Any  # () bool: healthy and both last step lengths ≥ ``min_step``


def _rescaled(groups, S, Z, rho):
    """``S``, ``Z`` stored at scale ``s_old`` in the coordinates of ``s_new``
    (``ρ = s_old/s_new``): ``S' = T S T``, ``Z' = ρ² T⁻¹ Z T⁻¹`` (module docstring)."""
    return _rescaled_dep(_dep_rows(groups), S, Z, rho)


def _dep_flat(vals, fp):
    """``_jax_api._dep_rows`` on the flat basis: per group (nb, k), whether the
    diagonal entry depends on ``v`` (some basis value there is nonzero)."""
    nzv = jnp.concatenate([vals != 0.0, jnp.zeros(1, bool)])
    flags = jnp.any(nzv[fp.diag_of], axis=1)
    out, o = [], 0
    for (sh0, _) in fp.shapes:
        n = sh0[0] * sh0[1]
        out.append(flags[o:o + n].reshape(sh0[:2]))
        o += n
    return out


def _kernel_iterate(F0f, vals, fp, v, S, Z, healthy, count, a_index, config):
    """:func:`_checked_jax` in the CPU kernel; S, Z as tuples of groups in and out."""
    static = _Static(fp.shapes, fp.sizes, fp.nz, count, a_index, config)
    v, S2, Z2, healthy, steps, pivots, gap, rp2 = _ffi_wrapped(
        F0f, vals, v, _kernel.flatten_blocks(S), _kernel.flatten_blocks(Z), healthy, static)
    return (v, _kernel.unflatten_blocks(S2, S), _kernel.unflatten_blocks(Z2, Z), healthy,
            steps, pivots, gap, rp2)


def _rescaled_dep(dep, S, Z, rho):
    """:func:`_rescaled` with the rows whose diagonal depends on ``v`` given (per group
    (nb, k) booleans: ``_jax_api._dep_rows``, from dense groups or the flat basis)."""
    ts = _scales_of(dep, rho)
    S = tuple(t[..., :, None] * Si * t[..., None, :] for Si, t in zip(S, ts))
    return S, _rescale_dual_by(Z, ts, rho)


def _x0(st, problem, X):
    """Normalised ``X̃ = diag(1/umax) X₀ diag(1/umax)`` → ``X₀``."""
    if not st.has_umax:
        return jnp.zeros((st.m, st.m))
    return problem.umax[:, None] * X * problem.umax[None, :]


def _group_shapes(st, data, margin):
    groups, _ = affine_blocks(st, data, margin)
    return [g.F0.shape for g in groups]


def init(problem: JaxProblem, config: TrackConfig = TrackConfig()) -> TrackState:
    """An invalid (empty) state for problems shaped like ``problem`` (one instance)."""
    st = structure(problem)
    data, _, _ = normalise(problem, config.x_floor)
    shapes = _group_shapes(st, data, config.margin)
    f = jnp.float64
    eye = tuple(jnp.broadcast_to(jnp.eye(sh[-1], dtype=f), sh) for sh in shapes)
    return TrackState(Q=jnp.zeros((st.n, st.n), f), Y=jnp.zeros((st.m, st.n), f),
                      a=jnp.zeros((), f), X0=jnp.zeros((st.m, st.m), f), S=eye, Z=eye,
                      s=jnp.ones((), f), valid=jnp.asarray(False))


def from_warm(problem: JaxProblem, warm: WarmStart,
              config: TrackConfig = TrackConfig()) -> TrackState:
    """The state at a converged solve's kept iterate (``solve``'s ``warm_next``).

    ``S = F(v)`` at this step's data (the kept iterate is primal feasible, so ``S ≻ 0``);
    ``Z`` the solve's dual blocks mapped to this step's scale. Valid only if ``S`` and
    ``Z`` factor and everything is finite.
    """
    st = structure(problem)
    data, s, w = normalise(problem, config.x_floor)
    v = _normalised_point(st, problem, warm.Q, warm.Y, warm.a, warm.X0, s, w)
    rho = jnp.where(warm.s > 0, warm.s, s) / s
    kern = config.recentre > 0 and use_kernel(config)
    if kern:
        F0f, vals, fp = _jax_basis.gather_flat(st, data, config.margin)
        like = tuple(jnp.zeros(sh0) for sh0, _ in fp.shapes)
        S = _kernel.unflatten_blocks(F0f.at[fp.nz_t].add(vals * v[fp.nz_j]), like)  # F(v)
        _, Z = _rescaled_dep(_dep_flat(vals, fp), like, warm.Z, rho)
    else:
        groups, _ = affine_blocks(st, data, config.margin)
        S = evaluate(groups, v)
        _, Z = _rescaled(groups, (), warm.Z, rho)
    ok = warm.valid & jnp.all(jnp.isfinite(v))
    for X in S + Z:
        ok = ok & jnp.all(pd_verdict(jnp.where(jnp.isfinite(X), X, -1.0)))
    if kern:
        v, S, Z, ok = _kernel_iterate(F0f, vals, fp, v, S, Z, ok, config.recentre,
                                      st.a_index, config)[:4]
    else:
        v, S, Z, ok = _checked_jax(groups, v, S, Z, ok, config.recentre, st.a_index,
                                   config)[:4]
    Qn, Yn, an, Xn = unpack(st, v)
    return TrackState(Q=s**2 * Qn, Y=s**2 * Yn, a=w**2 * s**2 * an, X0=_x0(st, problem, Xn),
                      S=S, Z=Z, s=s, valid=ok)


def _newton(groups, v, S, Z, nu: int, a_index: int, config: TrackConfig):
    """One HKM Newton step towards ``S Z = μ_t I`` on this step's data."""
    u = config.unroll
    c = ipm._e(v.shape[0], a_index, v.dtype)
    Rp = tuple(Fi - Si for Fi, Si in zip(ipm._ev(groups, v), S))
    fac, okS = ipm._inv_factors(S, u)
    LiS = [f[0] for f in fac]
    Sinv = [f[1] for f in fac]
    LZ = [cholesky(Zi, u) for Zi in Z]
    okZ = jnp.all(jnp.stack([jnp.all(o) for _, o in LZ]))
    LiZ = [tril_inverse(L, u) for L, _ in LZ]
    solve, okM = ipm._chol_solver(ipm._schur(groups, LiS, Z), u)
    mu_t = config.gap_target * jnp.abs(v[a_index]) / nu
    rhs = (mu_t * ipm._adj(groups, Sinv) - c
           - ipm._adj(groups, tuple(Si @ R @ Zi for Si, R, Zi in zip(Sinv, Rp, Z))))
    dv = solve(rhs)
    dS = tuple(A + R for A, R in zip(ipm._lin(groups, dv), Rp))
    dZ = tuple(ipm._sym(mu_t * Si - Zi - Si @ dSi @ Zi) for Si, Zi, dSi in zip(Sinv, Z, dS))
    ap = ipm._max_step(LiS, dS, config.step_frac, config.bisect, u)
    ad = ipm._max_step(LiZ, dZ, config.step_frac, config.bisect, u)
    healthy = okS & okZ & okM & jnp.all(jnp.isfinite(dv)) & jnp.isfinite(ap) & jnp.isfinite(ad)
    ap = jnp.where(healthy, ap, 0.0)
    ad = jnp.where(healthy, ad, 0.0)
    v = v + ap * dv
    S = tuple(Si + ap * d for Si, d in zip(S, dS))
    Z = tuple(ipm._sym(Zi + ad * d) for Zi, d in zip(Z, dZ))
    return v, S, Z, healthy, jnp.stack([ap, ad])


def use_kernel(config: TrackConfig) -> bool:
    """Whether ``config`` runs the Newton steps in the CPU kernel (decided at trace time)."""
    return _kernel.use(config.kernel, "TrackConfig.kernel")


def _checked_jax(groups, v, S, Z, healthy, count: int, a_index: int, config: TrackConfig):
    """``count`` Newton steps on the same data (:func:`_iterate_jax`), then the check at
    the final point: ``(v, S, Z, healthy, steps, pivots, gap, rp2)`` with ``pivots``
    whether every ``F_i(v) + margin·I`` has positive Cholesky pivots (the certificate's
    decision), ``gap = Σ tr(S Z)`` and ``rp2 = ‖F(v) − S‖²_F``. The kernel
    (:func:`_ffi_wrapped`) computes the same tuple."""
    v, S, Z, healthy, steps = _iterate_jax(groups, v, S, Z, healthy, count, a_index, config)
    F = evaluate(groups, v)
    pivots = jnp.asarray(True)
    for Fi in F:  # F_i(v) + margin·I: the LMI itself, without the solver's margin
        eye = jnp.eye(Fi.shape[-1], dtype=Fi.dtype)
        pivots = pivots & jnp.all(pd_verdict(Fi + config.margin * eye))
    rp2 = sum(jnp.sum((Fi - Si) ** 2) for Fi, Si in zip(F, S))
    return v, S, Z, healthy, steps, pivots, ipm._tr(S, Z), rp2


class _Static(NamedTuple):
    """The non-differentiable arguments of the kernel call (hashable)."""

    shapes: Any
    sizes: tuple
    nz: tuple  # the basis' structural nonzeros j·T + t (``_jax_basis.FlatPlan``)
    count: int
    a_index: int
    config: TrackConfig


def _jax_on_flat(F0, vals, v, S, Z, healthy, static):
    """:func:`_checked_jax` on the kernel's flat layout (the kernel's JVP reference)."""
    Fz = _kernel.dense_basis(vals, static.nz, v.shape[-1], F0.shape[-1])
    groups = _kernel.groups_of_flat(F0, Fz, static.shapes)
    like = tuple(jnp.zeros(s0) for s0, _ in static.shapes)
    v, S, Z, ok, steps, piv, gap, rp2 = _checked_jax(
        groups, v, _kernel.unflatten_blocks(S, like), _kernel.unflatten_blocks(Z, like),
        healthy, static.count, static.a_index, static.config)
    return v, _kernel.flatten_blocks(S), _kernel.flatten_blocks(Z), ok, steps, piv, gap, rp2


@partial(jax.custom_jvp, nondiff_argnums=(6,))
def _ffi_wrapped(F0, vals, v, S, Z, healthy, static):
    """The kernel: ``_checked_jax``'s tuple from the flat F0, the basis values at
    ``static.nz``, the point and the flat S, Z blocks."""
    _kernel.require()  # builds and registers the target before any lowering
    cfg = static.config
    f, i = v.dtype, jnp.int32
    out = (jax.ShapeDtypeStruct(v.shape, f), jax.ShapeDtypeStruct(S.shape, f),
           jax.ShapeDtypeStruct(Z.shape, f), jax.ShapeDtypeStruct((), i),
           jax.ShapeDtypeStruct((2,), f), jax.ShapeDtypeStruct((), i),
           jax.ShapeDtypeStruct((), f), jax.ShapeDtypeStruct((), f))
    v, S, Z, ok, steps, piv, gap, rp2 = jax.ffi.ffi_call(
        _kernel.TARGET, out, vmap_method="broadcast_all")(
        F0, vals, v, S, Z, healthy.astype(i), sizes=np.asarray(static.sizes, np.int64),
        nz_j=np.asarray(static.nz, np.int64) // F0.shape[-1],
        nz_t=np.asarray(static.nz, np.int64) % F0.shape[-1],
        count=np.int64(static.count), a_index=np.int64(static.a_index),
        bisect=np.int64(cfg.bisect), gap_target=np.float64(cfg.gap_target),
        step_frac=np.float64(cfg.step_frac), margin=np.float64(cfg.margin),
        threads=np.int64(cfg.threads))
    return v, S, Z, ok != 0, steps, piv != 0, gap, rp2


@_ffi_wrapped.defjvp
def _ffi_wrapped_jvp(static, primals, tangents):
    # the derivative is the pure-JAX step's (primal and tangent from the same program,
    # so they are consistent with each other; the kernel's primal agrees to rounding)
    return jax.jvp(lambda *p: _jax_on_flat(*p, static), primals, tangents)


def _iterate_jax(groups, v, S, Z, healthy, count: int, a_index: int, config: TrackConfig):
    """``count`` Newton steps in a ``lax.fori_loop`` (one copy of the step in the graph)."""
    nu = barrier_parameter(groups)

    def body(_, c):
        v, S, Z, ok, _ = c
        v, S, Z, ok_i, steps = _newton(groups, v, S, Z, nu, a_index, config)
        return v, S, Z, ok & ok_i, steps

    init = (v, S, Z, healthy, jnp.zeros(2, v.dtype))
    return jax.lax.fori_loop(0, count, body, init) if count > 0 else init


def step(problem: JaxProblem, state: TrackState, config: TrackConfig = TrackConfig()):
    """``config.iterations`` Newton steps on ``problem`` from ``state``; pure, jittable.

    Returns ``(result, next_state)``. ``next_state.valid`` is False when a step was not
    healthy (a factorisation failed or a value became non-finite): the iterate is then
    not moved, and the caller re-solves from scratch.
    """
    check_tangent(config.tangent, "TrackConfig.tangent")
    implicit = config.tangent == "implicit"
    # implicit: the carried state and the Newton steps see no tangent (the kernel is
    # not differentiated); the iterate's tangent is added after (_jax_implicit)
    cut = jax.lax.stop_gradient if implicit else (lambda t: t)
    st = structure(problem)
    data, s, w = normalise(problem, config.x_floor)
    state = cut(state)
    v = cut(_normalised_point(st, problem, state.Q, state.Y, state.a, state.X0, s, w))
    healthy = state.valid & jnp.all(jnp.isfinite(v))
    rho = cut(state.s / s)
    if config.iterations > 0 and use_kernel(config):
        # the basis gathered straight into the kernel's flat layout (no dense groups,
        # no transpose or concatenate: docs/engine.md, "The CPU kernel")
        F0f, vals, fp = _jax_basis.gather_flat(st, data, config.margin)
        F0f, vals = cut((F0f, vals))
        S, Z = _rescaled_dep(_dep_flat(vals, fp), state.S, state.Z, rho)
        v, S, Z, healthy, steps, pivots, gap, rp2 = _kernel_iterate(
            F0f, vals, fp, v, S, Z, healthy, config.iterations, st.a_index, config)
        f0 = jnp.sqrt(jnp.sum(F0f ** 2))
    else:
        groups, _ = affine_blocks(st, data, config.margin)
        g_run = cut(groups)
        S, Z = _rescaled(g_run, state.S, state.Z, rho)
        v, S, Z, healthy, steps, pivots, gap, rp2 = _checked_jax(
            g_run, v, S, Z, healthy, config.iterations, st.a_index, config)
        f0 = jnp.sqrt(sum(jnp.sum(g.F0 ** 2) for g in g_run))
    if implicit:
        v = implicit_point(st, config.margin, st.a_index, config.unroll, config.gap_target,
                           data, v, S, Z)
    Qn, Yn, an, Xn = unpack(st, v)
    K, okK = spd_solve(Qn, Yn, config.unroll)
    certified = healthy & pivots & okK & jnp.all(jnp.isfinite(K))
    rel_p = jnp.sqrt(rp2) / (1.0 + f0)
    Q, Y, a, X0 = s**2 * Qn, s**2 * Yn, w**2 * s**2 * an, _x0(st, problem, Xn)
    nxt = TrackState(Q=Q, Y=Y, a=a, X0=X0, S=S, Z=Z, s=s, valid=healthy)
    res = TrackResult(K=K, Q=Q, Y=Y, a=a, X0=X0, certified=certified,
                      rel_gap=gap / jnp.maximum(jnp.abs(an), 1e-300), rel_p=rel_p,
                      healthy=healthy, steps=steps,
                      on_path=healthy & (jnp.min(steps) >= config.min_step))
    return res, nxt
