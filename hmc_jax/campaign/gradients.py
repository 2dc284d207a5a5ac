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
from ..models.channels import CHANNELS, RATES, SURFACES
from ..models.units import DEG, RAD
from ..study import Study
from ..study.requirements import requirements
from . import draws as _draws

#: Dispersions ``--gradients`` refuses, and why.
NOT_DIFFERENTIABLE = {
    "noise_variance_deg2": "the noise level enters as σ = √variance (not differentiable "
                           "at 0) and its derivative is that of one noise realisation",
}
_AMPLITUDES = {"disturbance_roll_rad_s2": 0, "disturbance_pitch_rad_s2": 1,
               "disturbance_yaw_rad_s2": 2}
_INERTIA = ("ixx", "iyy", "izz", "ixz")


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


def with_values(batch: engine.Draw, names: Sequence[str], values) -> engine.Draw:
    """``batch`` with the leaves of dispersions ``names`` set to ``values`` ((B, d), the
    study's units) — the one place a dispersion NAME meets the engine's PyTree, written
    so that ``values`` flows into the leaves differentiably."""
    p = batch.params
    aero, inertia = p.aero._asdict(), p.inertia._asdict()
    amp, freq = p.moment_amp, p.moment_freq
    angles0, command = batch.angles0, batch.command
    for j, n in enumerate(names):
        v = values[:, j]
        if n in aero:
            aero[n] = v
        elif n in _INERTIA:
            inertia[n] = v
        elif n in _AMPLITUDES:
            amp = amp.at[:, _AMPLITUDES[n]].set(v)
        elif n == "disturbance_frequency_rad_s":
            freq = v
        elif n.startswith(("initial_", "command_")) and n.endswith("_deg"):
            sec, ch = n.split("_")[:2]
            c = CHANNELS.index(ch)
            if sec == "initial":
                angles0 = angles0.at[:, c].set(v * DEG)
            else:
                command = command.at[:, c].set(v * DEG)
        else:  # noise_variance_deg2 (check_differentiable) or a NAME added later
            raise StudyError(f"dispersion {n!r}: no differentiable engine input")
    params = p._replace(aero=type(p.aero)(**aero), inertia=type(p.inertia)(**inertia),
                        moment_amp=amp, moment_freq=freq)
    return batch._replace(params=params, angles0=angles0, command=command)


def _metric_source(column: str):
    """``(RunningMetrics field, index)`` of a requirement's column (the draw table's
    definitions, :mod:`hmc_jax.campaign.records`; radians there, degrees here)."""
    if column == "alpha_err_deg":
        return "err_after", 0
    if column == "phi_err_deg":
        return "err_after", 2
    if column == "beta_max_after_settle_deg":
        return "err_after", 1
    if column == "max_abs_alpha_deg":
        return "max_abs_angle", 0
    for j, s in enumerate(SURFACES):
        if column == f"max_abs_{s}_deg":
            return "max_abs_delta", j
    for j, w in enumerate(RATES):
        if column == f"max_abs_{w}_deg_s":
            return "max_abs_rate", j
    raise KeyError(column)


def _select(metrics, src):
    """``(B, R)`` requirement metrics in the draw table's units (degrees), jnp."""
    return jnp.stack([getattr(metrics, field)[:, j] * RAD for field, j in src], axis=1)


def jacobian(study: Study, setup: EngineSetup, batch: engine.Draw, values: np.ndarray,
             names: Sequence[str]):
    """``(outcome, J)``: the batch's outcome and ``J[i, r, j] = ∂m_r/∂p_j`` ((B, R, d),
    per unit of parameter j in the study's units) for the requirements of the study's
    plant and dispersions ``names``; NaN for draws whose status is not ``ok``."""
    reqs = requirements(study)
    src = tuple(_metric_source(r.column) for r in reqs)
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
        out = engine.run(cfg, ctl, with_values(batch, names, vals))
        return _select(out.metrics, src), out

    def one(t):
        return jax.jvp(f, (values,), (t,), has_aux=True)

    m, dm, out = jax.vmap(one, out_axes=(None, 0, None))(basis)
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
           "gradient_rows"]
