"""Study → engine inputs: the static :class:`~hmc_jax.loops.engine.EngineConfig`, the shared
:class:`~hmc_jax.loops.engine.Controls` and one :class:`~hmc_jax.loops.engine.Draw` per study.

The values come from the same functions the single-run path uses
(:func:`hmc_jax.loops.reference.channel_settings`, :func:`~hmc_jax.loops.reference.plant_params`), so
a draw run by the engine and by :func:`hmc_jax.loops.reference.simulate` are the same problem.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..models import charmodel, gray_id, noise
from . import engine
from ..lmi import _jax_api as lmi_jax
from ..lmi._jax_ipm import IPMConfig
from ..lmi._jax_track import TrackConfig
from .reference import channel_settings, plant_params
from ..study import Study
from ..models.units import DEG


#: Interior-point budget of a cold start (the first solve of each channel): cold solves
#: of the paper's problem take 17-25 iterations (docs/lmi.md).
COLD_ITERATIONS = 30


def engine_config(study: Study, *, resolve: str | None = None, theta_tol: float | None = None,
                  solver: lmi_jax.JaxConfig | None = None,
                  record: bool = False) -> engine.EngineConfig:
    """Static structure of ``study`` for the engine.

    ``resolve``, ``theta_tol`` default to the study's ``[lmi]`` values; ``solver`` to a
    warm-started interior-point method with a budget of ``lmi.iterations`` iterations
    per warm solve and ``COLD_ITERATIONS`` for a cold one (the first solve of a draw),
    each element of a batch stopping on its own budget and convergence (so a draw's
    result does not depend on its batch-mates); ``unroll=True``: the small
    factorisations unrolled, faster to run for a longer compile.
    """
    s0 = channel_settings(study, study.channels[0])
    m = study.mpc
    if solver is None:
        solver = lmi_jax.JaxConfig(ipm=IPMConfig(max_iter=study.lmi.iterations,
                                                 cold_iter=COLD_ITERATIONS, unroll=True))
    return engine.EngineConfig(
        plant=study.sim.plant, channels=study.channels, n_steps=study.n_steps,
        dt=study.sim.dt_s, substeps=study.sim.substeps,
        settle_step=int(np.ceil(study.sim.settle_s / study.sim.dt_s - 1e-9)),
        id_config=s0.id_config, identify=s0.identify,
        noise_to_ctrl=study.noise.target == "measurement",
        disturbance=m.disturbance, input_bound=m.input_bound, output_bounds=m.output_bounds,
        compensate=m.compensate, trim=m.trim,
        resolve=study.lmi.resolve if resolve is None else resolve,
        theta_tol=study.lmi.theta_tol if theta_tol is None else theta_tol,
        solver=solver, record=record,
        track=TrackConfig(iterations=study.lmi.iterations_per_step,
                          gap_target=study.lmi.gap_target, margin=solver.ipm.margin,
                          x_floor=solver.x_floor, unroll=solver.ipm.unroll))


def controls(study: Study) -> engine.Controls:
    """Controller data shared by the draws of ``study`` (stacked over channels)."""
    sets = [channel_settings(study, ch) for ch in study.channels]
    s0 = sets[0]
    prior = gray_id.Prior(*(jnp.stack([jnp.asarray(getattr(s.prior, f)) for s in sets])
                            for f in gray_id.Prior._fields))
    return engine.Controls(
        prior=prior, Wx=jnp.asarray(s0.Wx, float), Wu=jnp.asarray(s0.Wu, float),
        gamma=jnp.asarray(s0.gamma if s0.gamma is not None else 1.0),
        dmax=jnp.asarray(s0.dmax if s0.dmax is not None else 1.0),
        delta_max=jnp.asarray(s0.delta_max),
        angle_max=jnp.asarray([s.angle_max if s.angle_max is not None else 1.0 for s in sets]),
        rate_max=jnp.asarray([s.rate_max if s.rate_max is not None else 1.0 for s in sets]))


def draw(study: Study, key=None) -> engine.Draw:
    """One draw's inputs from a (per-draw) study; ``key``: its noise key."""
    i, c, cm = study.initial, study.command, study.charmodel
    key = noise.run_key(study.noise.seed) if key is None else key
    p = plant_params(study)
    return engine.Draw(
        params=jax.tree_util.tree_map(lambda v: jnp.asarray(v, float), p),
        charmodel=charmodel.ChannelModel(jnp.asarray(cm.f1), jnp.asarray(cm.f2),
                                         jnp.asarray(cm.g)),
        angles0=jnp.asarray([i.alpha_deg, i.beta_deg, i.phi_deg]) * DEG,
        command=jnp.asarray([c.alpha_deg, c.beta_deg, c.phi_deg]) * DEG,
        sigma=jnp.asarray(np.sqrt(study.noise.variance_deg2) * DEG),
        key=jnp.asarray(key))


def stack(draws: Sequence[engine.Draw]) -> engine.Draw:
    """Stack draws along a new leading axis (a batch)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *draws)
