"""cvxpy + Clarabel backend: one DPP-compiled problem per structure, cached.

The problem is built once per *structure* ``(n, m, L, nd, r, has_umax, p, q)`` with a
``cvxpy.Parameter`` for every numeric input of the normalised problem (vertices
``A_j, B_j``, ``Bd/γ̃``, ``c``, ``x``, ``Wx``, ``Wu``, the input-row scaling
``diag(s/umax)``, the output rows ``C̄A_j, C̄B_j`` with ``C̄ = diag(s/ymax) C``, and
the margin). It is DPP (``problem.is_dpp()`` is checked at build time), so later
calls only set ``.value``\\ s and cvxpy reuses the compiled canonicalisation: about
6 ms a solve for the α channel with all constraints, versus about 36 ms when the
problem is rebuilt (measured here; docs/paper-reading.md, “Mixed H2/H∞ MPC” says 10 and 50 ms).

Decision variables: ``Q = Qᵀ`` (n×n), ``Y`` (m×n), ``a`` (scalar) and, with an input
bound, ``X = Xᵀ`` (m×m). Objective: minimise ``a``. Each LMI matrix ``M`` from
``_blocks.lmi_blocks`` is enforced as ``(M + Mᵀ)/2 ⪰ margin·I`` so that the returned
point is interior (strictly feasible), which the eigenvalue certificate then checks.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Any, Mapping, Optional

import cvxpy as cp
import numpy as np

from ._blocks import LMIData, lmi_blocks, symmetrise

#: Clarabel settings used unless overridden (``solver_opts`` of ``robust_gain``).
#: ``accept_unknown``: when Clarabel stops on insufficient progress, cvxpy still hands
#: back its last iterate (status "optimal_inaccurate") instead of raising; the
#: eigenvalue certificate decides whether it is usable. Clarabel's own tolerances
#: (1e-8) are kept: the certified fraction in closed loop is the same with
#: ``ACCURATE_SOLVER_OPTS`` (docs/lmi.md) and the solve is about 10 % faster.
DEFAULT_SOLVER_OPTS: dict[str, Any] = {"accept_unknown": True}

#: Tighter Clarabel settings for single solves where the gain itself must be
#: accurate: K enters the objective only at second order, so with 1e-8 tolerances it
#: is known to ~1e-3 relative on some problems, with these to ~1e-4 (test_lqr_gain).
ACCURATE_SOLVER_OPTS: dict[str, Any] = {
    "tol_gap_abs": 1e-12,
    "tol_gap_rel": 1e-12,
    "tol_feas": 1e-12,
    "max_iter": 500,
}

#: Structure key -> compiled problem. Module level, so every caller shares it.
_CACHE: dict[tuple, "_Compiled"] = {}


@dataclasses.dataclass(frozen=True)
class _Compiled:
    problem: cp.Problem
    data: LMIData  # of cvxpy Parameters
    margin: cp.Parameter
    Q: cp.Variable
    Y: cp.Variable
    a: cp.Variable
    X: Optional[cp.Variable]


def structure_key(data: LMIData) -> tuple:
    """``(n, m, L, nd, r, has_umax, p, q)`` of numeric ``data`` (nd, r: 0 if absent)."""
    n = data.x.shape[0]
    m = data.B.shape[2]
    nd = 0 if data.Bd is None else data.Bd.shape[1]
    r = 0 if data.CA is None else data.CA.shape[1]
    has_umax = data.Su is not None
    return (n, m, len(data.A), nd, r, has_umax, data.Wx.shape[0], data.Wu.shape[0])


def _build(key: tuple) -> _Compiled:
    n, m, L, nd, r, has_umax, p, q = key
    P = cp.Parameter
    pdata = LMIData(
        A=[P((n, n), name=f"A{j}") for j in range(L)],
        B=[P((n, m), name=f"B{j}") for j in range(L)],
        x=P((n, 1), name="x"),
        Wx=P((p, n), name="Wx"),
        Wu=P((q, m), name="Wu"),
        Bd=P((n, nd), name="Bd") if nd else None,
        c=P(name="c", nonneg=True) if nd else None,
        Su=P((m, m), name="Su", diag=True) if has_umax else None,
        CA=[P((r, n), name=f"CA{j}") for j in range(L)] if r else None,
        CB=[P((r, m), name=f"CB{j}") for j in range(L)] if r else None,
    )
    margin = P(name="margin", nonneg=True)
    Q = cp.Variable((n, n), symmetric=True, name="Q")
    Y = cp.Variable((m, n), name="Y")
    a = cp.Variable(name="a")
    X = cp.Variable((m, m), symmetric=True, name="X") if has_umax else None
    blocks = lmi_blocks(pdata, Q, Y, a, X, bmat=cp.bmat)
    constraints = [
        symmetrise(M) >> margin * np.eye(M.shape[0]) for M in blocks.values()
    ]
    problem = cp.Problem(cp.Minimize(a), constraints)
    if not problem.is_dpp():  # a programming error, not a user error
        raise RuntimeError("hmc_jax.lmi: the LMI problem is not DPP; fix _blocks.py")
    return _Compiled(problem, pdata, margin, Q, Y, a, X)


def compiled(data: LMIData) -> _Compiled:
    """The cached compiled problem for the structure of ``data`` (built if new)."""
    key = structure_key(data)
    if key not in _CACHE:
        _CACHE[key] = _build(key)
    return _CACHE[key]


def _set(param, value) -> None:
    if param is not None:
        param.value = np.asarray(value, dtype=np.float64).reshape(param.shape)


def _solver_failure(exc: BaseException) -> bool:
    """A failure of the solve itself, recorded as ``solver_error``, not raised.

    Clarabel's Rust panics reach Python as ``pyo3_runtime.PanicException``, which
    derives from ``BaseException`` (not ``Exception``) and cannot be imported by name;
    Ctrl-C and ``SystemExit`` still propagate.
    """
    if isinstance(exc, (cp.error.SolverError, ArithmeticError, ValueError,
                        np.linalg.LinAlgError)):
        return True
    return type(exc).__name__ == "PanicException"


def solve(
    data: LMIData, margin: float, solver_opts: Optional[Mapping[str, Any]] = None
) -> tuple[str, Optional[tuple], float]:
    """Solve the normalised problem.

    Returns ``(raw_status, point, seconds)`` with ``point = (Q, Y, a, X)`` as numpy
    arrays (``X`` None without an input bound) or None when the solver returned no
    point. Never raises for numerical trouble: a ``cvxpy.error.SolverError`` (or any
    solver-side exception) becomes ``raw_status = "solver_error: <message>"``.
    """
    comp = compiled(data)
    pd = comp.data
    for j in range(len(pd.A)):
        _set(pd.A[j], data.A[j])
        _set(pd.B[j], data.B[j])
        if pd.CA is not None:
            _set(pd.CA[j], data.CA[j])
            _set(pd.CB[j], data.CB[j])
    for name in ("x", "Wx", "Wu", "Bd", "c", "Su"):
        _set(getattr(pd, name), getattr(data, name))
    comp.margin.value = float(margin)

    opts = dict(DEFAULT_SOLVER_OPTS)
    opts.update(solver_opts or {})
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():  # "may be inaccurate": the status says so
            warnings.simplefilter("ignore", UserWarning)
            comp.problem.solve(solver=cp.CLARABEL, **opts)
        raw = str(comp.problem.status)
    except BaseException as exc:  # noqa: BLE001 - see _solver_failure
        if not _solver_failure(exc):
            raise
        raw = f"solver_error: {type(exc).__name__}: {exc}"
    seconds = time.perf_counter() - t0

    vals = (comp.Q.value, comp.Y.value, comp.a.value)
    if raw.startswith("solver_error") or any(v is None for v in vals):
        return raw, None, seconds
    X = None if comp.X is None else comp.X.value
    if comp.X is not None and X is None:
        return raw, None, seconds
    point = tuple(np.array(v, dtype=np.float64) for v in vals) + (
        None if X is None else np.array(X, dtype=np.float64),
    )
    if not all(np.all(np.isfinite(v)) for v in point if v is not None):
        return raw, None, seconds
    return raw, point, seconds
