"""Small dense symmetric linear algebra in plain ``jax.numpy`` (no LAPACK calls).

Why not ``jnp.linalg``: on the 2-core development machine with jaxlib 0.10, a jitted,
vmapped program calling batched ``jnp.linalg.cholesky``/``solve``/``eigh`` inside
``lax.scan`` deadlocked (the LAPACK FFI's parallel batch loop). The matrices of the LMI
solver are tiny (11×11 at most for the paper's channel), so everything here is written
with elementwise operations, reductions and ``einsum``; loops run over the static
matrix size only, never over data. Every function takes arrays with any leading batch
axes ``(..., k, k)``.

* :func:`cholesky` — right-looking ``F = LLᵀ`` with a flag for a non-positive pivot
  (not numerically positive definite); :func:`is_pd` — the same test without ``L``;
  :func:`tril_inverse` — ``L⁻¹`` by forward substitution; :func:`spd_solve`.
  Each comes as a Python loop over ``k`` (``unroll=True``: about 1.5× faster to run) or
  as a ``lax.fori_loop`` on masked full-size arrays (``unroll=False``: a smaller
  program; the whole solver compiles 2-3× faster, docs/lmi.md).
* :func:`eigvalsh`, :func:`min_eig` — parallel cyclic Jacobi (round-robin "circle"
  ordering, a fixed number of sweeps in a ``lax.fori_loop``): within 1e-13·‖M‖ of
  ``numpy.linalg.eigvalsh`` after 8 sweeps for ``k ≤ 12``, also at condition number
  1e12 (quadratic convergence; 6 sweeps leave ~5e-12·‖M‖ there).
"""
from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

#: Jacobi sweeps used unless told otherwise.
JACOBI_SWEEPS = 8


def _cholesky_loop(F):
    """:func:`cholesky`, one column per step of a ``lax.fori_loop`` (masked updates)."""
    k = F.shape[-1]
    idx = jnp.arange(k)

    def body(j, carry):
        A, L, ok = carry
        colA = jnp.take(A, j, axis=-1)  # (..., k)
        piv = jnp.take(colA, j, axis=-1)
        good = piv > 0.0
        col = jnp.where(idx >= j, colA, 0.0) / jnp.sqrt(jnp.where(good, piv, 1.0))[..., None]
        L = L + jnp.where(idx == j, col[..., :, None], 0.0)
        A = A - col[..., :, None] * col[..., None, :]
        return A, L, ok & good

    ok = jnp.ones(F.shape[:-2], dtype=bool)
    _, L, ok = jax.lax.fori_loop(0, k, body, (F, jnp.zeros_like(F), ok))
    return L, ok


def _is_pd_loop(F):
    """:func:`is_pd` as a ``lax.fori_loop``."""
    k = F.shape[-1]
    idx = jnp.arange(k)

    def body(j, carry):
        A, ok = carry
        row = jnp.take(A, j, axis=-2)  # (..., k)
        piv = jnp.take(row, j, axis=-1)
        good = piv > 0.0
        r = jnp.where(idx > j, row, 0.0) / jnp.where(good, piv, 1.0)[..., None]
        A = A - jnp.take(A, j, axis=-1)[..., :, None] * r[..., None, :]
        return A, ok & good

    return jax.lax.fori_loop(0, k, body, (F, jnp.ones(F.shape[:-2], dtype=bool)))[1]


def _tril_inverse_loop(L):
    """:func:`tril_inverse`, one row per step of a ``lax.fori_loop``."""
    k = L.shape[-1]
    idx = jnp.arange(k)
    eye = jnp.eye(k, dtype=L.dtype)

    def body(i, X):
        Li = jnp.take(L, i, axis=-2)  # row i of L, (..., k)
        r = (jnp.take(eye, i, axis=0) - jnp.einsum("...l,...lk->...k", Li, X))
        r = r / jnp.take(Li, i, axis=-1)[..., None]
        return X + jnp.where(idx == i, 1.0, 0.0)[:, None] * r[..., None, :]

    return jax.lax.fori_loop(0, k, body, jnp.zeros_like(L))


