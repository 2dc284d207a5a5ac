"""The paper's requirements: one table, from which every pass/fail decision is derived.

A requirement bounds one per-run metric from above: a run meets it when
``metric ≤ bound`` (the metric's definition: :mod:`hmc_jax.analysis.metrics`). Each
row also names the trajectory signal it constrains, so figures draw the same bound
the verdict used:

- tracking (``reference`` set, ``after_settle``): ``|signal − reference| ≤ bound`` for
  t ≥ ``sim.settle_s``, a band about the command;
- amplitude (``reference`` None): ``|signal| ≤ bound``, lines at ± bound (after settling
  only where ``after_settle``).

The rows (bounds: docs/paper-reading.md, "Simulation analysis (the four cases)"); the
characteristic plant simulates the α channel only and has the rows marked *:

- ``alpha_tracking``*, ``phi_tracking``: ``alpha_err_deg``, ``phi_err_deg`` ≤ 0.5°
- ``beta_near_zero``: ``beta_max_after_settle_deg`` ≤ 0.5°
- ``input_de``*, ``input_da``, ``input_dr``: ``max_abs_{de,da,dr}_deg`` ≤ ``mpc.delta_max_deg``
- ``rate_wx``, ``rate_wy``*, ``rate_wz``: ``max_abs_{wx,wy,wz}_deg_s`` ≤ 60 °/s
- ``alpha_bound``*: ``max_abs_alpha_deg`` ≤ ``model.alpha.angle_max_deg``

Rows are built by keyword, so a column added later (the next issues' margin) is one
more field with a default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping

import numpy as np

from ..models.channels import rates_of, surfaces_of

if TYPE_CHECKING:
    from . import Study

# Section "Model Description and Problem Formulation", control goal (1): "The control
# errors of α and φ are within 0.5" (degrees); section "Simulation Analysis" repeats it
# for α ("the tracking accuracy of attack angle <0.5"). "β keep at 0" is not quantified;
# this tolerance is used for it too (docs/paper-reading.md, "Simulation analysis").
TRACKING_TOL_DEG = 0.5
# Section "Simulation Analysis": "the maximum of attitude angular velocity is
# ωxmax = ωymax = ωzmax = 60°/s" (the structural-safety constraint of the formulation).
RATE_MAX_DEG_S = 60.0
# The paper's input bound is "the maximum of input control is 30" (same section); it is a
# study key, mpc.delta_max_deg (default 30), because the actuator saturates at it too. The
# angle bound αmax of eq. 15 has no number in the paper: model.alpha.angle_max_deg.

_BOTH = ("nonlinear", "characteristic")
_PAPER_TRACKING = "control goal (1): the control errors of α and φ are within 0.5°"
_PAPER_BETA = ("control goal (1): make β keep at 0 (not quantified; the tracking "
               "tolerance is used)")
_PAPER_INPUT = "the saturation constraint of the rudder deflections: |δ| ≤ δmax (30° in the paper)"
_PAPER_RATE = "the angular-velocity constraint ωxmax = ωymax = ωzmax = 60°/s"
_PAPER_ALPHA = "the attack-angle constraint |α| ≤ αmax (eq. 15; αmax not given in the paper)"


@dataclass(frozen=True)
class Requirement:
    """One requirement: ``metric(column) ≤ bound`` (module docstring).

    ``text`` is the definition with its numbers (``|α − αc| ≤ 0.5° after 5 s``), ``paper``
    the paper's wording, ``quantity`` what the metric measures (for captions and axes),
    ``signal_label`` the short name of the constrained signal (for axes).
    """

    name: str
    column: str
    bound: float
    unit: str
    text: str
    paper: str
    quantity: str
    signal: str
    signal_label: str
    reference: str | None = None
    after_settle: bool = False
    plants: tuple[str, ...] = ("nonlinear", "characteristic")  # plants that simulate it


def table(study: Study) -> tuple[Requirement, ...]:
    """Every requirement of the paper with the study's bounds, whatever its plant."""
    tol, dmax, wmax = TRACKING_TOL_DEG, study.mpc.delta_max_deg, RATE_MAX_DEG_S
    amax = study.model.alpha.angle_max_deg
    after = f"after {study.sim.settle_s:g} s"
    nl = ("nonlinear",)
    rows = [
        Requirement(name="alpha_tracking", column="alpha_err_deg", bound=tol, unit="deg",
                    text=f"|α − αc| ≤ {tol:g}° {after}", paper=_PAPER_TRACKING,
                    quantity="α tracking error after settling", signal="alpha_deg",
                    signal_label="α", reference="alpha_cmd_deg", after_settle=True),
        Requirement(name="phi_tracking", column="phi_err_deg", bound=tol, unit="deg",
                    text=f"|φ − φc| ≤ {tol:g}° {after}", paper=_PAPER_TRACKING,
                    quantity="φ tracking error after settling", signal="phi_deg",
                    signal_label="φ", reference="phi_cmd_deg", after_settle=True, plants=nl),
        Requirement(name="beta_near_zero", column="beta_max_after_settle_deg", bound=tol,
                    unit="deg", text=f"|β| ≤ {tol:g}° {after}", paper=_PAPER_BETA,
                    quantity="largest |β| after settling", signal="beta_deg",
                    signal_label="β", after_settle=True, plants=nl),
    ]
    for s, sym in (("de", "δe"), ("da", "δa"), ("dr", "δr")):
        rows.append(Requirement(
            name=f"input_{s}", column=f"max_abs_{s}_deg", bound=dmax, unit="deg",
            text=f"commanded |{sym}| ≤ {dmax:g}°", paper=_PAPER_INPUT,
            quantity=f"largest commanded |{sym}|", signal=f"{s}_cmd_deg",
            signal_label=f"{sym} commanded", plants=_plants_with(surfaces_of, s)))
    for w, sym in (("wx", "ωx"), ("wy", "ωy"), ("wz", "ωz")):
        rows.append(Requirement(
            name=f"rate_{w}", column=f"max_abs_{w}_deg_s", bound=wmax, unit="deg/s",
            text=f"|{sym}| ≤ {wmax:g} °/s", paper=_PAPER_RATE, quantity=f"largest |{sym}|",
            signal=f"{w}_deg_s", signal_label=sym,
            plants=_plants_with(rates_of, w)))
    rows.append(Requirement(name="alpha_bound", column="max_abs_alpha_deg", bound=amax,
                            unit="deg", text=f"|α| ≤ {amax:g}°", paper=_PAPER_ALPHA,
                            quantity="largest |α|", signal="alpha_deg", signal_label="α"))
    return tuple(rows)


