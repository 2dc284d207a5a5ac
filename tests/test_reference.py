"""The lean reference loop (hmc_jax.loops.controller, .reference) against its definitions.

References: the jax.numpy functions the engine uses (tracking.augmented_system,
compensation.feedforward and tightened_bound, tracking.tracking_state,
gray_id.window_init/window_push and identify), of which the controller's numpy code is
a twin; and a transcription, written here, of the controller step as it was before the
twins (every formula through jax.numpy, the window a ``gray_id.Window``), driven with
the same inputs. Twins of the same operations in the same order give the same float64
numbers, so the checks are exact.
"""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from hmc_jax import lmi, study
from hmc_jax.loops import controller as ctl_mod
from hmc_jax.loops.settings import channel_settings
from hmc_jax.models import compensation, gray_id, tracking
from hmc_jax.models.units import DEG

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"


@pytest.mark.parametrize("trim", [True, False])
def test_numpy_twins_equal_the_jnp_functions(trim):
    rng = np.random.default_rng(0)
    for _ in range(50):
        theta = np.array([2.0, -1.0, 2.4e-3, 0.0, 0.0, 0.0]) + rng.normal(size=6) * [
            0.01, 0.01, 1e-4, 1e-3, 1e-3, 1e-5]
        c1, c2, y_cmd, dt = rng.normal(size=4) * [0.05, 0.05, 0.05, 0.001] + [0, 0, 0, 0.01]
        uc = ctl_mod.feedforward(theta, c1, c2, y_cmd, trim)
        assert uc == float(compensation.feedforward(theta, c1, c2, y_cmd, trim))
        A, B = ctl_mod.augmented_system(*theta[:3], dt)
        Aj, Bj, _ = tracking.augmented_system(*theta[:3], dt)
        np.testing.assert_array_equal(A, np.asarray(Aj))
        np.testing.assert_array_equal(B, np.asarray(Bj))


def test_buffers_equal_the_window_buffers():
    """The numpy window holds what gray_id.Window's buffers hold after the same pushes."""
    rng = np.random.default_rng(1)
    N, y0 = 7, 0.05
    buf, win = ctl_mod._Buffers(N, y0), gray_id.window_init(N, y0)
    for _ in range(2 * N + 3):
        y, u, c1, c2 = rng.normal(size=4)
        buf.push(y, u, c1, c2)
        win = gray_id.window_push(win, y, u, c1, c2)
        for a, b in zip((buf.y, buf.u, buf.c1, buf.c2), gray_id.window_data(win)):
            np.testing.assert_array_equal(a, np.asarray(b))


_identify = jax.jit(gray_id.identify, static_argnames=("config",))


class _JnpController:
    """The controller step as it was before the numpy twins (jax.numpy throughout)."""

    def __init__(self, s, y0):
        self.s, self.window = s, gray_id.window_init(s.id_config.window, y0)
        self.k, self.e, self.y_prev = 0, 0.0, y0
        self.K, self.theta = np.zeros(3), np.asarray(s.prior.mean, dtype=float)

    def step(self, y, c1, c2):
        s = self.s
        if s.identify and self.k >= s.id_config.window:
            est = _identify(*gray_id.window_data(self.window), s.prior, config=s.id_config)
            self.theta = np.asarray(est.theta)
        f1, f2, g = self.theta[:3]
        uc = float(compensation.feedforward(self.theta, c1, c2, s.y_cmd, s.trim)) \
            if s.compensate else 0.0
        umax = float(compensation.tightened_bound(s.delta_max, uc))
        x = np.asarray(tracking.tracking_state(self.e, self.y_prev, y, s.y_cmd))
        A, B, _ = (np.asarray(m) for m in tracking.augmented_system(f1, f2, g, s.dt))
        kw = dict(Bd=np.asarray(tracking.BD), gamma=s.gamma, dmax=s.dmax, umax=umax,
                  C=np.asarray(tracking.constraint_rows(s.dt)), ymax=np.asarray(
                      tracking.constraint_bounds(s.angle_max, s.rate_max, s.y_cmd)))
        if umax <= 0.0:
            status, a = lmi.INPUT_INFEASIBLE, float("nan")
        else:
            res = lmi.robust_gain(A, B, x, s.Wx, s.Wu, **kw)
            status, a = res.status, float(res.a)
            if lmi.is_certified(res):
                self.K = np.asarray(res.K, dtype=float).reshape(3)
        u = float(self.K @ x) + uc
        self.e = float(tracking.integrate_error(self.e, y, s.y_cmd, s.dt))
        self.y_prev, self.k = y, self.k + 1
        return self.theta.copy(), uc, umax, status, a, self.K.copy(), u

    def observe(self, y_next, u, c1, c2):
        self.window = gray_id.window_push(self.window, y_next, u, c1, c2)


def test_controller_reproduces_the_jnp_step():
    """30 steps past the 20-sample window of mc_tiny's α channel (identifying, all
    constraints on) in closed loop with a characteristic-model plant (f1 = 1.998,
    f2 = −0.998, the prior's g, a pitching disturbance T²·sin(0.2t), small coupling
    signals): the lean controller gives the transcription's θ̂, uc, umax, LMI status
    and a, gain and input exactly at every step."""
    st = study.load(TINY)
    s = channel_settings(st, "alpha")
    assert s.identify and s.gamma is not None and s.angle_max is not None
    n = s.id_config.window + 30
    g = float(s.prior.mean[2])
    y = np.empty(n + 1)
    y[0] = y_prev = 5.0 * DEG
    t = np.arange(n) * s.dt
    c1, c2 = 0.01 * np.sin(3 * t), 0.02 * np.cos(2 * t)
    lean, old = ctl_mod.ChannelController(s, y[0]), _JnpController(s, y[0])
    statuses = []
    for k in range(n):
        info = lean.step(y[k], c1[k], c2[k])
        want = old.step(y[k], c1[k], c2[k])
        got = (info.theta, info.uc, info.umax, info.lmi_status, info.lmi_a, info.K, info.u)
        for name, a, b in zip(("theta", "uc", "umax", "status", "a", "K", "u"), got, want):
            np.testing.assert_array_equal(a, b, err_msg=f"{name} at step {k}")
        statuses.append(info.lmi_status)
        u_app = float(np.clip(info.u, -s.delta_max, s.delta_max))
        y[k + 1] = (1.998 * y[k] - 0.998 * (y[k - 1] if k else y_prev) + g * u_app
                    + 1e-3 * c1[k] + s.dt ** 2 * np.sin(0.2 * t[k]))
        lean.observe(y[k + 1], u_app, c1[k], c2[k])
        old.observe(y[k + 1], u_app, c1[k], c2[k])
    assert info.id_status >= 0  # the identifier ran
    assert lean.theta[3:].any()  # and moved θ̂ off the prior
    assert statuses.count(lmi.CERTIFIED) >= 0.9 * n, statuses
