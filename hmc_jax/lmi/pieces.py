"""The pieces of the JAX backend's interior-point iteration, public for the benchmarks
that time them one by one (``benchmarks/lmi_cost.py``) and for tests of the pieces.

Not an interface for solving: the engine uses :func:`hmc_jax.lmi.jax_solve`,
:func:`~hmc_jax.lmi.still_feasible` and the tracking step of :mod:`hmc_jax.lmi`. Names
here follow the stages of one solve (docs/lmi.md): the problem's structure and
normalisation, its affine LMI blocks, the warm start mapped into the new normalisation,
one HKM step (inverse factors, Schur complement, step length), the certificate.
"""
from __future__ import annotations

from ._jax_api import _normalised_point as normalised_point  # noqa: F401
from ._jax_api import _rescale_dual as rescale_dual  # noqa: F401
from ._jax_api import _warm_point as warm_point  # noqa: F401
from ._jax_api import certificate_jax  # noqa: F401
from ._jax_batch import TRACE_COUNT  # noqa: F401
from ._jax_ipm import _inv_factors as inverse_factors  # noqa: F401
from ._jax_ipm import _max_step as max_step  # noqa: F401
from ._jax_ipm import _schur as schur  # noqa: F401
from ._jax_ipm import init_state as ipm_init_state  # noqa: F401
from ._jax_ipm import step as ipm_step  # noqa: F401
from ._jax_linalg import is_pd, min_eig  # noqa: F401
from ._jax_problem import (affine_blocks, barrier_parameter, evaluate,  # noqa: F401
                           normalise, structure)
from ._jax_track import _newton as track_newton  # noqa: F401

__all__ = ["normalised_point", "rescale_dual", "warm_point", "certificate_jax", "TRACE_COUNT",
           "inverse_factors", "max_step", "schur", "ipm_init_state", "ipm_step", "is_pd",
           "min_eig", "affine_blocks", "barrier_parameter", "evaluate", "normalise",
           "structure", "track_newton"]
