"""``hmc-jax report DIR``: the robustness report of a campaign (HTML, Markdown, JSON).

Everything comes from the folder (``draws.parquet``, ``study.toml``, ``manifest.json``
and, for the envelopes against time, the stored ``trajectories/``) through
:mod:`hmc_jax.analysis.statistics`; bounds and wording from the requirement table
(:mod:`hmc_jax.study.requirements`). The HTML embeds its figures (PNG as base64 data URIs),
so it opens offline as one file; each has a caption in words, and its axes follow the data
(a bound far from them is named as off scale, :func:`hmc_jax.analysis.plots.axis_limits`).
An incomplete campaign is refused (exit 2) with how many draws are missing: a report is
never built from partial data. A campaign whose draws all failed, or of one draw, still
gets its report, which says so.

The output folder is written whole (:func:`hmc_jax.files.replace_folder`): the three files
appear together or, on any failure (a full disk), not at all, and an earlier report
folder is left as it was. ``summary.json`` is strict JSON (a missing value is ``null``).
"""
from __future__ import annotations

import html
import warnings
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from . import statistics as analysis  # noqa: E402
from .plots import axis_limits, off_scale_note  # noqa: E402
from . import robust_report  # noqa: E402
from .robust_report import png_base64 as _png  # noqa: E402
from .tables import html_table, markdown_table  # noqa: E402
from ..errors import AnalysisError  # noqa: E402
from ..files import check_replaceable, replace_folder, write_json, write_text  # noqa: E402
from ..campaign.folder import read_parquet  # noqa: E402
from ..study.requirements import requirements  # noqa: E402

#: Envelopes against time: the median and two central bands (%), with their shading.
ENVELOPE = (50.0, ((90.0, 0.35), (99.73, 0.15)))
#: the files of a report folder (an existing folder holding only these may be replaced)
REPORT_FILES = ("report.html", "report.md", "summary.json")
#: the style of every report page (a wide table scrolls instead of leaving the page)
CSS = ("body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:"
       "collapse;font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px}"
       ".verdict{font-size:15px}img{max-width:100%}figure{margin:1.5em 0}"
       "figcaption{font-size:13px;color:#333;max-width:900px}"
       ".wide{overflow-x:auto}")
#: figures placed right after the verdict, before the tables
LEAD_FIGURES = ("requirement_shares", "search", "levels")


class Figure(NamedTuple):
    png: str      # base64 PNG
    caption: str  # what it shows, in words (the HTML's figcaption and the Markdown list)


# ----------------------------------------------------------------------------- figures
def fig_distributions(df, study) -> dict[str, Figure]:
    """Histogram and empirical CDF of each requirement's metric; the x axis follows the
    data and the bound is drawn only where :func:`~hmc_jax.analysis.plots.axis_limits`
    finds it on scale (else the legend says how far off)."""
    out = {}
    for r in requirements(study):
        if r.column not in df.columns:
            continue
        x = df[r.column].to_numpy(float)
        x = x[np.isfinite(x)]
        lim = axis_limits(x, (r.bound,))
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3))
        xlabel = f"{r.quantity} [{r.unit}]"
        if lim is None:
            note = f"no finite value in {len(df)} draws"
            for ax in (a1, a2):
                ax.text(0.5, 0.5, note, ha="center", va="center", transform=ax.transAxes)
                ax.set_xlabel(xlabel)
        else:
            lo, hi, on = lim
            k = int(np.clip(np.ceil(2 * len(x) ** (1 / 3)), 5, 40))  # Rice rule
            # bins of the data's spread, never thinner than 1/30 of the axis (a sliver)
            width = max(np.ptp(x) / k, (hi - lo) / 30)
            a1.hist(x, bins=np.arange(lo, hi + width, width), color="C0", edgecolor="white")
            xs = np.sort(x)
            a2.step(xs, np.arange(1, len(xs) + 1) / len(xs), where="post")
            if on:
                note = f"bound {r.bound:g}"
                for ax in (a1, a2):
                    ax.axvline(r.bound, color="r", ls="--", label=note)
                a1.legend(fontsize=8, loc="best")
            else:
                # above the panel, not in a legend box that would cover the bars
                note = off_scale_note(r.bound, x)
                a1.set_title(note, fontsize=8, color="r")
            for ax in (a1, a2):
                ax.set_xlim(lo, hi)
                ax.set_xlabel(xlabel)
                ax.locator_params(axis="x", nbins=5)  # long tick labels must not overlap
        a1.set_ylabel("draws")
        a2.set_ylabel("empirical CDF")
        fig.suptitle(f"{r.name}: {r.text}")
        fig.tight_layout()
        caption = (f"Distribution over the {len(df)} draws ({len(x)} finite) of the {r.quantity} "
                   f"({r.column}): histogram and empirical CDF. Requirement {r.name}: "
                   f"{r.text}; {note}; the paper: {r.paper}.")
        out[f"dist_{r.name}"] = Figure(_png(fig), caption)
    return out


