"""The affine basis of every LMI in closed form: a static gather from the problem data.

Every LMI matrix of ``_blocks.lmi_blocks`` (symmetrised) is affine in the normalised
data ``d`` (the entries of ``A, B, x, Wx, Wu, Bd, c, Su, CA, CB`` in that order) and
in the decision vector ``v``, with no product of two data entries and none of two
variables::

    F_i(v; d) = F_i0(d) + Σ_j v_j F_ij(d),   F_i0(d) = C_i0 + Σ_e d_e D_i0e,
                                             F_ij(d) = C_ij + Σ_e d_e D_ije

(``C``, ``D`` numbers: ``lmi_blocks`` multiplies data by variables and adds constants,
nothing else). Evaluating ``lmi_blocks`` on numpy at ``v ∈ {0, e_j}`` and
``d ∈ {0, e_e}``, once per problem structure, gives every coefficient exactly
(``D_ije = F(e_j, e_e) − F(e_j, 0) − F(0, e_e) + F(0, 0)``; all are 0, ±1 or ±½ for
the paper's problem). Most entries of the basis are then one data entry times a
number, or a number: per instance the basis is ``coef · d_ext[index]`` summed over at
most ``T`` terms (``T = 1`` for the paper's channel), one gather and one
multiply-add, instead of ``lmi_blocks`` evaluated, under ``vmap``, at ``v = 0`` and at
the ``N`` unit vectors (``_jax_problem.affine_blocks_by_evaluation``, kept as the
reference: the two agree to the last bit on the paper's problem, tests/test_lmi_jax.py).

``d_ext = (d, 1, 0)``: slot ``len(d)`` is the constant term, the last slot pads
entries with fewer than ``T`` terms (coefficient 0 on the value 0, an exact no-op).
The structure is probed with the data in general position afterwards: a future
``lmi_blocks`` that is not bilinear is refused at trace time, not silently wrong.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from ._blocks import LMIData, lmi_blocks


class _Plan(NamedTuple):
    """Static gather plan of one group of LMIs of size ``k`` (numpy constants)."""

    idx0: np.ndarray   # (T, nb·k·k) int: F0 entries' data slots
    coef0: np.ndarray  # (T, nb·k·k) float
    idxz: np.ndarray   # (T, N·nb·k·k)
    coefz: np.ndarray  # (T, N·nb·k·k)
    shape0: tuple      # (nb, k, k)
    shapez: tuple      # (nb, N, k, k)


#: data fields in the order of ``d`` (those that are None are absent from ``d``)
_FIELDS = ("A", "B", "x", "Wx", "Wu", "Bd", "c", "Su", "CA", "CB")


def field_shapes(st) -> list[tuple[str, tuple]]:
    """``(name, shape)`` of every data field present in problems of structure ``st``."""
    n, m, L = st.n, st.m, st.L
    out = [("A", (L, n, n)), ("B", (L, n, m)), ("x", (n, 1)), ("Wx", (st.p, n)),
           ("Wu", (st.q, m))]
    if st.nd:
        out += [("Bd", (n, st.nd)), ("c", ())]
    if st.has_umax:
        out.append(("Su", (m, m)))
    if st.r:
        out += [("CA", (L, st.r, n)), ("CB", (L, st.r, m))]
    return out


def _data_of(st, dvec: np.ndarray) -> LMIData:
    fields, pos = {}, 0
    for name, shape in field_shapes(st):
        size = int(np.prod(shape)) if shape else 1
        fields[name] = dvec[pos:pos + size].reshape(shape)
        pos += size
    return LMIData(**fields)


def _unpack_np(st, v):
    n, m = st.n, st.m
    i, j = np.triu_indices(n)
    nq = len(i)
    Q = np.zeros((n, n))
    Q[i, j] = v[:nq]
    Q[j, i] = v[:nq]
    Y = v[nq:nq + m * n].reshape(m, n)
    a = v[st.a_index]
    X = None
    if st.has_umax:
        i, j = np.triu_indices(m)
        X = np.zeros((m, m))
        X[i, j] = v[st.a_index + 1:]
        X[j, i] = v[st.a_index + 1:]
    return Q, Y, a, X


def _blocks_np(st, v, dvec) -> dict[str, np.ndarray]:
    Q, Y, a, X = _unpack_np(st, v)
    out = lmi_blocks(_data_of(st, dvec), Q, Y, a, X, bmat=np.block)
    return {k: (M + M.T) / 2 for k, M in out.items()}


def n_data(st) -> int:
    """Length of ``d``."""
    return sum(int(np.prod(s)) if s else 1 for _, s in field_shapes(st))


def _gather_plan(coefs: np.ndarray):
    """``coefs`` (size, Dn + 1): per entry its data and constant coefficients → a
    ``(T, size)`` index/coefficient pair (padding: slot ``Dn + 1``, coefficient 0)."""
    size, slots = coefs.shape
    nz = coefs != 0.0
    T = max(1, int(nz.sum(axis=1).max()))
    idx = np.full((T, size), slots, dtype=np.int32)  # slots == Dn + 1: the zero slot
    coef = np.zeros((T, size))
    for e in range(size):
        for t, s in enumerate(np.flatnonzero(nz[e])):
            idx[t, e], coef[t, e] = s, coefs[e, s]
    return idx, coef


@lru_cache(maxsize=None)
def plan(st) -> tuple[tuple[_Plan, ...], tuple[tuple[str, ...], ...]]:
    """Per group (sizes ascending, as ``affine_blocks``) the static gather plan, and
    the names of the LMIs each group stacks; computed once per structure."""
    N, Dn = st.n_vars, n_data(st)
    zero_v, zero_d = np.zeros(N), np.zeros(Dn)
    base = _blocks_np(st, zero_v, zero_d)
    names = list(base)
    at_e = [_blocks_np(st, zero_v, np.eye(Dn)[e]) for e in range(Dn)]
    at_j = [_blocks_np(st, np.eye(N)[j], zero_d) for j in range(N)]
    at_je = [[_blocks_np(st, np.eye(N)[j], np.eye(Dn)[e]) for e in range(Dn)]
             for j in range(N)]
    plans, group_names = [], []
    for k in sorted({M.shape[-1] for M in base.values()}):
        keys = [nm for nm in names if base[nm].shape[-1] == k]
        nb = len(keys)
        c0 = np.zeros((nb, k, k, Dn + 1))
        cz = np.zeros((nb, N, k, k, Dn + 1))
        for b, nm in enumerate(keys):
            c0[b, ..., Dn] = base[nm]
            for e in range(Dn):
                c0[b, ..., e] = at_e[e][nm] - base[nm]
            for j in range(N):
                cz[b, j, ..., Dn] = at_j[j][nm] - base[nm]
                for e in range(Dn):
                    cz[b, j, ..., e] = (at_je[j][e][nm] - at_j[j][nm] - at_e[e][nm]
                                        + base[nm])
        i0, k0 = _gather_plan(c0.reshape(-1, Dn + 1))
        iz, kz = _gather_plan(cz.reshape(-1, Dn + 1))
        plans.append(_Plan(i0, k0, iz, kz, (nb, k, k), (nb, N, k, k)))
        group_names.append(tuple(keys))
    plans, group_names = tuple(plans), tuple(group_names)
    _check_bilinear(st, plans, group_names)
    return plans, group_names


def _check_bilinear(st, plans, group_names) -> None:
    """The plan reproduces ``lmi_blocks`` at a point in general position (else
    ``lmi_blocks`` is not bilinear in (data, v) and the plan would be wrong)."""
    rng = np.random.default_rng(0)
    v, dvec = rng.normal(size=st.n_vars), rng.normal(size=n_data(st))
    ref = _blocks_np(st, v, dvec)
    dext = np.concatenate([dvec, [1.0, 0.0]])
    for p, keys in zip(plans, group_names):
        F0 = (p.coef0 * dext[p.idx0]).sum(0).reshape(p.shape0)
        Fz = (p.coefz * dext[p.idxz]).sum(0).reshape(p.shapez)
        F = F0 + np.einsum("j,bjkl->bkl", v, Fz)
        for b, nm in enumerate(keys):
            err = np.max(np.abs(F[b] - ref[nm])) / (1.0 + np.max(np.abs(ref[nm])))
            if not err < 1e-12:
                raise AssertionError(f"lmi_blocks is not bilinear in (data, v) for {nm!r}"
                                     f" (closed-form basis off by {err:.2e}); use "
                                     "affine_blocks_by_evaluation")


def flat_data(st, data: LMIData):
    """``d_ext = (d, 1, 0)`` of one instance (jnp)."""
    parts = [jnp.ravel(jnp.asarray(getattr(data, name))) for name, _ in field_shapes(st)]
    return jnp.concatenate(parts + [jnp.ones(1), jnp.zeros(1)])


def gather_blocks(st, data: LMIData, margin) -> tuple[list[Any], tuple]:
    """Per group ``(F0 − margin·I, Fz)`` of one instance, and the group names."""
    plans, names = plan(st)
    dext = flat_data(st, data)
    out = []
    for p in plans:
        F0 = _combine(dext, p.idx0, p.coef0).reshape(p.shape0)
        Fz = _combine(dext, p.idxz, p.coefz).reshape(p.shapez)
        out.append((F0 - margin * jnp.eye(p.shape0[-1]), Fz))
    return out, names


def _combine(dext, idx, coef):
    """``Σ_t coef[t] · dext[idx[t]]`` (static idx, coef)."""
    acc = coef[0] * dext[idx[0]]
    for t in range(1, idx.shape[0]):
        acc = acc + coef[t] * dext[idx[t]]
    return acc


class FlatPlan(NamedTuple):
    """:func:`plan` in the CPU kernel's layout (``lmi._kernel``): every LMI block of every
    group flattened and concatenated (``T = Σ k²`` entries), the basis as ``(N, T)``."""

    idx0: np.ndarray    # (terms, T) int
    coef0: np.ndarray   # (terms, T)
    idxz: np.ndarray    # (terms, nnz) int: the entries at ``nz`` only
    coefz: np.ndarray   # (terms, nnz)
    eye: np.ndarray     # (T,) 1 on the blocks' diagonals
    diag: tuple         # per group (nb·k,) the flat positions of its diagonals
    shapes: tuple       # per group ((nb, k, k), (nb, N, k, k))
    sizes: tuple        # every block's k, in order
    nz: tuple           # the structurally nonzero positions j·T + t of the (N, T) basis
    nz_j: np.ndarray    # their j
    nz_t: np.ndarray    # their t
    diag_of: np.ndarray  # (diagonal positions, c) entries of nz on each block diagonal
    #                      position (group order), padded with len(nz)
    take: tuple         # per group (positions in nz, indices into that group's Fz raveled)


def _pad_terms(idx, coef, terms, zero_slot):
    extra = terms - idx.shape[0]
    if extra:
        idx = np.concatenate([idx, np.full((extra,) + idx.shape[1:], zero_slot, idx.dtype)])
        coef = np.concatenate([coef, np.zeros((extra,) + coef.shape[1:])])
    return idx, coef


@lru_cache(maxsize=None)
def flat_plan(st) -> FlatPlan:
    """The gather plan of :func:`plan`, permuted once into the kernel's layout, so that
    the basis is produced in that layout by one gather (no transpose, no concatenate)."""
    plans, _ = plan(st)
    N, zero = st.n_vars, n_data(st) + 1
    terms = max(max(p.idx0.shape[0], p.idxz.shape[0]) for p in plans)
    i0, c0, iz, cz, eye, diag, shapes, sizes, off = [], [], [], [], [], [], [], [], 0
    for p in plans:
        nb, _, k, _ = p.shapez
        a, b = _pad_terms(p.idx0, p.coef0, terms, zero)
        i0.append(a)
        c0.append(b)
        a, b = _pad_terms(p.idxz, p.coefz, terms, zero)
        # (terms, nb, N, k, k) → (terms, N, nb·k·k)
        perm = lambda x: np.moveaxis(x.reshape((terms, nb, N, k, k)), 2, 1).reshape(  # noqa: E731
            terms, N, nb * k * k)
        iz.append(perm(a))
        cz.append(perm(b))
        eye.append(np.tile(np.eye(k).ravel(), nb))
        diag.append(off + (np.arange(nb)[:, None] * k * k + np.arange(k) * (k + 1)).ravel())
        shapes.append(((nb, k, k), (nb, N, k, k)))
        sizes += [k] * nb
        off += nb * k * k
    T = off
    iz = np.concatenate(iz, axis=2).reshape(terms, N * T)
    cz = np.concatenate(cz, axis=2).reshape(terms, N * T)
    nz = np.flatnonzero(np.any(cz != 0.0, axis=0))  # every other entry is 0 for all data
    nz_j, nz_t = nz // T, nz % T
    dpos = np.concatenate(diag)
    rows = [np.flatnonzero(nz_t == p) for p in dpos]
    width = max(1, max(len(r) for r in rows))
    diag_of = np.full((len(dpos), width), len(nz), dtype=np.int64)
    for i, r in enumerate(rows):
        diag_of[i, :len(r)] = r
    take, off = [], 0
    for (nb, k, _), _ in shapes:
        kk = k * k
        pos = np.flatnonzero((nz_t >= off) & (nz_t < off + nb * kk))
        b, rc = np.divmod(nz_t[pos] - off, kk)
        take.append((pos, (b * N + nz_j[pos]) * kk + rc))  # (nb, N, k, k) raveled
        off += nb * kk
    return FlatPlan(np.concatenate(i0, axis=1), np.concatenate(c0, axis=1), iz[:, nz], cz[:, nz],
                    np.concatenate(eye), tuple(diag), tuple(shapes), tuple(sizes),
                    tuple(int(e) for e in nz), nz_j, nz_t, diag_of, tuple(take))


def gather_flat(st, data: LMIData, margin):
    """``(F0 − margin·I, values, plan)`` of one instance in the kernel's layout: ``F0``
    flat ``(T,)``, the basis as its values at the structural nonzeros ``plan.nz`` of the
    ``(N, T)`` matrix (166 of 2,145 for the paper's channel: the rest is zero for every
    data), and the :class:`FlatPlan`."""
    fp = flat_plan(st)
    dext = flat_data(st, data)
    F0 = _combine(dext, fp.idx0, fp.coef0) - margin * fp.eye
    return F0, _combine(dext, fp.idxz, fp.coefz), fp


def values_from_groups(groups, fp: FlatPlan):
    """The basis values at ``fp.nz`` read from dense ``BlockGroup``s (what the solve has
    already built): a gather of the nonzeros, no dense relayout."""
    vals = jnp.zeros(len(fp.nz), groups[0].Fz.dtype)
    for g, (pos, idx) in zip(groups, fp.take):
        vals = vals.at[pos].set(g.Fz.reshape(-1)[idx])
    return vals
