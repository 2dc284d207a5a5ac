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

Noise: white Gaussian noise on the measured angles; ``noise.target`` says who sees
it (identifier and controller, or only the identifier's data). Tracking metrics use
the true angles.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np
import pandas as pd

from ..models import charmodel, gray_id, noise, plant
from .controller import ChannelController, ChannelSettings
from ..models.params import AeroCoeffs, Inertia, PlantParams
from ..study import Study
from ..models.units import DEG, RAD

_CROSS = {"alpha": ("beta", "phi"), "beta": ("alpha", "phi"), "phi": ("alpha", "beta")}
_SURFACE = {"alpha": "de", "beta": "dr", "phi": "da"}
_RATE = {"alpha": "wy", "beta": "wz", "phi": "wx"}


def plant_params(study: Study) -> PlantParams:
    """The study's plant as a PlantParams PyTree."""
    d = study.disturbance
    return PlantParams(
        aero=AeroCoeffs(**vars(study.aero)),
        inertia=Inertia(**vars(study.inertia)),
        moment_amp=np.array([d.roll_rad_s2, d.pitch_rad_s2, d.yaw_rad_s2]),
        moment_freq=d.frequency_rad_s,
        flight_path_angle=0.0,
    )


def channel_prior(study: Study, ch: str) -> gray_id.Prior:
    """A-priori θ = [f1, f2, g, m1, m2, Δ] of a channel: mean, scale and box."""
    p = getattr(study.model, ch)
    lo = np.array([p.f1_range[0], p.f2_range[0], p.g_range[0],
                   -p.coupling_max, -p.coupling_max, -p.delta_max_deg * DEG])
    hi = np.array([p.f1_range[1], p.f2_range[1], p.g_range[1],
                   p.coupling_max, p.coupling_max, p.delta_max_deg * DEG])
    mean = np.array([p.f1, p.f2, p.g, 0.0, 0.0, 0.0])
    return gray_id.Prior(mean=mean, scale=0.5 * (hi - lo), lo=lo, hi=hi)


def channel_settings(study: Study, ch: str) -> ChannelSettings:
    """Radian-unit controller settings of one channel."""
    m, ident, p = study.mpc, study.identifier, getattr(study.model, ch)
    free = {"all": (True,) * 6, "disturbance": (False,) * 3 + (True,) * 3,
            "none": (False,) * 6}[ident.estimate]
    cfg = gray_id.IdentifierConfig(window=ident.window, method=ident.method,
                                   ridge=ident.ridge, free=free, project=ident.project)
    return ChannelSettings(
        name=ch, dt=study.sim.dt_s, y_cmd=getattr(study.command, f"{ch}_deg") * DEG,
        prior=channel_prior(study, ch), id_config=cfg, identify=ident.estimate != "none",
        Wx=np.diag(m.q_weights), Wu=np.array([[m.r_weight]]),
        gamma=m.gamma if m.disturbance else None,
        dmax=m.dmax_deg2 * DEG ** 2 if m.disturbance else None,
        delta_max=m.delta_max_deg * DEG, input_bound=m.input_bound,
        angle_max=p.angle_max_deg * DEG if m.output_bounds else None,
        rate_max=p.rate_max_deg_s * DEG if m.output_bounds else None,
        compensate=m.compensate, trim=m.trim,
    )


@dataclass(frozen=True)
class Run:
    """A finished single run."""

    study: Study
    trajectory: pd.DataFrame
    truth: dict        # channel -> (f1, f2, g) at the final step
    settings: dict     # channel -> ChannelSettings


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
        dist = self.dt ** 2 * float(plant.disturbance_moments(t, self.params)[1])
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
        tr = self._truth(self.params, self.x[0], dt=self.dt)
        return {ch: tuple(float(v) for v in getattr(tr, ch)) for ch in charmodel.CHANNELS}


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
    idx = {"alpha": 0, "beta": 1, "phi": 2}
    sign = charmodel.INPUT_SIGN
    surf_idx = {"da": 0, "de": 1, "dr": 2}

    # The controller's feedback sees y_meas; the identifier's window sees y_id. With
    # noise.target = "identifier" only the latter is noisy (docs/paper-reading.md).
    to_ctrl = study.noise.target == "measurement"
    # Only simulated channels are measured (the characteristic plant has no β, φ).
    noisy = np.array([float(c in chans) for c in ("alpha", "beta", "phi")])

    def measure(k):
        """Angles measured at sample k: (what the feedback sees, what the identifier sees)."""
        y = pl.angles()
        y_id = y + noisy * np.asarray(noise.sample_host(key, k, sigma)) if sigma > 0 else y
        return (y_id if to_ctrl else y), y_id

    settings = {ch: channel_settings(study, ch) for ch in chans}
    y_meas, y_id = measure(0)
    ctrls = {ch: ChannelController(settings[ch], float(y_meas[idx[ch]]), float(y_id[idx[ch]]))
             for ch in chans}
    rows = []
    for k in range(n):
        t = k * dt
        true_angles, rates, truth = pl.angles(), pl.rates(), pl.truth()
        delta_cmd = np.zeros(3)
        infos = {}
        for ch in chans:
            c1, c2 = (float(y_meas[idx[o]]) for o in _CROSS[ch])
            info = ctrls[ch].step(float(y_meas[idx[ch]]), c1, c2)
            infos[ch] = info
            delta_cmd[surf_idx[_SURFACE[ch]]] = sign[ch] * info.u
        delta_applied = np.clip(delta_cmd, -dmax, dmax)
        pl.step(delta_applied, t)
        y_next, y_id_next = measure(k + 1)
        for ch in chans:
            c1, c2 = (float(y_id[idx[o]]) for o in _CROSS[ch])
            u_app = sign[ch] * float(delta_applied[surf_idx[_SURFACE[ch]]])
            ctrls[ch].observe(float(y_id_next[idx[ch]]), u_app, c1, c2)
        rows.append(_row(t, true_angles, y_meas, rates, delta_cmd, delta_applied, study,
                         infos, truth))
        y_meas, y_id = y_next, y_id_next
        if progress is not None:
            progress(k + 1, n)
    return Run(study=study, trajectory=pd.DataFrame(rows), truth=pl.truth(), settings=settings)


def _row(t, angles, meas, rates, dcmd, dapp, study, infos, truth):
    r = {"t_s": t}
    for i, nm in enumerate(("alpha", "beta", "phi")):
        r[f"{nm}_deg"] = angles[i] * RAD
        r[f"{nm}_meas_deg"] = meas[i] * RAD
        r[f"{nm}_cmd_deg"] = getattr(study.command, f"{nm}_deg")
    for i, nm in enumerate(("wx", "wy", "wz")):
        r[f"{nm}_deg_s"] = rates[i] * RAD
    for i, nm in enumerate(("da", "de", "dr")):
        r[f"{nm}_cmd_deg"] = dcmd[i] * RAD
        r[f"{nm}_deg"] = dapp[i] * RAD
    for ch, info in infos.items():
        for j, pn in enumerate(gray_id.PARAM_NAMES):
            r[f"{ch}_{pn}_hat"] = float(info.theta[j])
        for j, pn in enumerate(("f1", "f2", "g")):
            r[f"{ch}_{pn}_true"] = truth[ch][j]
        r[f"{ch}_id_status"] = info.id_status
        r[f"{ch}_id_cond"] = info.id_cond
        r[f"{ch}_uc_deg"] = info.uc * RAD
        r[f"{ch}_umax_deg"] = info.umax * RAD
        r[f"{ch}_delta1_deg"] = info.delta1 * RAD
        r[f"{ch}_lmi_status"] = info.lmi_status
        r[f"{ch}_lmi_a"] = info.lmi_a
        r[f"{ch}_lmi_min_eig"] = info.lmi_min_eig
        r[f"{ch}_fallback"] = info.fallback
        r[f"{ch}_solve_ms"] = info.solve_s * 1e3
        for j in range(3):
            r[f"{ch}_K{j}"] = float(info.K[j])
    return r