def fig_sensitivity(sens: pd.DataFrame, output: str) -> str | None:
    s = sens[sens["output"] == output].dropna(subset=["prcc"])
    if s.empty:
        return None
    s = s.reindex(s["prcc"].abs().sort_values().index)
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(s) + 1.2))
    ax.barh(s["parameter"], s["prcc"], color=np.where(s["prcc"] > 0, "C3", "C0"))
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlim(-1, 1)
    ax.set_xlabel(f"partial rank correlation with {output}")
    fig.tight_layout()
    return _png(fig)


def fig_scatter(df, flags, params, metric, bound) -> str | None:
    if len(params) < 2 or metric not in df.columns:
        return None
    fail = ~flags["all"].to_numpy()
    lim = axis_limits(df[metric], (bound,))
    fig, axs = plt.subplots(1, len(params), figsize=(4.5 * len(params), 3.5))
    for ax, p in zip(np.atleast_1d(axs), params):
        ax.scatter(df.loc[~fail, p], df.loc[~fail, metric], s=8, label="passed every requirement")
        ax.scatter(df.loc[fail, p], df.loc[fail, metric], s=14, c="r", marker="x", label="failed")
        if lim is not None and lim[2]:
            ax.axhline(bound, color="r", ls="--", lw=1)
        if lim is not None:
            ax.set_ylim(lim[0], lim[1])
        ax.set_xlabel(p)
        ax.set_ylabel(metric)
    if lim is not None and not lim[2]:
        np.atleast_1d(axs)[0].plot([], [], " ", label=off_scale_note(bound, df[metric]))
    np.atleast_1d(axs)[0].legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)


def envelope_signals(study) -> list[tuple[str, str, list]]:
    """``(signal column, axis label, requirements on it)`` for each trajectory signal a
    requirement of the study's plant constrains, in the table's order."""
    out: dict[str, tuple[str, str, list]] = {}
    for r in requirements(study):
        out.setdefault(r.signal, (r.signal, f"{r.signal_label} [{r.unit}]", []))[2].append(r)
    return list(out.values())


def fig_envelopes(trajs: list[pd.DataFrame], study) -> str | None:
    """Percentile envelopes (median, 90 %, 99.73 % of |·| bands) against time, with each
    requirement on the signal: the tracking band about the median command after
    settling, ± bound lines; one that would flatten the signal (more than 5x its
    range, :func:`~hmc_jax.analysis.plots.axis_limits`) is named as off scale."""
    if not trajs:
        return None
    sig = envelope_signals(study)
    t = trajs[0]["t_s"].to_numpy()
    fig, axs = plt.subplots(len(sig), 1, figsize=(8, 2.0 * len(sig)), sharex=True)
    for ax, (col, label, reqs) in zip(np.atleast_1d(axs), sig):
        Y = np.stack([tr[col].to_numpy(float) for tr in trajs])
        # a diverged draw's samples are NaN from its divergence on: the percentiles are
        # of the finite samples at each time (none: a gap in the curve)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ax.plot(t, np.nanpercentile(Y, ENVELOPE[0], axis=0), "k", lw=1, label="median")
            for p, a in ENVELOPE[1]:
                lo, hi = np.nanpercentile(Y, [(100 - p) / 2, 100 - (100 - p) / 2], axis=0)
                ax.fill_between(t, lo, hi, color="C0", alpha=a, label=f"central {p:g} %")
        notes = []
        for r in reqs:
            after = t >= study.sim.settle_s if r.after_settle else np.ones_like(t, bool)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                centre = (np.nanmedian(np.stack([tr[r.reference].to_numpy(float)
                                                 for tr in trajs]), axis=0)
                          if r.reference else np.zeros_like(t))
            band = (centre - r.bound)[after], (centre + r.bound)[after]
            lim = axis_limits(Y, np.concatenate(band), stretch=5.0)
            if not np.isfinite(Y).any():
                notes.append(f"{r.text}: no finite sample")
            elif lim is None or not lim[2]:
                notes.append(f"{r.text}: off scale")
            elif r.reference or r.after_settle:
                ax.fill_between(t[after], *band, color="g", alpha=0.15)
                notes.append(f"{r.text}: green band")
            else:
                ax.axhline(r.bound, color="r", ls="--", lw=1)
                ax.axhline(-r.bound, color="r", ls="--", lw=1)
                notes.append(f"{r.text}: dashed")
        ax.set_title("; ".join(notes), fontsize=8, loc="left")
        ax.set_ylabel(label)
    np.atleast_1d(axs)[0].legend(fontsize=7, loc="upper right")
    np.atleast_1d(axs)[-1].set_xlabel("time t [s]")
    fig.tight_layout()
    return _png(fig)