def _cholesky_unrolled(F):
    """:func:`cholesky` unrolled over ``k``, updating only the trailing submatrix."""
    k = F.shape[-1]
    A = F
    cols = []
    for j in range(k):
        piv = A[..., 0, 0]
        good = piv > 0.0
        col = A[..., :, 0] / jnp.sqrt(jnp.where(good, piv, 1.0))[..., None]  # (..., k-j)
        if j:
            col = jnp.concatenate([jnp.zeros(col.shape[:-1] + (j,), col.dtype), col], -1)
        cols.append(col)
        if j + 1 < k:
            c = col[..., j + 1 :]
            A = A[..., 1:, 1:] - c[..., :, None] * c[..., None, :]
    L = jnp.stack(cols, axis=-1)
    # ok from L's diagonal, L_jj = sqrt(piv) > 0 exactly when piv > 0 (else L_jj = piv
    # ≤ 0, or NaN), not as an AND along the elimination: a flag that depends on the
    # whole chain was fused into each consumer of it and the elimination recomputed
    # there, per element (docs/engine.md, "Where a tracking step's time went"). The
    # one difference: an infinite pivot gives L_jj = NaN, now "not ok".
    return L, jnp.all(jnp.diagonal(L, axis1=-2, axis2=-1) > 0.0, axis=-1)


def _is_pd_unrolled(F):
    """:func:`is_pd` unrolled: elimination without square roots, trailing updates."""
    k = F.shape[-1]
    ok = jnp.ones(F.shape[:-2], dtype=bool)
    A = F
    for j in range(k):
        piv = A[..., 0, 0]
        ok = ok & (piv > 0.0)
        if j + 1 < k:
            r = A[..., 0, 1:] / jnp.where(piv > 0.0, piv, 1.0)[..., None]
            A = A[..., 1:, 1:] - A[..., 1:, 0][..., :, None] * r[..., None, :]
    return ok


def _tril_inverse_unrolled(L):
    """:func:`tril_inverse` unrolled over the rows."""
    k = L.shape[-1]
    eye = jnp.eye(k, dtype=L.dtype)
    rows = []
    for i in range(k):
        r = eye[i]
        if i:
            prev = jnp.stack(rows, axis=-2)  # (..., i, k)
            r = r - jnp.einsum("...l,...lk->...k", L[..., i, :i], prev)
        rows.append(r / L[..., i, i][..., None])
    return jnp.stack(rows, axis=-2)


def cholesky(F, unroll: bool = True):
    """Lower-triangular ``L`` with ``F = LLᵀ``, and ``ok`` (every pivot ``> 0``).

    ``F``: (..., k, k) symmetric. Where a pivot is not positive, ``ok`` is False and
    that pivot is replaced by 1 so that ``L`` stays finite (its values are then
    meaningless). Returns ``(L, ok)``.
    """
    return (_cholesky_unrolled if unroll else _cholesky_loop)(F)


def is_pd(F, unroll: bool = True):
    """True where symmetric (..., k, k) ``F`` has a Cholesky factor (all pivots > 0)."""
    return (_is_pd_unrolled if unroll else _is_pd_loop)(F)


def pd_verdict(F):
    """:func:`is_pd` for a verdict that selects between large arrays (a certificate, a
    warm start's validity): always the loop form, whatever ``unroll`` says elsewhere.

    Unrolled, the elimination is a chain of slices and elementwise operations ending in
    one boolean; XLA fused that chain into each consumer of the boolean — a
    ``where(ok, S_new, S_old)`` over (n, k, k) blocks — and recomputed it for every
    element (measured: three such fusions of 1,139 instructions took 70 of the 224 µs
    of an engine tracking step, docs/engine.md). In a ``lax.fori_loop`` the verdict is
    a loop-carried value, computed once. Same operations as the unrolled form on the
    trailing submatrix, so the same pivots.
    """
    return _is_pd_loop(F)


def tril_inverse(L, unroll: bool = True):
    """``L⁻¹`` of a lower-triangular (..., k, k) ``L`` with nonzero diagonal."""
    return (_tril_inverse_unrolled if unroll else _tril_inverse_loop)(L)


def logdet_from_cholesky(L):
    """``log det F = 2 Σ log L_jj`` for ``F = L Lᵀ``."""
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def spd_solve(F, b, unroll: bool = True):
    """``F⁻¹ b`` for symmetric positive definite ``F`` (..., k, k), ``b`` (..., k).

    Returns ``(x, ok)``; ``ok`` is False where the Cholesky factorisation failed.
    """
    L, ok = cholesky(F, unroll)
    Li = tril_inverse(L, unroll)
    y = jnp.einsum("...ij,...j->...i", Li, b)
    return jnp.einsum("...ji,...j->...i", Li, y), ok


