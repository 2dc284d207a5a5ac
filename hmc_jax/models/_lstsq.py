"""Small dense least squares in plain ``jax.numpy``: Householder QR and an unrolled
Cholesky, no LAPACK.

Why not ``jnp.linalg.qr`` / ``lstsq`` / ``solve``: those lower to LAPACK custom calls on
CPU, and a batched engine that ran them inside ``lax.scan`` deadlocked on this machine.
Everything here is elementwise arithmetic, reductions and static slices, so it jits,
vmaps and scans like any other ``jnp`` code. The column count ``n`` is static and
small (≤ 6 in ``gray_id``), so the column loop is unrolled in Python.

Method (Golub & Van Loan, *Matrix Computations*, 4th ed., Alg. 5.1.1 and §5.3.3):
for column i, the reflector H_i = I − β v vᵀ with v = x + sign(x₀)‖x‖e₁ maps the
sub-column x = A[i:, i] to −sign(x₀)‖x‖e₁. Applying H_n⋯H_1 to the augmented matrix
[A | b] gives [R | c] with Qᵀb = c on top; min‖Ax − b‖ is solved by R x = c[:n].
The QR path never forms the normal equations (AᵀA)x = Aᵀb: they square the condition
number. The Cholesky functions below solve exactly those, for the caller that only has
the Gram matrix (``gray_id``'s sliding solver, which equilibrates and regularises first).
"""
from __future__ import annotations

import jax.numpy as jnp
from jax import lax


def householder_triangularize(M, n):
    """Apply n Householder reflections to the columns 0..n−1 of ``M`` (m, p), p ≥ n.

    Returns ``M`` with its first n columns upper-triangular (entries below the diagonal
    set to exact zeros) and the same orthogonal transform applied to columns n..p−1.
    A zero sub-column leaves the reflector at the identity (β = 0), so an all-zero
    column gives R_ii = 0 instead of NaN. A ``fori_loop`` with row/column masks keeps
    shapes static, so the compiled program does not grow with n.
    """
    m = M.shape[0]
    rows = jnp.arange(m)

    def reflect(i, M):
        col = M[:, i]
        x = jnp.where(rows >= i, col, 0.0)
        x0 = col[i]
        norm = jnp.sqrt(jnp.sum(x * x))
        sign = jnp.where(x0 >= 0, 1.0, -1.0).astype(M.dtype)
        v = x + jnp.where(rows == i, sign * norm, 0.0)
        vtv = 2.0 * norm * (norm + jnp.abs(x0))  # = vᵀv, computed without cancellation
        beta = jnp.where(vtv > 0, 2.0 / jnp.where(vtv > 0, vtv, 1.0), 0.0)
        M = M - beta * jnp.outer(v, v @ M)  # columns < i: v @ M[:, j] = 0 exactly
        # The reflected column is exactly (…, −sign·‖x‖, 0, …, 0); write it exactly.
        diag = jnp.where(vtv > 0, -sign * norm, 0.0)
        new = jnp.where(rows < i, col, jnp.where(rows == i, diag, 0.0))
        return M.at[:, i].set(new)

    return lax.fori_loop(0, min(n, m), reflect, M)


def back_substitute(R, c, rtol=None):
    """Solve the upper-triangular system R x = c; c may be (n,) or (n, k).

    A pivot with |R_ii| ≤ rtol·max|R_jj| is treated as zero and its unknown set to 0
    (the basic solution of a rank-deficient problem, Golub & Van Loan §5.5.5);
    rtol defaults to n·eps. Entries of R below the diagonal must be zero.
    Returns ``(x, rank_deficient)``.
    """
    n = R.shape[0]
    if rtol is None:
        rtol = n * jnp.finfo(R.dtype).eps
    d = jnp.abs(jnp.diagonal(R))
    ok = d > rtol * jnp.max(d)

    def step(t, x):
        i = n - 1 - t
        rhs = c[i] - R[i] @ x  # x[j] = 0 for j ≤ i, so only the solved part counts
        piv = jnp.where(ok[i], R[i, i], 1.0)
        return x.at[i].set(jnp.where(ok[i], rhs / piv, 0.0))

    x = lax.fori_loop(0, n, step, jnp.zeros_like(c))
    return x, ~jnp.all(ok)


def equilibrate(A):
    """Column norms of ``A`` with zero columns guarded to 1: returns ``(A / s, s)``."""
    s = jnp.sqrt(jnp.sum(A * A, axis=0))
    s = jnp.where(s > 0, s, 1.0)
    return A / s, s


def triangular_cond(R):
    """Frobenius condition number κ_F(R) = ‖R‖_F ‖R⁻¹‖_F of a square triangular R.

    It bounds the 2-norm condition number: κ₂ ≤ κ_F ≤ n κ₂. R⁻¹ comes from back
    substitution on the identity (n is tiny). Returns +inf for a numerically
    singular R (a pivot below n·eps relative to the largest).
    """
    n = R.shape[0]
    Rinv, singular = back_substitute(R, jnp.eye(n, dtype=R.dtype))
    kappa = jnp.sqrt(jnp.sum(R * R)) * jnp.sqrt(jnp.sum(Rinv * Rinv))
    return jnp.where(singular, jnp.inf, kappa)


