"""Unit conversions at the edges.

Everything inside hmc_jax is in SI with angles in **radians** and rates in rad/s.
Study files, metrics and output columns use degrees (``_deg``, ``_deg_s``), as the
paper reports them. Convert only where data enters or leaves.
"""
from __future__ import annotations

import math

DEG = math.pi / 180.0  # radians per degree
RAD = 180.0 / math.pi  # degrees per radian


def deg2rad(x):
    """Degrees to radians (works on floats, numpy and jax arrays)."""
    return x * DEG


def rad2deg(x):
    """Radians to degrees (works on floats, numpy and jax arrays)."""
    return x * RAD
