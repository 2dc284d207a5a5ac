"""Derivatives of every requirement's margin with respect to every dispersed parameter,
per draw, by forward mode (``jax.jvp``) through the whole closed loop.

For draw i with dispersed values p ∈ R^d (the study's units) and requirement r
(``metric_r ≤ bound_r``), the margin is m_r = (bound_r − metric_r(p))/bound_r, so

    ∂m_r/∂p_j = −(∂metric_r/∂p_j) / bound_r,

and ∂metric/∂p is one forward-mode pass of the engine (:func:`hmc_jax.loops.engine.run`)
with the d unit tangents batched (``vmap`` of ``jvp``, primal computed once, as
``jax.jacfwd`` does). What is differentiated:

- the plant, the gray identifier, the compensation, the saturation and the metrics as
  written (a metric that is a maximum over time has the derivative of the step that
  attains it; at a tie JAX splits it evenly);
- each LMI step by the implicit function theorem on its central path
  (:mod:`hmc_jax.lmi._jax_implicit`): the gain as a function of this step's data, not
  of where the solver started; discrete decisions (certified or not, re-solve or follow,
  step lengths, iteration counts) are held fixed, as any derivative of a piecewise
  smooth map does. docs/derivatives.md measures what that gives against finite
  differences.

Only a draw whose status is ``ok`` has derivatives (others: NaN, as their margins are
−inf). A dispersion whose value does not enter the engine smoothly is refused
(:func:`check_differentiable`): ``noise_variance_deg2`` (the noise level enters as
σ = √variance, not differentiable at 0, and the derivative would be that of one noise
realisation).
"""
from __future__ import annotations

from functools import partial
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..errors import StudyError
from ..loops import engine
from ..loops.settings import EngineSetup
from ..models.units import DEG, RAD
from ..study import Study
from ..study.requirements import requirements
from . import draws as _draws

#: Dispersions ``--gradients`` refuses, and why.
NOT_DIFFERENTIABLE = {
    "noise_variance_deg2": "the noise level enters as σ = √variance (not differentiable "
                           "at 0) and its derivative is that of one noise realisation",
}


def check_differentiable(study: Study, flag: str = "--gradients") -> tuple[str, ...]:
    """The random dispersions of ``study`` (the coordinates differentiated), or
    StudyError naming the first one that cannot be differentiated and why."""
    names = study.dispersions.random_names()
    for n in names:
        if n in NOT_DIFFERENTIABLE:
            raise StudyError(f"{flag}: study {study.study.name!r} disperses {n!r}, which "
                             f"cannot be differentiated: {NOT_DIFFERENTIABLE[n]}; leave "
                             f"{flag} out, or fix {n} (dist = 'fixed')")
    if not names:
        raise StudyError(f"{flag}: study {study.study.name!r} has no random dispersion to "
                         "differentiate with respect to")
    return tuple(names)


def with_values(batch: engine.Draw, names: Sequence[str], values, vehicle) -> engine.Draw:
    """``batch`` with the leaves of dispersions ``names`` set to ``values`` ((B, d), the
    study's units) — the one place a dispersion NAME meets the engine's PyTree, written
    so that ``values`` flows into the leaves differentiably. ``vehicle``: the study's
    (its ``with_values`` sets the coefficient leaves; initial and commanded outputs are
    set here)."""
    angles0, command = batch.angles0, batch.command
    coef = {}
    for j, n in enumerate(names):
        v = values[:, j]
        if n.startswith(("initial_", "command_")) and n.endswith("_deg") \
                and n.split("_", 1)[1][:-len("_deg")] in vehicle.output_names:
            sec, y = n.split("_", 1)[0], n.split("_", 1)[1][:-len("_deg")]
            c = vehicle.output_names.index(y)
            if sec == "initial":
                angles0 = angles0.at[:, c].set(v * DEG)
            else:
                command = command.at[:, c].set(v * DEG)
        elif n in NOT_DIFFERENTIABLE:
            raise StudyError(f"dispersion {n!r}: no differentiable engine input")
        else:
            coef[n] = v
    try:
        params = vehicle.with_values(batch.params, coef) if coef else batch.params
    except KeyError as exc:  # a NAME added later without an engine input
        raise StudyError(f"dispersion {exc.args[0]!r}: no differentiable engine input") from None
    return batch._replace(params=params, angles0=angles0, command=command)


def _metric_source(r) -> tuple[str, int]:
    """``(RunningMetrics field, index)`` of requirement ``r``'s metric (declared with the
    vehicle's requirement rows; radians there, degrees in the draw table)."""
    if r.source is None:
        raise StudyError(f"requirement {r.name!r}: its metric has no engine source "
                         "(Requirement.source), so it cannot be differentiated")
    return r.source


def _select(metrics, src):
    """``(B, R)`` requirement metrics in the draw table's units (degrees), jnp."""
    return jnp.stack([getattr(metrics, field)[:, j] * RAD for field, j in src], axis=1)