def load_trajectories(folder: Path, study, draws=None) -> tuple[list[pd.DataFrame], list[str]]:
    """``(trajectories, names of the files left out)``: the stored
    ``trajectories/draw-I.parquet`` of a campaign folder whose I is in ``draws`` (all if
    None), each checked: a file that cannot be read (truncated, zeroed), lacks a column
    the envelopes draw or has another time axis than the first is refused (AnalysisError
    naming it). A file of a draw the table does not hold is left out, and named."""
    need = ["t_s"] + list(dict.fromkeys(
        c for r in requirements(study) for c in (r.signal, r.reference) if c))
    keep = None if draws is None else {int(d) for d in draws}
    out, left_out, t0 = [], [], None
    for f in sorted((Path(folder) / "trajectories").glob("draw-*.parquet")):
        index = f.name[len("draw-"):-len(".parquet")]
        if keep is not None and not (index.isdigit() and int(index) in keep):
            left_out.append(f.name)
            continue
        fix = ("; delete it to build the report without it, or rerun the campaign into a "
               "new folder with --trajectories")
        tr = read_parquet(f, error=AnalysisError)
        missing = [c for c in need if c not in tr.columns]
        if missing:
            raise AnalysisError(f"trajectory file {str(f)!r}: missing columns {missing!r}{fix}")
        t = tr["t_s"].to_numpy(float)
        if t0 is None:
            t0 = t
            if not len(t):
                raise AnalysisError(f"trajectory file {str(f)!r}: no rows{fix}")
        elif len(t) != len(t0) or not np.allclose(t, t0, rtol=0, atol=1e-12):
            raise AnalysisError(f"trajectory file {str(f)!r}: {len(t)} samples on another time "
                                f"axis than the first trajectory's {len(t0)}{fix}")
        out.append(tr)
    return out, left_out


