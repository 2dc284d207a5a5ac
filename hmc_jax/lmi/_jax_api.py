"""The JAX backend's pure solve: one robust MPC LMI step, jittable and vmappable.

``solve(problem, warm, config) -> (result, warm_next)`` is the engine's interface: one
instance, no Python branching on values, no host callbacks and no LAPACK (plain-jnp
linear algebra, ``_jax_linalg``), so it runs under ``jax.jit``, ``jax.vmap`` and
``lax.scan`` and, unchanged, on a GPU. ``warm_init(problem)`` makes the empty warm start.

Steps: normalise (``_jax_problem.normalise``: the cvxpy backend's scalings), map the
warm start into the new normalisation, build the affine basis of every LMI from
``lmi_blocks``, run the interior-point method (``_jax_ipm``), check the eigenvalue
certificate at the returned point (Cholesky pivots of every LMI decide it, plain-jnp Jacobi
eigenvalues are reported; normalised coordinates, no margin)
and map the point back to the caller's units.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _jax_basis, _jax_ipm
from ._jax_implicit import check_tangent, implicit_point
from ._jax_ipm import IPMConfig
from ._jax_linalg import min_eig, pd_verdict, spd_solve
from ._jax_problem import (
    JaxProblem,
    affine_blocks,
    barrier_parameter,
    block_matrices,
    normalise,
    pack,
    structure,
    unpack,
)
from ._result import CERTIFIED, INFEASIBLE, SOLVER_ERROR, STATUSES, UNCERTIFIED
from ._scaling import X_FLOOR

#: Integer status codes of the JAX backend: ``STATUSES[code]`` is the status string.
STATUS_CODES = {name: i for i, name in enumerate(STATUSES)}
CERTIFIED_CODE = STATUS_CODES[CERTIFIED]
INFEASIBLE_CODE = STATUS_CODES[INFEASIBLE]
UNCERTIFIED_CODE = STATUS_CODES[UNCERTIFIED]
SOLVER_ERROR_CODE = STATUS_CODES[SOLVER_ERROR]


class JaxConfig(NamedTuple):
    """Static settings of the JAX backend (hashable).

    ``ipm``: the interior-point settings (:class:`IPMConfig`: iteration budget, margin,
    tolerances, loop kind). ``x_floor``: floor on the state scale ``s``. ``tangent``:
    what ``jax.jvp`` differentiates, ``"implicit"`` (the returned point as a function
    of this step's data, by the implicit function theorem on the central path,
    :mod:`hmc_jax.lmi._jax_implicit`; the iterations see no tangent) or
    ``"iterations"`` (through every interior-point iteration and the warm start).
    """

    ipm: IPMConfig = IPMConfig()
    x_floor: float = X_FLOOR
    tangent: str = "implicit"


class WarmStart(NamedTuple):
    """What one solve hands to the next (a PyTree; batch axes lead every field).

    The primal point is in the caller's units, so it survives a change of the state
    normalisation (``Q̃ = Q/s², Ỹ = Y/s², ã = a/(w²s²), X̃ = diag(1/umax)X₀diag(1/umax)``);
    the dual blocks ``Z`` are in the normalised coordinates of scale ``s``.
    """

    Q: Any  # (n, n)
    Y: Any  # (m, n)
    a: Any  # ()
    X0: Any  # (m, m) Kothare's X (|u_i| ≤ sqrt(X0_ii)); zeros without an input bound
    Z: Any  # tuple over LMI groups of (nb, k, k)
    s: Any  # () state scale of Z
    valid: Any  # () bool; False: the next solve starts cold


class JaxLMIResult(NamedTuple):
    """One solve in the caller's units (a PyTree; batch axes lead every field).

    ``status`` is an int code into ``STATUSES`` (``status_name`` gives the strings):
    ``certified`` only if every LMI matrix and ``Q̃`` at the returned point is positive
    definite, decided by their Cholesky pivots (normalised coordinates, no margin:
    congruence preserves inertia, so this is positive definiteness of the paper's
    matrices); ``min_eig`` reports the smallest Jacobi eigenvalue of the same matrices
    (the tests check that the two agree, and numpy's ``eigvalsh`` on each). ``infeasible``: no strictly feasible point was reached within the budget
    (or a Farkas certificate was found); then ``K, a, Q, Y`` are NaN.
    """

    K: Any  # (m, n) gain, u = K x
    a: Any  # () bound a (Σ zᵀz ≤ a)
    Q: Any  # (n, n)
    Y: Any  # (m, n)
    X0: Any  # (m, m) Kothare's X (|u_i| ≤ sqrt(X0_ii)); zeros without an input bound
    status: Any  # () int32 code into STATUSES
    min_eig: Any  # () smallest eigenvalue over all LMIs and Q̃ at the returned point
    converged: Any  # () bool: gap and residual tolerances met
    rel_gap: Any  # () Σ tr(SZ)/ã: bounds (ã − ã*)/ã once dual feasible
    iterations: Any  # () int: interior-point iterations
    scale: Any  # (2,) (s, w)
    warm: WarmStart  # hand to the next solve

    @property
    def status_name(self):
        """The status strings (numpy array of ``str``, or one ``str``)."""
        names = status_names(self.status)
        return names if np.ndim(self.status) else str(names)

    @property
    def certified(self):
        return self.status == CERTIFIED_CODE


def status_names(codes):
    """Status strings for int codes (an object array, or one ``str`` for a scalar)."""
    return np.asarray(STATUSES, dtype=object)[np.asarray(codes)]


def _group_shapes(problem: JaxProblem):
    st = structure(problem)
    spec = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a), jnp.float64),
                                  problem)

    def groups(p):
        return affine_blocks(st, normalise(p)[0], 0.0)[0]

    return [g.F0.shape for g in jax.eval_shape(groups, spec)]


def warm_init(problem: JaxProblem) -> WarmStart:
    """An empty warm start (``valid=False``) for problems shaped like ``problem``.

    Only the shapes of one instance are read (no batch axes).
    """
    st = structure(problem)
    f = jnp.float64
    return WarmStart(
        Q=jnp.zeros((st.n, st.n), f), Y=jnp.zeros((st.m, st.n), f), a=jnp.zeros((), f),
        X0=jnp.zeros((st.m, st.m), f), Z=tuple(jnp.zeros(sh, f) for sh in _group_shapes(problem)),
        s=jnp.zeros((), f), valid=jnp.asarray(False),
    )


def certificate_jax(st, data, v, sweeps: int):
    """Smallest eigenvalue of every LMI matrix (no margin) and of ``Q̃`` at ``v``.

    Returns ``(names, eigs)``: the static names (``lmi_blocks`` order, then ``"Q"``)
    and their smallest eigenvalues (plain-jnp Jacobi), the twin of
    ``_result.certificate``.
    """
    mats = block_matrices(st, data, v)
    mats["Q"] = unpack(st, v)[0]
    names = list(mats)
    eig = {}
    for k in sorted({M.shape[-1] for M in mats.values()}):
        keys = [nm for nm in names if mats[nm].shape[-1] == k]
        eig.update(zip(keys, min_eig(jnp.stack([mats[nm] for nm in keys]), sweeps)))
    return names, jnp.stack([eig[nm] for nm in names])


def _pivots_pd(st, data, v):
    """Every LMI matrix (no margin) and ``Q̃`` at ``v`` has positive Cholesky pivots
    (``pd_verdict``: the loop form, so the verdict is not recomputed in its consumers)."""
    mats = block_matrices(st, data, v)
    mats["Q"] = unpack(st, v)[0]
    ok = jnp.all(jnp.isfinite(v))
    for M in mats.values():
        ok = ok & jnp.all(pd_verdict(jnp.where(jnp.isfinite(M), M, -1.0)))
    return ok


def still_feasible(problem: JaxProblem, Q, Y, a, X0, config: JaxConfig = JaxConfig()):
    """Whether a point ``(Q, Y, a, X₀)`` (caller's units) strictly satisfies every LMI of
    ``problem``: the test of a cached solution against the current step's data.

    Each LMI matrix (and ``Q̃``) at the point, in ``problem``'s normalisation, must have a
    full set of positive Cholesky pivots (plain jnp): by Sylvester's criterion this is
    exactly positive definiteness, the same inertia the eigenvalue certificate tests,
    at a fraction of its cost. It covers the state leaving the invariant ellipsoid (the
    ``h2`` LMI is ``xᵀQ⁻¹x ≤ 1 − γ²dmax/a``), a tighter input bound (``input_bound``:
    ``X₀_ii ≤ umax_i²``) and a changed model (``dissipation``, ``output``). Jittable
    and vmappable; ``False`` for non-finite input.
    """
    st = structure(problem)
    data, s, w = normalise(problem, config.x_floor)
    v = _normalised_point(st, problem, Q, Y, a, X0, s, w)
    return _pivots_pd(st, data, v)


def _normalised_point(st, prob: JaxProblem, Q, Y, a, X0, s, w):
    """The decision vector ``v`` of a caller-units point in the normalisation ``(s, w)``:
    ``Q̃ = Q/s², Ỹ = Y/s², ã = a/(w²s²), X̃ = diag(1/umax) X₀ diag(1/umax)``."""
    X = None
    if st.has_umax:
        iu = 1.0 / prob.umax
        X = iu[:, None] * X0 * iu[None, :]
    return pack(st, Q / s**2, Y / s**2, a / (w**2 * s**2), X)


def _warm_point(st, prob: JaxProblem, warm: WarmStart, s, w):
    """The warm start in the new normalisation, and whether it is usable."""
    v = _normalised_point(st, prob, warm.Q, warm.Y, warm.a, warm.X0, s, w)
    ok = warm.valid & jnp.all(jnp.isfinite(v))
    return jnp.where(ok, v, 0.0), ok


def _dep_rows(groups):
    """Per group (nb, k): the rows whose diagonal depends on ``v`` (``Q``, ``a``)."""
    return [jnp.any(jnp.diagonal(g.Fz, axis1=-2, axis2=-1) != 0.0, axis=1) for g in groups]


def _scales_of(dep, rho):
    """The congruence scale ``t`` of a state-scale change ``ρ``: ``ρ`` on the rows of
    ``dep``, ``1`` on the constant ones."""
    return [jnp.where(d, rho, 1.0) for d in dep]


def _dep_scale(groups, rho):
    """Per group the congruence scale ``t`` (nb, k) of a state-scale change ``ρ``: ``ρ`` on
    the rows whose diagonal depends on ``v``, ``1`` on the constant ones."""
    return _scales_of(_dep_rows(groups), rho)


def _rescale_dual_by(Z, ts, rho):
    """``Z' = ρ² T⁻¹ Z T⁻¹`` with ``T = diag(t)`` per group (:func:`_rescale_dual`)."""
    return tuple(rho**2 * Zi / (t[..., :, None] * t[..., None, :]) for Zi, t in zip(Z, ts))


def _rescale_dual(groups, Z, rho):
    """Dual blocks stored at state scale ``s_old`` mapped to ``s_new`` (``ρ = s_old/s_new``).

    A change of the state scale alone maps every LMI by a congruence ``T = diag(t)``,
    ``t_k = ρ`` on the rows whose diagonal depends on ``v`` (``Q``, ``a``) and ``1`` on
    the constant ones (the ``1`` of the H2, input and output LMIs), while ``ã`` scales
    by ``ρ²`` (``_scaling.py``, step 3). ``Z' = ρ² T⁻¹ Z T⁻¹`` then satisfies
    ``𝒜'*(Z') = 𝒜*(Z)`` and ``S'Z' ~ ρ² SZ``: dual feasibility and centrality carry over.
    """
    return _rescale_dual_by(Z, _dep_scale(groups, rho), rho)


def solve(problem: JaxProblem, warm: WarmStart, config: JaxConfig = JaxConfig()):
    """Solve one instance; pure and jittable with ``config`` static.

    Returns ``(result, warm_next)`` (``result.warm`` is ``warm_next``). ``warm_next``
    is the iterate kept by the method for warm starts (``_jax_ipm``: near the central
    path, not the final nearly-boundary point), or the last iterate when the budget ran
    out before a feasible point was reached (so a small per-step budget still makes
    progress over successive steps); after a Farkas certificate of infeasibility the
    incoming ``warm`` is passed on unchanged.
    """
    ic = config.ipm
    check_tangent(config.tangent, "JaxConfig.tangent")
    implicit = config.tangent == "implicit"
    st = structure(problem)
    data, s, w = normalise(problem, config.x_floor)
    groups, _ = affine_blocks(st, data, ic.margin)
    nu = barrier_parameter(groups)
    v0, is_warm = _warm_point(st, problem, warm, s, w)
    Z0 = _rescale_dual(groups, warm.Z, jnp.where(is_warm, warm.s, s) / s)
    Z_ok = is_warm & jnp.all(jnp.stack([jnp.all(jnp.isfinite(Zi)) for Zi in Z0]))
    # implicit: the iterations run on values without tangents (no derivative of the
    # solver's path is formed); the point's tangent is added after (_jax_implicit)
    cut = jax.lax.stop_gradient if implicit else (lambda t: t)
    g_run = cut(groups)
    v0, Z0 = cut((v0, Z0))
    state = _jax_ipm.run(
        g_run, _jax_ipm.init_state(g_run, v0, is_warm, Z0, Z_ok, ic, st.a_index),
        ic, nu, st.a_index, plan=_jax_basis.flat_plan(st))

    v = state.v
    if implicit:
        v = implicit_point(st, ic.margin, st.a_index, ic.unroll, 0.0, data, v, state.S,
                           state.Z)
    # implicit: the diagnostics (residuals, certificate eigenvalues, pivots) see no
    # tangent either: their derivatives are no one's, and tracing the JVP of the Jacobi
    # sweeps cost the derivative program more than its whole implicit rule (issue 30)
    groups_d, data_d, v_d = cut((groups, data, v))
    _, _, _, rel_p, _, rel_gap = _jax_ipm.residuals(groups_d, state, st.a_index)
    found = rel_p <= 10.0 * ic.feas_tol  # R_p ≈ 0: F(v) = S ≻ 0
    # The certificate decision: Cholesky pivots of every LMI matrix (no margin) and of
    # Q̃ (Sylvester: exactly positive definiteness). The Jacobi eigenvalues are only
    # reported (``min_eig``); where nobody reads them (the engine) XLA drops them.
    _, eigs = certificate_jax(st, data_d, v_d, ic.jacobi_sweeps)
    lam = jnp.min(eigs)
    pd = _pivots_pd(st, data_d, v_d)
    Qn, Yn, an, Xn = unpack(st, v)
    K, okK = spd_solve(Qn, Yn, ic.unroll)  # rows of K = Ỹ Q̃⁻¹ (Q̃ symmetric)
    finite = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(K))
    status = jnp.where(
        found & finite & okK & pd, CERTIFIED_CODE,
        jnp.where(~found, INFEASIBLE_CODE,
                  jnp.where(finite, UNCERTIFIED_CODE, SOLVER_ERROR_CODE))).astype(jnp.int32)

    vw = jnp.where(state.snap_ok, state.snap_v, v)
    Zw = tuple(jnp.where(state.snap_ok, a, b) for a, b in zip(state.snap_Z, state.Z))
    Qw, Yw, aw, Xw = unpack(st, vw)

    def x0(X):  # normalised X̃ = diag(1/umax) X₀ diag(1/umax) → X₀
        if not st.has_umax:
            return jnp.zeros((st.m, st.m))
        return problem.umax[:, None] * X * problem.umax[None, :]

    X0 = x0(Xw)
    fresh = WarmStart(Q=s**2 * Qw, Y=s**2 * Yw, a=w**2 * s**2 * aw, X0=X0, Z=Zw, s=s,
                      valid=jnp.asarray(True))
    # keep the new point if it is feasible, or if the budget ran out on the way there
    # (the next solve continues from it); after a Farkas certificate pass the old one on
    keep = found | ~state.infeasible
    warm_next = jax.tree_util.tree_map(lambda a_, b_: jnp.where(keep, a_, b_), fresh,
                                       jax.tree_util.tree_map(jnp.asarray, warm))
    nan = lambda x: jnp.where(found, x, jnp.nan)  # noqa: E731
    result = JaxLMIResult(
        K=nan(K), a=nan(w**2 * s**2 * an), Q=nan(s**2 * Qn), Y=nan(s**2 * Yn), X0=nan(x0(Xn)),
        status=status, min_eig=lam, converged=state.converged & found,
        rel_gap=jnp.where(found, rel_gap, jnp.inf), iterations=state.it,
        scale=jnp.stack([s, w]), warm=warm_next,
    )
    return result, warm_next