def _plants_with(of, name: str) -> tuple[str, ...]:
    """Plants that have surface or rate ``name`` (the channel layout says which)."""
    return tuple(p for p in _BOTH if name in of(p))


def requirements(study: Study) -> tuple[Requirement, ...]:
    """The requirements of the study's plant (the characteristic plant simulates the α
    channel only: α tracking, δe, ωy and the α bound)."""
    return tuple(r for r in table(study) if study.sim.plant in r.plants)


def claims(metrics: Mapping, study: Study) -> dict:
    """``{name: metric ≤ bound}`` for every requirement of :func:`table`, and ``all``.

    One rule with :func:`margins`: a requirement of the study's plant
    (:func:`requirements`) whose metric is None or NaN could not be measured, and is not
    met (False; its margin is −inf). A requirement of another plant (a channel this plant
    does not simulate) is None and left out of ``all``.
    """
    mine = {r.name for r in requirements(study)}
    out = {r.name: (_le(metrics.get(r.column), r.bound) if r.name in mine else None)
           for r in table(study)}
    out["all"] = all(v for v in out.values() if v is not None)
    return out


def _le(v, bound) -> bool:
    if v is None or (isinstance(v, (float, np.floating)) and math.isnan(v)):
        return False  # not measured: not met
    return bool(v <= bound)


# ----------------------------------------------------------------------------- margin
#: ``margin`` of a draw whose status is not ``ok`` (diverged, non-finite, never certified,
#: a chunk that raised): it failed before any requirement could be measured, so it is
#: below every measured margin. ``margin_requirement`` is then :data:`STATUS_REQUIREMENT`.
NOT_OK_MARGIN = -math.inf
STATUS_REQUIREMENT = "status"


#: ``margin_<name>``: the per-requirement margin columns of every draw table.
MARGIN_PREFIX = "margin_"


def margin_column(name: str) -> str:
    """The column of requirement ``name``'s margin (``margin_<name>``)."""
    return MARGIN_PREFIX + name


