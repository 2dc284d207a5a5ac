"""The CPU kernels (``hmc_jax.lmi._kernel``) against their references: the tracking
step against the pure-JAX step (``_jax_track`` with ``kernel="jax"``), the solve's
iteration loop against ``_jax_ipm`` (``IPMConfig.kernel="jax"``) and, through that,
against numpy's eigenvalues (every certified kernel solution) and Clarabel's optimum
(tests/test_lmi_jax.py runs its cvxpy comparison through the kernel by default).

The kernel computes the same arithmetic in another summation order, so the two agree
to rounding, not bit for bit: the tolerances below are a few hundred ulps of the
quantities' scale (measured at 750 instances: K within 5e-9 relative, the carried
S, Z within 1e-9). Decisions (healthy, certified, on the path) must be identical. The
kernel's ``jax.jvp`` is the JAX step's by construction, so it is checked against
central differences of the kernel's own primal (tests/test_lmi_track.py runs its
derivative test through the kernel too). Instances: the paper's per-channel problems
(tests/test_lmi_jax.py), as in tests/test_lmi_track.py.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmc_jax.lmi import _jax_api as api, _jax_track as trk, _kernel
from test_lmi_jax import _numpy_min_eig, paper_instances
from test_lmi_track import N, SOLVER, TRACK, _converged, _prob, jitted

# one xdist group with tests/test_lmi_track.py: the same solve (and, with the kernel
# chosen by "auto", the same step) compiled once for both modules, not on two workers
# at the same time
pytestmark = [pytest.mark.skipif(not _kernel.available(),
                                 reason=f"no CPU kernel: {_kernel.unavailable_reason()}"),
              pytest.mark.xdist_group("lmi-track")]

JAX = TRACK._replace(kernel="jax")
FFI = TRACK._replace(kernel="ffi")


def _fns(cfg):
    return jitted("start", cfg), jitted("step", cfg)


@pytest.fixture(scope="module")
def setup():
    inst, args, res, W1 = _converged(jitted("solve", SOLVER))
    return inst, args, W1, {"jax": _fns(JAX), "ffi": _fns(FFI)}


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _same_decisions(r1, r2):
    for name in ("certified", "healthy", "on_path"):
        np.testing.assert_array_equal(np.asarray(getattr(r1, name)),
                                      np.asarray(getattr(r2, name)), err_msg=name)


def test_kernel_follows_the_jax_step_on_moving_data(setup):
    """30 steps on data that move as in test_lmi_track (state ×0.99 a step, |u| bound
    ±0.1 %).

    One step from the same state (the JAX path's carried iterate): every decision
    identical; where the step lengths agree, gains, bounds and the next S, Z within
    rounding. The step-length search compares pivots against zero, so a rounding
    difference can move a step length by one bisection level: such rows are counted
    (measured: none of 360; worst difference elsewhere 9.7e-10) and must still agree on
    ``a`` within the gap target.
    Each path carrying its own iterate for the 30 steps: the same decisions and, on
    the path, ``a`` within 5·gap_target of the other (each is within 1 + 5·gap_target
    of the optimum there, tests/test_lmi_track.py; measured: 2.8e-13 on the path, 1.6e-3
    off it, where the engine re-solves; the Newton step contracts both towards the path)."""
    (A, B, x, umax, ymax), args, W1, fns = setup
    Tj = fns["jax"][0](*args, W1)
    Tf = fns["ffi"][0](*args, W1)
    np.testing.assert_array_equal(np.asarray(Tj.valid), np.asarray(Tf.valid))
    assert _rel(Tf.Q, Tj.Q) < 1e-9 and _rel(Tf.a, Tj.a) < 1e-9
    rng = np.random.default_rng(0)
    worst, flips, carried = 0.0, 0, 0.0
    for k in range(30):
        x = x * 0.99
        umax = umax * (1.0 + rng.uniform(-1e-3, 1e-3, N))
        a = tuple(jnp.asarray(v) for v in (A, B, x, umax, ymax))
        rj, Tj_next = fns["jax"][1](*a, Tj)
        r1, T1 = fns["ffi"][1](*a, Tj)  # one step from the same state
        rf, Tf = fns["ffi"][1](*a, Tf)  # the kernel's own carried iterate
        _same_decisions(rj, r1)
        _same_decisions(rj, rf)
        agree = np.all(np.abs(np.asarray(r1.steps) - np.asarray(rj.steps)) < 1e-6, axis=1)
        flips += int((~agree).sum())
        sel = lambda t: np.asarray(t)[agree]  # noqa: E731
        for name in ("K", "Q", "Y", "a", "rel_gap"):
            e = _rel(sel(getattr(r1, name)), sel(getattr(rj, name)))
            assert e < 1e-7, (k, name, e)
            worst = max(worst, e)
        for Xj, X1 in zip(Tj_next.S + Tj_next.Z, T1.S + T1.Z):
            assert _rel(sel(X1), sel(Xj)) < 1e-7, k
        gap = np.abs(np.asarray(r1.a) / np.asarray(rj.a) - 1.0)
        assert gap.max() < TRACK.gap_target, (k, gap.max())
        # the carried iterates: each within 1 + 5·gap_target of the optimum where on the
        # path (test_lmi_track), so within that of each other
        on = np.asarray(rj.on_path)
        gap = np.abs(np.asarray(rf.a) / np.asarray(rj.a) - 1.0)[on]
        assert gap.max(initial=0.0) < 5 * TRACK.gap_target, (k, gap.max())
        carried = max(carried, gap.max(initial=0.0))
        Tj = Tj_next
    print(f"one step: worst relative difference {worst:.1e}, step-length flips {flips} of "
          f"{30 * N}; carried 30 steps: a within {carried:.1e}")
    assert flips <= 0.05 * 30 * N


def test_kernel_several_iterations_match(setup):
    """``iterations = 4`` (the kernel loops inside one call) against the JAX loop."""
    (A, B, x, umax, ymax), args, W1, fns = setup
    cj, cf = JAX._replace(iterations=4), FFI._replace(iterations=4)
    Tj = fns["jax"][0](*args, W1)
    a = tuple(jnp.asarray(v) for v in (A, B, x * 0.97, umax, ymax))
    rj, _ = jitted("step", cj)(*a, Tj)
    rf, _ = jitted("step", cf)(*a, Tj)
    _same_decisions(rj, rf)
    assert _rel(rf.K, rj.K) < 1e-7 and _rel(rf.a, rj.a) < 1e-9


def test_a_row_does_not_depend_on_its_batch(setup):
    """The kernel runs eight instances per vector (lanes); every lane's arithmetic is its
    own, so an instance's result is bit for bit the same whatever batch it is in: alone,
    in a batch that is not a multiple of eight, reversed, or under two vmaps (what
    makes a replayed draw reproduce its row, whatever its batch-mates)."""
    (A, B, x, umax, ymax), args, W1, fns = setup
    T = fns["jax"][0](*args, W1)
    a = tuple(jnp.asarray(v) for v in (A, B, x * 0.99, umax, ymax))
    ref, _ = fns["ffi"][1](*a, T)
    one = jax.jit(lambda *p: trk.step(_prob(*p[:5]), p[5], FFI))
    take = lambda tree, i: jax.tree_util.tree_map(lambda v: v[i], tree)  # noqa: E731
    for i in (0, 5, N - 1):
        r, _ = one(*(v[i] for v in a), take(T, i))
        np.testing.assert_array_equal(np.asarray(r.K), np.asarray(ref.K)[i])
    rev = jnp.arange(N)[::-1]
    r, _ = fns["ffi"][1](*(v[rev] for v in a), take(T, rev))
    np.testing.assert_array_equal(np.asarray(r.K)[::-1], np.asarray(ref.K))
    two = jax.jit(jax.vmap(jax.vmap(lambda *p: trk.step(_prob(*p[:5]), p[5], FFI))))
    sh = lambda v: v.reshape((3, N // 3) + v.shape[1:])  # noqa: E731
    r, _ = two(*(sh(v) for v in a), jax.tree_util.tree_map(sh, T))
    np.testing.assert_array_equal(np.asarray(r.K).reshape(np.shape(ref.K)), np.asarray(ref.K))


def test_broken_iterates_are_flagged_and_do_not_touch_their_neighbours(setup):
    """An S block with a NaN, a Z block that is not positive definite and an invalid
    state: not healthy and not certified in both paths; every other instance exactly as
    in the clean batch."""
    (A, B, x, umax, ymax), args, W1, fns = setup
    T = fns["jax"][0](*args, W1)
    a = tuple(jnp.asarray(v) for v in (A, B, x * 0.99, umax, ymax))
    clean, _ = fns["ffi"][1](*a, T)
    S = list(T.S)
    S[-1] = S[-1].at[1, 0, 3, 3].set(jnp.nan)
    Z = list(T.Z)
    Z[0] = Z[0].at[2, 0, 0, 0].set(-1.0)
    bad = T._replace(S=tuple(S), Z=tuple(Z), valid=T.valid.at[3].set(False))
    rj, _ = fns["jax"][1](*a, bad)
    rf, _ = fns["ffi"][1](*a, bad)
    _same_decisions(rj, rf)
    hit = np.zeros(N, bool)
    hit[[1, 2, 3]] = True
    assert not np.asarray(rf.healthy)[hit].any() and not np.asarray(rf.certified)[hit].any()
    np.testing.assert_array_equal(np.asarray(rf.K)[~hit], np.asarray(clean.K)[~hit])


def test_kernel_jvp_matches_differences_of_the_kernel(setup):
    """``jax.jvp`` of a kernel step (its rule: the JAX step's derivative) against
    central differences of the kernel's own primal in the state (h = 1e-4 of its size,
    as in test_lmi_track; instances whose step lengths switch between x ± h left out)."""
    (A, B, x, umax, ymax), args, W1, fns = setup
    T = fns["jax"][0](*args, W1)
    A_, B_, x_, u_, y_ = args
    dx = jnp.asarray(np.random.default_rng(7).normal(size=np.shape(x))
                     * np.abs(np.asarray(x)).max(axis=1, keepdims=True))

    def f(xx):
        r, _ = fns["ffi"][1](A_, B_, xx, u_, y_, T)
        return r.K, r.steps

    (K, steps), (dK, _) = jax.jvp(f, (x_,), (dx,))
    h = 1e-4
    Kp, sp = f(x_ + h * dx)
    Km, sm = f(x_ - h * dx)
    same = np.all(np.asarray(sp) == np.asarray(sm), axis=1) & np.all(
        np.asarray(sp) == np.asarray(steps), axis=1)
    assert same.sum() >= N // 2
    fd = (np.asarray(Kp) - np.asarray(Km)) / (2 * h)
    for i in np.flatnonzero(same):
        np.testing.assert_allclose(np.asarray(dK)[i], fd[i], rtol=1e-5,
                                   atol=1e-5 * np.abs(fd[i]).max())


def test_kernel_choice_is_checked(monkeypatch):
    """A kernel name outside the allowed ones is refused naming the field; ``"ffi"``
    without a kernel stops with the reason; ``"auto"`` then runs the JAX step."""
    with pytest.raises(ValueError, match=r"TrackConfig.kernel: got 'gpu', allowed"):
        trk.use_kernel(TRACK._replace(kernel="gpu"))
    with pytest.raises(ValueError, match=r"IPMConfig.kernel: got 'C', allowed"):
        _kernel.use("C", "IPMConfig.kernel")
    assert trk.use_kernel(FFI) and not trk.use_kernel(JAX)
    monkeypatch.setattr(_kernel, "_load", lambda: "no C++ compiler on PATH (set CXX)")
    with pytest.raises(RuntimeError, match="not available: no C\\+\\+ compiler"):
        trk.use_kernel(FFI)
    assert not trk.use_kernel(TRACK._replace(kernel="auto"))


def test_a_failed_build_leaves_nothing_behind(tmp_path, monkeypatch):
    """A compiler that fails: the error names the command and its output, and the
    cache folder holds no library (nothing half-written is ever loaded)."""
    monkeypatch.setenv("CXX", "false")
    out = tmp_path / "kernels" / "track_newton-test.so"
    with pytest.raises(RuntimeError, match="failed"):
        _kernel._build(out)
    assert list(out.parent.iterdir()) == []
    monkeypatch.setenv("HMC_JAX_KERNEL_CACHE", str(tmp_path / "cache"))
    assert _kernel._library_path().parent == tmp_path / "cache"


# ------------------------------------------------------------------ the solve's loop


def _solver(kernel, **kw):
    return jitted("solve", api.JaxConfig(ipm=SOLVER.ipm._replace(kernel=kernel, **kw),
                                         tangent="iterations"))


@pytest.fixture(scope="module")
def solves():
    """24 paper instances (the last two infeasible), cold and then warm on the next
    state (×0.98), by the JAX loop and by the kernel."""
    A, B, x, umax, ymax = paper_instances(24, seed=11)
    args = tuple(jnp.asarray(v) for v in (A, B, x, umax, ymax))
    w0 = api.warm_init(_prob(*(v[0] for v in args)))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (24,) + v.shape), w0)
    args2 = tuple(jnp.asarray(v) for v in (A, B, x * 0.98, umax, ymax))
    out = {}
    for kernel in ("jax", "ffi"):
        f = _solver(kernel)
        r1, W1 = f(*args, W)
        r2, _ = f(*args2, W1)
        out[kernel] = (r1, r2)
    inst = dict(A=A, B=B, x=x, umax=umax, ymax=ymax)
    return inst, dict(inst, x=x * 0.98), out


def test_kernel_solve_matches_the_jax_loop(solves):
    """Cold and warm: the same status on every instance, the same iteration count on
    (nearly) all, ``a`` within 1e-8 and ``K`` within 1e-5 relative where certified
    (measured at 750 instances: a 7e-9, K 3e-6, iterations equal on 99 %)."""
    _, _, out = solves
    for r_j, r_f in zip(out["jax"], out["ffi"]):
        st = np.asarray(r_j.status)
        np.testing.assert_array_equal(np.asarray(r_f.status), st)
        assert np.mean(np.asarray(r_f.iterations) == np.asarray(r_j.iterations)) >= 0.9
        ok = st == api.CERTIFIED_CODE
        assert ok.sum() >= 18
        ea = np.abs(np.asarray(r_f.a)[ok] / np.asarray(r_j.a)[ok] - 1.0)
        assert ea.max() < 1e-8
        assert _rel(np.asarray(r_f.K)[ok], np.asarray(r_j.K)[ok]) < 1e-5


def test_every_certified_kernel_solution_passes_numpy(solves):
    """The certificate, checked independently: every LMI matrix at every certified
    kernel solution has a positive smallest eigenvalue (numpy's eigvalsh); the two
    forced-infeasible instances come back infeasible."""
    inst, inst2, out = solves
    for p, r in ((inst, out["ffi"][0]), (inst2, out["ffi"][1])):
        st = np.asarray(r.status)
        for i in np.flatnonzero(st == api.CERTIFIED_CODE):
            assert _numpy_min_eig(p, i, r) > 0.0, i
        assert np.all(st[-2:] == api.INFEASIBLE_CODE)


def test_kernel_solve_stops_on_the_budget_like_the_loop(solves):
    """A budget of 3 iterations (cold 5): the same iteration counts, convergence flags
    and statuses as the JAX loop, whatever is left unconverged."""
    inst, _, _ = solves
    args = tuple(jnp.asarray(inst[k]) for k in ("A", "B", "x", "umax", "ymax"))
    w0 = api.warm_init(_prob(*(v[0] for v in args)))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (24,) + v.shape), w0)
    rj, _ = _solver("jax", max_iter=3, cold_iter=5)(*args, W)
    rf, _ = _solver("ffi", max_iter=3, cold_iter=5)(*args, W)
    np.testing.assert_array_equal(np.asarray(rf.iterations), np.asarray(rj.iterations))
    np.testing.assert_array_equal(np.asarray(rf.converged), np.asarray(rj.converged))
    np.testing.assert_array_equal(np.asarray(rf.status), np.asarray(rj.status))
    assert np.asarray(rf.iterations).max() == 5


def test_kernel_solve_jvp_matches_differences(solves):
    """``jax.jvp`` of a warm kernel solve in the state (its rule: the JAX loop's forward
    derivative) against central differences of the kernel's own ``a`` (h = 1e-4 of the
    state's size; instances whose iteration count changes between x ± h left out)."""
    inst, _, out = solves
    args = [jnp.asarray(inst[k]) for k in ("A", "B", "x", "umax", "ymax")]
    w0 = api.warm_init(_prob(*(v[0] for v in args)))
    W = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (24,) + v.shape), w0)
    # the loop form of the small factorisations (unroll=False): the rule traces the JAX
    # loop, and its unrolled form made this the suite's largest program but one (92 s
    # of compile, issue 30); the kernel's rule is what is tested, not the unrolling
    f = _solver("ffi", unroll=False)
    _, W1 = f(*args, W)
    x = args[2]
    dx = jnp.asarray(np.random.default_rng(3).normal(size=np.shape(x))
                     * np.abs(np.asarray(x)).max(axis=1, keepdims=True))

    def g(xx):
        r, _ = f(args[0], args[1], xx, args[3], args[4], W1)
        return r.a, r.iterations

    (a, it), (da, _) = jax.jvp(g, (x * 0.98,), (dx,))
    h = 1e-4
    ap, ip = g(x * 0.98 + h * dx)
    am, im = g(x * 0.98 - h * dx)
    ok = (np.asarray(ip) == np.asarray(im)) & (np.asarray(ip) == np.asarray(it)) & np.isfinite(
        np.asarray(a))
    assert ok.sum() >= 10
    fd = (np.asarray(ap) - np.asarray(am)) / (2 * h)
    np.testing.assert_allclose(np.asarray(da)[ok], fd[ok], rtol=1e-4,
                               atol=1e-6 * np.abs(np.asarray(a)[ok]).max())
