"""``robust_gain(..., backend="jax")``: argument checks, batch axes, one jitted vmap.

Batch axes are the leading axes of ``x``: ``x`` is ``(*batch, n)``. Every other
argument is either shared by the whole batch (the shapes the cvxpy backend accepts) or
carries the same leading axes (size 1 broadcasts):

* ``A``: ``(n, n)`` shared, or ``(*batch, n, n)`` (one vertex), or ``(*batch, L, n, n)``;
  ``B`` likewise with ``(n, m)``; ``(n,)`` also means one input when there is no batch;
* ``Wx``, ``Wu``, ``Bd``, ``C``: their cvxpy-backend shapes (shared), or ``(*batch, ·, ·)``;
* ``gamma``, ``dmax``: scalars or ``batch``-shaped;
* ``umax`` (``ymax``): scalar or ``(m,)`` (``(r,)``) shared, ``batch``-shaped (one bound
  for every input of an instance), or ``(*batch, m)`` (``(*batch, r)``).

Shapes are checked at trace time; values (finite, positive bounds) only when they are
concrete, so the function can also be called inside ``jax.jit``. The solve itself is
``_jax_api.solve`` under ``jax.vmap``, jitted once per shape and configuration.
"""
from __future__ import annotations

from functools import partial
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import LMIInputError
from ._jax_api import JaxConfig, JaxLMIResult, WarmStart, solve, warm_init
from ._jax_ipm import IPMConfig
from ._jax_problem import JaxProblem
from ._validate import check_margin, validate
from ._scaling import X_FLOOR

#: Number of times the batched solve has been traced (tests check it does not grow).
TRACE_COUNT = {"solve": 0}


@partial(jax.jit, static_argnames=("config",))
def _solve_flat(problem: JaxProblem, warm: WarmStart, config: JaxConfig) -> JaxLMIResult:
    TRACE_COUNT["solve"] += 1  # runs at trace time only
    return jax.vmap(lambda p, w: solve(p, w, config)[0])(problem, warm)


def robust_gain_jax(
    A, B, x, Wx, Wu, *, Bd=None, gamma=None, dmax=None, umax=None, C=None, ymax=None,
    margin: float = 1e-7, solver_opts: Optional[Mapping[str, Any]] = None,
    x_floor: float = X_FLOOR, warm: Optional[WarmStart] = None,
    config: Optional[JaxConfig] = None,
) -> JaxLMIResult:
    """The JAX backend of ``robust_gain`` (same problem, same normalisation).

    Leading batch axes are those of ``x`` (module docstring). ``solver_opts`` overrides
    fields of :class:`IPMConfig` (e.g. ``{"max_iter": 20}``; unknown keys raise
    ``TypeError``); ``config`` replaces the whole :class:`JaxConfig` (``margin``,
    ``solver_opts`` and ``x_floor`` are then applied on top of it). ``warm``: the
    ``warm`` field of a previous result with the same batch shape (``None``: cold).

    Returns a :class:`JaxLMIResult` whose fields carry the batch axes; ``status`` holds
    int codes into ``STATUSES`` (``result.status_name`` gives the strings).
    """
    cfg = config if config is not None else JaxConfig()
    opts = dict(solver_opts or {})
    unknown = set(opts) - set(IPMConfig._fields)
    if unknown:
        raise TypeError(f"solver_opts: unknown setting(s) {sorted(unknown)} for the jax "
                        f"backend; allowed {IPMConfig._fields}")
    cfg = cfg._replace(ipm=cfg.ipm._replace(margin=check_margin(margin), **opts),
                       x_floor=float(x_floor))

    prob, batch = validate(A, B, x, Wx, Wu, Bd, gamma, dmax, umax, C, ymax)
    size = int(np.prod(batch)) if batch else 1
    flat = jax.tree_util.tree_map(lambda a: a.reshape((size,) + a.shape[len(batch):]), prob)
    one = jax.tree_util.tree_map(lambda a: a[0], flat)
    if warm is None:
        warm_flat = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (size,) + a.shape),
                                           warm_init(one))
    else:
        ref = warm_init(one)
        try:
            warm_flat = jax.tree_util.tree_map(
                lambda a, r: jnp.asarray(a).reshape((size,) + r.shape), warm, ref)
        except (TypeError, ValueError) as exc:
            raise LMIInputError(f"warm: does not match this problem's shapes and batch "
                                f"{batch} ({exc})") from exc
    res = _solve_flat(flat, warm_flat, cfg)
    return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), res)
