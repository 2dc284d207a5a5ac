"""Mixed H2/H∞ robust MPC step as an LMI problem (paper Theorem 1; Kothare et al. 1996).

Public API: :func:`robust_gain` returns an :class:`LMIResult`; :func:`is_certified`
and the status constants say whether its gain carries an eigenvalue certificate.
:func:`lmi_blocks` is the single definition of the LMI matrices, usable with cvxpy,
numpy or jax.numpy. ``robust_gain(..., backend="jax")`` and :func:`jax_solve` are the
jittable, vmappable JAX backend (:class:`JaxLMIResult`, :class:`WarmStart`,
:func:`jax_warm_init`), the surface the batched engine uses:

- a problem: :class:`JaxProblem` from :func:`problem_from_arrays` (validated shapes);
- a solve: ``jax_solve(problem, warm, JaxConfig(ipm=IPMConfig(...)))`` → (result, warm);
- the cache test: :func:`still_feasible` (does a kept point strictly satisfy this step's
  LMIs?), decided by Cholesky pivots like every certificate of the JAX backend;
- path following across steps: :class:`TrackConfig`, :class:`TrackState`,
  :func:`track_init`, :func:`track_from_warm`, :func:`track_step`;
- statuses: :data:`STATUSES` (names), :data:`STATUS_CODES` / :data:`CERTIFIED_CODE`
  (their integer codes as data under ``jit``), :func:`status_names`.

The pieces of one interior-point iteration, for benchmarks that time them, are
:mod:`hmc_jax.lmi.pieces`. See docs/lmi.md. On a CPU the solve's iteration loop and the
tracking step's Newton steps run in a C++ kernel through ``jax.ffi`` (``_kernel``; the
same arithmetic to rounding, the pure-JAX iteration kept as reference, GPU path and
derivative: ``IPMConfig.kernel``, ``TrackConfig.kernel``; docs/engine.md, "The CPU
kernel"); :mod:`hmc_jax.lmi.kernel_path` says which path a configuration runs in this
process, and why.

Stage 3 of study → models → lmi → loops → campaign → analysis → robust → cli: a problem
comes in as arrays, so it imports only ``errors`` and ``enums``; never ``study``,
``models`` or a later stage.
"""
from ._api import BACKENDS, normalised_problem, robust_gain
from ._blocks import LMIData, lmi_blocks, symmetrise
from ._result import (
    CERTIFIED,
    INFEASIBLE,
    INPUT_INFEASIBLE,
    LMI_STATUS,
    SOLVER_ERROR,
    STATUSES,
    UNCERTIFIED,
    LMIResult,
    certificate,
    is_certified,
)
from ._cvxpy import ACCURATE_SOLVER_OPTS, DEFAULT_SOLVER_OPTS
from ._scaling import X_FLOOR
from ._jax_api import (
    CERTIFIED_CODE,
    STATUS_CODES,
    JaxConfig,
    JaxLMIResult,
    WarmStart,
    status_names,
    still_feasible,
)
from ._jax_api import solve as jax_solve
from ._jax_api import warm_init as jax_warm_init
from ._jax_ipm import IPMConfig
from ._jax_problem import JaxProblem, problem_from_arrays
from ._jax_track import TrackConfig, TrackResult, TrackState
from ._jax_track import from_warm as track_from_warm
from ._jax_track import init as track_init
from ._jax_track import step as track_step
from . import kernel_path

__all__ = [
    "CERTIFIED_CODE",
    "TrackConfig",
    "TrackResult",
    "TrackState",
    "problem_from_arrays",
    "still_feasible",
    "track_from_warm",
    "track_init",
    "track_step",
    "ACCURATE_SOLVER_OPTS",
    "DEFAULT_SOLVER_OPTS",
    "BACKENDS",
    "CERTIFIED",
    "INFEASIBLE",
    "INPUT_INFEASIBLE",
    "LMI_STATUS",
    "IPMConfig",
    "JaxConfig",
    "JaxLMIResult",
    "JaxProblem",
    "STATUS_CODES",
    "WarmStart",
    "SOLVER_ERROR",
    "STATUSES",
    "UNCERTIFIED",
    "LMIData",
    "LMIResult",
    "X_FLOOR",
    "certificate",
    "is_certified",
    "jax_solve",
    "jax_warm_init",
    "kernel_path",
    "lmi_blocks",
    "normalised_problem",
    "robust_gain",
    "status_names",
    "symmetrise",
]
