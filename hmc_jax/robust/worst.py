"""``hmc-jax search STUDY --each-requirement``: the worst case of every requirement.

The draw margin is a minimum over requirements, and on the paper's own study that
minimum is the first step's commanded aileron in every flight (its value is set by the
prior model and the initial state, not by the aerodynamics), so a search of it learns
nothing about the requirements the dispersions do move. Here each requirement r of
the study's plant gets its own answer:

1. ``DIR/mc``: a Monte Carlo campaign of the study (``--budget`` draws, its sampler and
   seed, draw 0's trajectory stored): an ordinary campaign folder (report, replay).
2. A requirement whose own margin m_r is the same to :data:`FLAT` in every ok draw of it
   is **plant-independent**: no dispersion moves it, so it is not searched; the step and
   signal that decide it are read off draw 0's trajectory (the step where the
   requirement's signal attains its value).
3. Every other requirement: a search of its own margin (``hmc-jax search --requirement
   r``, ``--budget`` simulations, the campaign's seed) in ``DIR/<r>``, resumable.
4. ``DIR/worst-cases.json``: per requirement, the worst value found by the search and by
   the campaign, its margin, the coefficients there, and the ``hmc-jax replay`` command
   that reproduces the row. ``hmc-jax report DIR`` shows it as its first table
   (:func:`hmc_jax.analysis.robust_report.worst_table`).

The budget is per requirement (stated in the file): the campaign and each search run
``--budget`` simulations, so the whole costs (1 + searched requirements) × budget.
A rerun of the same command resumes the campaign and the searches.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..analysis.robust_report import WORST_FILE
from ..campaign import folder
from ..campaign.run import check_arguments as campaign_arguments, run_campaign
from ..errors import CampaignError
from ..files import check_output_folder, write_json
from ..study import Study, loads, read_text
from ..study.requirements import margin_column, requirement_margins, requirements
from . import output, search as search_mod
from .space import Space

#: A requirement whose margin spreads less than this over every ok draw is plant-independent.
FLAT = 1e-9


def check_out(out: Path, study: Study) -> Path:
    """A new folder, or one this command wrote (its campaign, searches, table, report)."""
    check_output_folder(out, "--out")
    if out.is_dir():
        mine = {"mc", "report", WORST_FILE} | {r.name for r in requirements(study)}
        other = sorted(p.name for p in out.iterdir()
                       if p.name not in mine and not p.name.startswith("."))
        if other:
            raise CampaignError(f"--out {str(out)!r}: holds {other[:3]} that hmc-jax search "
                                "--each-requirement does not write; give a new folder")
    return out


def run_each(study_path, out=None, *, budget: int, population: int | None = None,
             seed: int | None = None, progress: bool = True) -> Path:
    """Run (or resume) every requirement's worst case; returns the folder (default
    ``runs/<name>-worst``)."""
    study_path = Path(study_path)
    text = read_text(study_path)
    study = loads(text, str(study_path))
    Space.of(study)
    budget, pop, seed = search_mod.check_arguments(study, budget, population, seed)
    campaign_arguments(study, budget, None, seed, (0,))  # e.g. a Saltelli draw count
    out = check_out(Path(out) if out is not None
                    else Path("runs") / f"{study.study.name}-worst", study)
    out.mkdir(parents=True, exist_ok=True)
    run_campaign(study_path, out / "mc", draws=budget, seed=seed, trajectories=[0],
                 progress=progress)
    mc, _, _ = folder.read_complete(out / "mc")
    own = requirement_margins(mc, study)
    ok = (mc["status"] == "ok").to_numpy()
    traj = _trajectory(out / "mc", 0)
    rows, tables = [], [mc]
    for r in requirements(study):
        m = own[margin_column(r.name)][ok]
        flat = bool(ok.sum() >= 2 and np.ptp(m) <= FLAT)
        found = None
        if not flat:
            sub = search_mod.run_search(study_path, out / r.name, budget=budget,
                                        population=pop, seed=seed, baseline=False,
                                        progress=progress, requirement=r.name,
                                        study=study, text=text)
            found = folder.read_parquet(sub / folder.TABLE)
            tables.append(found)
        rows.append(worst_row(r, study, out, mc, found, flat,
                              decided_by(r, study, traj) if flat else None))
    write_json(out / WORST_FILE, {
        "study": study.study.name, "study_file": str(study_path), "budget_per_requirement":
        budget, "population": pop, "seed": seed, "flat_tolerance": FLAT,
        "simulations": budget * (1 + sum(not r["plant_independent"] for r in rows)),
        "requirements": rows, "lmi_kernel": output.kernel_record(study, *tables),
        "command": folder.command_line()})
    return out


def _trajectory(camp: Path, draw: int) -> pd.DataFrame | None:
    p = folder.trajectory_path(camp, draw)
    return folder.read_parquet(p) if p.exists() else None


def decided_by(r, study: Study, traj: pd.DataFrame | None) -> dict | None:
    """Where a plant-independent requirement's value is set: the step of draw 0 at which
    its signal (|signal − reference| for a tracking requirement, after settling where
    it applies) is largest, with that time and value. None without the trajectory."""
    if traj is None:
        return None
    t = traj["t_s"].to_numpy(float)
    v = np.abs(traj[r.signal].to_numpy(float)
               - (traj[r.reference].to_numpy(float) if r.reference else 0.0))
    if r.after_settle:
        v = np.where(t >= study.sim.settle_s, v, -np.inf)
    if not np.isfinite(v).any():
        return None
    k = int(np.nanargmax(v))
    return {"signal": r.signal, "step": k, "t_s": float(t[k]), "value": float(v[k]),
            "text": f"{r.signal} at step {k} (t = {t[k]:.3g} s): {v[k]:.6g} {r.unit}"}


def worst_row(r, study: Study, out: Path, mc: pd.DataFrame, found: pd.DataFrame | None,
              flat: bool, decided: dict | None) -> dict:
    """One requirement's row of ``worst-cases.json`` (module docstring)."""
    col = margin_column(r.name)
    names = list(study.dispersions.random_names())

    def worst(df: pd.DataFrame, where: Path) -> dict:
        m = requirement_margins(df, study)[col]
        i = int(np.argmin(m))
        row = df.iloc[i]
        value = float(row[r.column]) if r.column in df.columns else math.nan
        return {"value": value, "margin": float(m[i]), "draw": int(row["draw"]),
                "status": str(row["status"]),
                "coefficients": {n: float(row[n]) for n in names if n in df.columns},
                "replay": f"hmc-jax replay {where} --draw {int(row['draw'])}"}

    mc_w = worst(mc, out / "mc")
    se_w = worst(found, out / r.name) if found is not None else None
    lowest = se_w if se_w is not None and se_w["margin"] < mc_w["margin"] else mc_w
    return {"requirement": r.name, "definition": r.text, "bound": r.bound, "unit": r.unit,
            "plant_independent": flat, "decided_by": decided,
            "search": se_w, "monte_carlo": mc_w,
            "worst_margin": lowest["margin"], "worst_from": "search" if lowest is se_w else "mc",
            "holds": bool(lowest["margin"] >= 0)}