@lru_cache(maxsize=None)
def _round_robin(k: int) -> tuple[np.ndarray, int]:
    """Slot permutation for parallel Jacobi on an even size ``k``.

    The matrix is kept so that the pairs rotated together are the adjacent slots
    ``(2i, 2i+1)``. After each round the slots are gathered with the returned
    permutation, which realises one step of the round-robin "circle" schedule
    (player 0 fixed, the others rotate): after ``k − 1`` rounds every pair of the
    original indices has been rotated exactly once (checked in the tests).
    """
    h = k // 2
    # circle positions: position p holds a player; pairs (p, k-1-p) for p < h.
    # slot of position p: 2p for p < h, 2(k-1-p)+1 for p >= h.
    slot = np.array([2 * p if p < h else 2 * (k - 1 - p) + 1 for p in range(k)])
    # rotation of positions 1..k-1: the player at position p moves to position p+1
    # (k-1 wraps to 1); position 0 stays.
    nxt = np.array([0] + [p + 1 if p + 1 < k else 1 for p in range(1, k)])
    perm = np.empty(k, dtype=np.int64)  # new_slot_content[slot[nxt[p]]] = old[slot[p]]
    for p in range(k):
        perm[slot[nxt[p]]] = slot[p]
    return perm, k - 1


def _jacobi_round(A):
    """Rotate every adjacent slot pair (2i, 2i+1) of (..., k, k) ``A`` at once."""
    k = A.shape[-1]
    h = k // 2
    A4 = A.reshape(A.shape[:-2] + (h, 2, h, 2))
    app = jnp.diagonal(A[..., 0::2, 0::2], axis1=-2, axis2=-1)  # (..., h)
    aqq = jnp.diagonal(A[..., 1::2, 1::2], axis1=-2, axis2=-1)
    apq = jnp.diagonal(A[..., 0::2, 1::2], axis1=-2, axis2=-1)
    nz = apq != 0.0
    tau = (aqq - app) / (2.0 * jnp.where(nz, apq, 1.0))
    t = jnp.where(tau >= 0.0, 1.0, -1.0) / (jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau))
    t = jnp.where(nz, t, 0.0)
    c = 1.0 / jnp.sqrt(1.0 + t * t)
    s = t * c
    # A <- Jᵀ A J with J = [[c, s], [-s, c]] on each pair: rows, then columns
    cr, sr = c[..., :, None, None], s[..., :, None, None]  # (..., h, 1, 1)
    r0, r1 = A4[..., :, 0, :, :], A4[..., :, 1, :, :]  # (..., h, h, 2)
    A4 = jnp.stack([cr * r0 - sr * r1, sr * r0 + cr * r1], axis=-3)
    cc, sc = c[..., None, None, :], s[..., None, None, :]  # (..., 1, 1, h)
    c0, c1 = A4[..., 0], A4[..., 1]  # (..., h, 2, h)
    A4 = jnp.stack([cc * c0 - sc * c1, sc * c0 + cc * c1], axis=-1)
    return A4.reshape(A.shape)


def eigvalsh(M, sweeps: int = JACOBI_SWEEPS):
    """Eigenvalues (ascending) of symmetric (..., k, k) ``M``, by parallel Jacobi.

    The matrix is symmetrised first; an odd ``k`` is padded with one row/column whose
    diagonal entry lies above every eigenvalue (it is dropped from the output).
    """
    M = (M + jnp.swapaxes(M, -1, -2)) / 2.0
    k = M.shape[-1]
    if k == 1:
        return M[..., 0, :]
    kp = k + (k % 2)
    if kp != k:
        big = 2.0 * jnp.sqrt(jnp.sum(M * M, axis=(-2, -1))) + 1.0  # > ‖M‖₂
        pad = jnp.zeros(M.shape[:-2] + (kp, kp), M.dtype)
        pad = pad.at[..., :k, :k].set(M)
        M = pad.at[..., k, k].set(big)
    perm, rounds = _round_robin(kp)
    perm = jnp.asarray(perm)

    def body(_, A):
        A = _jacobi_round(A)
        return A[..., perm, :][..., :, perm]

    A = jax.lax.fori_loop(0, sweeps * rounds, body, M)
    ev = jnp.sort(jnp.diagonal(A, axis1=-2, axis2=-1), axis=-1)
    return ev[..., :k]


def min_eig(M, sweeps: int = JACOBI_SWEEPS):
    """Smallest eigenvalue of symmetric (..., k, k) ``M``."""
    return eigvalsh(M, sweeps)[..., 0]
