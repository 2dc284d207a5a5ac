"""Tests of the JAX backend of hmc_jax.lmi (``robust_gain(..., backend="jax")``).

References that do not go through the JAX code: numpy.linalg (Cholesky, triangular
inverse, eigenvalues), scipy's discrete Riccati solver (LQR gain), the cvxpy + Clarabel
backend on the paper's per-channel instances (benchmarks/crossval_lmi.py does the same
on 1,000), and an eigenvalue check with numpy.linalg.eigvalsh of the ``lmi_blocks``
matrices at every point the JAX backend certifies.

Compile time dominates: every distinct (structure, batch shape, config) compiles once
(~10 s with the default ``unroll=False``), so the tests share a few batches.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

import jax
import jax.numpy as jnp

from hmc_jax.models import tracking
from hmc_jax.errors import LMIInputError
from hmc_jax.lmi import (
    STATUS_CODES,
    IPMConfig,
    JaxConfig,
    JaxProblem,
    jax_solve,
    jax_warm_init,
    lmi_blocks,
    normalised_problem,
    robust_gain,
    status_names,
    symmetrise,
)
from hmc_jax.lmi import _jax_batch, _validate
from hmc_jax.lmi import _jax_linalg as la

DEG = np.pi / 180.0
T = 0.01
WX, WU, GAMMA, DMAX = 1000.0 * np.eye(3), np.array([[10.0]]), 1e5, 1e-4 * DEG**2
BD = np.array([[0.0], [0.0], [1.0]])
C_ROWS = np.asarray(tracking.constraint_rows(T))
G_RANGE = {"alpha": (2.2e-3, 2.6e-3), "beta": (3.3e-4, 4.6e-4), "phi": (3.3e-3, 4.2e-3)}
ANGLE = {"alpha": 8.0, "beta": 5.0, "phi": 30.0}  # angle bound − |command|, deg


def paper_instances(n: int, seed: int):
    """The case-4 channel problems over the dispersion ranges (as in crossval_lmi.py),
    with closed-loop-like states down to ‖x‖ = 1e-7; the last two are made infeasible
    (a large state and |u| ≤ 1e-3 deg)."""
    rng = np.random.default_rng(seed)
    names = list(G_RANGE)
    ch = [names[i % 3] for i in range(n)]
    f1 = rng.uniform(1.99, 2.01, n)
    f2 = 1.0 - f1 + rng.uniform(-0.01, 0.01, n)
    g = np.array([rng.uniform(*G_RANGE[c]) for c in ch])
    A, B, _ = (np.asarray(m) for m in tracking.augmented_system(f1, f2, g, T))
    umax = (30.0 - np.abs(rng.uniform(-5, 5, n))) * DEG
    ymax = np.array([[ANGLE[c], 60.0] for c in ch]) * DEG
    r = 10.0 ** rng.uniform(-7.0, np.log10(0.05), n)
    y = rng.normal(size=n)
    x = np.stack([0.5 * rng.normal(size=n), y * (1 - 5 * T * rng.normal(size=n)), y], -1)
    x = x / np.linalg.norm(x, axis=1, keepdims=True) * r[:, None]
    x[-2:] = x[-2:] / np.linalg.norm(x[-2:], axis=1, keepdims=True) * 0.05
    umax[-2:] = 1e-3 * DEG
    return A, B, x, umax, ymax


def paper_kw(umax, ymax):
    return dict(Bd=BD, gamma=GAMMA, dmax=DMAX, umax=umax, C=C_ROWS, ymax=ymax)


N_PAPER = 42


@pytest.fixture(scope="module")
def paper():
    """42 instances solved by both backends (one JAX compile for the whole module)."""
    A, B, x, umax, ymax = paper_instances(N_PAPER, seed=3)
    jres = robust_gain(A, B, x, WX, WU, backend="jax", **paper_kw(umax, ymax))
    cres = [robust_gain(A[i], B[i], x[i], WX, WU, **paper_kw(umax[i], ymax[i]))
            for i in range(N_PAPER)]
    return dict(A=A, B=B, x=x, umax=umax, ymax=ymax, jax=jres, cvx=cres)


# ------------------------------------------------------------------ plain-jnp linalg


def _spd(rng, batch, k, cond=1e8):
    U = np.linalg.qr(rng.normal(size=batch + (k, k)))[0]
    ev = np.logspace(0, -np.log10(cond), k) * rng.uniform(0.5, 2.0, batch + (1,))
    return np.einsum("...ij,...j,...kj->...ik", U, ev, U)


@pytest.mark.parametrize("unroll", [True, False])
@pytest.mark.parametrize("k", [1, 4, 11])
def test_cholesky_and_inverse_match_numpy(k, unroll):
    rng = np.random.default_rng(k)
    F = _spd(rng, (6,), k)
    L, ok = la.cholesky(jnp.asarray(F), unroll)
    Lref = np.linalg.cholesky(F)
    assert np.all(np.asarray(ok))
    np.testing.assert_allclose(np.asarray(L), Lref, rtol=0, atol=1e-12 * np.abs(Lref).max())
    Li = np.asarray(la.tril_inverse(L, unroll))
    np.testing.assert_allclose(Li @ Lref, np.broadcast_to(np.eye(k), F.shape), atol=1e-6)
    b = rng.normal(size=(6, k))
    xs, ok = la.spd_solve(jnp.asarray(F), jnp.asarray(b), unroll)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", F, np.asarray(xs)), b, atol=1e-6)
    # an indefinite matrix fails the pivot test (and only that one)
    G = F.copy()
    G[0] -= (np.linalg.eigvalsh(F[0])[0] + 1e-3) * np.eye(k)
    assert np.asarray(la.is_pd(jnp.asarray(G), unroll)).tolist() == [False] + [True] * 5
    assert not bool(la.cholesky(jnp.asarray(G), unroll)[1][0])


def test_jacobi_schedule_covers_every_pair():
    for k in (2, 4, 6, 12):
        perm, rounds = la._round_robin(k)
        labels, seen = np.arange(k), set()
        for _ in range(rounds):
            seen |= {frozenset(labels[2 * i: 2 * i + 2]) for i in range(k // 2)}
            labels = labels[perm]
        assert len(seen) == k * (k - 1) // 2


@pytest.mark.parametrize("k", [1, 3, 4, 5, 11, 12])
def test_eigvalsh_matches_numpy(k):
    """Symmetric indefinite and ill-conditioned PSD matrices: ≤ 1e-13·‖M‖ after the
    8 sweeps the certificate uses (6 sweeps leave ~5e-12·‖M‖ at condition 1e12)."""
    rng = np.random.default_rng(10 + k)
    M = rng.normal(size=(8, k, k))
    M = M + np.swapaxes(M, -1, -2)
    P = _spd(rng, (8,), k, cond=1e12)
    for X in (M, P):
        ev = np.asarray(la.eigvalsh(jnp.asarray(X), 8))
        ref = np.linalg.eigvalsh(X)
        scale = np.abs(ref).max(axis=-1, keepdims=True)
        assert np.all(np.abs(ev - ref) <= 1e-13 * scale)


# ------------------------------------------------------------------------- the solver


@pytest.mark.timeout(300)
def test_lqr_gain():
    """One vertex, no constraints, no disturbance: the LMI is the Schur form of the
    Riccati inequality (Kothare, Balakrishnan & Morari 1996), so K = −K_lqr.
    Reference: scipy.linalg.solve_discrete_are. Eight random 3-state systems plus the
    paper's α channel, in one batch. Solved with ``margin=0``: the default 1e-7 margin
    is a different (tightened) problem, whose gain differs from the LQR gain by 1.7e-4
    on the α channel (Clarabel with ACCURATE_SOLVER_OPTS gives the same 1.7e-4). At
    margin 0 and ``gap_tol=1e-10`` the JAX gain matches to 2e-8 there and to ≤ 1.5e-5
    on the random systems (K enters the objective at second order, test_lmi.py)."""
    Wx, Wu = np.diag([1.0, 2.0, 0.5]), np.array([[0.3]])
    As, Bs, xs = [], [], []
    for seed in range(8):
        r = np.random.default_rng(seed)
        As.append(r.normal(size=(3, 3)) * 1.1 / np.sqrt(3))
        Bs.append(r.normal(size=(3, 1)))
        xs.append(r.normal(size=3))
    A_alpha, B_alpha, _ = tracking.augmented_system(1.9968, -1.0032, 2.4e-3, T)
    As.append(np.asarray(A_alpha))
    Bs.append(np.asarray(B_alpha))
    xs.append(np.array([0.0, 3.0, 3.0]) * DEG)
    As, Bs, xs = map(np.array, (As, Bs, xs))
    res = robust_gain(As, Bs, xs, Wx, Wu, backend="jax", margin=0.0,
                      solver_opts={"gap_tol": 1e-10})
    assert np.all(np.asarray(res.status) == STATUS_CODES["certified"])
    for i in range(len(As)):
        P = sla.solve_discrete_are(As[i], Bs[i], Wx.T @ Wx, Wu.T @ Wu)
        Klqr = np.linalg.solve(Wu.T @ Wu + Bs[i].T @ P @ Bs[i], Bs[i].T @ P @ As[i])
        K = np.asarray(res.K[i])
        assert np.linalg.norm(K + Klqr) <= 1e-4 * np.linalg.norm(Klqr)
        cost = xs[i] @ P @ xs[i]
        assert abs(float(res.a[i]) - cost) <= 1e-8 * cost


def _numpy_min_eig(p, i, res):
    """Smallest eigenvalue of every lmi_blocks matrix at the JAX point, numpy only."""
    data, s, w = normalised_problem(p["A"][i], p["B"][i], p["x"][i], WX, WU,
                                    **paper_kw(p["umax"][i], p["ymax"][i]))
    Q, Y, a, X0 = (np.asarray(getattr(res, k)[i]) for k in ("Q", "Y", "a", "X0"))
    Xn = X0 / p["umax"][i] ** 2
    blocks = lmi_blocks(data, Q / s**2, Y / s**2, float(a) / (w * s) ** 2, Xn, np.block)
    eigs = [np.linalg.eigvalsh(symmetrise(M))[0] for M in blocks.values()]
    return min(eigs + [np.linalg.eigvalsh(Q / s**2)[0]])


@pytest.mark.timeout(300)
def test_agrees_with_cvxpy(paper):
    """Where Clarabel certifies (and reports "optimal"), a agrees to 1e-4 relative
    (measured ≤ 1e-6 on 1,000 instances). K agrees to 1e-3 wherever the objective
    determines it: the state-dependent share κ = 1 − γ²dmax/a ≥ 1e-2 (docs/lmi.md: for
    smaller κ the optimal face is flat in K and both solvers return different, equally
    good gains). Statuses agree except where Clarabel itself fails to decide."""
    jr = paper["jax"]
    jst = status_names(jr.status)
    cst = np.array([r.status for r in paper["cvx"]])
    raw = np.array([r.solver_status for r in paper["cvx"]])
    a_c = np.array([r.a for r in paper["cvx"]])
    K_c = np.array([r.K.ravel() for r in paper["cvx"]])
    # every certified JAX point passes an independent numpy eigenvalue check
    for i in np.where(jst == "certified")[0]:
        assert _numpy_min_eig(paper, i, jr) > 0.0
        assert float(jr.min_eig[i]) > 0.0
    # statuses: no disagreement on a problem Clarabel decides cleanly
    clean = (raw == "optimal") | (raw == "infeasible")
    assert np.all(jst[clean] == cst[clean])
    assert jst[-1] == jst[-2] == "infeasible"
    both = (jst == "certified") & (cst == "certified") & (raw == "optimal")
    assert both.sum() >= N_PAPER // 2
    ea = np.abs(np.asarray(jr.a)[both] - a_c[both]) / a_c[both]
    assert ea.max() <= 1e-4
    kappa = 1.0 - GAMMA**2 * DMAX / a_c
    det = both & (kappa >= 1e-2)
    assert det.sum() >= 5
    K_j = np.asarray(jr.K)[:, 0, :]
    eK = np.linalg.norm(K_j[det] - K_c[det], axis=1) / np.linalg.norm(K_c[det], axis=1)
    assert eK.max() <= 1e-3


def test_infeasible_is_never_certified(paper):
    """Forced infeasible instances come back "infeasible" with NaN gains, and no
    instance is labelled certified with a non-positive eigenvalue."""
    jr = paper["jax"]
    st = np.asarray(jr.status)
    assert np.all(st[-2:] == STATUS_CODES["infeasible"])
    assert np.all(np.isnan(np.asarray(jr.K)[-2:]))
    assert not np.any((st == STATUS_CODES["certified"]) & ~(np.asarray(jr.min_eig) > 0))


@pytest.mark.timeout(300)
def test_vmap_equals_single(paper):
    """A batch gives what the same instances give one by one (STYLE.md): the pure
    ``jax_solve``, jitted without vmap, on single instances."""
    jr = paper["jax"]
    solve1 = jax.jit(lambda p, w: jax_solve(p, w)[0])
    for i in (0, 7, N_PAPER - 1):
        prob, _ = _validate.validate(
            paper["A"][i], paper["B"][i], paper["x"][i], WX, WU, BD, GAMMA, DMAX,
            paper["umax"][i], C_ROWS, paper["ymax"][i])
        one = solve1(prob, jax_warm_init(prob))
        assert int(one.status) == int(jr.status[i])
        if int(one.status) == 0:
            assert abs(float(one.a) - float(jr.a[i])) <= 1e-9 * abs(float(jr.a[i]))
            np.testing.assert_allclose(np.asarray(one.K), np.asarray(jr.K[i]), rtol=1e-6)


@pytest.mark.timeout(300)
def test_warm_start_and_no_recompile(paper):
    """The next closed-loop state, warm-started: fewer iterations, the same answer as
    a cold solve of it, and no retrace for new values of the same shapes."""
    jr = paper["jax"]
    ok = np.asarray(jr.status) == 0
    K = np.nan_to_num(np.asarray(jr.K))
    Acl = paper["A"] + paper["B"] @ K
    x1 = np.einsum("bij,bj->bi", Acl, paper["x"])
    kw = paper_kw(paper["umax"], paper["ymax"])
    traces = _jax_batch.TRACE_COUNT["solve"]
    cold = robust_gain(paper["A"], paper["B"], x1, WX, WU, backend="jax", **kw)
    warm = robust_gain(paper["A"], paper["B"], x1, WX, WU, backend="jax", warm=jr.warm, **kw)
    assert _jax_batch.TRACE_COUNT["solve"] == traces  # same shapes: nothing recompiled
    both = ok & (np.asarray(cold.status) == 0) & (np.asarray(warm.status) == 0)
    assert both.sum() == ok.sum()
    it_c, it_w = np.asarray(cold.iterations)[both], np.asarray(warm.iterations)[both]
    assert np.mean(it_w) < 0.6 * np.mean(it_c)
    ea = np.abs(np.asarray(warm.a) - np.asarray(cold.a))[both] / np.asarray(cold.a)[both]
    assert ea.max() <= 1e-6


@pytest.mark.timeout(300)
def test_pure_solve_in_jitted_scan():
    """The engine's use: lax.scan over closed-loop steps of jax_solve, vmapped over
    instances, jitted (plain-jnp linear algebra: no LAPACK call that could deadlock)."""
    A, B, x, umax, ymax = paper_instances(5, seed=5)  # the last two are infeasible
    A, B, x, umax, ymax = A[:3], B[:3], x[:3], umax[:3], ymax[:3]
    x = x / np.linalg.norm(x, axis=1, keepdims=True) * 0.005  # feasible for all three
    prob = JaxProblem(A=jnp.asarray(A[:, None]), B=jnp.asarray(B[:, None]), x=jnp.asarray(x),
                      Wx=jnp.broadcast_to(WX, (3, 3, 3)), Wu=jnp.broadcast_to(WU, (3, 1, 1)),
                      Bd=jnp.broadcast_to(BD, (3, 3, 1)), gamma=jnp.full(3, GAMMA),
                      dmax=jnp.full(3, DMAX), umax=jnp.asarray(umax[:, None]),
                      C=jnp.broadcast_to(C_ROWS, (3, 2, 3)), ymax=jnp.asarray(ymax))
    cfg = JaxConfig(ipm=IPMConfig(max_iter=25, loop="fori"))
    one = jax.tree_util.tree_map(lambda a: a[0], prob)
    warm0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (3,) + a.shape),
                                   jax_warm_init(one))

    def loop(prob, warm):
        def body(carry, _):
            xk, w = carry
            res, w = jax.vmap(lambda p, ww: jax_solve(p, ww, cfg))(prob._replace(x=xk), w)
            u = jnp.einsum("bij,bj->bi", res.K, xk)
            xk = jnp.einsum("bij,bj->bi", prob.A[:, 0], xk) + prob.B[:, 0, :, 0] * u
            return (xk, w), (res.status, res.iterations, res.a)
        return jax.lax.scan(body, (prob.x, warm), None, length=6)[1]

    status, iters, a = jax.jit(loop)(prob, warm0)
    assert np.all(np.asarray(status) == 0)
    assert np.all(np.diff(np.asarray(a), axis=0) <= 1e-9 * np.asarray(a)[1:])  # a falls
    assert np.asarray(iters)[1:].mean() < np.asarray(iters)[0].mean()


def test_input_errors_are_raised_before_compiling():
    A, B, x, umax, ymax = paper_instances(3, seed=1)
    kw = paper_kw(umax, ymax)
    with pytest.raises(LMIInputError, match="x"):
        robust_gain(A, B, x[:, :0], WX, WU, backend="jax", **kw)
    with pytest.raises(LMIInputError, match="A: got shape"):
        robust_gain(A, B, x[:, :2], WX, WU, backend="jax", **kw)
    with pytest.raises(LMIInputError, match="umax"):
        robust_gain(A, B, x, WX, WU, backend="jax", **paper_kw(-umax, ymax))
    with pytest.raises(LMIInputError, match="gamma"):
        robust_gain(A, B, x, WX, WU, backend="jax", **{**kw, "gamma": None})
    with pytest.raises(LMIInputError, match="A"):
        robust_gain(A[:, :2], B, x, WX, WU, backend="jax", **kw)
    with pytest.raises(TypeError, match="max_iters"):
        robust_gain(A, B, x, WX, WU, backend="jax", solver_opts={"max_iters": 3}, **kw)
    with pytest.raises(LMIInputError, match="backend='jax'"):
        robust_gain(A[0], B[0], x[0], WX, WU, warm=object())


@pytest.mark.timeout(300)
def test_still_feasible_matches_numpy_eigenvalues(paper):
    """The cache test (Cholesky pivots of every LMI at a stored point) against numpy
    eigenvalues of the ``lmi_blocks`` matrices: a certified solution passes for its own
    problem; it fails when the state leaves the invariant ellipsoid (x scaled by 1.5:
    the optimum puts x on the h2 boundary) and when the input bound drops below
    sqrt(X₀); in every case its verdict equals the sign of the smallest eigenvalue."""
    from hmc_jax.lmi._jax_api import still_feasible
    from hmc_jax.lmi._jax_problem import problem_from_arrays

    jr = paper["jax"]
    cert = np.where(status_names(jr.status) == "certified")[0][:8]
    check = jax.jit(lambda p, Q, Y, a, X0: still_feasible(p, Q, Y, a, X0))
    verdicts = []
    for i in cert:
        Q, Y, a, X0 = (np.asarray(f[i]) for f in (jr.Q, jr.Y, jr.a, jr.X0))
        for x_scale, u_scale in ((1.0, 1.0), (1.5, 1.0), (1.0, 0.5)):
            x = paper["x"][i] * x_scale
            umax = np.array([paper["umax"][i] * u_scale])
            if u_scale < 1.0:  # below the bound the stored X₀ implies
                umax = np.array([0.5 * np.sqrt(X0[0, 0])])
            prob = problem_from_arrays(paper["A"][i][None], paper["B"][i][None], x, WX, WU,
                                       **paper_kw(umax, paper["ymax"][i]))
            ok = bool(check(prob, Q, Y, a, X0))
            lam = _numpy_min_eig_at(paper["A"][i], paper["B"][i], x, umax,
                                    paper["ymax"][i], Q, Y, a, X0)
            assert ok == (lam > 0.0), (i, x_scale, u_scale, lam)
            verdicts.append((x_scale, u_scale, ok))
    own = [ok for xs, us, ok in verdicts if xs == 1.0 and us == 1.0]
    assert all(own)
    assert not any(ok for xs, us, ok in verdicts if us < 1.0)
    assert not all(ok for xs, us, ok in verdicts if xs > 1.0)


def _numpy_min_eig_at(A, B, x, umax, ymax, Q, Y, a, X0):
    """Smallest eigenvalue (numpy) of every normalised LMI at a caller-units point."""
    data, s, w = normalised_problem(A, B, x, WX, WU, **paper_kw(umax, ymax))
    Xn = np.diag(1 / umax) @ X0 @ np.diag(1 / umax)
    blocks = lmi_blocks(data, Q / s**2, Y / s**2, float(a) / (w * s) ** 2, Xn, np.block)
    eigs = [np.linalg.eigvalsh(symmetrise(M))[0] for M in blocks.values()]
    return min(eigs + [np.linalg.eigvalsh(Q / s**2)[0]])
