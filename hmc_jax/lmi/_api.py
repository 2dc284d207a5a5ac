"""``robust_gain``: one step of the mixed H2/H∞ LMI robust MPC (paper Theorem 1)."""
from __future__ import annotations

from typing import Any, Mapping, Optional

import numpy as np

from ..errors import LMIInputError
from . import _cvxpy
from ._blocks import LMIData
from ._result import LMIResult, certificate, decide_status
from ._scaling import X_FLOOR, normalise, unscale
from ._validate import as_numpy, check_margin, validate_numpy

BACKENDS = ("cvxpy", "jax")


def robust_gain(
    A,
    B,
    x,
    Wx,
    Wu,
    *,
    Bd=None,
    gamma=None,
    dmax=None,
    umax=None,
    C=None,
    ymax=None,
    backend: str = "cvxpy",
    margin: float = 1e-7,
    solver_opts: Optional[Mapping[str, Any]] = None,
    x_floor: float = X_FLOOR,
    warm=None,
    config=None,
):
    """Robust state-feedback gain ``u = K x`` for the polytope ``{(A_j, B_j)}`` at ``x``.

    Minimise ``a`` over ``Q = Qᵀ ≻ 0``, ``Y``, ``a`` (and ``X`` with an input bound)
    subject to, for ``G_j = A_jQ + B_jY`` and every vertex ``j``:

    * H2 (Schur form of ``xᵀQ⁻¹x ≤ 1 − γ²dmax/a``)::

        [[1, γ²dmax, xᵀ], [γ²dmax, aγ²dmax, 0], [x, 0, Q]] ⪰ 0

    * dissipation (Schur form of ``V(x⁺) − V(x) ≤ γ²dᵀd − zᵀz``, ``V = a xᵀQ⁻¹x``,
      ``z = [Wx x; Wu u]``)::

        [[Q, 0, G_jᵀ, (WxQ)ᵀ, (WuY)ᵀ], [0, aγ²I, aBdᵀ, 0, 0], [G_j, aBd, Q, 0, 0],
         [WxQ, 0, 0, aI, 0], [WuY, 0, 0, 0, aI]] ≻ 0

    * input (``umax`` given): ``[[X, Y], [Yᵀ, Q]] ⪰ 0``, ``X_ii ≤ umax_i²``;
    * output (``C, ymax`` given), per row ``r``:
      ``[[ymax_r², C_r G_j], [(C_r G_j)ᵀ, Q]] ⪰ 0`` (one-step-ahead bound).

    Then ``K = YQ⁻¹``, ``P = aQ⁻¹``: ``Σ zᵀz ≤ xᵀPx + γ²Σdᵀd ≤ a`` for every
    disturbance with ``Σ dᵀd ≤ dmax``. Without ``Bd`` the d row/column is dropped and
    the H2 block is ``[[1, xᵀ], [x, Q]] ⪰ 0``: exactly the LMI MPC of Kothare,
    Balakrishnan & Morari (Automatica 32(10), 1996), whose one-vertex unconstrained
    gain is the discrete LQR gain with ``Q = WxᵀWx, R = WuᵀWu`` (``K = −K_lqr``).

    The problem is solved in normalised form (``_scaling.py``: d row by ``1/γ``, H2 row
    by ``1/(γ√dmax)``, weights by ``w = max(‖Wx‖, ‖Wu‖)``, state by
    ``s = max(‖x‖, γ√dmax/w)``, input and output rows by their bounds), each LMI as
    ``M ⪰ margin·I`` in those coordinates, and the result is mapped back. Every
    scaling is a congruence, so the certificate holds for the paper's matrices.

    Args:
        A: (L, n, n) polytope vertices, or one (n, n).
        B: (L, n, m), or one (n, m) (or (n,) for one input). If exactly one of ``A``
            and ``B`` has a single vertex it is shared by all ``L`` vertices.
        x: (n,) current state.
        Wx: (p, n) state weight (a scalar means ``Wx·I``).
        Wu: (q, m) input weight (a scalar means ``Wu·I``).
        Bd: (n, nd) disturbance input (or (n,)); ``gamma > 0`` and ``dmax > 0``
            (``Σ dᵀd ≤ dmax``) must be given with it: all three or none.
        umax: scalar or (m,) bound ``|u_i| ≤ umax_i``.
        C, ymax: (r, n) (or (n,)) output rows and scalar or (r,) bounds
            ``|C_r x(k+1)| ≤ ymax_r`` for every vertex.
        backend: ``"cvxpy"`` (cvxpy + Clarabel, DPP-compiled once per structure) or
            ``"jax"`` (a primal-dual interior-point method in plain ``jax.numpy``,
            jitted and vmapped: leading batch axes of ``x`` and the other arguments
            are allowed; see ``_jax_batch.py`` and docs/lmi.md).
        margin: each LMI is enforced as ``M ⪰ margin·I`` in the normalised problem.
        solver_opts: Clarabel settings merged over ``DEFAULT_SOLVER_OPTS`` (e.g.
            ``ACCURATE_SOLVER_OPTS``); for ``backend="jax"``, fields of ``IPMConfig``
            (e.g. ``{"max_iter": 20}``). An unknown setting raises ``TypeError``.
        x_floor: floor on the state scale ``s`` (matters only for ``x = 0`` without
            a disturbance).
        warm, config: ``backend="jax"`` only: the ``warm`` field of a previous JAX
            result (warm start), and a ``JaxConfig``.

    Returns:
        An :class:`LMIResult` (cvxpy) or a ``JaxLMIResult`` (jax: a NamedTuple of
        arrays with the batch axes, ``status`` as int codes into ``STATUSES``); the
        status is ``"certified"`` only if every LMI's smallest eigenvalue at the
        returned point is positive. Numerical trouble is reported in the status, never
        raised.

    Raises:
        LMIInputError: bad shapes, non-finite values, non-positive ``gamma``, ``dmax``,
            ``umax``, ``ymax``, or ``Bd/gamma/dmax`` (``C/ymax``) given incompletely.
    """
    if backend not in BACKENDS:
        raise LMIInputError(f"backend: got {backend!r}, allowed {BACKENDS}")
    if backend == "jax":
        from ._jax_batch import robust_gain_jax  # jax-only dependencies stay lazy

        return robust_gain_jax(A, B, x, Wx, Wu, Bd=Bd, gamma=gamma, dmax=dmax, umax=umax,
                               C=C, ymax=ymax, margin=margin, solver_opts=solver_opts,
                               x_floor=x_floor, warm=warm, config=config)
    if warm is not None or config is not None:
        raise LMIInputError("warm, config: only for backend='jax'")
    prob = _one_problem(A, B, x, Wx, Wu, Bd, gamma, dmax, umax, C, ymax)
    margin = check_margin(margin)
    data, s, w = normalise(prob, x_floor)
    raw, point, seconds = _cvxpy.solve(data, margin, solver_opts)

    n, m = prob.B.shape[1], prob.B.shape[2]
    K = np.full((m, n), np.nan)
    Q = np.full((n, n), np.nan)
    Y = np.full((m, n), np.nan)
    a, eigs, min_eig = float("nan"), {}, float("nan")
    if point is not None:
        Qn, Yn, an, Xn = point
        eigs = certificate(data, Qn, Yn, an, Xn)
        min_eig = min(eigs.values())
        Q, Y, a = s**2 * Qn, s**2 * Yn, float(w**2 * s**2 * an)
        try:
            K = unscale(Qn, Yn, an, s, w)[0]
        except np.linalg.LinAlgError:  # singular Q: its eigenvalue fails the check
            pass
    return LMIResult(
        K=K, a=a, Q=Q, Y=Y, status=decide_status(raw, point is not None, min_eig),
        solver_status=raw, min_eig=float(min_eig), min_eigs=eigs, solve_time_s=seconds,
        scale=(s, w),
    )


