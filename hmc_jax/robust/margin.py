"""``hmc-jax margin STUDY --scales 1,1.5,2``: how far beyond its dispersions the study holds.

At every scale s (``[dispersions] scale = s``: every dispersion scaled by s about the
study's nominal value, :func:`hmc_jax.study.dispersion.apply_scale`; a scale that lets a
coefficient change sign is refused before anything runs) it runs

- a Monte Carlo campaign of ``--draws`` draws (``DIR/scale-S/mc``, an ordinary,
  resumable campaign folder): the pass rate with its 95 % Clopper-Pearson interval;
- a worst-case search of ``--budget`` simulations (``DIR/scale-S/search``,
  :mod:`hmc_jax.robust.search`): the worst margin found.

The **robustness margin** is the largest tested scale below the smallest scale at which
a failure was found (by the search or the campaign), with that failing point; if no
scale fails, it is the largest tested scale, stated as a lower bound. ``margin.json``
holds the table and the headline; ``hmc-jax report DIR`` plots pass rate and worst
margin against scale. A rerun with the same arguments resumes the campaigns and skips
finished searches.
"""
from __future__ import annotations

import math
import re

import numpy as np
from pathlib import Path

from ..analysis.statistics import clopper_pearson
from ..campaign import folder
from ..campaign.run import check_arguments as campaign_arguments, run_campaign
from ..errors import CampaignError, StudyError
from ..files import check_output_folder, write_json, write_text
from ..study import load, loads, read_text
from ..study.dispersion import largest_valid_scale
from ..study.requirements import margin_column, requirement_margins, requirements
from . import output, search as search_mod
from .cmaes import MIN_POPSIZE
from .space import Space

MARGIN_FILE = "margin.json"
DEFAULT_DRAWS, DEFAULT_BUDGET = 200, 256


def parse_scales(text: str) -> list[float]:
    """``"1,1.5,2"`` → [1.0, 1.5, 2.0]: positive, finite, strictly increasing."""
    try:
        scales = [float(s) for s in str(text).split(",") if s.strip()]
    except ValueError:
        raise CampaignError(f"--scales = {text!r}: must be comma-separated numbers, "
                            "e.g. 1,1.5,2") from None
    if not scales:
        raise CampaignError(f"--scales = {text!r}: no scale given, e.g. 1,1.5,2")
    for s in scales:
        if not math.isfinite(s) or s <= 0:
            raise CampaignError(f"--scales = {text!r}: scale {s!r} must be a positive finite "
                                "number")
    if any(b <= a for a, b in zip(scales, scales[1:])):
        raise CampaignError(f"--scales = {text!r}: must be strictly increasing")
    return scales


def scaled_text(text: str, s: float, where: str) -> str:
    """The study text with ``scale = s`` in its ``[dispersions]`` table (checked by parsing)."""
    line = f"scale = {s!r}   # written by hmc-jax margin"
    head = re.compile(r"^\[dispersions\][ \t]*(#.*)?$", re.M)
    m = head.search(text)
    new = (text[:m.end()] + "\n" + line + text[m.end():] if m
           else text.rstrip("\n") + f"\n\n[dispersions]\n{line}\n")
    try:
        st = loads(new, where)
    except StudyError as exc:
        raise StudyError(f"--scales: at scale {s!r}: {exc}") from None
    if st.dispersions.scale != s:  # the insertion did not land in the table: say so
        raise CampaignError(f"{where}: could not set [dispersions] scale (write the "
                            "[dispersions] table as a [dispersions] header)")
    return new