def jacobian(study: Study, setup: EngineSetup, batch: engine.Draw, values: np.ndarray,
             names: Sequence[str]):
    """``(outcome, J)``: the batch's outcome and ``J[i, r, j] = ∂m_r/∂p_j`` ((B, R, d),
    per unit of parameter j in the study's units) for the requirements of the study's
    plant and dispersions ``names``; NaN for draws whose status is not ``ok``."""
    reqs = requirements(study)
    src = tuple(_metric_source(r) for r in reqs)
    values = jnp.asarray(values, float)
    B, d = values.shape
    # tangent j: ones in column j for every draw (the draws are independent)
    basis = jnp.stack([jnp.zeros((B, d)).at[:, j].set(1.0) for j in range(d)])
    out, _, dm = _jacobian_jit(setup.config, src, tuple(names), setup.controls, batch,
                               values, basis)
    bounds = np.array([r.bound for r in reqs])
    J = -np.moveaxis(np.asarray(dm), 0, -1) / bounds[None, :, None]  # (B, R, d)
    ok = np.asarray(out.status) == engine.DRAW_OK
    return out, np.where(ok[:, None, None], J, np.nan)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _jacobian_jit(cfg, src, names, ctl, batch, values, basis):
    """``(outcome, metrics (B, R), dmetrics (d, B, R))``: ``vmap`` of ``jvp`` over the
    tangents, the primal unbatched (computed once, as ``jax.jacfwd`` does)."""
    def f(vals):
        out = engine.run(cfg, ctl, with_values(batch, names, vals, cfg.vehicle))
        return _select(out.metrics, src), out

    def one(t):
        return jax.jvp(f, (values,), (t,), has_aux=True)

    m, dm, out = jax.vmap(one, out_axes=(None, 0, None))(basis)
    return out, m, dm


def controls_jacobian(study: Study, setup: EngineSetup, batch: engine.Draw, tangents):
    """``(outcome, J)``: the batch's outcome under ``setup.controls`` (shared by every
    draw) and ``J[i, r, k] = ∂m_r/∂t_k`` ((B, R, K)), the derivative of draw i's margin
    of requirement r along tangent k of the controls: ``tangents`` is a
    :class:`~hmc_jax.loops.engine.Controls` whose every leaf has a leading axis of K
    directions in the space of the controls (``ridge`` given: the identifier's weight
    as data). The tuned parameters of ``hmc-jax tune --refine`` enter the controls
    affinely (:func:`hmc_jax.robust.tunable.controls_tangent`), so a parameter's
    direction is one such tangent. The same forward mode as :func:`jacobian` (the LMI
    steps by their implicit rule, discrete decisions held); NaN for draws not ``ok``."""
    reqs = requirements(study)
    src = tuple(_metric_source(r) for r in reqs)
    out, _, dm = _controls_jvp_jit(setup.config, src, setup.controls, batch, tangents)
    bounds = np.array([r.bound for r in reqs])
    J = -np.moveaxis(np.asarray(dm), 0, -1) / bounds[None, :, None]  # (B, R, K)
    ok = np.asarray(out.status) == engine.DRAW_OK
    return out, np.where(ok[:, None, None], J, np.nan)


@partial(jax.jit, static_argnums=(0, 1))
def _controls_jvp_jit(cfg, src, ctl, batch, tangents):
    """``(outcome, metrics (B, R), dmetrics (K, B, R))``: ``vmap`` of ``jvp`` over the K
    tangents of the controls, the primal unbatched (computed once)."""
    def f(c):
        out = engine.run(cfg, c, batch)
        return _select(out.metrics, src), out

    def one(t):
        return jax.jvp(f, (ctl,), (t,), has_aux=True)

    m, dm, out = jax.vmap(one, out_axes=(None, 0, None))(tangents)
    return out, m, dm


def gradient_rows(study: Study, setup: EngineSetup, table: pd.DataFrame,
                  ids: Sequence[int], size: int, seed: int) -> pd.DataFrame:
    """The gradient table rows of draws ``ids`` (run as one padded batch of ``size``,
    as :func:`hmc_jax.campaign.chunks.run_chunk` runs them): one row per (draw,
    requirement), columns ``draw``, ``requirement`` and one per random dispersion
    holding ∂margin/∂value (per unit of the value, the study's units)."""
    names = check_differentiable(study)
    padded = list(ids) + [ids[0]] * (size - len(ids))
    rows = table.set_index("draw").loc[padded].reset_index()
    batch = _draws.engine_draws(study, rows, seed)
    values = rows[list(names)].to_numpy(float)
    _, J = jacobian(study, setup, batch, values, names)
    return _frame(study, ids, names, J[:len(ids)])


def failed_rows(study: Study, ids: Sequence[int], error: str) -> pd.DataFrame:
    """Gradient rows of a chunk whose derivative program raised: NaN, with ``error``."""
    names = study.dispersions.random_names()
    R = len(requirements(study))
    return _frame(study, ids, names, np.full((len(ids), R, len(names)), np.nan)).assign(
        error=error)


def _frame(study: Study, ids: Sequence[int], names, J: np.ndarray) -> pd.DataFrame:
    """One row per (draw, requirement) of ``J`` ((n, R, d)), a column per dispersion."""
    reqs = [r.name for r in requirements(study)]
    n = len(ids)
    out = pd.DataFrame({"draw": np.repeat(np.asarray(ids, np.int64), len(reqs)),
                        "requirement": np.tile(reqs, n)})
    flat = J.reshape(n * len(reqs), len(names))
    for j, name in enumerate(names):
        out[name] = flat[:, j]
    return out


__all__ = ["NOT_DIFFERENTIABLE", "failed_rows", "check_differentiable", "with_values", "jacobian",
           "controls_jacobian", "gradient_rows"]
