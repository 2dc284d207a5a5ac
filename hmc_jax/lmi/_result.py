"""The result of one LMI MPC step, its status vocabulary and the certificate.

Status rule (never trust a solver's own status: SCS was measured returning "optimal" at
points that violate the LMIs by O(1), docs/paper-reading.md, “Mixed H2/H∞ MPC”):

* ``CERTIFIED``: the solver returned a point and the smallest eigenvalue of every LMI
  matrix (and of ``Q``) at that point is ``> 0``, whatever the solver printed (a
  Clarabel "optimal_inaccurate" point may be certified);
* ``INFEASIBLE``: otherwise, if the solver reported (primal) infeasibility;
* ``UNCERTIFIED``: otherwise, if a point came back but fails the eigenvalue check;
* ``SOLVER_ERROR``: an exception or no point at all.

What to do with a non-certified step (keep the last certified gain, Theorem 2) is the
controller's business, not this module's.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from ..enums import Enumeration
from ._blocks import LMIData, lmi_blocks, symmetrise

#: Status of one LMI step: the name (tables, ``LMIResult.status``), its integer code (the
#: JAX backend's data under ``jit``: ``LMI_STATUS.CERTIFIED`` …) and its meaning.
LMI_STATUS = Enumeration(
    "LMI",
    certified="a point came back and every LMI (and Q) is positive definite there",
    infeasible="the solver reported infeasibility and no certified point came back",
    uncertified="a point came back but fails the eigenvalue certificate",
    solver_error="an exception, or no point at all",
    input_infeasible="the tightened input bound umax = δmax − |uc| is ≤ 0: nothing to "
                     "solve (the controller's check before the LMI)",
)
CERTIFIED, INFEASIBLE, UNCERTIFIED, SOLVER_ERROR, INPUT_INFEASIBLE = tuple(LMI_STATUS)
STATUSES = tuple(LMI_STATUS)

#: Raw cvxpy statuses that mean "the solver says the problem is infeasible".
_INFEASIBLE_RAW = ("infeasible", "infeasible_inaccurate")


@dataclasses.dataclass(frozen=True, eq=False)  # eq=False: array fields
class LMIResult:
    """One solve of the robust MPC LMI problem, in the caller's (unnormalised) units.

    Attributes:
        K: (m, n) state-feedback gain, ``u = K x`` (``K = Y Q⁻¹``); NaN if no point.
        a: the optimal bound ``a`` (``Σ zᵀz ≤ a``); NaN if no point.
        Q: (n, n) ``Q``, ``{ξ : ξᵀQ⁻¹ξ ≤ 1}`` is the invariant ellipsoid.
        Y: (m, n) ``Y = K Q``.
        status: one of ``STATUSES``.
        solver_status: the raw cvxpy status string (or the exception text).
        min_eig: smallest eigenvalue over all LMI matrices and ``Q`` (normalised
            coordinates); NaN if no point.
        min_eigs: the same per LMI name (``"h2"``, ``"dissipation[j]"``, ``"input"``,
            ``"input_bound[i]"``, ``"output[r][j]"``, ``"Q"``).
        solve_time_s: wall time of the solver call (cvxpy ``solve``), seconds.
        scale: ``(s, w)``, the state and weight normalisations used.
    """

    K: np.ndarray
    a: float
    Q: np.ndarray
    Y: np.ndarray
    status: str
    solver_status: str
    min_eig: float
    min_eigs: Mapping[str, float]
    solve_time_s: float
    scale: tuple[float, float]

    @property
    def P(self) -> np.ndarray:
        """Lyapunov matrix ``P = a Q⁻¹``, ``V(x) = xᵀ P x``."""
        return self.a * np.linalg.inv(self.Q)

    @property
    def certified(self) -> bool:
        return self.status == CERTIFIED


def is_certified(result: LMIResult) -> bool:
    """True iff ``result.status == CERTIFIED`` (every LMI checked positive definite)."""
    return result.status == CERTIFIED


def bmat2d(rows) -> np.ndarray:
    """``np.block`` for a list of rows of 2-D arrays: the same matrix, without
    ``np.block``'s generality (scalars, any depth), which costs about 60 µs for an
    11×11 dissipation block against 10 µs here."""
    return np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)


def certificate(data: LMIData, Q, Y, a, X) -> dict[str, float]:
    """Smallest eigenvalue of every LMI matrix and of ``Q`` at a point, by name.

    Computed with ``numpy.linalg.eigvalsh`` on the symmetrised matrices of the
    *normalised* problem. Each normalisation is a congruence ``M ↦ Tᵀ M T`` with
    ``T`` nonsingular (see ``_scaling.py``), and congruence preserves inertia
    (Sylvester's law), so positive definiteness here is positive definiteness of the
    paper's matrices. ``X`` is the scaled ``X = S X₀ S`` of ``_blocks.py``.
    """
    blocks = lmi_blocks(data, Q, Y, a, X, bmat=bmat2d)
    eigs = {k: float(np.linalg.eigvalsh(symmetrise(M))[0]) for k, M in blocks.items()}
    eigs["Q"] = float(np.linalg.eigvalsh(symmetrise(Q))[0])
    return eigs


def decide_status(raw: str, have_point: bool, min_eig: float) -> str:
    """Map (raw solver status, point returned?, smallest eigenvalue) to a status."""
    if have_point and np.isfinite(min_eig) and min_eig > 0.0:
        return CERTIFIED
    if raw in _INFEASIBLE_RAW:
        return INFEASIBLE
    if have_point:
        return UNCERTIFIED
    return SOLVER_ERROR