def _margin_matrix(rows, study: Study):
    """``(ok (n,), m (n, R))``: per row and requirement of the study's plant,
    ``(bound − value)/bound`` with −inf for a missing value (NaN), before the status."""
    reqs = requirements(study)
    for r in reqs:
        if not r.bound > 0:
            raise ValueError(f"requirement {r.name}: bound {r.bound!r} must be positive "
                             "for a normalised margin")
    n = len(rows)
    ok = np.asarray(rows["status"] == "ok") if "status" in rows else np.ones(n, bool)
    m = np.stack([(r.bound - np.asarray(rows[r.column], float)) / r.bound
                  if r.column in rows else np.full(n, np.nan) for r in reqs], axis=1)
    return reqs, ok, np.where(np.isnan(m), -np.inf, m)


def requirement_margins(rows, study: Study) -> dict:
    """``{margin_<name>: (n,) array}``: each requirement's own normalised margin
    ``(bound − value)/bound`` (:func:`margins`), −inf for a missing value and for a row
    whose status is not ``ok``; in requirement-table order. ``margin`` is their minimum."""
    reqs, ok, m = _margin_matrix(rows, study)
    return {margin_column(r.name): np.where(ok, m[:, i], NOT_OK_MARGIN)
            for i, r in enumerate(reqs)}


def margins(rows, study: Study) -> tuple:
    """The robustness margin of every row of a draw table, and what attains it.

    For requirement r (``metric ≤ bound``, :func:`requirements`) the normalised margin is
    ``(bound_r − value_r) / bound_r``: 1 at a value of 0, 0 on the bound, negative past
    it (−1: twice the bound). A draw's margin is the smallest over the study's
    requirements,

        margin = min_r (bound_r − value_r) / bound_r,

    so ``margin ≥ 0`` exactly when the draw meets every requirement (every bound is
    positive, and ``bound − value ≥ 0 ⇔ value ≤ bound`` holds in floating point too). A
    draw whose status is not ``ok``, or with a required metric missing (NaN), gets
    :data:`NOT_OK_MARGIN` (−inf): it fails, below every finite failure. Each
    requirement's own margin is :func:`requirement_margins`.

    ``rows``: a DataFrame with ``status`` and every requirement's column. Returns
    ``(margin (n,) float array, margin_requirement (n,) object array of names)``.
    """
    reqs, ok, m = _margin_matrix(rows, study)
    n = len(rows)
    which = np.argmin(m, axis=1)
    margin = m[np.arange(n), which]
    names = np.array([r.name for r in reqs], dtype=object)[which]
    margin = np.where(ok, margin, NOT_OK_MARGIN)
    names = np.where(ok, names, STATUS_REQUIREMENT)
    return margin, names


#: The exponent p of :func:`soft_margin` (its temperature is 1/p).
SOFT_MARGIN_P = 1.0


def soft_margin(rows, study: Study, p: float = SOFT_MARGIN_P) -> np.ndarray:
    """A margin that ranks where the minimum ties on a plateau, with the same sign.

    With m_r the per-requirement margins of a row (:func:`requirement_margins`)::

        soft = min_r m_r                        if some m_r < 0 (a requirement fails)
        soft = (Σ_r m_r^(−p))^(−1/p)           if every m_r ≥ 0 (0 when some m_r = 0)

    so ``soft < 0`` exactly when ``margin < 0`` (the pass/fail meaning is kept, and a
    failing row's value is the margin itself), ``soft = 0`` exactly when ``margin = 0``,
    and for passing rows ``margin / R^(1/p) ≤ soft ≤ margin`` (R requirements): a soft
    minimum of temperature 1/p, the p-norm of the reciprocal margins, whose limit p → ∞
    is the minimum. Unlike the minimum it moves with every requirement, so a row that
    brings any requirement nearer its bound ranks lower even while the minimum is held
    by one that no dispersion moves (aero_uniform's first-step aileron). Not ok: −inf.
    """
    if not (isinstance(p, (int, float)) and math.isfinite(p) and p > 0):
        raise ValueError(f"p = {p!r}: the soft margin's exponent must be a positive number")
    _, ok, m = _margin_matrix(rows, study)
    low = m.min(axis=1)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        pos = np.where(m > 0, m, 1.0)  # placeholders where m ≤ 0: no 0 ** −p, no nan
        s = np.sum(np.where(m > 0, pos ** (-p), np.inf), axis=1)
        soft = np.where(np.isinf(s), 0.0, s ** (-1.0 / p))
    return np.where(ok, np.where(low < 0, low, soft), NOT_OK_MARGIN)
