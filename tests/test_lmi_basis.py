"""The JAX solver's pieces rewritten for speed (issue 19), against independent references.

* The closed-form affine basis (``_jax_basis``: a static gather from the data) against
  the basis obtained by evaluating ``lmi_blocks`` at ``v = 0`` and the unit vectors
  (``affine_blocks_by_evaluation``) and against numpy's ``lmi_blocks`` at a random
  point, for every optional structure (disturbance, input bound, output rows, several
  vertices and inputs).
* The step-length rule (``_jax_ipm._max_step``: ``1/frac`` if it passes, else a
  log-scale bisection) against a numpy transcription of the same rule whose
  feasibility test is ``numpy.linalg.eigvalsh`` (not pivots).
* Cholesky's ``ok`` read from ``L``'s diagonal (unrolled) against the AND of the pivot
  tests of the loop version and against numpy's eigenvalues.
* The Schur complement (``_jax_ipm._schur``: products of ``L⁻¹F_j`` with ``Z``) against
  the HKM definition ``M_jk = Σ_i tr(F_ij S_i⁻¹ F_ik Z_i)`` in numpy, also where a dual
  block is singular (a converging dual: its Cholesky fails, ``M`` must not).
"""
from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from hmc_jax.lmi import _jax_basis, _jax_ipm, lmi_blocks
from hmc_jax.lmi import _jax_linalg as la
from hmc_jax.lmi._jax_problem import (BlockGroup, affine_blocks, affine_blocks_by_evaluation,
                                      normalise, problem_from_arrays, structure, unpack)

pytestmark = pytest.mark.timeout(300)


def _problem(rng, *, L=1, n=3, m=1, p=3, q=1, disturbance=True, umax=True, outputs=2):
    A = rng.normal(size=(L, n, n))
    B = rng.normal(size=(L, n, m))
    kw = {}
    if disturbance:
        kw.update(Bd=rng.normal(size=(n, 1)), gamma=2.0 + rng.random(), dmax=0.5 + rng.random())
    if umax:
        kw["umax"] = 0.5 + rng.random(m)
    if outputs:
        kw.update(C=rng.normal(size=(outputs, n)), ymax=0.5 + rng.random(outputs))
    return problem_from_arrays(A, B, rng.normal(size=n), rng.normal(size=(p, n)),
                               rng.normal(size=(q, m)), **kw)


STRUCTURES = {
    "paper channel": {},
    "no disturbance": {"disturbance": False},
    "no input bound": {"umax": False},
    "no outputs": {"outputs": 0},
    "bare Kothare": {"disturbance": False, "umax": False, "outputs": 0},
    "two vertices, two inputs": {"L": 2, "m": 2, "q": 2},
}


@pytest.mark.parametrize("name", list(STRUCTURES))
def test_closed_form_basis_equals_evaluated_basis(name):
    rng = np.random.default_rng(sorted(STRUCTURES).index(name))
    probs = [_problem(rng, **STRUCTURES[name]) for _ in range(4)]
    st = structure(probs[0])
    stack = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *probs)

    def both(p):
        data, _, _ = normalise(p)
        return affine_blocks(st, data, 1e-7)[0], affine_blocks_by_evaluation(st, data, 1e-7)[0]

    new, ref = jax.jit(jax.vmap(both))(stack)
    assert affine_blocks(st, normalise(probs[0])[0], 0.0)[1] == \
        affine_blocks_by_evaluation(st, normalise(probs[0])[0], 0.0)[1]
    for g_new, g_ref in zip(new, ref):
        for a, b in ((g_new.F0, g_ref.F0), (g_new.Fz, g_ref.Fz)):
            a, b = np.asarray(a), np.asarray(b)
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-15 * np.abs(b).max())

    # and against numpy's lmi_blocks at a random decision vector (independent of jnp)
    data, _, _ = normalise(probs[0])
    v = rng.normal(size=st.n_vars)
    groups, names = affine_blocks(st, data, 0.0)
    Q, Y, a, X = (None if t is None else np.asarray(t) for t in unpack(st, jnp.asarray(v)))
    ref_np = lmi_blocks(jax.tree_util.tree_map(np.asarray, data), Q, Y, a, X, bmat=np.block)
    for g, keys in zip(groups, names):
        F = np.asarray(g.F0) + np.einsum("j,bjkl->bkl", v, np.asarray(g.Fz))
        for b, nm in enumerate(keys):
            M = (ref_np[nm] + ref_np[nm].T) / 2
            np.testing.assert_allclose(F[b], M, rtol=1e-12, atol=1e-12 * np.abs(M).max())


def test_basis_plan_refuses_a_definition_that_is_not_bilinear():
    """The trace-time self-check: a plan whose coefficient is wrong (as a non-bilinear
    lmi_blocks would give) is refused with the LMI's name."""
    rng = np.random.default_rng(0)
    st = structure(_problem(rng))
    plans, names = _jax_basis.plan(st)
    bad = list(plans)
    p = bad[-1]
    coefz = p.coefz.copy()
    coefz[0, np.flatnonzero(coefz[0])[0]] *= 2.0
    bad[-1] = p._replace(coefz=coefz)
    with pytest.raises(AssertionError, match="dissipation"):
        _jax_basis._check_bilinear(st, tuple(bad), names)


