"""Per-channel second-order characteristic model (paper eqs 3-5, docs/paper-reading.md, “Characteristic model”).

Each attitude channel c ∈ (α, β, φ) is described by::

    y(k+1) = f1 y(k) + f2 y(k−1) + g u(k) + Δ(k)

with y the channel's angle, u its *equivalent input* and Δ the lumped disturbance
(cross-channel coupling m·(other two angles) plus a slowly varying remainder).

Where the true (f1, f2, g) come from
------------------------------------
At small rates each channel linearises to ``ÿ = k ẏ + b u`` (see
:func:`channel_linear`). The exact zero-order-hold (ZOH) discretisation of that
system with period T is the ARX model (:func:`zoh_taps`)::

    y(k+1) = (1 + a) y(k) − a y(k−1) + b0 u(k) + b1 u(k−1),     a = e^{kT}
    b0 = b ((a − 1)/k² − T/k) = b T² φ2(kT),   φ2(x) = (eˣ − 1 − x)/x²
    b1 = b (a T/k − (a − 1)/k²) = b T² (φ1(kT) − φ2(kT)),  φ1(x) = (eˣ − 1)/x

The characteristic model keeps one input tap and gives it the whole static gain,
``g = b0 + b1 = b T (a − 1)/k = b T² φ1(kT)``, so ``f1 = 1 + a``, ``f2 = −a`` and
``f1 + f2 = 1`` (the paper's "sum of coefficients" property). As k → 0 this is the
double integrator f1 = 2, f2 = −1, g = b T² (b0 = b1 = b T²/2).

Equivalent inputs and their signs
---------------------------------
``α ← δe`` (+1), ``β ← δr`` (−1), ``φ ← δa`` (+1): the surface deflection is
``δ_surface = INPUT_SIGN[c] · u_c``. For the sideslip, β̈ ≈ kzz β̇ + (sin α kxr −
cos α kzr) δr: with the project's positive control powers (``hmc_jax.models.params``) the δr
coefficient is negative at small α, so the equivalent input δβ = −δr makes g2 > 0.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .params import PlantParams
from .channels import (CHANNELS, CROSS_CHANNELS, CROSS_INDICES, INPUT_INDEX,  # noqa: F401
                       INPUT_INDICES, INPUT_SIGN, INPUT_SIGNS, OUTPUT_INDEX, OUTPUT_INDICES)
from .plant import DELTA_A, DELTA_E, DELTA_R

# The channel layout (which angle, surface and sign each channel has) is defined once in
# hmc_jax.models.channels; the names above are re-exported for the formulas below.


class ChannelModel(NamedTuple):
    """Characteristic-model coefficients of one channel (scalars or arrays; a PyTree)."""

    f1: float  # coefficient of y(k)
    f2: float  # coefficient of y(k−1)
    g: float  # gain of the equivalent input u(k), rad per rad


class ZohTaps(NamedTuple):
    """Exact ZOH ARX model y(k+1) = f1 y(k) + f2 y(k−1) + b0 u(k) + b1 u(k−1)."""

    f1: float
    f2: float
    b0: float
    b1: float


class ChannelLinear(NamedTuple):
    """Continuous small-rate model ÿ = k ẏ + b u of one channel."""

    k: float  # rate damping, 1/s
    b: float  # equivalent-input control power, rad/s² per rad


class ChannelModels(NamedTuple):
    """One item per channel, in CHANNELS order (a PyTree container)."""

    alpha: object
    beta: object
    phi: object


#: The paper's printed ranges (Simulation Analysis), per channel, each field (lo, hi).
#: The truth of :func:`channel_truth` over ``PAPER_AERO_RANGES`` (T = 0.01 s; pinned in
#: ``tests/test_charmodel.py``): α inside (fα1 ∈ [1.99706, 1.99894], g1 ∈ [2.27567,
#: 2.53091]e-3); φ inside (fφ1 ∈ [1.98576, 1.99642], g3 ∈ [3.409, 4.100]e-3 for
#: θ ∈ [0°, 10°]); β's f1, f2 inside (fβ1 ∈ [1.99962, 1.99975]) but g2 does not match:
#: printed [3.376, 4.058]e-4 vs (cos α kzr − sin α kxr) T² ≈ [3.84, 4.54]e-4 for
#: α ∈ [0°, 5°] (the printed ends would need α ≈ 12.1° and 7.9°). The printed f
#: intervals are symmetric about 2 and −1, wider than the truth.
PAPER_MODEL_RANGES: dict[str, ChannelModel] = {
    "alpha": ChannelModel(f1=(1.9968, 2.0032), f2=(-1.0032, -0.9968), g=(2.2754e-3, 2.5363e-3)),
    "beta": ChannelModel(f1=(1.9965, 2.0035), f2=(-1.0035, -0.9965), g=(3.3760e-4, 4.0577e-4)),
    "phi": ChannelModel(f1=(1.9823, 2.0181), f2=(-1.0181, -0.9823), g=(3.3055e-3, 4.1957e-3)),
}

# |kT| below this uses the Taylor series of φ1, φ2 (truncation ≤ x⁶/5040 ≈ 2e-16
# relative at the threshold; the closed form there loses ≈ eps/x ≈ 2e-14).
_SERIES_BELOW = 1e-2


def _phi12(x):
    """φ1(x) = (eˣ − 1)/x and φ2(x) = (eˣ − 1 − x)/x², smooth through x = 0.

    Uses ``jnp.where`` with a safe argument in the closed-form branch so values and
    gradients stay finite at x = 0 (jittable, no Python branching on x).
    """
    x = jnp.asarray(x)
    small = jnp.abs(x) < _SERIES_BELOW
    xs = jnp.where(small, 1.0, x)  # safe: closed form never sees x ≈ 0
    em1 = jnp.expm1(xs)
    phi1_exact = em1 / xs
    phi2_exact = (em1 - xs) / (xs * xs)
    # Taylor: φ1 = Σ x^n/(n+1)!, φ2 = Σ x^n/(n+2)!
    phi1_series = 1.0 + x * (1 / 2 + x * (1 / 6 + x * (1 / 24 + x * (1 / 120 + x * (1 / 720)))))
    phi2_series = 1 / 2 + x * (1 / 6 + x * (1 / 24 + x * (1 / 120 + x * (1 / 720 + x * (1 / 5040)))))
    return jnp.where(small, phi1_series, phi1_exact), jnp.where(small, phi2_series, phi2_exact)


def zoh_taps(k, b, dt) -> ZohTaps:
    """Exact ZOH discretisation of ÿ = k ẏ + b u (module docstring), as ARX taps.

    ``f1 = 1 + e^{kT}``, ``f2 = −e^{kT}``, ``b0 = b T² φ2(kT)``,
    ``b1 = b T² (φ1(kT) − φ2(kT))``. Robust as k → 0 (series below |kT| < 1e-2).
    """
    x = k * dt
    a = jnp.exp(x)
    phi1, phi2 = _phi12(x)
    bt2 = b * dt * dt
    return ZohTaps(f1=1.0 + a, f2=-a, b0=bt2 * phi2, b1=bt2 * (phi1 - phi2))


def discretize(k, b, dt) -> ChannelModel:
    """Characteristic model of ÿ = k ẏ + b u: ``f1 = 1 + a``, ``f2 = −a``,
    ``g = b0 + b1 = b T (a − 1)/k = b T² φ1(kT)``, ``a = e^{kT}``.

    The two ZOH input taps are lumped into one of equal static gain. Jittable and
    finite (with finite gradients) at k = 0, where g = b T².
    """
    x = k * dt
    a = jnp.exp(x)
    phi1, _ = _phi12(x)
    return ChannelModel(f1=1.0 + a, f2=-a, g=b * dt * dt * phi1)


def channel_linear(params: PlantParams, alpha) -> ChannelModels:
    """Small-rate linearisation ÿ = k ẏ + b u of each channel at angle of attack α.

    Linearised about ω ≈ 0, β ≈ φ ≈ 0 (gyroscopic products are second order, α and θ
    held at the operating point):

    - α: α̇ ≈ ωy, so α̈ = ω̇y = kyy α̇ + kye δe:  ``k = kyy``, ``b = kye``.
    - β: β̇ = ωx sin α − ωz cos α, so β̈ ≈ sin α ω̇x − cos α ω̇z, whose δr term is
      (sin α kxr − cos α kzr) δr and whose damping, written on β̇, is kzz β̇ plus
      roll-rate terms [sin α (kxx − kzz) − cos α kzx] ωx + sin α kxz ωz lumped into Δβ:
      ``k = kzz``, ``b = INPUT_SIGN["beta"] (sin α kxr − cos α kzr) = cos α kzr −
      sin α kxr`` (> 0 for α < atan(kzr/kxr) ≈ 54°).
    - φ: φ̇ ≈ ωx + tan θ ωz (θ = α + γ_fp), so φ̈ ≈ ω̇x + tan θ ω̇z, whose δa term
      is (kxa + tan θ kza) δa; the damping is kxx φ̇ plus tan θ kzx ωx +
      (kxz + tan θ (kzz − kxx)) ωz lumped into Δφ: ``k = kxx``,
      ``b = kxa + tan θ kza``. (The tan θ kza term is the instantaneous δa → φ̈
      gain; at θ = 5° it adds ≈ 0.6 % to kxa. δa also drives ωz, hence β, via kza:
      that is cross-channel coupling, not part of this channel's g.)
    """
    a = params.aero
    sa, ca = jnp.sin(alpha), jnp.cos(alpha)
    tan_theta = jnp.tan(alpha + params.flight_path_angle)
    return ChannelModels(
        alpha=ChannelLinear(k=a.kyy, b=INPUT_SIGN["alpha"] * a.kye),
        beta=ChannelLinear(k=a.kzz, b=INPUT_SIGN["beta"] * (sa * a.kxr - ca * a.kzr)),
        phi=ChannelLinear(k=a.kxx, b=INPUT_SIGN["phi"] * (a.kxa + tan_theta * a.kza)),
    )


def channel_truth(params: PlantParams, alpha, dt) -> ChannelModels:
    """True characteristic model (f1, f2, g) of each channel at angle of attack α.

    :func:`discretize` of each channel of :func:`channel_linear`. Returns
    ``ChannelModels(alpha=ChannelModel, beta=ChannelModel, phi=ChannelModel)``.
    """
    lin = channel_linear(params, alpha)
    return ChannelModels(*(discretize(c.k, c.b, dt) for c in lin))


def channel_taps(params: PlantParams, alpha, dt) -> ChannelModels:
    """Exact ZOH taps (f1, f2, b0, b1) of each channel (:func:`zoh_taps`)."""
    lin = channel_linear(params, alpha)
    return ChannelModels(*(zoh_taps(c.k, c.b, dt) for c in lin))


def charmodel_step(y, y_prev, u, disturbance, model: ChannelModel):
    """The characteristic model as a plant: ``y(k+1) = f1 y(k) + f2 y(k−1) + g u(k) + Δ(k)``.

    ``u`` is the equivalent input, ``disturbance`` Δ(k) in the output's unit per step.
    Broadcasts elementwise (batches of channels or draws).
    """
    return model.f1 * y + model.f2 * y_prev + model.g * u + disturbance


def surfaces_from_equivalent(u_alpha, u_beta, u_phi):
    """Surface deflections δ = [δa, δe, δr] from the equivalent inputs (δ = sign · u)."""
    cols = [None] * 3
    for c, u in zip(CHANNELS, (u_alpha, u_beta, u_phi)):
        cols[INPUT_INDEX[c]] = INPUT_SIGN[c] * jnp.asarray(u)
    return jnp.stack(cols, axis=-1)


def equivalent_from_surfaces(delta):
    """Equivalent inputs (u_α, u_β, u_φ) from δ = [δa, δe, δr] (u = sign · δ)."""
    delta = jnp.asarray(delta)
    return ChannelModels(
        alpha=INPUT_SIGN["alpha"] * delta[..., DELTA_E],
        beta=INPUT_SIGN["beta"] * delta[..., DELTA_R],
        phi=INPUT_SIGN["phi"] * delta[..., DELTA_A],
    )