# ----------------------------------------------------------------------------- report
def write_report(folder: str | Path, out: str | Path | None = None) -> dict[str, Path]:
    """Write ``report.html``, ``report.md`` and ``summary.json`` into the folder ``out``
    (default ``folder/report``), all at once; return their paths."""
    folder = Path(folder)
    if (folder / "margin.json").is_file() and not (folder / "manifest.json").exists():
        return write_margin_report(folder, out)
    out = check_replaceable(out if out is not None else folder / "report",
                    "--out" if out is not None else "--out (default DIR/report)", REPORT_FILES)
    df, study, manifest = analysis.load_campaign(folder)
    kind = manifest["identity"].get("kind", "campaign")
    summ = analysis.summary(folder, loaded=(df, study, manifest))
    sampled = kind not in CHOSEN_KINDS
    if not sampled:
        # an algorithm chose these rows (it crowds where the margin is low): a rank
        # correlation over them describes its path, not the dispersions
        summ["sensitivity"], summ["top_sensitivities"] = [], []
        summ["sensitivity_left_out"] = SENSITIVITY_LEFT_OUT
    flags = analysis.requirement_flags(df, study)
    req = pd.DataFrame(summ["requirements"])
    sens = pd.DataFrame(summ["sensitivity"])
    top = summ["top_sensitivities"]

    # the weakest requirement: lowest pass rate, then the worst value closest to its bound
    per = req[req["requirement"] != "all"]
    worst_req = (per.sort_values(["pass_rate", "worst_over_bound"], ascending=[True, False])
                 .iloc[0]["requirement"] if len(per) else None)
    reqs = {r.name: r for r in requirements(study)}
    figs: dict[str, Figure | None] = {}
    figs["requirement_shares"] = Figure(*robust_report.fig_requirement_shares(df, study))
    lead, extra_sections = _method_part(kind, folder, df, manifest, figs)
    figs.update(fig_distributions(df, study))
    if len(sens):
        figs["sensitivity_failure"] = _figure(
            fig_sensitivity(sens, "failure"),
            "Partial rank correlation (PRCC) of each dispersed parameter with failure "
            "(1 where a draw failed any requirement): which parameters drive failures.")
    if worst_req is not None and len(sens):
        w = reqs[worst_req]
        figs["sensitivity_worst"] = _figure(
            fig_sensitivity(sens, w.column),
            f"PRCC of each dispersed parameter with the {w.quantity} ({w.column}), the metric "
            f"of the weakest requirement {w.name}: {w.text}.")
        s = sens[sens["output"] == w.column].dropna(subset=["prcc"])
        strongest = list(s.reindex(s["prcc"].abs().sort_values(ascending=False).index)
                         ["parameter"][:2])
        figs["scatter"] = _figure(
            fig_scatter(df, flags, strongest, w.column, w.bound),
            f"{w.column} of every draw against the parameters it is most sensitive to "
            f"({', '.join(strongest)}); red crosses: draws that failed a requirement; the "
            f"bound of {w.name} ({w.text}) dashed where on scale.")
    trajs, stray = load_trajectories(folder, study, df["draw"])
    figs["envelopes"] = _figure(
        fig_envelopes(trajs, study),
        f"Envelopes against time of the {len(trajs)} stored trajectories: median and central "
        "90 % and 99.73 % bands of each signal a requirement constrains; the requirements "
        "over each panel (tracking bands after settling in green, amplitude bounds dashed).")
    figs = {k: v for k, v in figs.items() if v is not None}

    all_row = req[req["requirement"] == "all"].iloc[0]
    n_ok = int((df["status"] == "ok").sum())
    verdict = ""
    if n_ok == 0:
        verdict = (f"Every one of the {len(df)} draws failed: none has status ok (status "
                   f"counts {summ['status_counts']}), so each fails every requirement. ")
    verdict += (f"{int(all_row['passed'])} of {int(all_row['draws'])} draws met every "
                f"requirement: pass rate {all_row['pass_rate']:.3f}, 95 % interval "
                f"[{all_row['ci_low']:.3f}, {all_row['ci_high']:.3f}]; failure probability "
                f"≤ {all_row['failure_upper_bound']:.3g} (one-sided 95 %).")
    if lead:
        verdict = (f"{lead} The {len(df)} evaluations are not a random sample of the "
                   "dispersions, so their pass rates below are not probabilities: "
                   + verdict.replace("draws met", "evaluations met"))
    if len(df) == 1:
        verdict += (" One draw only: the rates and intervals are those of a single trial, "
                    "no sensitivity or tolerance bound can be estimated.")
    if worst_req is not None:
        w = per.set_index("requirement").loc[worst_req]
        if np.isfinite(w["worst_value"]):
            worst_text = (f"worst draw {w['worst_value']:.4g} = "
                          f"{100 * w['worst_over_bound']:.0f} % of the bound")
        elif np.isinf(w["worst_value"]):
            worst_text = f"worst draw {w['worst_value']:g} (not finite)"
        else:
            worst_text = "no draw has a finite value of its metric"
        verdict += (f" Weakest requirement: {worst_req} ({reqs[worst_req].text}): pass rate "
                    f"{w['pass_rate']:.3f}, {worst_text}.")
    if top:
        verdict += " Strongest sensitivities (PRCC): " + "; ".join(
            f"{t['parameter']} → {t['output']} {t['prcc']:+.2f}" for t in top) + "."

    req_show = req[["requirement", "definition", "passed", "draws", "pass_rate", "ci_low",
                    "ci_high", "failure_upper_bound", "worst_value", "worst_over_bound"]]
    pct = pd.DataFrame(summ["percentiles"])
    health = pd.DataFrame(summ["lmi_health"])
    ident = pd.DataFrame(summ["identification"])
    worst = pd.DataFrame(summ["worst_draws"])
    status = pd.DataFrame([{"status": k, "draws": v} for k, v in summ["status_counts"].items()])
    notes = [f"Campaign: {folder} — study {study.study.name!r}, "
             f"{manifest['identity'].get('draws')} draws, sampler "
             f"{manifest['identity'].get('sampler')}, seed {manifest['identity'].get('seed')}, "
             f"LMI policy {manifest['identity'].get('resolve')}, git "
             f"{manifest.get('git_revision')}.",
             f"Zero-failure draws needed for 95 % reliability at 95 % confidence: "
             f"{summ['zero_failure_draws_95_95']}.",
             "A draw whose status is not ok (non-finite, diverged, never certified) fails every "
             "requirement."]
    estimate = study.identifier.estimate
    if study.identifier.identifies_model:
        ident_title = "Identification: final estimate against the true characteristic model"
    else:
        ident_title = ("Characteristic model: the prior (f1, f2, g held, not identified) "
                       "against the true model")
        notes.append(f"identifier.estimate = {estimate!r}: f1, f2 and g are held at the prior "
                     "(model.<channel>), so the characteristic-model table shows the prior's "
                     "mismatch with the true model, not an identification error.")
    if not sampled:
        notes.append(SENSITIVITY_LEFT_OUT)
    if stray:
        notes.append(f"Left out of the envelopes: {', '.join(stray)} in trajectories/, of draws "
                     "the draws table does not hold.")
    if not trajs:
        notes.append("No trajectories stored: rerun the campaign command with "
                     "--trajectories I,J,... for the envelopes against time.")
    sections = extra_sections + [
        ("Status of the draws", status), ("Requirements", req_show),
        ("Percentiles and 95 % upper tolerance bounds", pct),
        ("LMI health (shares of channel-steps)", health),
        (ident_title, ident),
        ("Worst draws", worst),
    ]
    md = [f"# Robustness report: {study.study.name}", "", f"**{verdict}**", ""]
    md += [f"- {n}" for n in notes] + [""]
    for title, tab in sections:
        md += [f"## {title}", "", markdown_table(tab) if len(tab) else "(none)", ""]
    md += ["## Figures", "", "Embedded in report.html:", ""]
    md += [f"- {f.caption}" for f in figs.values()] + [""]
    body = [f"<h1>Robustness report: {html.escape(study.study.name)}</h1>",
            f"<p class='verdict'><b>{html.escape(verdict)}</b></p>",
            "<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>"]
    def figure_html(name, f):
        cap = html.escape(f.caption, quote=True)
        return (f"<figure id='{name}'><img alt=\"{cap}\" src='data:image/png;base64,{f.png}'/>"
                f"<figcaption>{cap}</figcaption></figure>")

    # the report opens with every draw against every requirement (and a search's or a
    # subset simulation's own figure); the other figures follow the tables
    body += [figure_html(n, f) for n, f in figs.items() if n in LEAD_FIGURES]
    for title, tab in sections:
        body += [f"<h2>{html.escape(title)}</h2>",
                 f"<div class='wide'>{html_table(tab)}</div>" if len(tab) else "<p>(none)</p>"]
    body.append("<h2>Figures</h2>")
    body += [figure_html(n, f) for n, f in figs.items() if n not in LEAD_FIGURES]
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(study.study.name)}"
            f" robustness report</title><style>{CSS}</style></head><body>{''.join(body)}"
            "</body></html>")
    summ["verdict"] = verdict
    summ["figures"] = list(figs)
    texts = dict(zip(REPORT_FILES, (page, "\n".join(md))))

    def fill(tmp: Path):
        for name, text in texts.items():
            write_text(tmp / name, text)
        write_json(tmp / "summary.json", summ)

    replace_folder(out, fill)  # the report folder appears whole, or not at all
    return {"html": out / "report.html", "md": out / "report.md", "json": out / "summary.json"}


