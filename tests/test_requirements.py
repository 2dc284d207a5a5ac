"""The table of requirements (hmc_jax.study.requirements) and the claims derived from it.

References: the paper's numbers (docs/paper-reading.md, "Simulation analysis (the four
cases)"): tracking within 0.5°, |ω| ≤ 60 °/s, |δ| ≤ δmax; the expected rows below are
written out by hand, with the bounds a study sets (δmax = 25°, αmax = 8°, settling 3 s).
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from hmc_jax.analysis import metrics, statistics
from hmc_jax.study import from_dict
from hmc_jax.study.requirements import (RATE_MAX_DEG_S, TRACKING_TOL_DEG, claims,
                                        requirements, table)


def _study(plant):
    return from_dict({"sim": {"plant": plant, "settle_s": 3.0},
                      "mpc": {"delta_max_deg": 25.0},
                      "model": {"alpha": {"angle_max_deg": 8.0}}})


# (name, metric column, bound, unit, constrained signal, reference, after settling, text)
NONLINEAR = [
    ("alpha_tracking", "alpha_err_deg", 0.5, "deg", "alpha_deg", "alpha_cmd_deg", True,
     "|α − αc| ≤ 0.5° after 3 s"),
    ("phi_tracking", "phi_err_deg", 0.5, "deg", "phi_deg", "phi_cmd_deg", True,
     "|φ − φc| ≤ 0.5° after 3 s"),
    ("beta_near_zero", "beta_max_after_settle_deg", 0.5, "deg", "beta_deg", None, True,
     "|β| ≤ 0.5° after 3 s"),
    ("input_de", "max_abs_de_deg", 25.0, "deg", "de_cmd_deg", None, False,
     "commanded |δe| ≤ 25°"),
    ("input_da", "max_abs_da_deg", 25.0, "deg", "da_cmd_deg", None, False,
     "commanded |δa| ≤ 25°"),
    ("input_dr", "max_abs_dr_deg", 25.0, "deg", "dr_cmd_deg", None, False,
     "commanded |δr| ≤ 25°"),
    ("rate_wx", "max_abs_wx_deg_s", 60.0, "deg/s", "wx_deg_s", None, False, "|ωx| ≤ 60 °/s"),
    ("rate_wy", "max_abs_wy_deg_s", 60.0, "deg/s", "wy_deg_s", None, False, "|ωy| ≤ 60 °/s"),
    ("rate_wz", "max_abs_wz_deg_s", 60.0, "deg/s", "wz_deg_s", None, False, "|ωz| ≤ 60 °/s"),
    ("alpha_bound", "max_abs_alpha_deg", 8.0, "deg", "alpha_deg", None, False, "|α| ≤ 8°"),
]
CHARACTERISTIC = ("alpha_tracking", "input_de", "rate_wy", "alpha_bound")


def _rows(reqs):
    return [(r.name, r.column, r.bound, r.unit, r.signal, r.reference, r.after_settle, r.text)
            for r in reqs]


def test_paper_constants():
    assert TRACKING_TOL_DEG == 0.5 and RATE_MAX_DEG_S == 60.0


def test_table_of_the_nonlinear_plant():
    st = _study("nonlinear")
    assert _rows(requirements(st)) == NONLINEAR
    assert _rows(table(st)) == NONLINEAR
    assert all(r.paper and r.quantity and r.signal_label for r in requirements(st))


def test_table_of_the_characteristic_plant():
    """α channel only: α tracking, δe, ωy (the finite difference of α) and the α bound."""
    st = _study("characteristic")
    assert _rows(requirements(st)) == [row for row in NONLINEAR if row[0] in CHARACTERISTIC]
    assert _rows(table(st)) == NONLINEAR  # claims still name every requirement


def test_statistics_uses_the_same_table():
    st = _study("characteristic")
    assert statistics.requirements is requirements
    assert statistics.Requirement is type(requirements(st)[0])
    assert metrics.claims is claims


def _metrics(**over):
    m = {"alpha_err_deg": 0.1, "phi_err_deg": 0.2, "beta_max_after_settle_deg": 0.01,
         "max_abs_de_deg": 20.0, "max_abs_da_deg": 25.0, "max_abs_dr_deg": 3.0,
         "max_abs_wx_deg_s": 30.0, "max_abs_wy_deg_s": 60.0, "max_abs_wz_deg_s": 2.0,
         "max_abs_alpha_deg": 5.0}
    m.update(over)
    return m


def test_claims_bounds_none_and_nan():
    st = _study("nonlinear")
    c = claims(_metrics(), st)
    # the key order of metrics.json's "claims" (every requirement, then "all")
    assert list(c) == [row[0] for row in NONLINEAR] + ["all"]
    assert all(c.values())  # 25° = δmax and 60 °/s = ωmax meet their bounds (≤)
    c = claims(_metrics(max_abs_da_deg=25.01), st)
    assert c["input_da"] is False and c["all"] is False
    # None and NaN (float or numpy) of a requirement of the plant: not measured, not met
    # (the rule of margins(): -inf); each alone makes "all" False
    c = claims(_metrics(phi_err_deg=None, max_abs_dr_deg=math.nan,
                        max_abs_wz_deg_s=np.float64("nan")), st)
    assert c["phi_tracking"] is False and c["input_dr"] is False and c["rate_wz"] is False
    assert c["all"] is False
    for key in ("phi_err_deg", "max_abs_dr_deg", "max_abs_wz_deg_s"):
        assert claims(_metrics(**{key: np.float64("nan")}), st)["all"] is False, key
    c = claims(_metrics(phi_err_deg=None, alpha_err_deg=0.6), st)
    assert c["alpha_tracking"] is False and c["all"] is False
    # the characteristic plant: its metrics of the lateral channels are None
    lateral = {k: None for k in ("phi_err_deg", "beta_max_after_settle_deg", "max_abs_da_deg",
                                 "max_abs_dr_deg", "max_abs_wx_deg_s", "max_abs_wz_deg_s")}
    c = claims(_metrics(**lateral, max_abs_alpha_deg=8.5), _study("characteristic"))
    assert [k for k, v in c.items() if v is None] == [
        "phi_tracking", "beta_near_zero", "input_da", "input_dr", "rate_wx", "rate_wz"]
    assert c["alpha_bound"] is False and c["all"] is False


def test_requirement_flags_follow_the_study_bounds():
    """A value between the default bound and the study's: δe 27° fails at δmax = 25°."""
    st = _study("characteristic")
    df = pd.DataFrame({"status": ["ok", "ok", "diverged"], "alpha_err_deg": [0.1, 0.1, 0.1],
                       "max_abs_de_deg": [20.0, 27.0, 1.0], "max_abs_wy_deg_s": [10.0] * 3,
                       "max_abs_alpha_deg": [5.0, 5.0, 5.0]})
    f = statistics.requirement_flags(df, st)
    assert list(f.columns) == list(CHARACTERISTIC) + ["all"]
    assert f["input_de"].tolist() == [True, False, False]
    assert f["all"].tolist() == [True, False, False]