def check_arguments(study_path, scales, draws, budget, population, seed):
    """Everything checked before anything runs: the scaled studies, the numbers."""
    text = read_text(study_path)
    study = load(study_path)
    Space.of(study)  # refuses a study without random dispersion
    if study.dispersions.scale != 1.0:
        raise CampaignError(f"{study_path}: sets dispersions.scale = "
                            f"{study.dispersions.scale!r}; --scales are absolute: remove it")
    scales = parse_scales(scales) if isinstance(scales, str) else parse_scales(
        ",".join(repr(float(s)) for s in scales))
    texts = [scaled_text(text, s, str(study_path)) for s in scales]
    draws = DEFAULT_DRAWS if draws is None else draws
    budget = DEFAULT_BUDGET if budget is None else budget
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise CampaignError(f"--draws = {draws!r}: must be a positive integer")
    if population is None:  # the campaigns' batch, so one program serves both
        population = max(min(study.campaign.chunk, draws, 64), MIN_POPSIZE)
    first = loads(texts[0])  # the scale changes no argument rule: one scale checks all
    search_mod.check_arguments(first, budget, population, seed)
    campaign_arguments(first, draws, None, seed, ())  # e.g. a Saltelli draw count
    return study, scales, texts, draws, budget, population


def _fmt(s: float) -> str:
    return f"{s:g}".replace(".", "_")


def run_margin(study_path, out=None, *, scales="1,1.5,2,3,4", draws=None, budget=None,
               population=None, seed=None, progress=True) -> Path:
    """Run every scale and write ``margin.json`` (default ``runs/<name>-margin``)."""
    study_path = Path(study_path)
    study, scales, texts, draws, budget, population = check_arguments(
        study_path, scales, draws, budget, population, seed)
    out = Path(out) if out is not None else Path("runs") / f"{study.study.name}-margin"
    check_output_folder(out, "--out")
    if out.is_dir():
        other = [p.name for p in out.iterdir()
                 if not (p.name == MARGIN_FILE or p.name.startswith("scale-")
                         or p.name == "report" or p.name.startswith("."))]
        if other:
            raise CampaignError(f"--out {str(out)!r}: holds {other[:3]} that hmc-jax margin "
                                "does not write; give a new folder")
    out.mkdir(parents=True, exist_ok=True)
    rows, tables = [], []
    for s, text in zip(scales, texts):
        sub = out / f"scale-{_fmt(s)}"
        sub.mkdir(exist_ok=True)
        spath = sub / "study.toml"
        if not spath.exists() or spath.read_text(encoding="utf-8") != text:
            write_text(spath, text)
        run_campaign(spath, sub / "mc", draws=draws, seed=seed, progress=progress)
        # a finished search with this identity is returned as it is; an interrupted one
        # resumes (the search folder protocol, hmc_jax.robust.output)
        search_mod.run_search(spath, sub / "search", budget=budget, population=population,
                              seed=seed, baseline=False, progress=progress)
        man = folder.read_manifest(sub / "search")
        mc = folder.read_parquet(sub / "mc" / folder.TABLE)
        found = folder.read_parquet(sub / "search" / folder.TABLE)
        tables += [mc, found]
        k, n = int(mc["passed"].sum()), len(mc)
        lo, hi = clopper_pearson(k, n)
        best = man["search"]["best"]
        mc_worst = int(mc["margin"].to_numpy().argmin())
        rows.append({"scale": s, "mc_draws": n, "mc_passed": k, "pass_rate": k / n,
                     "ci_low": lo, "ci_high": hi,
                     "mc_worst_margin": float(mc["margin"].iloc[mc_worst]),
                     "mc_worst_draw": int(mc["draw"].iloc[mc_worst]),
                     "search_budget": budget, "search_evaluations": man["search"]["evaluations"],
                     "search_worst_margin": best["margin"], "search_worst_draw": best["draw"],
                     "search_worst_requirement": best["requirement"],
                     "search_failures": man["search"]["failures"],
                     "failure_found": bool(k < n or man["search"]["failures"] > 0),
                     "folder": sub.name, "lmi_kernel": folder.kernel_labels(mc, found),
                     "requirements": per_requirement(mc, found, loads(text))})
    limit = largest_valid_scale(study)
    headline = summarize(rows, limit)
    write_json(out / MARGIN_FILE, {"study": study.study.name, "study_file": str(study_path),
                                   "draws": draws, "budget": budget, "scales": rows,
                                   "per_requirement": requirement_scales(rows),
                                   "largest_valid_scale": limit,
                                   "headline": headline,
                                   "lmi_kernel": output.kernel_record(study, *tables),
                                   "command": folder.command_line()})
    return out