def normalised_problem(
    A, B, x, Wx, Wu, *, Bd=None, gamma=None, dmax=None, umax=None, C=None, ymax=None,
    x_floor: float = X_FLOOR,
) -> tuple[LMIData, float, float]:
    """Validate the arguments of :func:`robust_gain` and return ``(data, s, w)``.

    ``data`` is the normalised :class:`LMIData` (numpy arrays) that
    :func:`lmi_blocks` consumes; ``s`` and ``w`` are the state and weight scales
    (``K = ỸQ̃⁻¹``, ``Q = s²Q̃``, ``Y = s²Ỹ``, ``a = w²s²ã``). For other backends and
    for checking a candidate point with :func:`certificate`.
    """
    return normalise(_one_problem(A, B, x, Wx, Wu, Bd, gamma, dmax, umax, C, ymax), x_floor)


def _one_problem(A, B, x, Wx, Wu, Bd, gamma, dmax, umax, C, ymax):
    """The validated problem of one instance, as numpy arrays (the cvxpy backend)."""
    prob, batch = validate_numpy(A, B, x, Wx, Wu, Bd, gamma, dmax, umax, C, ymax)
    if batch:
        raise LMIInputError(f"x: got shape {tuple(prob.x.shape)}; the cvxpy backend solves "
                            "one problem, allowed (n,); leading batch axes need "
                            "backend='jax'")
    return as_numpy(prob)
