"""Single-run closed loop: the reference path (Python loop, cvxpy + Clarabel).

``simulate(study)`` runs the paper's Algorithm on the plant the study names and
returns a :class:`Run` holding the per-step record as a pandas DataFrame (degrees at
this edge, with the unit in each column name) and the settings used.

Plants:
- ``nonlinear``: the 6-state attitude dynamics (:mod:`hmc_jax.models.plant`), all three
  channels controlled; the pitch disturbance is the moment M2(t) (rad/s²).
- ``characteristic``: the α channel's characteristic model itself,
  α(k+1) = f1 α(k) + f2 α(k−1) + g δe(k) + Δα(k), with Δα(k) = T²·M2(t_k): the
  per-step effect of the same pitching-moment disturbance (docs/paper-reading.md).

Per step the Python loop calls JAX only for the plant (one jitted step, numpy in and
out), the ground truth and the noise (one jitted call each) and each channel's
identifier (:mod:`hmc_jax.loops.controller`); everything else is numpy.

Noise: white Gaussian noise on the measured angles; ``noise.target`` says who sees
it (identifier and controller, or only the identifier's data). Tracking metrics use
the true angles.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np
import pandas as pd

from ..models import charmodel, noise, plant
from ..models.channels import CHANNELS, CROSS_CHANNELS, INPUT_INDEX, INPUT_SIGN, OUTPUT_INDEX
from ..models.units import DEG, RAD
from ..study import Study
from . import trajectory
from .controller import ChannelController
from .settings import channel_settings, plant_params


@dataclass(frozen=True)
class Run:
    """A finished single run."""

    study: Study
    trajectory: pd.DataFrame
    truth: dict        # channel -> (f1, f2, g) at the final step
    settings: dict     # channel -> ChannelSettings


# jitted: one call a step (eager jax.numpy dispatches each operation), and XLA's sin as
# in the engine, not libm's
_moments = jax.jit(plant.disturbance_moments)


class _CharPlant:
    """α(k+1) = f1 α(k) + f2 α(k−1) + g u(k) + T² M2(t_k)."""

    def __init__(self, study, params):
        c = study.charmodel
        self.model = charmodel.ChannelModel(c.f1, c.f2, c.g)
        self.dt, self.params = study.sim.dt_s, params
        a0 = study.initial.alpha_deg * DEG
        self.y, self.y_prev = a0, a0

    def angles(self):
        return np.array([self.y, 0.0, 0.0])

    def rates(self):
        return np.array([0.0, (self.y - self.y_prev) / self.dt, 0.0])

    def step(self, delta, t):
        de = float(delta[1])  # already saturated by the caller
        dist = self.dt ** 2 * float(np.asarray(_moments(t, self.params))[1])
        y_next = float(charmodel.charmodel_step(self.y, self.y_prev, de, dist, self.model))
        self.y_prev, self.y = self.y, y_next

    def truth(self):
        return {"alpha": tuple(map(float, self.model))}


class _NonlinearPlant:
    def __init__(self, study, params):
        self.params, self.dt, self.sub = params, study.sim.dt_s, study.sim.substeps
        i = study.initial
        self.x = np.array([i.alpha_deg * DEG, i.beta_deg * DEG, i.phi_deg * DEG, 0, 0, 0.0])
        self._step = jax.jit(plant.step, static_argnames=("dt", "substeps"))
        self._truth = jax.jit(charmodel.channel_truth, static_argnames=("dt",))

    def angles(self):
        return self.x[:3].copy()

    def rates(self):
        return self.x[3:].copy()

    def step(self, delta, t):
        self.x = np.asarray(self._step(self.x, delta, t, self.params, dt=self.dt,
                                       substeps=self.sub, delta_max=np.inf))

    def truth(self):
        tr = jax.device_get(self._truth(self.params, self.x[0], dt=self.dt))  # one transfer
        return {ch: tuple(float(v) for v in getattr(tr, ch)) for ch in CHANNELS}


def simulate(study: Study, progress=None, noise_key=None) -> Run:
    """Run the study's closed loop once.

    progress: optional callable(k, n). noise_key: the run's noise key (default
    ``noise.run_key(study.noise.seed)``; a campaign draw passes its own).
    """
    params = plant_params(study)
    pl = _CharPlant(study, params) if study.sim.plant == "characteristic" \
        else _NonlinearPlant(study, params)
    dt, n, chans = study.sim.dt_s, study.n_steps, study.channels
    dmax = study.mpc.delta_max_deg * DEG
    key = noise.run_key(study.noise.seed) if noise_key is None else noise_key
    sigma = np.sqrt(study.noise.variance_deg2) * DEG
    idx = OUTPUT_INDEX

    # The controller's feedback sees y_meas; the identifier's window sees y_id. With
    # noise.target = "identifier" only the latter is noisy (docs/paper-reading.md).
    to_ctrl = study.noise.target == "measurement"
    # Only simulated channels are measured (the characteristic plant has no β, φ).
    noisy = np.array([float(c in chans) for c in CHANNELS])

    def measure(k):
        """Angles measured at sample k: (what the feedback sees, what the identifier sees)."""
        y = pl.angles()
        y_id = y + noisy * np.asarray(noise.sample_host(key, k, sigma)) if sigma > 0 else y
        return (y_id if to_ctrl else y), y_id

    settings = {ch: channel_settings(study, ch) for ch in chans}
    y_meas, y_id = measure(0)
    ctrls = {ch: ChannelController(settings[ch], float(y_meas[idx[ch]]), float(y_id[idx[ch]]))
             for ch in chans}
    rec = {k: [] for k in ("angles", "meas", "rates", "delta_cmd", "delta")}
    infos: dict = {ch: [] for ch in chans}
    truths: dict = {ch: [] for ch in chans}
    for k in range(n):
        t = k * dt
        true_angles, rates, truth = pl.angles(), pl.rates(), pl.truth()
        delta_cmd = np.zeros(3)
        for ch in chans:
            c1, c2 = (float(y_meas[idx[o]]) for o in CROSS_CHANNELS[ch])
            info = ctrls[ch].step(float(y_meas[idx[ch]]), c1, c2)
            infos[ch].append(info)
            truths[ch].append(truth[ch])
            delta_cmd[INPUT_INDEX[ch]] = INPUT_SIGN[ch] * info.u
        delta_applied = np.clip(delta_cmd, -dmax, dmax)
        pl.step(delta_applied, t)
        y_next, y_id_next = measure(k + 1)
        for ch in chans:
            c1, c2 = (float(y_id[idx[o]]) for o in CROSS_CHANNELS[ch])
            u_app = INPUT_SIGN[ch] * float(delta_applied[INPUT_INDEX[ch]])
            ctrls[ch].observe(float(y_id_next[idx[ch]]), u_app, c1, c2)
        for name, v in (("angles", true_angles), ("meas", y_meas), ("rates", rates),
                        ("delta_cmd", delta_cmd), ("delta", delta_applied)):
            rec[name].append(np.asarray(v, float))
        y_meas, y_id = y_next, y_id_next
        if progress is not None:
            progress(k + 1, n)
    traj = trajectory.frame(
        np.arange(n) * dt, rec["angles"], rec["rates"], rec["delta_cmd"], rec["delta"],
        np.array([getattr(study.command, f"{c}_deg") for c in CHANNELS]) * DEG,
        theta={ch: [i.theta for i in infos[ch]] for ch in chans}, truth=truths,
        uc={ch: [i.uc for i in infos[ch]] for ch in chans}, measured=rec["meas"],
        extra={ch: _controller_columns(infos[ch]) for ch in chans})
    return Run(study=study, trajectory=traj, truth=pl.truth(), settings=settings)


def _controller_columns(infos) -> dict:
    """The reference controller's own per-step columns of one channel."""
    col = {"id_status": [i.id_status for i in infos], "id_cond": [i.id_cond for i in infos],
           "umax_deg": [i.umax * RAD for i in infos],
           "delta1_deg": [i.delta1 * RAD for i in infos],
           "lmi_status": [i.lmi_status for i in infos], "lmi_a": [i.lmi_a for i in infos],
           "lmi_min_eig": [i.lmi_min_eig for i in infos],
           "fallback": [i.fallback for i in infos],
           "solve_ms": [i.solve_s * 1e3 for i in infos]}
    for j in range(3):
        col[f"K{j}"] = [float(i.K[j]) for i in infos]
    return col
