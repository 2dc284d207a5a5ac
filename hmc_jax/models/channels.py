"""The channel layout: one definition of which angle, surface and rate belong to which
controlled channel, and of the names every table uses for them.

The plant's state is ``x = [α, β, φ, ωx, ωy, ωz]`` and its input ``δ = [δa, δe, δr]``
(:mod:`hmc_jax.models.plant`). Each controlled channel c ∈ (α, β, φ) has an output
angle, a surface driving it through the equivalent input ``δ_surface = INPUT_SIGN[c]·u_c``
(the sign makes every characteristic-model gain g positive; docs/paper-reading.md §2),
the body rate that is its angle's rate, and two cross channels whose angles enter its
lumped disturbance (Δα = m11 β + m12 φ + Δα1, Δβ = m21 α + m22 φ + Δβ1,
Δφ = m31 α + m32 β + Δφ1). Column names of trajectories, records and reports are
spelled from the names here (units in the suffix: ``alpha_deg``, ``de_cmd_deg``,
``wy_deg_s``, ``alpha_f1_hat``).
"""
from __future__ import annotations

from .plant import ALPHA, BETA, DELTA_A, DELTA_E, DELTA_R, PHI

#: Controlled channels, in the order of every per-channel array.
CHANNELS = ("alpha", "beta", "phi")
#: Plant inputs (surfaces) and body rates, in the plant's order.
SURFACES = ("da", "de", "dr")
RATES = ("wx", "wy", "wz")
#: State index of each channel's output angle.
OUTPUT_INDEX = {"alpha": ALPHA, "beta": BETA, "phi": PHI}
#: Surface (input index) driving each channel, and its name.
INPUT_INDEX = {"alpha": DELTA_E, "beta": DELTA_R, "phi": DELTA_A}
SURFACE = {c: SURFACES[INPUT_INDEX[c]] for c in CHANNELS}
#: Body rate of each channel's angle (wy is the pitch rate, α̇ ≈ ωy).
RATE = {"alpha": "wy", "beta": "wz", "phi": "wx"}
#: δ_surface = INPUT_SIGN[c] · u_c (equivalent input u_c); makes every g positive.
INPUT_SIGN = {"alpha": 1.0, "beta": -1.0, "phi": 1.0}
#: The other two channels, whose angles enter each channel's lumped disturbance.
CROSS_CHANNELS = {"alpha": ("beta", "phi"), "beta": ("alpha", "phi"),
                  "phi": ("alpha", "beta")}
#: What the characteristic plant (sim.plant = "characteristic") simulates: the α channel
#: alone, driven by δe, with the rate ωy as the finite difference of α.
CHARACTERISTIC_CHANNELS = ("alpha",)

#: θ = [f1, f2, g, m1, m2, Δ]: the identified parameters of a channel, and the three of
#: them that form the characteristic model (the rest is the lumped disturbance).
PARAM_NAMES = ("f1", "f2", "g", "m1", "m2", "delta")
MODEL_PARAMS = ("f1", "f2", "g")

#: The same maps as tuples in CHANNELS order, for array code.
OUTPUT_INDICES = tuple(OUTPUT_INDEX[c] for c in CHANNELS)
INPUT_INDICES = tuple(INPUT_INDEX[c] for c in CHANNELS)
INPUT_SIGNS = tuple(INPUT_SIGN[c] for c in CHANNELS)
CROSS_INDICES = tuple(tuple(OUTPUT_INDEX[o] for o in CROSS_CHANNELS[c]) for c in CHANNELS)


def channels_of(plant: str) -> tuple[str, ...]:
    """Channels a plant simulates: all three (``nonlinear``) or α (``characteristic``)."""
    return CHARACTERISTIC_CHANNELS if plant == "characteristic" else CHANNELS


def surfaces_of(plant: str) -> tuple[str, ...]:
    """Surfaces a plant uses, in plant order."""
    return tuple(s for s in SURFACES if s in {SURFACE[c] for c in channels_of(plant)})


def rates_of(plant: str) -> tuple[str, ...]:
    """Body rates a plant has, in plant order (the characteristic plant: ωy only)."""
    return tuple(w for w in RATES if w in {RATE[c] for c in channels_of(plant)})
