"""Path-following across control steps (``hmc_jax.lmi._jax_track``) against references.

References:
* the optimum of each step's LMI problem from the cvxpy + Clarabel backend (the
  reference path): a strictly feasible iterate can never beat it, and a centred
  iterate at relative gap ``g`` exceeds it by at most about ``g·a`` (weak duality:
  ``ã − ã* ≤ Σ tr(SZ)`` for a primal-dual feasible pair);
* numpy's ``eigvalsh`` of every ``lmi_blocks`` matrix at each certified iterate (the
  certificate is decided by Cholesky pivots in plain jnp; numpy must agree).
Instances: the paper's per-channel problems of tests/test_lmi_jax.py.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmc_jax.lmi import _jax_api as api, _jax_ipm as ipm, _jax_track as trk
from hmc_jax.lmi import robust_gain
from hmc_jax.lmi._jax_problem import problem_from_arrays
from test_lmi_jax import WU, WX, _numpy_min_eig, paper_instances, paper_kw

N = 12
GAP = 1e-3
# tangent="iterations": the jvp tests here differentiate the Newton steps and the
# solve's iterations themselves (the engine's default, "implicit", is
# tests/test_derivatives.py's); the primal is the same either way
SOLVER = api.JaxConfig(ipm=ipm.IPMConfig(max_iter=30, unroll=True, warm_gap=GAP),
                       tangent="iterations")
TRACK = trk.TrackConfig(iterations=1, gap_target=GAP, tangent="iterations")


def _prob(A, B, x, umax, ymax):
    kw = paper_kw(jnp.reshape(umax, (1,)), ymax)
    return problem_from_arrays(A[None], B[None], x, WX, WU, **kw)


#: one xdist group with tests/test_lmi_kernel.py, which compiles the same solve and steps:
#: run on one worker, one after the other, they share these programs (issue 30)
pytestmark = pytest.mark.xdist_group("lmi-track")


@functools.lru_cache(maxsize=None)
def jitted(kind: str, config):
    """The module's vmapped programs, one per (kind, config) in a process: ``"solve"``
    (``api.solve`` with a ``JaxConfig``), ``"start"`` (``trk.from_warm``) and ``"step"``
    (``trk.step``) with a ``TrackConfig``; shared with tests/test_lmi_kernel.py."""
    if kind == "solve":
        return jax.jit(jax.vmap(lambda A, B, x, u, y, w: api.solve(_prob(A, B, x, u, y), w,
                                                                   config)))
    if kind == "start":
        return jax.jit(jax.vmap(lambda A, B, x, u, y, w: trk.from_warm(_prob(A, B, x, u, y),
                                                                       w, config)))
    return jax.jit(jax.vmap(lambda A, B, x, u, y, t: trk.step(_prob(A, B, x, u, y), t,
                                                              config)))


@pytest.fixture(scope="module")
def compiled():
    return jitted("solve", SOLVER), jitted("start", TRACK), jitted("step", TRACK)


def test_a_tangent_outside_the_allowed_is_refused_naming_the_field():
    """The fast tier's test of this module (no compile): ``TrackConfig.tangent`` and
    ``JaxConfig.tangent`` other than "implicit" or "iterations" are refused while
    tracing, naming the field, the value and what is allowed."""
    A, B, x, umax, ymax = _instances()
    p = _prob(*(jnp.asarray(v[0]) for v in (A, B, x, umax, ymax)))
    w = api.warm_init(p)
    with pytest.raises(ValueError, match=r"JaxConfig.tangent = 'forward': must be one of "
                                         r"implicit, iterations"):
        api.solve(p, w, SOLVER._replace(tangent="forward"))
    with pytest.raises(ValueError, match=r"TrackConfig.tangent = 'reverse': must be one of "
                                         r"implicit, iterations"):
        trk.step(p, trk.from_warm(p, w, TRACK), TRACK._replace(tangent="reverse"))


def _instances():
    A, B, x, umax, ymax = paper_instances(N + 2, seed=5)
    # feasible ones with a state that matters (‖x‖ ≥ 1e-3) so that the data move
    keep = np.argsort(-np.linalg.norm(x[:-2], axis=1))[:N]
    return A[keep], B[keep], x[keep], umax[keep], ymax[keep]


def _converged(solve):
    """The instances, their arguments, and the converged solve's result and warm start."""
    A, B, x, umax, ymax = _instances()
    w0 = api.warm_init(_prob(A[0], B[0], x[0], umax[0], ymax[0]))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (N,) + v.shape), w0)
    args = tuple(jnp.asarray(v) for v in (A, B, x, umax, ymax))
    res, W1 = solve(*args, W)
    return (A, B, x, umax, ymax), args, res, W1


def _clarabel_a(A, B, x, umax, ymax):
    return np.array([robust_gain(A[i], B[i], x[i], WX, WU, **paper_kw(umax[i], ymax[i])).a
                     for i in range(len(x))])


def _as_result(inst, res):
    A, B, x, umax, ymax = inst
    return dict(A=A, B=B, x=x, umax=umax, ymax=ymax), res


