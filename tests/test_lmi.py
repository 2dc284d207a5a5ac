"""Tests of hmc_jax.lmi: the mixed H2/H∞ LMI robust MPC step.

Each result is checked against something that does not go through the LMI code:
scipy's discrete Riccati solver, the example of Kothare, Balakrishnan & Morari (1996),
the dissipation inequality evaluated from K and P directly, a closed-loop simulation,
a literal cvxpy transcription of the paper's LMIs, and exact scaling laws.
"""
from __future__ import annotations

import time

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

from hmc_jax.errors import LMIInputError
from hmc_jax.lmi import (
    ACCURATE_SOLVER_OPTS,
    CERTIFIED,
    INFEASIBLE,
    SOLVER_ERROR,
    UNCERTIFIED,
    is_certified,
    lmi_blocks,
    normalised_problem,
    robust_gain,
    symmetrise,
)
from hmc_jax.lmi import _cvxpy as lmi_cvxpy
from hmc_jax.lmi import _validate
from hmc_jax.lmi._result import bmat2d, decide_status

# Clarabel settings for single high-accuracy solves (see test_lqr_gain).
TIGHT = ACCURATE_SOLVER_OPTS


# --------------------------------------------------------------------------------------
# The paper's α channel (READING.md §4): x = [e, ỹ(k−1), ỹ(k)], degrees.
T = 0.01
F1, F2, G = 1.9968, -1.0032, 2.4e-3
A_ALPHA = np.array([[1.0, 0.0, T], [0.0, 0.0, 1.0], [0.0, F2, F1]])
B_ALPHA = np.array([[0.0], [0.0], [G]])
BD_ALPHA = np.array([[0.0], [0.0], [1.0]])
C_ALPHA = np.array([[0.0, 0.0, 1.0], [0.0, -1.0 / T, 1.0 / T]])  # angle, rate rows
YMAX_ALPHA = np.array([10.0, 60.0])  # αmax = 10°, ω limit 60 °/s
X_ALPHA = np.array([0.0, 3.0, 3.0])
ALPHA_KW = dict(Bd=BD_ALPHA, gamma=100.0, dmax=1e-4, umax=30.0, C=C_ALPHA, ymax=YMAX_ALPHA)


def _alpha_data(A=A_ALPHA):
    return normalised_problem(A, B_ALPHA, X_ALPHA, np.eye(3), 0.01, **ALPHA_KW)[0]


def alpha_gain(**over):
    kw = dict(A=A_ALPHA, B=B_ALPHA, x=X_ALPHA, Wx=np.eye(3), Wu=0.01, **ALPHA_KW)
    kw.update(over)
    return robust_gain(kw.pop("A"), kw.pop("B"), kw.pop("x"), kw.pop("Wx"), kw.pop("Wu"), **kw)


# --------------------------------------------------------------------------------------
# 1. One vertex, no constraints, no disturbance: the discrete LQR gain.


