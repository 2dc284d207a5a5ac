"""The LMI problem as data for the JAX solver: normalisation, decision vector, basis.

Everything here is jittable and per instance (``jax.vmap`` adds batch axes). Structure
(which optional constraints exist, the sizes) is static and read from which fields are
``None`` and from array shapes; values are never branched on.

* :class:`JaxProblem` — the problem in the caller's units (the arguments of
  ``robust_gain``), as arrays.
* :func:`normalise` — the jittable twin of ``_scaling.normalise`` (the same four
  steps, the same formulas; ``‖W‖₂`` by plain-jnp Jacobi instead of LAPACK's SVD).
* :func:`pack` / :func:`unpack` — the decision vector ``v = (vech Q, vec Y, a, vech X)``.
* :func:`affine_blocks` — every LMI matrix as ``F_i(v) = F_i0 + Σ_j v_j F_ij``, in
  closed form: one static gather from the data (``_jax_basis``, whose coefficients are
  probed from the one problem definition ``_blocks.lmi_blocks`` once per structure),
  grouped by matrix size so that each group is one stacked array;
  :func:`affine_blocks_by_evaluation` — the same by evaluating ``lmi_blocks`` at
  ``v = 0`` and at the unit vectors (exact: the LMIs are affine in ``v``), the
  reference.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _jax_basis
from ._blocks import LMIData, lmi_blocks
from ._jax_linalg import eigvalsh
from . import _scaling
from ._scaling import X_FLOOR
from ._validate import Problem


#: The JAX backend's problem is the one validated problem type of both backends.
JaxProblem = Problem


class Structure(NamedTuple):
    """Static sizes of a problem (hashable)."""

    n: int
    m: int
    L: int
    p: int
    q: int
    nd: int  # 0: no disturbance channel
    r: int  # 0: no output rows
    has_umax: bool

    @property
    def n_vars(self) -> int:
        """Length of the decision vector ``v``."""
        n, m = self.n, self.m
        return n * (n + 1) // 2 + m * n + 1 + (m * (m + 1) // 2 if self.has_umax else 0)

    @property
    def a_index(self) -> int:
        n, m = self.n, self.m
        return n * (n + 1) // 2 + m * n


def structure(prob: JaxProblem) -> Structure:
    L, n, _ = prob.A.shape
    m = prob.B.shape[-1]
    return Structure(
        n=n, m=m, L=L, p=prob.Wx.shape[0], q=prob.Wu.shape[0],
        nd=0 if prob.Bd is None else prob.Bd.shape[1],
        r=0 if prob.C is None else prob.C.shape[0],
        has_umax=prob.umax is not None,
    )


def _spectral_norm(W):
    """``‖W‖₂`` as ``sqrt(λmax(WᵀW))`` (plain-jnp Jacobi)."""
    return jnp.sqrt(jnp.maximum(eigvalsh(W.T @ W)[-1], 0.0))


def scales(prob: JaxProblem, x_floor: float = X_FLOOR):
    """``(s, w)`` of ``_scaling.scales``, jittable (plain-jnp spectral norms)."""
    return _scaling.scales(prob, x_floor, xp=jnp, spectral_norm=_spectral_norm)


def normalise(prob: JaxProblem, x_floor: float = X_FLOOR):
    """The normalised :class:`LMIData` (jnp) and ``(s, w)``: ``_scaling.normalise``."""
    return _scaling.normalise(prob, x_floor, xp=jnp, spectral_norm=_spectral_norm)


def _vech(M):
    i, j = np.triu_indices(M.shape[-1])
    return M[..., i, j]


def _unvech(h, k: int):
    i, j = np.triu_indices(k)
    M = jnp.zeros(h.shape[:-1] + (k, k), h.dtype)
    M = M.at[..., i, j].set(h)
    return M.at[..., j, i].set(h)


def pack(st: Structure, Q, Y, a, X=None):
    """``v = (vech Q, vec Y, a[, vech X])`` (row-major ``vec``)."""
    parts = [_vech(Q), Y.reshape(Y.shape[:-2] + (-1,)), jnp.asarray(a)[..., None]]
    if st.has_umax:
        parts.append(_vech(X))
    return jnp.concatenate(parts, axis=-1)


def unpack(st: Structure, v):
    """Inverse of :func:`pack`: ``(Q, Y, a, X)`` (``X`` None without an input bound)."""
    n, m = st.n, st.m
    nq = n * (n + 1) // 2
    Q = _unvech(v[..., :nq], n)
    Y = v[..., nq : nq + m * n].reshape(v.shape[:-1] + (m, n))
    a = v[..., st.a_index]
    X = _unvech(v[..., st.a_index + 1 :], m) if st.has_umax else None
    return Q, Y, a, X


class BlockGroup(NamedTuple):
    """LMIs of one size ``k``: ``F(z) = F0 + Σ_j z_j Fz[:, j]`` (stacked over LMIs)."""

    F0: Any  # (nb, k, k)
    Fz: Any  # (nb, N, k, k)  N = length of the decision vector z; LMI leading, so that
    #          under vmap the batch axes (instances, LMIs) lead every product's operands


def block_matrices(st: Structure, data: LMIData, v) -> dict[str, Any]:
    """Symmetrised LMI matrices at decision vector ``v`` (``lmi_blocks`` with jnp)."""
    Q, Y, a, X = unpack(st, v)
    out = lmi_blocks(data, Q, Y, a, X, bmat=jnp.block)
    return {k: (M + M.T) / 2 for k, M in out.items()}


def affine_blocks(st: Structure, data: LMIData, margin):
    """Every LMI as an affine map ``F_i(v) = F_i0 + Σ_j v_j F_ij``, stacked by size.

    In closed form (``_jax_basis``: one static gather from the data per instance; the
    coefficients probed from ``lmi_blocks`` once per structure). Returns ``(groups,
    names)`` as :func:`affine_blocks_by_evaluation`, which is its reference.
    """
    parts, names = _jax_basis.gather_blocks(st, data, margin)
    return tuple(BlockGroup(F0=F0, Fz=Fz) for F0, Fz in parts), [list(n) for n in names]


def affine_blocks_by_evaluation(st: Structure, data: LMIData, margin):
    """:func:`affine_blocks` by evaluating the problem definition (the reference).

    The basis is exact: ``F_i0 = lmi_i(0) − margin·I`` and ``F_ij = lmi_i(e_j) −
    lmi_i(0)`` (``lmi_blocks`` with ``jnp.block``, at ``v = 0`` and, under ``vmap``, at
    the unit vectors). Returns ``(groups, names)``: a tuple of :class:`BlockGroup`, one
    per matrix size (smallest first; 1, 4, 5 and 11 for the paper's channel), and per
    group the names of the LMIs it stacks, in ``lmi_blocks`` order.
    """
    N = st.n_vars
    zero = block_matrices(st, data, jnp.zeros(N))
    unit = jax.vmap(lambda e: block_matrices(st, data, e))(jnp.eye(N))
    groups, names = [], []
    for k in sorted({M.shape[-1] for M in zero.values()}):
        keys = [nm for nm, M in zero.items() if M.shape[-1] == k]
        F0 = jnp.stack([zero[nm] for nm in keys])  # (nb, k, k)
        Fz = jnp.stack([unit[nm] for nm in keys], axis=0) - F0[:, None]  # (nb, N, k, k)
        groups.append(BlockGroup(F0=F0 - margin * jnp.eye(k), Fz=Fz))
        names.append(keys)
    return tuple(groups), names


def evaluate(groups, z):
    """``F(z)`` for every group: a tuple of (nb, k, k) arrays."""
    return tuple(g.F0 + jnp.einsum("j,bjkl->bkl", z, g.Fz) for g in groups)


def barrier_parameter(groups) -> int:
    """``ν = Σ_i k_i``: the log-det barrier parameter (static)."""
    return int(sum(g.F0.shape[0] * g.F0.shape[1] for g in groups))


def problem_from_arrays(A, B, x, Wx, Wu, Bd=None, gamma=None, dmax=None, umax=None,
                        C=None, ymax=None) -> JaxProblem:
    """A :class:`JaxProblem` of float64 jnp arrays (no value checks; see ``_jax_api``)."""
    f = lambda v: None if v is None else jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return JaxProblem(f(A), f(B), f(x), f(Wx), f(Wu), f(Bd), f(gamma), f(dmax), f(umax),
                      f(C), f(ymax))

