"""Report pieces of the robustness questions: every draw against every requirement, a
search's margin against simulations, a subset simulation's levels, a FORM run's design
point and importance samples, and the margin against scale of ``hmc-jax margin``.

Figures return base64 PNG (:func:`png_base64`, also the campaign report's); a margin of −inf
(a draw that is not ``ok``) is drawn at the bottom of its axis, marked and counted in
the caption, never dropped.
"""
from __future__ import annotations

import base64
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from ..study.requirements import requirements  # noqa: E402

#: the summary of ``hmc-jax search --each-requirement`` (:mod:`hmc_jax.robust.worst`)
WORST_FILE = "worst-cases.json"

#: the share-of-bound axis of the requirement figure (log): values beyond are drawn at its ends
SHARE_RANGE = (1e-3, 1e2)


def png_base64(fig) -> str:
    """The figure as base64 PNG (closed afterwards): how every report embeds figures."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def fig_requirement_shares(df: pd.DataFrame, study) -> tuple[str, str]:
    """One row per requirement: each draw's value / bound (log axis), failures red, the
    line at 1. Returns ``(png, caption)``."""
    reqs = [r for r in requirements(study) if r.column in df.columns]
    ok = (df["status"] == "ok").to_numpy()
    rng = np.random.default_rng(0)  # jitter only: the same figure every time
    lo, hi = SHARE_RANGE
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(reqs) + 1.4))
    off = 0
    for i, r in enumerate(reqs):
        share = df[r.column].to_numpy(float) / r.bound
        bad = ~ok | ~(share <= 1.0)
        shown = np.where(np.isfinite(share), np.clip(share, lo, hi), hi)
        off += int(np.sum(~np.isfinite(share) | (share > hi) | (share < lo)))
        y = i + rng.uniform(-0.3, 0.3, len(share))
        ax.scatter(shown[~bad], y[~bad], s=6, color="C0", alpha=0.6, lw=0)
        ax.scatter(shown[bad], y[bad], s=14, color="red", marker="x", lw=0.8)
    ax.axvline(1.0, color="k", lw=1)
    ax.set_xscale("log")
    ax.set_xlim(lo / 1.5, hi * 1.5)
    ax.set_yticks(range(len(reqs)), [f"{r.name}  ({r.text})" for r in reqs], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("value / bound (log scale; 1 = on the bound, right of it = broken)")
    fig.tight_layout()
    n_bad = int((~(df["margin"].to_numpy(float) >= 0)).sum()) if "margin" in df else None
    cap = (f"Every one of the {len(df)} draws against every requirement: a point per draw "
           "and requirement at its metric as a share of the bound (jittered vertically); red "
           "crosses fail (beyond the bound, or a draw whose status is not ok); the line at 1 "
           f"is the bound. {n_bad if n_bad is not None else '?'} draws fail at least one "
           f"requirement. Values outside [{lo:g}, {hi:g}] × bound, and missing values of "
           f"draws that are not ok, are drawn at the axis ends ({off} points).")
    return png_base64(fig), cap


def _floor(*arrays) -> float:
    """Where −inf margins are drawn: below every finite margin shown."""
    fin = np.concatenate([a[np.isfinite(a)] for a in arrays if len(a)] or [np.zeros(1)])
    lo = min(float(fin.min()) if len(fin) else 0.0, -0.1)
    return lo - 0.1 * max(1.0, float(np.ptp(fin)) if len(fin) else 1.0)


def fig_search(rows: pd.DataFrame, base: pd.DataFrame | None) -> tuple[str, str]:
    """Margin of every search evaluation against simulations used, its running minimum,
    and the running minimum of plain Monte Carlo with the same simulations."""
    m = rows["margin"].to_numpy(float)
    b = base["margin"].to_numpy(float) if base is not None else np.zeros(0)
    floor = _floor(m, b)
    k = np.arange(1, len(m) + 1)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.scatter(k, np.where(np.isfinite(m), m, floor), s=7, color="0.6", lw=0,
               label="search evaluation")
    ax.step(k, np.maximum(np.minimum.accumulate(m), floor), where="post", color="C0", lw=2,
            label="search: worst so far")
    if len(b):
        kb = np.arange(1, len(b) + 1)
        ax.step(kb, np.maximum(np.minimum.accumulate(b), floor), where="post", color="C1",
                lw=2, label="plain Monte Carlo: worst so far")
    ax.axhline(0.0, color="r", ls="--", lw=1, label="margin 0 (a requirement on its bound)")
    ax.axhline(floor, color="k", ls=":", lw=0.8)
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("simulations used")
    ax.set_ylabel("margin (linear within ±0.1, log beyond)")
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    n_inf = int(np.sum(~np.isfinite(m))) + int(np.sum(~np.isfinite(b)))
    cap = ("Margin (smallest normalised requirement margin; negative = failed) of every "
           "search evaluation against the simulations used, the search's running minimum "
           + ("and the running minimum of plain Monte Carlo (independent draws, same seed) "
              "with as many simulations. " if len(b) else ". ")
           + f"Draws that are not ok (margin −inf, {n_inf}) are drawn on the dotted line.")
    return png_base64(fig), cap


def fig_levels(rows: pd.DataFrame, levels: list[dict]) -> tuple[str, str]:
    """Margins of the samples of each subset level (first run), with the thresholds."""
    r0 = rows[rows["run"] == rows["run"].min()]
    m = r0["margin"].to_numpy(float)
    floor = _floor(m)
    rng = np.random.default_rng(0)
    fig, ax = plt.subplots(figsize=(8, 4))
    for j in sorted(r0["level"].unique()):
        v = r0.loc[r0["level"] == j, "margin"].to_numpy(float)
        x = j + rng.uniform(-0.3, 0.3, len(v))
        ax.scatter(x, np.where(np.isfinite(v), v, floor), s=5, lw=0,
                   color=np.where(v < 0, "red", "C0"))
    for j, lv in enumerate(levels):
        t = lv.get("threshold")
        if t is not None and np.isfinite(t):
            ax.hlines(t, j - 0.4, j + 0.4, color="k", lw=2)
    ax.axhline(0.0, color="r", ls="--", lw=1)
    ax.set_yscale("symlog", linthresh=0.1)  # the thresholds near 0 and failures at −100s
    ax.set_xlabel("level j (samples generated conditional on margin < b_j)")
    ax.set_ylabel("margin (linear within ±0.1, logarithmic beyond)")
    ax.set_xticks(range(len(levels)))
    fig.tight_layout()
    cap = ("Subset simulation, first run: the margin of every sample of each level (red: "
           "failed, margin < 0) and the level's threshold b_j (black bars, the p0-quantile "
           "of its samples); the last threshold is 0, the failure boundary. Samples that "
           "are not ok are drawn at the bottom.")
    return png_base64(fig), cap


def fig_form(rows: pd.DataFrame, result: dict) -> tuple[str, str]:
    """A FORM run (``hmc-jax rare --method form``): its importance samples in standard
    normal space, in the plane of the two coordinates of largest importance |α_j| (one
    coordinate: z against the limit state), failures red, with the HL-RF path from the
    origin to the design point z*."""
    names = list(result["alpha"])
    alpha = np.array([np.nan if result["alpha"][n] is None else result["alpha"][n]
                      for n in names], float)
    order = np.argsort(-np.nan_to_num(np.abs(alpha), nan=-1.0), kind="stable")
    g = rows[result["limit_state"]].to_numpy(float)
    bad = ~(g >= 0)
    path = np.array([[h["z"][n] for n in names] for h in result["history"]])
    fig, ax = plt.subplots(figsize=(6.5, 5))
    if len(names) >= 2:
        i, j = order[:2]
        zi, zj = rows[f"z_{names[i]}"].to_numpy(float), rows[f"z_{names[j]}"].to_numpy(float)
        ax.scatter(zi[~bad], zj[~bad], s=8, color="C0", lw=0, alpha=0.7, label="passed")
        ax.scatter(zi[bad], zj[bad], s=14, color="red", marker="x", lw=0.8, label="failed")
        ax.plot(path[:, i], path[:, j], "k.-", lw=1, label="HL-RF iterates")
        ax.plot(path[-1, i], path[-1, j], "k*", ms=12, label="design point z*")
        ax.plot(0, 0, "ko", mfc="none", ms=8, label="nominal (z = 0)")
        ax.set_xlabel(f"z of {names[i]}")
        ax.set_ylabel(f"z of {names[j]}")
        ax.set_aspect("equal", adjustable="datalim")
        where = f"the plane of {names[i]} and {names[j]}, the two largest |α|"
    else:
        z = rows[f"z_{names[0]}"].to_numpy(float)
        floor = _floor(g)
        gs = np.where(np.isfinite(g), g, floor)
        ax.scatter(z[~bad], gs[~bad], s=8, color="C0", lw=0, label="passed")
        ax.scatter(z[bad], gs[bad], s=14, color="red", marker="x", lw=0.8, label="failed")
        ax.axvline(path[-1, 0], color="k", lw=1, label="design point z*")
        ax.axhline(0.0, color="r", ls="--", lw=1)
        ax.set_xlabel(f"z of {names[0]}")
        ax.set_ylabel(result["limit_state"])
        where = f"z of {names[0]} against the limit state"
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    cap = (f"FORM: the {len(rows)} importance samples (z ~ N(z*, I), standard normal "
           f"coordinates, u = Φ(z)) in {where}; red crosses fail ({int(bad.sum())}); the "
           "HL-RF iterates from the nominal point to the design point z*, the nearest "
           f"point of the limit state surface found (β = {result['beta']:.3g}).")
    return png_base64(fig), cap


def form_tables(result: dict) -> list[tuple[str, pd.DataFrame]]:
    """The report's tables of ``form.json``: the design point per coefficient, and the
    HL-RF iterates."""
    dp = result["design_point"]
    point = pd.DataFrame([{"coefficient": n, "nominal value": dp["nominal"][n],
                           "design point value": dp["values"][n], "z*": dp["z"][n],
                           "alpha": result["alpha"][n],
                           "alpha²": (None if result["alpha"][n] is None
                                      else result["alpha"][n] ** 2)}
                          for n in dp["z"]])
    its = pd.DataFrame([{"iteration": h["iteration"], "g": h["g"],
                         "|grad g|": h["gradient_norm"],
                         "|z|": float(np.linalg.norm(list(h["z"].values()))),
                         "step": h["step"], **{f"z_{n}": v for n, v in h["z"].items()}}
                        for h in result["history"]])
    return [("FORM design point (importance factors α = −∇g/|∇g| at z*)", point),
            ("HL-RF iterates", its)]


def fig_margin_scale(rows: list[dict]) -> tuple[str, str]:
    """Pass rate (Clopper-Pearson) and worst margin found against the dispersion scale."""
    s = np.array([r["scale"] for r in rows])
    p = np.array([r["pass_rate"] for r in rows])
    lo = np.array([r["ci_low"] for r in rows])
    hi = np.array([r["ci_high"] for r in rows])
    ws = np.array([np.nan if r["search_worst_margin"] is None else r["search_worst_margin"]
                   for r in rows], float)
    wm = np.array([np.nan if r["mc_worst_margin"] is None else r["mc_worst_margin"]
                   for r in rows], float)
    ws = np.where(np.isnan(ws), -np.inf, ws)
    wm = np.where(np.isnan(wm), -np.inf, wm)
    floor = _floor(ws, wm)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.errorbar(s, p, yerr=[p - lo, hi - p], fmt="o-", capsize=3)
    a1.set_xlabel("dispersion scale")
    a1.set_ylabel("Monte Carlo pass rate (95 % CP interval)")
    a1.set_ylim(min(0.0, float(lo.min())) - 0.02, 1.02)
    a2.plot(s, np.maximum(ws, floor), "o-", label="worst margin found by the search")
    a2.plot(s, np.maximum(wm, floor), "s--", label="worst margin of the Monte Carlo draws")
    a2.axhline(0.0, color="r", ls="--", lw=1)
    a2.set_xlabel("dispersion scale")
    a2.set_ylabel("margin")
    a2.legend(fontsize=8)
    fig.tight_layout()
    cap = ("Against the dispersion scale (every dispersion scaled about its nominal value): "
           "left, the Monte Carlo pass rate with its 95 % Clopper-Pearson interval; right, "
           "the worst margin the search found and the worst of the Monte Carlo draws "
           "(negative = a requirement broken; −inf, a draw not ok, drawn at the bottom).")
    return png_base64(fig), cap


def fig_margin_scale_requirements(rows: list[dict]) -> tuple[str, str] | None:
    """Each requirement's worst own margin (Monte Carlo and search together) against the
    dispersion scale, one line per requirement. None for a margin folder written before
    the per-requirement figures (its rows have no ``requirements``)."""
    if not rows or "requirements" not in rows[0]:
        return None
    s = np.array([r["scale"] for r in rows])
    names = list(rows[0]["requirements"])
    W = np.array([[np.nan if r["requirements"][n]["worst_margin"] is None
                   else r["requirements"][n]["worst_margin"] for n in names] for r in rows],
                 float)
    W = np.where(np.isnan(W), -np.inf, W)
    floor = _floor(W)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    styles = ["o-", "s-", "^-", "D-", "v-", "o--", "s--", "^--", "D--", "v--", "o:", "s:"]
    for j, n in enumerate(names):
        ax.plot(s, np.maximum(W[:, j], floor), styles[j % len(styles)], label=n, ms=4)
    ax.axhline(0.0, color="r", ls="--", lw=1)
    ax.set_xlabel("dispersion scale")
    ax.set_ylabel("worst margin of the requirement")
    # beside the axes: inside, it hides the lines it names (they span the whole width)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    cap = ("Each requirement's worst own margin ((bound − value)/bound, the lowest over the "
           "scale's Monte Carlo draws and its search's evaluations) against the dispersion "
           "scale: negative = broken at that scale; a flat line is a requirement the "
           "dispersions do not move; −inf (a draw not ok) is drawn at the bottom.")
    return png_base64(fig), cap


def _json_margin(v) -> float:
    """A margin read back from JSON, which has no −inf: null is a draw not ok (−inf)."""
    return -np.inf if v is None else float(v)


def fig_worst_cases(result: dict) -> tuple[str, str]:
    """Each requirement's worst own margin found by its search and by the Monte Carlo
    campaign (``hmc-jax search --each-requirement``), side by side."""
    rows = result["requirements"]
    mc = np.array([_json_margin(r["monte_carlo"]["margin"]) for r in rows], float)
    se = np.array([np.nan if r["search"] is None else _json_margin(r["search"]["margin"])
                   for r in rows], float)
    floor = _floor(mc, se[np.isfinite(se) | np.isinf(se)])
    y = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(9, 0.42 * len(rows) + 1.4))
    ax.barh(y - 0.2, np.maximum(mc, floor), 0.4, color="C0", label="Monte Carlo campaign")
    ax.barh(y + 0.2, np.where(np.isnan(se), 0.0, np.maximum(se, floor)), 0.4, color="C1",
            label="search of the requirement's own margin")
    for i, r in enumerate(rows):
        for dy, v in ((-0.2, mc[i]), (0.2, se[i])):
            if v == -np.inf:  # a draw that is not ok: drawn at the floor, said so
                ax.text(floor, y[i] + dy, " −inf (not ok)", fontsize=7, va="center")
        if r["plant_independent"]:
            ax.text(0.01, y[i] + 0.2, "plant-independent: not searched", fontsize=7,
                    va="center")
    ax.axvline(0.0, color="r", ls="--", lw=1)
    ax.set_yticks(y, [r["requirement"] for r in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("worst margin found ((bound − value)/bound; negative = broken)")
    # above the axes: inside, it covers the bars of the last rows
    ax.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2,
              frameon=False)
    fig.tight_layout()
    cap = ("Each requirement's worst own margin: by the Monte Carlo campaign (blue) and by "
           "a CMA-ES search of that margin alone (orange), with the same number of "
           f"simulations ({result['budget_per_requirement']}); a requirement no draw moves "
           "is plant-independent and not searched. −inf (a draw not ok) is drawn at the "
           "left end.")
    return png_base64(fig), cap


def worst_table(result: dict) -> pd.DataFrame:
    """The report's table of ``worst-cases.json`` (``hmc-jax search --each-requirement``,
    :mod:`hmc_jax.robust.worst`): one row per requirement, its worst case and the replay
    command of the row that attains it."""
    out = []
    for r in result["requirements"]:
        s, m = r["search"], r["monte_carlo"]
        w = s if r["worst_from"] == "search" else m
        out.append({
            "requirement": r["requirement"], "definition": r["definition"],
            "plant-independent": ("yes: " + r["decided_by"]["text"]) if r["plant_independent"]
            and r["decided_by"] else ("yes" if r["plant_independent"] else "no"),
            "search worst value": s["value"] if s else None,
            "search margin": _json_margin(s["margin"]) if s else None,
            "MC worst value": m["value"], "MC margin": _json_margin(m["margin"]),
            "worst margin": _json_margin(r["worst_margin"]), "holds": r["holds"],
            "coefficients at the worst": ", ".join(f"{k} = {v:.4g}"
                                                   for k, v in w["coefficients"].items()),
            "replay": w["replay"]})
    return pd.DataFrame(out)


_BASIS_TEXT = {
    "defensive": "every weight of the defensive mixture is at most 1/λ: a bound",
    "effective_sample_size": "the rule of three on the weights' effective sample size: an "
                             "estimate, since the weights of λ = 0 are unbounded",
}


def interval_text(interval, one_sided: bool, basis: str | None, fmt) -> str:
    """How an importance sampling estimate's 95 % interval reads on the terminal and in
    the report: two-sided, or with no failing sample the one-sided upper bound and its
    basis (:func:`hmc_jax.robust.form.zero_failure_bound`), or plainly none."""
    lo, hi = interval
    if not one_sided:
        return f"95 % interval [{fmt(lo)}, {fmt(hi)}]"
    if basis not in _BASIS_TEXT:  # "none"
        return ("no failing sample, and no upper bound can be given from these samples "
                "(as a sample of the nominal density their effective size is below one)")
    return (f"no failing sample: one-sided 95 % upper bound {fmt(hi)} "
            f"({_BASIS_TEXT[basis]})")


def design_point_text(converged: bool, stopped: str, iterations: int, beta, pf, fmt) -> str:
    """β and Φ(−β) as a converged HL-RF run gives them, or, for one that stopped short,
    said to be its last iterate's (not a reliability index)."""
    if converged:
        return (f"FORM β = {fmt(beta)}, p_f(FORM) = Φ(−β) = {fmt(pf)} (HL-RF converged in "
                f"{iterations} iterations)")
    return (f"HL-RF did NOT converge (stopped: {stopped}, after {iterations} iterations): "
            f"β = {fmt(beta)} is the distance of its last iterate, not a reliability "
            f"index, and Φ(−β) = {fmt(pf)} is not a FORM estimate")