def _random_system(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    m = int(rng.integers(1, 3))
    A = rng.normal(size=(n, n)) * 1.1 / np.sqrt(n)
    B = rng.normal(size=(n, m))
    Wx = np.eye(n) + 0.3 * rng.normal(size=(n, n))
    Wu = np.diag(rng.uniform(0.3, 1.5, size=m))
    x = rng.normal(size=n)
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
    assert np.linalg.matrix_rank(ctrb) == n  # controllable, hence stabilizable
    return A, B, Wx, Wu, x


def _dlqr(A, B, Wx, Wu):
    Pare = sla.solve_discrete_are(A, B, Wx.T @ Wx, Wu.T @ Wu)
    Klqr = np.linalg.solve(Wu.T @ Wu + B.T @ Pare @ B, B.T @ Pare @ A)
    return Klqr, Pare


@pytest.mark.parametrize("seed", range(12))
def test_lqr_gain(seed):
    """READING §4 and Kothare et al. (1996), Automatica 32(10) 1361-1379: for one
    vertex and no constraints the LMI is the Schur form of the Riccati inequality,
    whose solutions satisfy P ⪰ P_are, so min a = xᵀP_are x at the LQR gain.
    Reference: scipy.linalg.solve_discrete_are (u = −K_lqr x ⇒ K = −K_lqr).

    K enters the objective only at second order and only through the closed-loop
    trajectory from x, so K's error goes like sqrt(solver tolerance / λ_min of that
    trajectory's Gramian (down to 4e-5 for seed 10)): with Clarabel's default 1e-8
    tolerances these systems give K to 5e-6..8e-3 relative (the cost to 2e-6); with
    the TIGHT settings to < 7e-5. The default-tolerance bound below is that measured
    level, not the LQR claim, which is checked with TIGHT.
    """
    A, B, Wx, Wu, x = _random_system(seed)
    Klqr, Pare = _dlqr(A, B, Wx, Wu)
    res = robust_gain(A, B, x, Wx, Wu, solver_opts=TIGHT)
    assert res.status == CERTIFIED and is_certified(res)
    assert np.linalg.norm(res.K + Klqr) <= 1e-4 * np.linalg.norm(Klqr)
    cost = x @ Pare @ x
    assert abs(x @ res.P @ x - cost) <= 1e-5 * cost
    assert abs(res.a - cost) <= 1e-5 * cost

    default = robust_gain(A, B, x, Wx, Wu)  # Clarabel's default tolerances
    assert default.status == CERTIFIED
    assert abs(default.a - cost) <= 1e-5 * cost
    assert np.linalg.norm(default.K + Klqr) <= 2e-2 * np.linalg.norm(Klqr)


# --------------------------------------------------------------------------------------
# 2. Kothare, Balakrishnan & Morari (1996), angular positioning example.

KAPPA = 0.787


def _positioner(alpha):
    A = np.array([[1.0, 0.1], [0.0, 1.0 - 0.1 * alpha]])
    B = np.array([[0.0], [0.1 * KAPPA]])
    return A, B


def _kothare_run(umax, alpha_of_k, steps=40):
    verts = [_positioner(0.1), _positioner(10.0)]
    A = np.stack([v[0] for v in verts])
    B = np.stack([v[1] for v in verts])
    Wx, Wu = np.diag([1.0, 0.0]), np.sqrt(2e-5)  # Q1 = diag(1, 0), R = 2e-5
    x = np.array([0.05, 0.0])
    xs, us, results = [x], [], []
    for k in range(steps):
        res = robust_gain(A, B, x, Wx, Wu, umax=umax)
        results.append(res)
        u = res.K @ x
        Ap, Bp = _positioner(alpha_of_k(k))
        x = Ap @ x + Bp @ u
        xs.append(x)
        us.append(float(u[0]))
    return np.array(xs), np.array(us), results


_RNG_ALPHA = np.random.default_rng(7).uniform(0.1, 10.0, size=40)


@pytest.mark.parametrize("plant", ["alpha=9", "alpha varying"])
@pytest.mark.parametrize("umax", [None, 2.0])
def test_kothare_example(plant, umax):
    """Kothare, Balakrishnan & Morari (1996), Automatica 32(10), numerical example
    (angular positioning system):
    x(k+1) = [[1, 0.1], [0, 1 − 0.1α(k)]] x(k) + [[0], [0.1κ]] u(k), κ = 0.787,
    0.1 ≤ α(k) ≤ 10 (two vertices), Q1 = diag(1, 0), R = 2·10⁻⁵, x(0) = [0.05, 0],
    |u| ≤ 2 V; the true plant has α = 9 (and here also a random α(k) in the range).
    The paper reports that the robust receding-horizon controller stabilises the
    plant and, with the input LMI, keeps |u| ≤ 2 V, while the unconstrained robust
    controller's first move exceeds it (values quoted from memory of the paper's
    figures, not re-read; the checks below are the qualitative claims).
    """
    alpha_of_k = (lambda k: 9.0) if plant == "alpha=9" else (lambda k: _RNG_ALPHA[k])
    xs, us, results = _kothare_run(umax, alpha_of_k)
    assert all(r.status == CERTIFIED for r in results)
    assert min(r.min_eig for r in results) > 0
    assert np.linalg.norm(xs[-1]) < 1e-4 * np.linalg.norm(xs[0])
    if umax is None:
        assert abs(us[0]) > 2.0  # the bound would be active
    else:
        assert np.all(np.abs(us) <= umax)


# --------------------------------------------------------------------------------------
# 3. Mixed H2/H∞: the dissipation inequality from K and P, and a simulation.


def test_dissipation_inequality_from_K_and_P():
    """Paper Theorem 1 (proof, M(k) < 0) and READING §4: with P = aQ⁻¹, Acl = A + BK,
    Ccl = [Wx; Wu K], the matrix [[AclᵀPAcl − P + CclᵀCcl, AclᵀPBd],
    [BdᵀPAcl, BdᵀPBd − γ²I]] is ⪯ 0 and xᵀPx + γ²dmax ≤ a. Evaluated from K and P
    directly, not through the LMI code.
    """
    res = alpha_gain()
    assert res.status == CERTIFIED
    K, P, gamma, dmax = res.K, res.P, ALPHA_KW["gamma"], ALPHA_KW["dmax"]
    Wx, Wu = np.eye(3), np.array([[0.01]])
    Acl = A_ALPHA + B_ALPHA @ K
    Ccl = np.vstack([Wx, Wu @ K])
    M = np.block(
        [
            [Acl.T @ P @ Acl - P + Ccl.T @ Ccl, Acl.T @ P @ BD_ALPHA],
            [BD_ALPHA.T @ P @ Acl, BD_ALPHA.T @ P @ BD_ALPHA - gamma**2 * np.eye(1)],
        ]
    )
    scale = np.linalg.norm(P, 2) * max(1.0, np.linalg.norm(Acl, 2)) ** 2 + gamma**2
    assert np.linalg.eigvalsh((M + M.T) / 2)[-1] <= 1e-9 * scale
    assert X_ALPHA @ P @ X_ALPHA + gamma**2 * dmax <= res.a * (1 + 1e-9)


def test_h2_bound_in_simulation():
    """Paper Theorem 1 (II): for every disturbance with Σ dᵀd ≤ dmax the closed loop
    x⁺ = (A + BK)x + Bd d has Σ zᵀz ≤ xᵀPx + γ²Σdᵀd ≤ a (telescoping the
    dissipation inequality). Random sequences, most at the full energy dmax.
    """
    res = alpha_gain()
    K, a, dmax = res.K, res.a, ALPHA_KW["dmax"]
    rng = np.random.default_rng(3)
    worst = 0.0
    for trial in range(20):
        d = rng.normal(size=300)
        if trial % 2:
            d *= np.exp(-np.arange(300) / 20.0)  # front-loaded
        d *= np.sqrt(dmax * (1.0 if trial < 16 else rng.uniform())) / np.linalg.norm(d)
        x, zz = X_ALPHA.copy(), 0.0
        for k in range(300):
            u = K @ x
            zz += x @ x + (0.01 * u) @ (0.01 * u)
            x = A_ALPHA @ x + B_ALPHA @ u + BD_ALPHA[:, 0] * d[k]
        worst = max(worst, zz)
    assert worst <= a


def _literal_paper_lmi(Wx, Wu, gamma, dmax):
    """The paper's Theorem 1 LMIs as printed (READING §4), without any scaling."""
    Q = cp.Variable((3, 3), symmetric=True)
    Y = cp.Variable((1, 3))
    a = cp.Variable()
    Gm = A_ALPHA @ Q + B_ALPHA @ Y
    g2d = gamma**2 * dmax
    z, o = np.zeros, np.ones((1, 1))
    x = X_ALPHA[:, None]
    h2 = cp.bmat([[o, g2d * o, x.T], [g2d * o, a * g2d * o, z((1, 3))], [x, z((3, 1)), Q]])
    diss = cp.bmat(
        [
            [Q, z((3, 1)), Gm.T, (Wx @ Q).T, (Wu @ Y).T],
            [z((1, 3)), a * gamma**2 * o, a * BD_ALPHA.T, z((1, 3)), z((1, 1))],
            [Gm, a * BD_ALPHA, Q, z((3, 3)), z((3, 1))],
            [Wx @ Q, z((3, 1)), z((3, 3)), a * np.eye(3), z((3, 1))],
            [Wu @ Y, z((1, 1)), z((1, 3)), z((1, 3)), a * o],
        ]
    )
    outs = [
        cp.bmat([[ym**2 * o, C[None] @ Gm], [(C[None] @ Gm).T, Q]])
        for C, ym in zip(C_ALPHA, YMAX_ALPHA)
    ]
    inp = cp.bmat([[30.0**2 * o, Y], [Y.T, Q]])
    cons = [symmetrise(M) >> 0 for M in [h2, diss, inp, *outs]]
    cp.Problem(cp.Minimize(a), cons).solve(solver=cp.CLARABEL)
    return float(a.value), Y.value @ np.linalg.inv(Q.value)


def test_alpha_channel_regression():
    """READING.md §4 (measured with cvxpy 1.9 + Clarabel 0.11): weights (I, 0.01),
    γ = 100, dmax = 1e-4, x = [0, 3, 3]°, αmax = 10°, rate 60 °/s, |u| ≤ 30°:
    optimal, a ≈ 152.2, K ≈ [−4.243, 49.005, −56.442]. The default margin 1e-7 moves
    the optimum by ~3e-4 relative (a = 152.256); with margin = 0 the result matches a
    literal, unscaled cvxpy transcription of the paper's LMIs (in this file) to 1e-4.
    """
    res = alpha_gain()
    assert res.status == CERTIFIED and res.solver_status == "optimal"
    np.testing.assert_allclose(res.a, 152.2, rtol=1e-3)
    np.testing.assert_allclose(res.K[0], [-4.243, 49.005, -56.442], rtol=1e-3)

    a_lit, K_lit = _literal_paper_lmi(np.eye(3), np.array([[0.01]]), 100.0, 1e-4)
    exact = alpha_gain(margin=0.0)
    np.testing.assert_allclose(exact.a, a_lit, rtol=1e-5)
    np.testing.assert_allclose(exact.K, K_lit, rtol=1e-4)
    assert np.all(np.abs(res.K @ X_ALPHA) <= 30.0)


def test_zero_state():
    """x = 0: the H2 bound reduces to a ≥ γ²dmax (paper eq. 19 with x(k) = 0); the
    optimum is a = γ²dmax. Without a disturbance the problem is degenerate (a → 0):
    only a valid status is required, no exception."""
    res = alpha_gain(x=np.zeros(3))
    assert res.status == CERTIFIED
    np.testing.assert_allclose(res.a, 100.0**2 * 1e-4, rtol=1e-4)
    bare = alpha_gain(x=np.zeros(3), Bd=None, gamma=None, dmax=None)
    assert bare.status in (CERTIFIED, UNCERTIFIED, INFEASIBLE, SOLVER_ERROR)


# --------------------------------------------------------------------------------------
# 4. Scaling invariance.


def test_weight_scaling_invariance():
    """READING §4: scaling z and γ together leaves K unchanged, so the paper's weights
    (1000·I, 10) with γ·1000 are the same problem as (I, 0.01) with γ; a scales by
    1000² (Σzᵀz does). The paper-literal transcription fails (Clarabel) on the paper
    weights, which is why the normalisation exists."""
    ref = alpha_gain()
    big = alpha_gain(Wx=1000 * np.eye(3), Wu=10.0, gamma=1e5)
    assert big.status == CERTIFIED
    np.testing.assert_allclose(big.K, ref.K, rtol=1e-4)
    np.testing.assert_allclose(big.a, 1e6 * ref.a, rtol=1e-6)
    np.testing.assert_allclose(big.Q, ref.Q, rtol=1e-4)


@pytest.mark.parametrize("sigma", [1e-2, 30.0])
def test_state_scaling_invariance(sigma):
    """Exact homogeneity: (x, umax, ymax, dmax) → (σx, σumax, σymax, σ²dmax) maps
    (Q, Y, a) → σ²(Q, Y, a) with the same K; without a disturbance x → σx with
    σumax likewise (Kothare 1996: the LMIs are homogeneous in (Q, Y, a))."""
    ref = alpha_gain()
    scaled = alpha_gain(x=sigma * X_ALPHA, umax=30.0 * sigma, ymax=YMAX_ALPHA * sigma,
                        dmax=1e-4 * sigma**2)
    assert scaled.status == CERTIFIED
    # Exact in arithmetic; rounding of the scaled data changes the solver's path, and
    # K is the least well-determined output (see test_lqr_gain), hence 1e-4 on K.
    np.testing.assert_allclose(scaled.K, ref.K, rtol=1e-4)
    np.testing.assert_allclose(scaled.a, sigma**2 * ref.a, rtol=1e-6)

    A, B, Wx, Wu, x = _random_system(1)
    r1 = robust_gain(A, B, x, Wx, Wu, umax=0.5)
    r2 = robust_gain(A, B, sigma * x, Wx, Wu, umax=0.5 * sigma)
    np.testing.assert_allclose(r2.K, r1.K, rtol=1e-4)
    np.testing.assert_allclose(r2.a, sigma**2 * r1.a, rtol=1e-6)


# --------------------------------------------------------------------------------------
# 5. Infeasible instances, bad inputs, status rule.


def test_infeasible_input_bound():
    """x⁺ = 1.2x + u needs |K| > 0.2 to be stable, but |u| = |K|·|x| ≤ 0.01 with
    x = 10 allows |K| ≤ 0.001: no invariant ellipsoid exists (Kothare 1996, input
    constraint LMI: K²Q ≤ umax² with Q ≥ x²)."""
    res = robust_gain([[1.2]], [[1.0]], [10.0], [[1.0]], [[1.0]], umax=0.01)
    assert res.status == INFEASIBLE and not is_certified(res)
    assert np.all(np.isnan(res.K))


def test_infeasible_small_gamma():
    """READING §4: rejecting a constant d needs u = −d/g, so γ must exceed about
    R/g = 0.01/2.4e-3 ≈ 4.2; γ = 1 is infeasible."""
    res = alpha_gain(gamma=1.0, umax=None, C=None, ymax=None)
    assert res.status == INFEASIBLE


BAD_INPUTS = [
    (dict(A=np.eye(3)[:2]), "A"),
    (dict(B=np.ones((2, 1))), "B"),
    (dict(A=np.stack([A_ALPHA] * 2), B=np.stack([B_ALPHA] * 3)), "B"),
    (dict(x=np.ones(2)), "x"),
    (dict(x=np.array([0.0, np.nan, 1.0])), "x"),
    (dict(Wx=np.ones((3, 2))), "Wx"),
    (dict(Wu=np.ones((1, 2))), "Wu"),
    (dict(gamma=-1.0), "gamma"),
    (dict(gamma=None), "gamma"),
    (dict(dmax=0.0), "dmax"),
    (dict(Bd=None), "Bd"),
    (dict(Bd=np.ones((2, 1))), "Bd"),
    (dict(umax=0.0), "umax"),
    (dict(umax=[1.0, 2.0]), "umax"),
    (dict(ymax=[10.0, -1.0]), "ymax"),
    (dict(ymax=None), "ymax"),
    (dict(C=np.ones((2, 2))), "C"),
    (dict(margin=-1.0), "margin"),
    (dict(backend="scs"), "backend"),
]


@pytest.mark.parametrize("over,name", BAD_INPUTS)
def test_bad_inputs_raise(over, name):
    with pytest.raises(LMIInputError, match=rf"^{name}\b"):
        alpha_gain(**over)


# Beyond BAD_INPUTS: values only the conversion itself or the weight check rejects.
MORE_BAD_INPUTS = [
    (dict(x=None), "x"),
    (dict(A="abc"), "A"),
    (dict(Wx=[[1.0, 2.0], [3.0]]), "Wx"),
    (dict(umax=np.inf), "umax"),
    (dict(ymax=[10.0, np.nan]), "ymax"),
    (dict(Wx=0.0, Wu=0.0), "Wx, Wu"),
    (dict(x=np.ones((2, 3))), "x"),  # batch axes: the cvxpy backend solves one problem
]


def _validate_kw(over):
    kw = dict(A=A_ALPHA, B=B_ALPHA, x=X_ALPHA, Wx=np.eye(3), Wu=0.01, **ALPHA_KW)
    kw.update(over)
    return kw


@pytest.mark.parametrize("over,name", [b for b in BAD_INPUTS + MORE_BAD_INPUTS
                                       if not {"margin", "backend"} & set(b[0])])
def test_numpy_validation_rejects_as_jax_does(over, name):
    """The cvxpy path validates in numpy (``xp=np``): every input the jax.numpy
    validator rejects it rejects too, naming the same argument, with the same message
    (None aside: jnp and numpy word its refusal differently)."""
    kw = _validate_kw(over)
    alpha_gain()  # the valid structure is cached: a bad value of that shape is seen there
    with pytest.raises(LMIInputError, match=rf"^{name}\b") as e_np:
        alpha_gain(**over)
    try:
        _validate.validate(**kw)  # the JAX backend's reading (batch axes allowed)
    except LMIInputError as e_jnp:
        if over.get("x", 0) is not None:
            assert str(e_jnp) == str(e_np.value)
    else:
        assert np.ndim(over.get("x")) > 1  # a batch: valid for the JAX backend only


def test_numpy_validation_same_problem():
    """Valid inputs: the numpy validator's Problem equals the jax.numpy one, field by
    field, and so does the structure-cached one on its first call and on later calls
    (exactly: all of them only reshape, broadcast, scale by I and convert to float64)."""
    for over in ({}, dict(Wx=2.0, Wu=0.5, umax=[30.0], C=C_ALPHA[0], ymax=10.0),
                 dict(A=np.stack([A_ALPHA, 0.9 * A_ALPHA]), B=B_ALPHA[:, 0],
                      Bd=BD_ALPHA[:, 0], umax=None),
                 dict(A=A_ALPHA[None], B=np.stack([B_ALPHA, 2 * B_ALPHA]), Bd=None,
                      gamma=None, dmax=None, C=None, ymax=None)):
        kw = _validate_kw(over)
        p_j, b_j = _validate.validate(**kw)
        results = [_validate.validate(**kw, xp=np), _validate.validate_numpy(**kw),
                   _validate.validate_numpy(**kw)]
        kw2 = {**kw, "x": 2 * kw["x"]}  # new values, same structure: the cached path
        p_j2 = _validate.validate(**kw2)[0]
        for (p_np, b_np), want in zip(results + [_validate.validate_numpy(**kw2)],
                                      [p_j] * 3 + [p_j2]):
            assert b_np == b_j == ()
            for f, a, b in zip(_validate.Problem._fields, p_np, want):
                assert (a is None) == (b is None), f
                if a is not None:
                    assert isinstance(a, np.ndarray), f
                    np.testing.assert_array_equal(a, np.asarray(b), err_msg=f)
    assert _validate._SHAPES  # the structures were recorded


def test_status_rule():
    """The status follows the eigenvalue certificate, not the solver's word (READING
    §4: SCS said "optimal" at points violating the LMIs by O(1))."""
    assert decide_status("optimal", True, 1e-9) == CERTIFIED
    assert decide_status("optimal_inaccurate", True, 1e-9) == CERTIFIED
    assert decide_status("optimal", True, -1e-3) == UNCERTIFIED
    assert decide_status("infeasible", False, np.nan) == INFEASIBLE
    assert decide_status("infeasible_inaccurate", True, -1.0) == INFEASIBLE
    assert decide_status("solver_error: x", False, np.nan) == SOLVER_ERROR
    assert decide_status("optimal", True, np.nan) == UNCERTIFIED


def test_solver_exception_is_reported(monkeypatch):
    """A cvxpy SolverError becomes status "solver_error" with NaN gain, never raised."""
    comp = lmi_cvxpy.compiled(_alpha_data())

    def boom(*args, **kwargs):
        raise cp.error.SolverError("simulated failure")

    monkeypatch.setattr(comp.problem, "solve", boom)
    res = alpha_gain()
    assert res.status == SOLVER_ERROR and "simulated failure" in res.solver_status
    assert np.all(np.isnan(res.K)) and not is_certified(res)


# --------------------------------------------------------------------------------------
# 6. One problem definition, DPP-compiled once.


def test_dpp_problem_compiled_once():
    """cvxpy DPP (Agrawal et al. 2019): a parametrised problem is canonicalised once
    and re-solved by updating Parameter values."""
    alpha_gain()
    n_cached = len(lmi_cvxpy._CACHE)
    data = _alpha_data()
    comp = lmi_cvxpy.compiled(data)
    assert comp.problem.is_dpp()
    other = alpha_gain(x=np.array([0.1, 2.0, 2.1]), gamma=200.0)
    assert other.status == CERTIFIED
    assert len(lmi_cvxpy._CACHE) == n_cached
    assert lmi_cvxpy.compiled(data) is comp
    no_umax = lmi_cvxpy.structure_key(
        normalised_problem(A_ALPHA, B_ALPHA, X_ALPHA, np.eye(3), 0.01,
                           **{**ALPHA_KW, "umax": None})[0])
    is_new = no_umax not in lmi_cvxpy._CACHE
    alpha_gain(umax=None)  # another structure: its own compiled problem
    assert no_umax in lmi_cvxpy._CACHE
    assert len(lmi_cvxpy._CACHE) == n_cached + is_new


def test_blocks_same_in_cvxpy_numpy_and_jax():
    """The single definition (_blocks.lmi_blocks) gives the same matrices built as
    cvxpy expressions, numpy arrays and (jitted) jax arrays."""
    data = _alpha_data(A=np.stack([A_ALPHA, 1.01 * A_ALPHA]))
    rng = np.random.default_rng(0)
    R = rng.normal(size=(3, 3))
    Qv, Yv, av, Xv = R @ R.T + np.eye(3), rng.normal(size=(1, 3)), 2.5, np.eye(1) * 0.5
    ref = lmi_blocks(data, Qv, Yv, av, Xv, bmat=np.block)

    Q = cp.Variable((3, 3), symmetric=True, value=Qv)
    Y = cp.Variable((1, 3), value=Yv)
    a = cp.Variable(value=av)
    X = cp.Variable((1, 1), symmetric=True, value=Xv)
    exprs = lmi_blocks(data, Q, Y, a, X, bmat=cp.bmat)

    jdata = jax.tree_util.tree_map(jnp.asarray, data)
    jitted = jax.jit(lambda d, q, y, aa, xx: lmi_blocks(d, q, y, aa, xx, bmat=jnp.block))
    jblocks = jitted(jdata, Qv, Yv, av, Xv)

    assert list(ref) == list(exprs) and set(ref) == set(jblocks)  # jit sorts keys
    assert {"h2", "dissipation[0]", "dissipation[1]", "input", "input_bound[0]",
            "output[1][1]"} <= set(ref)
    for k in ref:
        np.testing.assert_allclose(exprs[k].value, ref[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(jblocks[k]), ref[k], rtol=1e-12, atol=1e-12)
    # the certificate's lean block constructor: np.block's matrices, exactly
    lean = lmi_blocks(data, Qv, Yv, av, Xv, bmat=bmat2d)
    assert list(lean) == list(ref)
    for k in ref:
        np.testing.assert_array_equal(lean[k], ref[k])


def test_result_fields():
    res = alpha_gain()
    s, w = res.scale
    assert s == pytest.approx(np.linalg.norm(X_ALPHA)) and w == pytest.approx(1.0)
    assert res.K.shape == (1, 3) and res.Q.shape == (3, 3) and res.Y.shape == (1, 3)
    np.testing.assert_allclose(res.K @ res.Q, res.Y, rtol=1e-9, atol=1e-12)
    assert res.min_eig == min(res.min_eigs.values()) > 0
    assert set(res.min_eigs) == {"h2", "dissipation[0]", "input", "input_bound[0]",
                                 "output[0][0]", "output[1][0]", "Q"}
    assert res.solve_time_s > 0


def test_solve_time_per_step():
    """Median wall time of the cvxpy solve for the α-channel problem with all
    constraints (READING §4: about 10 ms with a DPP-compiled problem). Printed for
    the report; asserted only loosely (machines differ)."""
    alpha_gain()  # compile
    rng = np.random.default_rng(5)
    times, wall = [], []
    for _ in range(50):
        x = X_ALPHA + rng.normal(scale=0.3, size=3)
        t0 = time.perf_counter()
        res = alpha_gain(x=x)
        wall.append(time.perf_counter() - t0)
        times.append(res.solve_time_s)
    print(f"\nLMI step: median solve {1e3 * np.median(times):.1f} ms, "
          f"median robust_gain call {1e3 * np.median(wall):.1f} ms")
    assert np.median(times) < 0.25


def test_solver_panic_is_reported(monkeypatch):
    """A Rust panic of Clarabel arrives as pyo3_runtime.PanicException, a BaseException
    that is not an Exception: it too becomes "solver_error", while Ctrl-C propagates."""
    comp = lmi_cvxpy.compiled(_alpha_data())
    PanicException = type("PanicException", (BaseException,), {})

    def panic(*args, **kwargs):
        raise PanicException("index out of bounds")

    monkeypatch.setattr(comp.problem, "solve", panic)
    res = alpha_gain()
    assert res.status == SOLVER_ERROR and "PanicException" in res.solver_status

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(comp.problem, "solve", interrupt)
    with pytest.raises(KeyboardInterrupt):
        alpha_gain()