def lstsq_qr(A, b):
    """min ‖A x − b‖₂ for tall A (m, n), m ≥ n, by equilibrated Householder QR.

    Columns are scaled to unit norm first (x = z / s), which makes the result invariant
    to the units of each regressor. Returns ``(x, cond)`` with cond = κ_F of the
    equilibrated R (+inf when rank-deficient; then the deficient unknowns are 0).
    """
    As, s = equilibrate(A)
    n = A.shape[1]
    M = householder_triangularize(jnp.concatenate([As, b[:, None]], axis=1), n)
    R, c = M[:n, :n], M[:n, n]
    z, _ = back_substitute(R, c)
    return z / s, triangular_cond(R)


# --------------------------------------------------------------------------------------
# Normal equations of a tiny symmetric system, unrolled to scalars.
#
# For the sliding identifier (gray_id, solver="sliding") the data arrive as a Gram
# matrix, so the solve is a Cholesky factorisation M = L Lᵀ (Golub & Van Loan,
# Alg. 4.2.1, column by column) and two triangular substitutions. With n ≤ 6 it is
# written out entry by entry on lists of arrays: every operation is elementwise on the
# leading (batch) axes, with no n-sized arrays, reductions or loops, which XLA on CPU
# runs far faster than masked vector steps for matrices this small. Two XLA habits
# shape the code: it recomputes cheap shared values inside every consumer kernel but
# stores expensive ones (divisions, square roots), hence ``_div``; and a fused kernel
# whose output stacks several such values recomputes the shared work for each entry,
# so callers should combine results without ``jnp.stack`` where it matters (gray_id
# sums one-hot rows).


def _dot(xs, ys):
    """Σ x_k y_k over two Python lists of arrays (None for an empty sum)."""
    out = None
    for x, y in zip(xs, ys):
        out = x * y if out is None else out + x * y
    return out


def _cholesky(m, tol):
    """Cholesky factor of the symmetric matrix given as a list of lists of arrays.

    Column j's pivot d_j = m_jj − Σ_k L_jk² is accepted when d_j > tol. A pivot at or
    below tol is treated as zero: column j of L is set to 0 and ``_div`` by its L_jj
    gives 0, so the solves leave unknown j at 0 and the others do not see it (the basic
    solution of a rank-deficient system, as ``back_substitute`` gives from a QR factor).
    Only the lower triangle is read. Returns ``(L, diag, ok)``: L[i][j] for i > j,
    diag[j] = L_jj (1 where rejected), ok[j] the accepted pivots.
    """
    n = len(m)
    L = [[None] * n for _ in range(n)]
    diag, ok = [None] * n, [None] * n
    for j in range(n):
        s = _dot(L[j][:j], L[j][:j])
        d = m[j][j] if s is None else m[j][j] - s
        ok[j] = d > tol
        diag[j] = jnp.sqrt(jnp.where(ok[j], d, 1.0))
        for i in range(j + 1, n):
            s = _dot(L[i][:j], L[j][:j])
            L[i][j] = _div(m[i][j] if s is None else m[i][j] - s, diag[j], ok[j])
    return L, diag, ok


def _div(num, den, ok):
    """num / den where ok, else 0. A true division, not a product with 1/den: XLA
    treats a division as expensive, so a value used by several later entries is
    computed once and stored instead of being recomputed inside every consumer (which
    made the unrolled solve about five times slower)."""
    return jnp.where(ok, num / den, 0.0)


def _entries(M):
    n = M.shape[-1]
    return [[M[..., i, j] for j in range(n)] for i in range(n)]


def cholesky_solve_entries(m, b, tol):
    """x with M x = b, M symmetric positive (semi)definite given entry by entry.

    m: list of n lists of arrays (only m[i][j], j ≤ i, is read), b: list of n arrays.
    Rejected pivots (≤ tol, see ``_cholesky``) leave their unknowns at 0.
    Returns ``(x, ok)``, both lists of n arrays.
    """
    n = len(b)
    L, diag, ok = _cholesky(m, tol)
    y = [None] * n
    for i in range(n):  # L y = b
        s = _dot(L[i][:i], y[:i])
        y[i] = _div(b[i] if s is None else b[i] - s, diag[i], ok[i])
    x = [None] * n
    for i in reversed(range(n)):  # Lᵀ x = y
        s = _dot([L[k][i] for k in range(i + 1, n)], x[i + 1:])
        x[i] = _div(y[i] if s is None else y[i] - s, diag[i], ok[i])
    return x, ok


def cholesky_inverse_trace_entries(m, tol):
    """trace(M⁻¹) = ‖L⁻¹‖_F² of symmetric M given entry by entry, and whether every
    pivot passed. L⁻¹ is formed by forward substitution on the identity, column by
    column, and only its squared entries are summed (no n × n output is assembled)."""
    n = len(m)
    L, diag, ok = _cholesky(m, tol)
    total, all_ok = None, ok[0]
    for j in range(n):
        W = [_div(1.0, diag[j], ok[j])]  # column j of L⁻¹, rows j..n−1
        for i in range(j + 1, n):
            W.append(_div(-_dot(L[i][j:i], W), diag[i], ok[i]))
        s = _dot(W, W)
        total = s if total is None else total + s
        all_ok = all_ok & ok[j]
    return total, all_ok


def cholesky_solve(M, b, tol):
    """``cholesky_solve_entries`` on arrays: M (..., n, n), b (..., n) → (x, ok) (..., n)."""
    n = M.shape[-1]
    x, ok = cholesky_solve_entries(_entries(M), [b[..., i] for i in range(n)], tol)
    return jnp.stack(x, axis=-1), jnp.stack(ok, axis=-1)


def cholesky_inverse_trace(M, tol):
    """``cholesky_inverse_trace_entries`` on an array M (..., n, n)."""
    return cholesky_inverse_trace_entries(_entries(M), tol)