#: folder kinds whose rows an algorithm chose (not a random sample of the dispersions)
CHOSEN_KINDS = ("search", "rare")
SENSITIVITY_LEFT_OUT = (
    "No sensitivities (PRCC) here: the evaluations were chosen by the search or the subset "
    "simulation, not sampled from the dispersions, so rank correlations over them would "
    "describe the algorithm's path, not the parameters' influence; a Monte Carlo campaign "
    "of the study gives them (its report, or this folder's baseline for a search).")


def _method_part(kind, folder, df, manifest, figs):
    """The lead sentence, figures and tables of a search or subset-simulation folder."""
    fmt = lambda v: "−inf" if v is None else f"{v:.4g}"  # noqa: E731  (JSON null = −inf)
    if kind == "search":
        s, b = manifest["search"], manifest.get("baseline")
        base = (read_parquet(folder / "baseline.parquet", error=AnalysisError)
                if b else None)
        figs["search"] = Figure(*robust_report.fig_search(df, base))
        first = s["first_failure_after"]
        lead = (f"Worst-case search (CMA-ES, population {s['population']}): {s['evaluations']} "
                f"simulations in {s['generations']} generations ({s['stopped']}); worst margin "
                f"{fmt(s['best']['margin'])} ({s['best']['requirement']}) at draw "
                f"{s['best']['draw']} (hmc-jax replay {folder} --draw {s['best']['draw']}); "
                + (f"first failure after {first} simulations." if first else
                   "no failure found within the budget."))
        if b:
            bf = b["first_failure_after"]
            lead += (f" Plain Monte Carlo with the same {b['draws']} simulations: worst margin "
                     f"{fmt(b['best']['margin'])}, "
                     + (f"first failure after {bf}." if bf else "no failure."))
        return lead, []
    if kind == "rare":
        r = manifest["rare"]
        ci = r["interval"]
        lead = (f"Subset simulation (Au & Beck 2001): failure probability {fmt(r['probability'])}"
                f", coefficient of variation {fmt(r['cov'])}, 95 % interval [{fmt(ci[0])}, "
                f"{fmt(ci[1])}], from {len(r['runs'])} independent run(s) of {r['per_level']} "
                f"samples per level (p0 = {r['p0']:g}), {r['evaluations']} simulations, "
                f"{r['failing']} failing samples"
                + (". " if r["reached_target"] else
                   f"; the target CoV {r['target_cov']:g} was NOT reached. "))
        figs["levels"] = Figure(*robust_report.fig_levels(df, r["runs"][0]["levels"]))
        levels = pd.DataFrame([{"run": k, "level": j, **lv} for k, run in enumerate(r["runs"])
                               for j, lv in enumerate(run["levels"])])
        runs = pd.DataFrame([{k: v for k, v in run.items() if k != "levels"}
                             for run in r["runs"]])
        fails = df.loc[~df["passed"].astype(bool)].sort_values("margin").head(20)
        show = [c for c in ["draw", "run", "level", "margin", "margin_requirement", "status"]
                + list(manifest["rare"]["space"]) if c in fails.columns]
        return lead, [("Subset simulation runs", runs), ("Levels", levels),
                      ("Failing samples (lowest margin first, at most 20)", fails[show])]
    return "", []


