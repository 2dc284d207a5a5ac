"""One channel's controller, the paper's Algorithm (reference path).

At each sampling time k, for each channel (α/δe, β/−δr, φ/δa):

1. identify θ̂(k) = [f1, f2, g, m1, m2, Δ] from the sliding window (gray 1-AGO or
   plain least squares, :mod:`hmc_jax.models.gray_id`);
2. compensate: uc = −ĝ⁻¹(m̂1 c1 + m̂2 c2 + Δ̂ + (f̂1 + f̂2 − 1) y_c) and tighten the input
   bound to umax = δmax − |uc| (:mod:`hmc_jax.models.compensation`);
3. solve the mixed H2/H∞ LMI of Theorem 1 for the augmented model of θ̂ at
   x(k) = [e, ỹ(k−1), ỹ(k)] (:mod:`hmc_jax.lmi`); if the step is not certified (or
   umax ≤ 0), keep the last certified gain (Theorem 2) and count a fallback;
4. apply u = δ1 + uc with δ1 = K x(k); repeat.

This object is imperative (it calls cvxpy) and is the baseline the batched engine is
measured against. The numerics it calls are the pure functions the engine reuses.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import numpy as np

from ..models import compensation, gray_id, tracking
from .. import lmi


@dataclass(frozen=True)
class ChannelSettings:
    """Everything one channel's controller needs, in radians and seconds."""

    name: str
    dt: float
    y_cmd: float
    prior: gray_id.Prior
    id_config: gray_id.IdentifierConfig
    identify: bool            # False: hold θ̂ at the prior mean
    Wx: np.ndarray            # (3, 3)
    Wu: np.ndarray            # (1, 1)
    gamma: float | None       # None: Kothare form (no disturbance channel)
    dmax: float | None        # rad²
    delta_max: float          # rad
    input_bound: bool
    angle_max: float | None   # rad; None: no output rows
    rate_max: float | None    # rad/s
    compensate: bool
    trim: bool


class StepInfo(NamedTuple):
    """What one control step did (recorded per step)."""

    theta: np.ndarray     # (6,) identified [f1, f2, g, m1, m2, Δ]
    id_status: int
    id_cond: float
    uc: float             # feedforward, rad
    umax: float           # bound left for δ1, rad
    lmi_status: str       # a name of lmi.LMI_STATUS (input_infeasible when umax ≤ 0)
    lmi_a: float
    lmi_min_eig: float
    K: np.ndarray         # (3,) gain actually used
    fallback: bool        # the gain used is a kept one (or none exists yet)
    solve_s: float
    delta1: float         # Kx, rad
    u: float              # δ1 + uc (before actuator saturation), rad


_identify = jax.jit(gray_id.identify, static_argnames=("config",))
_push = jax.jit(gray_id.window_push)


class ChannelController:
    """Identify → compensate → solve → apply, for one channel."""

    def __init__(self, s: ChannelSettings, y0: float, y0_id: float | None = None):
        """y0: the initial angle the feedback sees; y0_id: the identifier's (default y0)."""
        self.s = s
        self.window = gray_id.window_init(s.id_config.window, y0 if y0_id is None else y0_id)
        self.k = 0
        self.e = 0.0
        self.y_prev = y0
        self.K = np.zeros(3)
        self.has_certified = False
        self.theta = np.asarray(s.prior.mean, dtype=float)
        self._Bd = np.asarray(tracking.BD)
        self._C = np.asarray(tracking.constraint_rows(s.dt))

    def step(self, y: float, c1: float, c2: float) -> StepInfo:
        """Control for measurement y(k) and cross-channel angles c1(k), c2(k)."""
        s = self.s
        id_status, id_cond = -1, float("nan")
        if s.identify and self.k >= s.id_config.window:
            est = _identify(*gray_id.window_data(self.window), s.prior, config=s.id_config)
            self.theta = np.asarray(est.theta)
            id_status, id_cond = int(est.status), float(est.cond)
        f1, f2, g = self.theta[:3]

        uc = float(compensation.feedforward(self.theta, c1, c2, s.y_cmd, s.trim)) \
            if s.compensate else 0.0
        umax = float(compensation.tightened_bound(s.delta_max, uc))
        x = np.asarray(tracking.tracking_state(self.e, self.y_prev, y, s.y_cmd))

        A, B, _ = (np.asarray(m) for m in tracking.augmented_system(f1, f2, g, s.dt))
        t0 = time.perf_counter()
        if s.input_bound and umax <= 0.0:
            status, a, min_eig = lmi.INPUT_INFEASIBLE, float("nan"), float("nan")
        else:
            kw = {}
            if s.gamma is not None:
                kw.update(Bd=self._Bd, gamma=s.gamma, dmax=s.dmax)
            if s.input_bound:
                kw.update(umax=umax)
            if s.angle_max is not None:
                kw.update(C=self._C, ymax=np.asarray(
                    tracking.constraint_bounds(s.angle_max, s.rate_max, s.y_cmd)))
            res = lmi.robust_gain(A, B, x, s.Wx, s.Wu, **kw)
            status, a, min_eig = res.status, float(res.a), float(res.min_eig)
            if lmi.is_certified(res):
                self.K = np.asarray(res.K, dtype=float).reshape(3)
                self.has_certified = True
        solve_s = time.perf_counter() - t0
        fallback = status != lmi.CERTIFIED

        delta1 = float(self.K @ x)
        u = delta1 + uc
        self.e = float(tracking.integrate_error(self.e, y, s.y_cmd, s.dt))
        self.y_prev = y
        self.k += 1
        return StepInfo(self.theta.copy(), id_status, id_cond, uc, umax, status, a, min_eig,
                        self.K.copy(), fallback, solve_s, delta1, u)

    def observe(self, y_next: float, u_applied: float, c1: float, c2: float) -> None:
        """Push the applied input u(k) (after saturation), c(k) and y(k+1) into the window."""
        self.window = _push(self.window, y_next, u_applied, c1, c2)