def per_requirement(mc, found, study) -> dict:
    """``{name: {mc_worst_margin, search_worst_margin, worst_margin, holds}}`` at one
    scale: each requirement's lowest own margin (``margin_<name>``,
    :func:`hmc_jax.study.requirements.requirement_margins`) over the campaign's draws and
    over the search's evaluations (the search minimises the draw margin, so its rows are
    where it looked, not a search of each requirement: ``hmc-jax search
    --each-requirement`` is that), and whether it held in both (every value ≥ 0)."""
    a, b = requirement_margins(mc, study), requirement_margins(found, study)
    out = {}
    for r in requirements(study):
        c = margin_column(r.name)
        lo_mc, lo_se = float(np.min(a[c])), float(np.min(b[c]))
        out[r.name] = {"mc_worst_margin": lo_mc, "search_worst_margin": lo_se,
                       "worst_margin": min(lo_mc, lo_se), "holds": bool(min(lo_mc, lo_se) >= 0)}
    return out


def requirement_scales(rows: list[dict]) -> list[dict]:
    """Per requirement, the largest tested scale at which it holds (Monte Carlo and
    search) below the first scale at which it fails, as :func:`summarize` does for the
    draw margin; ``bounded`` false: it held at every tested scale (a lower bound)."""
    out = []
    for name in rows[0]["requirements"]:
        fails = [r["scale"] for r in rows if not r["requirements"][name]["holds"]]
        first = fails[0] if fails else None
        held = [r["scale"] for r in rows if first is None or r["scale"] < first]
        out.append({"requirement": name, "holds_up_to_scale": held[-1] if held else None,
                    "first_failing_scale": first, "bounded": first is not None,
                    "worst_margin_at_largest_scale":
                        rows[-1]["requirements"][name]["worst_margin"]})
    return out


def summarize(rows: list[dict], largest_valid: float | None = None) -> dict:
    """The robustness margin of the scale table (module docstring); ``largest_valid``:
    the largest scale the study's physical limits admit (stated when no scale fails)."""
    failing = [r for r in rows if r["failure_found"]]
    if not failing:
        s = rows[-1]["scale"]
        limit = ("" if largest_valid is None else
                 f"; scales above {largest_valid:.5g} are not physical (a dispersed "
                 "coefficient could change sign there)")
        return {"margin_scale": s, "bounded": False, "first_failing_scale": None,
                "failing_point": None,
                "text": f"no failure found at any tested scale (up to {s:g}): the robustness "
                        f"margin is at least {s:g}{limit}"}
    first = failing[0]
    below = [r["scale"] for r in rows if r["scale"] < first["scale"]]
    where = ("search" if first["search_failures"] else "mc")
    draw = first["search_worst_draw"] if where == "search" else first["mc_worst_draw"]
    point = {"scale": first["scale"], "folder": f"{first['folder']}/{where}", "draw": draw,
             "margin": (first["search_worst_margin"] if where == "search"
                        else first["mc_worst_margin"])}
    s = below[-1] if below else None
    text = (f"robustness margin {s:g}: no failure found up to scale {s:g}; at scale "
            f"{first['scale']:g} {point['folder']} draw {draw} fails (margin "
            f"{point['margin']:.3g})" if s is not None else
            f"a failure at the smallest tested scale {first['scale']:g}: "
            f"{point['folder']} draw {draw} (margin {point['margin']:.3g})")
    return {"margin_scale": s, "bounded": True, "first_failing_scale": first["scale"],
            "failing_point": point, "text": text}