def _max_step_numpy(Lis, dX, frac, bisect):
    """The rule of ``_max_step`` with eigenvalues deciding feasibility: α = 1/frac if
    I + αD ≻ 0 for every block, else ``bisect`` log-scale bisection steps from the
    Frobenius bound; min(1, frac·α)."""
    Ds = [np.einsum("...ij,...jk,...lk->...il", Li, d, Li) for Li, d in zip(Lis, dX)]
    Ds = [(D + np.swapaxes(D, -1, -2)) / 2 for D in Ds]
    nrm = np.sqrt(sum(np.sum(D * D) for D in Ds))
    hi = 1.0 / frac
    lo = min(0.999 / max(nrm, 1e-300), hi)
    feas = lambda al: all(np.linalg.eigvalsh(np.eye(D.shape[-1]) + al * D).min() > 0  # noqa: E731
                          for D in Ds)
    if feas(hi):
        return min(1.0, frac * hi)
    for _ in range(bisect):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if feas(mid) else (lo, mid)
    return min(1.0, frac * lo)


@pytest.mark.parametrize("unroll", [True, False])
def test_step_length_follows_its_rule(unroll):
    rng = np.random.default_rng(3)
    cases = []
    for scale in (0.01, 0.3, 1.0, 3.0, 30.0):  # full steps, cut steps, tiny steps
        S = [np.eye(k) + 0.1 * (lambda M: M @ np.swapaxes(M, -1, -2))(rng.normal(size=(nb, k, k)))
             for nb, k in ((1, 11), (3, 4))]
        dS = [scale * (lambda M: (M + np.swapaxes(M, -1, -2)) / 2)(rng.normal(size=s.shape))
              for s in S]
        cases.append((S, dS))
    for S, dS in cases:
        Lis = [np.linalg.inv(np.linalg.cholesky(s)) for s in S]
        got = float(_jax_ipm._max_step([jnp.asarray(x) for x in Lis],
                                       [jnp.asarray(x) for x in dS], 0.95, 6, unroll))
        want = _max_step_numpy(Lis, dS, 0.95, 6)
        assert got == pytest.approx(want, rel=1e-12)
        # and the step it gives keeps S + αΔS positive definite
        assert all(np.linalg.eigvalsh(s + got * d).min() > 0 for s, d in zip(S, dS))


@pytest.mark.parametrize("k", [1, 4, 11])
def test_cholesky_ok_is_the_pivot_test(k):
    """``ok`` of the unrolled Cholesky (read from L's diagonal) equals the AND of the
    pivot tests of the loop version and numpy's positive definiteness, on definite,
    indefinite, singular and non-finite matrices."""
    rng = np.random.default_rng(k)
    M = rng.normal(size=(40, k, k))
    F = M @ np.swapaxes(M, -1, -2) + 1e-3 * np.eye(k)
    shift = np.linalg.eigvalsh(F)[:, 0]
    F[10:20] -= (shift[10:20] + 1e-2)[:, None, None] * np.eye(k)  # indefinite
    F[20:25] -= shift[20:25, None, None] * np.eye(k)  # singular (within rounding)
    F[25, 0, 0] = np.nan
    F[26, k - 1, k - 1] = -np.inf
    unrolled = np.asarray(la.cholesky(jnp.asarray(F), True)[1])
    loop = np.asarray(la.cholesky(jnp.asarray(F), False)[1])
    sure = list(range(10)) + list(range(10, 20)) + [25, 26] + list(range(27, 40))
    np.testing.assert_array_equal(unrolled[sure], loop[sure])
    for i in sure:
        if i in (25, 26):
            assert not unrolled[i]
        else:
            assert unrolled[i] == (np.linalg.eigvalsh(F[i]).min() > 0)


@pytest.mark.slow
def test_schur_complement_is_the_hkm_definition_also_for_a_singular_dual():
    rng = np.random.default_rng(19)
    n, N = 5, 11
    sizes = ((1, 11), (3, 4), (1, 1))
    sym = lambda M: (M + np.swapaxes(M, -1, -2)) / 2  # noqa: E731
    Fz = [sym(rng.normal(size=(n, nb, N, k, k))) for nb, k in sizes]
    S = [(lambda M: M @ np.swapaxes(M, -1, -2) + 0.1 * np.eye(k))(rng.normal(size=(n, nb, k, k)))
         for nb, k in sizes]
    Z = [(lambda M: M @ np.swapaxes(M, -1, -2) + 0.1 * np.eye(k))(rng.normal(size=(n, nb, k, k)))
         for nb, k in sizes]
    r = rng.normal(size=(11, 3))
    Z[0][1, 0] = r @ r.T  # rank 3 of 11: positive semidefinite, singular
    Z[1][2, 1] = 0.0  # a dual block at zero (an inactive LMI at the optimum)
    want = np.zeros((n, N, N))
    for i in range(n):
        for F, Si, Zi in zip(Fz, S, Z):
            for b in range(F.shape[1]):
                T = np.linalg.solve(Si[i, b], F[i, b])  # S⁻¹ F_k, (N, k, k)
                want[i] += np.einsum("jkl,mlp,pk->jm", F[i, b], T, Zi[i, b])  # tr(F_j S⁻¹F_m Z)
    assert not bool(la.cholesky(jnp.asarray(Z[1][2, 1]))[1])  # a factor of Z fails there

    def schur(Fz, S, Z):
        Lis = [la.tril_inverse(la.cholesky(Si)[0]) for Si in S]
        return _jax_ipm._schur([BlockGroup(F0=None, Fz=F) for F in Fz], Lis, Z)  # reads Fz

    got = np.asarray(jax.vmap(schur)([jnp.asarray(F) for F in Fz], [jnp.asarray(x) for x in S],
                                     [jnp.asarray(x) for x in Z]))
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11 * np.abs(want).max())
    np.testing.assert_array_equal(got, np.swapaxes(got, -1, -2))