@pytest.mark.timeout(600)
def test_tracking_on_moving_data_stays_certified_and_near_the_optimum(compiled):
    """From a converged solve, 30 steps of one Newton step each while the state
    contracts by 1 % a step and the input bound wobbles by ±0.1 %: every step is
    certified (numpy agrees) and never below Clarabel's optimum of that step's data.
    Where the step stays on the path (both step lengths ≥ ``min_step``; elsewhere the
    engine re-solves) it is within 1 + 5·gap_target of that optimum (the gap target's
    sub-optimality, with slack for the lag of one step), and it does so for most
    instance-steps."""
    solve, start, step = compiled
    (A, B, x, umax, ymax), args, res, W1 = _converged(solve)
    assert np.all(np.asarray(res.status) == api.CERTIFIED_CODE)
    T = start(*args, W1)
    assert np.all(np.asarray(T.valid))
    rng = np.random.default_rng(0)
    ratios, on = [], []
    for k in range(30):
        x = x * 0.99
        umax = umax * (1.0 + rng.uniform(-1e-3, 1e-3, N))
        args = tuple(jnp.asarray(v) for v in (A, B, x, umax, ymax))
        r, T = step(*args, T)
        assert np.all(np.asarray(r.certified)), k
        assert np.all(np.asarray(T.valid)), k
        if k % 10 == 0 or k == 29:
            a_ref = _clarabel_a(A, B, x, umax, ymax)
            ratios.append(np.asarray(r.a) / a_ref)
            on.append(np.asarray(r.on_path))
            p, rr = _as_result((A, B, x, umax, ymax), r)
            for i in range(N):
                assert _numpy_min_eig(p, i, rr) > 0.0, (k, i)
    ratios, on = np.array(ratios), np.array(on)
    print("a / a_clarabel:", ratios.round(5), "on path:", on.astype(int))
    assert ratios.min() >= 1.0 - 1e-6
    assert on.mean() >= 0.75
    assert ratios[on].max() <= 1.0 + 5 * GAP  # measured: 1.0032 (first step), 1.0002 after
    # the gap is held at its target (the iterate is centred there, not converged)
    np.testing.assert_allclose(np.asarray(r.rel_gap), GAP, rtol=0.2)


@pytest.mark.timeout(600)
def test_a_jump_in_the_data_is_not_certified_silently(compiled):
    """A state ten times outside the carried iterate's ellipsoid cannot be followed by
    one Newton step: the step comes back not certified or off the path (so the engine
    re-solves), and whatever it says certified passes numpy's eigenvalue check."""
    solve, start, step = compiled
    (A, B, x, umax, ymax), args, _, W1 = _converged(solve)
    T = start(*args, W1)
    x2 = x * 10.0
    r, _ = step(*(jnp.asarray(v) for v in (A, B, x2, umax, ymax)), T)
    followed = np.asarray(r.certified) & np.asarray(r.on_path)
    assert not followed.all()
    p, rr = _as_result((A, B, x2, umax, ymax), r)
    for i in np.where(np.asarray(r.certified))[0]:
        assert _numpy_min_eig(p, i, rr) > 0.0


@pytest.mark.timeout(600)
def test_tracking_step_is_differentiable_by_jvp(compiled):
    """``jax.jvp`` through one tracking step (closed-form basis, Newton step, step-length
    loop, pivot certificate, gain) is finite and matches central differences of the
    gain ``K`` and the bound ``a`` in the state ``x`` (the step lengths are piecewise
    constant in the data, so away from a switch the derivative is that of a smooth map;
    the instances whose step lengths differ at ``x ± h`` are left out and counted).
    h = 1e-4 of the state's size: measured, the central-difference error is then
    ≤ 6e-7 relative on these instances (truncation O(h²) above, rounding noise of the
    ill-conditioned Newton system below: 2e-4 at h = 1e-6)."""
    solve, start, step = compiled
    inst, args, res, W1 = _converged(solve)
    T1 = start(*args, W1)
    A, B, x, u, y = args
    rng = np.random.default_rng(7)
    dx = jnp.asarray(rng.normal(size=np.shape(x)) * np.abs(np.asarray(x)).max(axis=1,
                                                                              keepdims=True))

    def f(xx):
        r, _ = step(A, B, xx, u, y, T1)
        return r.K, r.a, r.steps

    (K, a, steps), (dK, da, _) = jax.jvp(f, (x,), (dx,))
    assert np.all(np.isfinite(np.asarray(dK))) and np.all(np.isfinite(np.asarray(da)))
    h = 1e-4
    Kp, ap, sp = f(x + h * dx)
    Km, am, sm = f(x - h * dx)
    same = np.all(np.asarray(sp) == np.asarray(sm), axis=1) & np.all(
        np.asarray(sp) == np.asarray(steps), axis=1)
    assert same.sum() >= N // 2, f"step lengths switched on {N - same.sum()} of {N}"
    fd_K = (np.asarray(Kp) - np.asarray(Km)) / (2 * h)
    fd_a = (np.asarray(ap) - np.asarray(am)) / (2 * h)
    for i in np.flatnonzero(same):
        np.testing.assert_allclose(np.asarray(dK)[i], fd_K[i], rtol=1e-5,
                                   atol=1e-5 * np.abs(fd_K[i]).max())
        np.testing.assert_allclose(np.asarray(da)[i], fd_a[i], rtol=1e-5,
                                   atol=1e-8 * abs(float(np.asarray(a)[i])))
