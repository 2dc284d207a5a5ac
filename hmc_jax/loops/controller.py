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
measured against. The identifier is the engine's own pure function, jitted and called
once a step with numpy buffers in and numpy out; the rest of a step is a few scalar
formulas, written here in numpy as twins of the jax.numpy ones the engine uses
(:func:`tracking.augmented_system`, :func:`compensation.feedforward`, …: the same
operations in the same order, so the same float64 numbers). Dispatching those small
jax.numpy calls from Python cost about 5 ms a channel-step, more than the glue of
the LMI solve itself; tests/test_reference.py checks each twin against its original.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import numpy as np

from ..models import gray_id, tracking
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


def _identify_tuple(y, u, c1, c2, prior, config):
    """``gray_id.identify``'s (θ̂, status, cond), one jitted call and one transfer back."""
    est = gray_id.identify(y, u, c1, c2, prior, config)
    return est.theta, est.status, est.cond


_identify = jax.jit(_identify_tuple, static_argnames=("config",))


def feedforward(theta, c1: float, c2: float, y_cmd: float, trim: bool) -> float:
    """uc = −ĝ⁻¹(m̂1 c1 + m̂2 c2 + Δ̂ + trim·(f̂1 + f̂2 − 1) y_c): the numpy twin of
    :func:`compensation.feedforward` (same operations, same order)."""
    f1, f2, g, m1, m2, d = (float(v) for v in theta)
    lumped = m1 * c1 + m2 * c2 + d + ((f1 + f2 - 1.0) * y_cmd if trim else 0.0)
    return -lumped / g


def augmented_system(f1: float, f2: float, g: float, dt: float):
    """(A, B) of :func:`tracking.augmented_system` in numpy: A = [[1, 0, T], [0, 0, 1],
    [0, f2, f1]], B = [0, 0, g]ᵀ."""
    A = np.array([[1.0, 0.0, dt], [0.0, 0.0, 1.0], [0.0, f2, f1]])
    B = np.array([[0.0], [0.0], [g]])
    return A, B


class _Buffers:
    """The identifier's window as numpy buffers: y (N+1,), u, c1, c2 (N,), oldest first.

    The reference identifies by QR from the buffers alone (``gray_id.identify``), so the
    running sums a ``gray_id.Window`` keeps for the engine's sliding solver are not
    needed here; the buffers are those of ``gray_id.window_init``/``window_push``.
    """

    def __init__(self, N: int, y0: float):
        self.y = np.full(N + 1, float(y0))
        self.u, self.c1, self.c2 = np.zeros(N), np.zeros(N), np.zeros(N)

    def push(self, y_new: float, u: float, c1: float, c2: float) -> None:
        # new arrays, not shifts in place: the last ones may still be held by JAX
        self.y = np.append(self.y[1:], y_new)
        self.u = np.append(self.u[1:], u)
        self.c1 = np.append(self.c1[1:], c1)
        self.c2 = np.append(self.c2[1:], c2)


class ChannelController:
    """Identify → compensate → solve → apply, for one channel."""

    def __init__(self, s: ChannelSettings, y0: float, y0_id: float | None = None):
        """y0: the initial angle the feedback sees; y0_id: the identifier's (default y0)."""
        self.s = s
        self.window = _Buffers(s.id_config.window, y0 if y0_id is None else y0_id)
        self.k = 0
        self.e = 0.0
        self.y_prev = y0
        self.K = np.zeros(3)
        self.has_certified = False
        self.theta = np.asarray(s.prior.mean, dtype=float)
        self._Bd = np.asarray(tracking.BD)
        self._C = np.asarray(tracking.constraint_rows(s.dt))
        self._ymax = None if s.angle_max is None else np.asarray(
            tracking.constraint_bounds(s.angle_max, s.rate_max, s.y_cmd))

    def step(self, y: float, c1: float, c2: float) -> StepInfo:
        """Control for measurement y(k) and cross-channel angles c1(k), c2(k)."""
        s = self.s
        id_status, id_cond = -1, float("nan")
        if s.identify and self.k >= s.id_config.window:
            w = self.window
            theta, status, cond = jax.device_get(
                _identify(w.y, w.u, w.c1, w.c2, s.prior, config=s.id_config))
            self.theta = np.asarray(theta)
            id_status, id_cond = int(status), float(cond)
        f1, f2, g = (float(v) for v in self.theta[:3])

        uc = feedforward(self.theta, c1, c2, s.y_cmd, s.trim) if s.compensate else 0.0
        umax = s.delta_max - abs(uc)  # compensation.tightened_bound
        # tracking.tracking_state: x = [e, y(k−1) − y_c, y(k) − y_c]
        x = np.array([self.e, self.y_prev - s.y_cmd, y - s.y_cmd])

        A, B = augmented_system(f1, f2, g, s.dt)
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
                kw.update(C=self._C, ymax=self._ymax)
            res = lmi.robust_gain(A, B, x, s.Wx, s.Wu, **kw)
            status, a, min_eig = res.status, float(res.a), float(res.min_eig)
            if lmi.is_certified(res):
                self.K = np.asarray(res.K, dtype=float).reshape(3)
                self.has_certified = True
        solve_s = time.perf_counter() - t0
        fallback = status != lmi.CERTIFIED

        delta1 = float(self.K @ x)
        u = delta1 + uc
        self.e = self.e + s.dt * (y - s.y_cmd)  # tracking.integrate_error
        self.y_prev = y
        self.k += 1
        return StepInfo(self.theta.copy(), id_status, id_cond, uc, umax, status, a, min_eig,
                        self.K.copy(), fallback, solve_s, delta1, u)

    def observe(self, y_next: float, u_applied: float, c1: float, c2: float) -> None:
        """Push the applied input u(k) (after saturation), c(k) and y(k+1) into the window."""
        self.window.push(y_next, u_applied, c1, c2)