def write_margin_report(folder: Path, out=None) -> dict[str, Path]:
    """The report of an ``hmc-jax margin`` folder: headline, table, figure."""
    import json
    out = check_replaceable(out if out is not None else folder / "report",
                            "--out" if out is not None else "--out (default DIR/report)",
                            REPORT_FILES)
    try:
        m = json.loads((folder / "margin.json").read_text(encoding="utf-8"))
        rows = m["scales"]
        headline = m["headline"]["text"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise AnalysisError(f"{str(folder / 'margin.json')!r}: not a margin summary "
                            f"({type(exc).__name__}: {exc})") from None
    png, cap = robust_report.fig_margin_scale(rows)
    tab = pd.DataFrame(rows)
    title = f"Robustness margin: {m.get('study')}"
    md = [f"# {title}", "", f"**{headline}**", "", markdown_table(tab), "", f"- {cap}", ""]
    cap_e = html.escape(cap, quote=True)
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>"
            f"{html.escape(title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p><b>{html.escape(headline)}</b></p>"
            f"<p>Command: <code>{html.escape(str(m.get('command')))}</code>. Each scale's "
            "campaign and search are ordinary folders (scale-S/mc, scale-S/search) with "
            f"their own reports.</p><div class='wide'>{html_table(tab)}</div><figure><img alt=\"{cap_e}\" "
            f"src='data:image/png;base64,{png}'/><figcaption>{cap_e}</figcaption></figure>"
            "</body></html>")
    summ = {"headline": m["headline"], "scales": rows, "figures": ["margin_scale"]}

    def fill(tmp: Path):
        write_text(tmp / "report.html", page)
        write_text(tmp / "report.md", "\n".join(md))
        write_json(tmp / "summary.json", summ)

    replace_folder(out, fill)
    return {"html": out / "report.html", "md": out / "report.md", "json": out / "summary.json"}


def _figure(png: str | None, caption: str) -> Figure | None:
    return None if png is None else Figure(png, caption)
