"""``hmc-jax report DIR``: the robustness report of a campaign (HTML, Markdown, JSON).

Everything comes from the folder (``draws.parquet``, ``study.toml``, ``manifest.json``
and, for the envelopes against time, the stored ``trajectories/``) through
:mod:`hmc_jax.analysis.statistics`. The HTML embeds its figures (PNG as base64 data URIs), so it
opens offline as one file. An incomplete campaign is refused (exit 2) with how many
draws are missing: a report is never built from partial data.
"""
from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from . import statistics as analysis  # noqa: E402

ENVELOPE = (50.0, 90.0, 99.73)


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _fmt(v, digits=4):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _md_table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def _html_table(df: pd.DataFrame) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(r[c]))}</td>" for c in df.columns)
                   + "</tr>" for _, r in df.iterrows())
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# ----------------------------------------------------------------------------- figures
def fig_distributions(df, study) -> dict[str, str]:
    """Histogram and empirical CDF of each requirement's metric, with its bound."""
    out = {}
    for r in analysis.requirements(study):
        if r.column not in df.columns:
            continue
        x = df[r.column].to_numpy(float)
        x = x[np.isfinite(x)]
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3))
        a1.hist(x, bins=40, color="C0")
        a1.axvline(r.bound, color="r", ls="--", label=f"bound {r.bound:g}")
        a1.set_xlabel(r.column)
        a1.set_ylabel("draws")
        a1.legend()
        xs = np.sort(x)
        a2.step(xs, np.arange(1, len(xs) + 1) / max(len(xs), 1), where="post")
        a2.axvline(r.bound, color="r", ls="--")
        a2.set_xlabel(r.column)
        a2.set_ylabel("empirical CDF")
        fig.suptitle(r.text)
        fig.tight_layout()
        out[f"dist_{r.name}"] = _png(fig)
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
    fig, axs = plt.subplots(1, len(params), figsize=(4.5 * len(params), 3.5))
    for ax, p in zip(np.atleast_1d(axs), params):
        ax.scatter(df.loc[~fail, p], df.loc[~fail, metric], s=8, label="passed every requirement")
        ax.scatter(df.loc[fail, p], df.loc[fail, metric], s=14, c="r", marker="x", label="failed")
        ax.axhline(bound, color="r", ls="--", lw=1)
        ax.set_xlabel(p)
        ax.set_ylabel(metric)
    np.atleast_1d(axs)[0].legend()
    fig.tight_layout()
    return _png(fig)


def _envelope_signals(study):
    sig = [("alpha_deg", "α [deg]", None), ("de_cmd_deg", "δe commanded [deg]", study.mpc.delta_max_deg),
           ("wy_deg_s", "ωy [deg/s]", 60.0)]
    if study.sim.plant == "nonlinear":
        sig += [("beta_deg", "β [deg]", None), ("phi_deg", "φ [deg]", None),
                ("da_cmd_deg", "δa commanded [deg]", study.mpc.delta_max_deg),
                ("dr_cmd_deg", "δr commanded [deg]", study.mpc.delta_max_deg),
                ("wx_deg_s", "ωx [deg/s]", 60.0), ("wz_deg_s", "ωz [deg/s]", 60.0)]
    return sig


def fig_envelopes(trajs: list[pd.DataFrame], study) -> str | None:
    """Percentile envelopes (median, 90 %, 99.73 % of |·| bands) against time."""
    if not trajs:
        return None
    sig = _envelope_signals(study)
    t = trajs[0]["t_s"].to_numpy()
    fig, axs = plt.subplots(len(sig), 1, figsize=(8, 2.0 * len(sig)), sharex=True)
    for ax, (col, label, bound) in zip(np.atleast_1d(axs), sig):
        Y = np.stack([tr[col].to_numpy() for tr in trajs])
        ax.plot(t, np.percentile(Y, 50, axis=0), "k", lw=1, label="median")
        for p, a in ((90.0, 0.35), (99.73, 0.15)):
            lo, hi = np.percentile(Y, [(100 - p) / 2, 100 - (100 - p) / 2], axis=0)
            ax.fill_between(t, lo, hi, color="C0", alpha=a, label=f"central {p:g} %")
        if bound is not None:
            ax.axhline(bound, color="r", ls="--", lw=1)
            ax.axhline(-bound, color="r", ls="--", lw=1)
        ax.set_ylabel(label)
    np.atleast_1d(axs)[0].legend(fontsize=7, loc="upper right")
    np.atleast_1d(axs)[-1].set_xlabel("time t [s]")
    fig.suptitle(f"{len(trajs)} stored trajectories")
    fig.tight_layout()
    return _png(fig)


# ----------------------------------------------------------------------------- report
def write_report(folder: str | Path, out: str | Path | None = None) -> dict[str, Path]:
    """Write ``report.html``, ``report.md`` and ``summary.json``; return their paths."""
    folder = Path(folder)
    df, study, manifest = analysis.load_campaign(folder)
    out = Path(out) if out is not None else folder / "report"
    summ = analysis.summary(folder, loaded=(df, study, manifest))
    flags = analysis.requirement_flags(df, study)
    req = pd.DataFrame(summ["requirements"])
    sens = pd.DataFrame(summ["sensitivity"])
    params = summ["dispersed"]
    top = summ["top_sensitivities"]

    # the weakest requirement: lowest pass rate, then the worst value closest to its bound
    per = req[req["requirement"] != "all"]
    worst_req = (per.sort_values(["pass_rate", "worst_over_bound"], ascending=[True, False])
                 .iloc[0]["requirement"] if len(per) else None)
    reqs = {r.name: r for r in analysis.requirements(study)}
    figs: dict[str, str | None] = {}
    figs.update(fig_distributions(df, study))
    figs["sensitivity_failure"] = fig_sensitivity(sens, "failure") if len(sens) else None
    if worst_req is not None and len(sens):
        figs["sensitivity_worst"] = fig_sensitivity(sens, reqs[worst_req].column)
        s = sens[sens["output"] == reqs[worst_req].column].dropna(subset=["prcc"])
        strongest = list(s.reindex(s["prcc"].abs().sort_values(ascending=False).index)
                         ["parameter"][:2])
        figs["scatter"] = fig_scatter(df, flags, strongest, reqs[worst_req].column,
                                      reqs[worst_req].bound)
    trajs = [pd.read_parquet(f) for f in sorted((folder / "trajectories").glob("draw-*.parquet"))]
    figs["envelopes"] = fig_envelopes(trajs, study)
    figs = {k: v for k, v in figs.items() if v is not None}

    all_row = req[req["requirement"] == "all"].iloc[0]
    verdict = (f"{int(all_row['passed'])} of {int(all_row['draws'])} draws met every "
               f"requirement: pass rate {all_row['pass_rate']:.3f}, 95 % interval "
               f"[{all_row['ci_low']:.3f}, {all_row['ci_high']:.3f}]; failure probability "
               f"≤ {all_row['failure_upper_bound']:.3g} (one-sided 95 %).")
    if worst_req is not None:
        w = per.set_index("requirement").loc[worst_req]
        verdict += (f" Weakest requirement: {worst_req} ({reqs[worst_req].text}): pass rate "
                    f"{w['pass_rate']:.3f}, worst draw {w['worst_value']:.4g} = "
                    f"{100 * w['worst_over_bound']:.0f} % of the bound.")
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
    if not trajs:
        notes.append("No trajectories stored: rerun the campaign command with "
                     "--trajectories I,J,... for the envelopes against time.")
    sections = [
        ("Status of the draws", status), ("Requirements", req_show),
        ("Percentiles and 95 % upper tolerance bounds", pct),
        ("LMI health (shares of channel-steps)", health),
        ("Identification: final estimate against the true characteristic model", ident),
        ("Worst draws", worst),
    ]
    out.mkdir(parents=True, exist_ok=True)
    md = [f"# Robustness report: {study.study.name}", "", f"**{verdict}**", ""]
    md += [f"- {n}" for n in notes] + [""]
    for title, tab in sections:
        md += [f"## {title}", "", _md_table(tab) if len(tab) else "(none)", ""]
    md += ["## Figures", "", "See report.html (figures embedded): " + ", ".join(figs), ""]
    body = [f"<h1>Robustness report: {html.escape(study.study.name)}</h1>",
            f"<p class='verdict'><b>{html.escape(verdict)}</b></p>",
            "<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>"]
    for title, tab in sections:
        body += [f"<h2>{html.escape(title)}</h2>", _html_table(tab) if len(tab) else "<p>(none)</p>"]
    body.append("<h2>Figures</h2>")
    for name, b64 in figs.items():
        body.append(f"<figure id='{name}'><img alt='{name}' src='data:image/png;base64,{b64}'/>"
                    f"<figcaption>{html.escape(name)}</figcaption></figure>")
    css = ("body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:"
           "collapse;font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px}"
           ".verdict{font-size:15px}img{max-width:100%}")
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(study.study.name)}"
            f" robustness report</title><style>{css}</style></head><body>{''.join(body)}"
            "</body></html>")
    paths = {"html": out / "report.html", "md": out / "report.md", "json": out / "summary.json"}
    summ["verdict"] = verdict
    summ["figures"] = list(figs)
    for key, text in (("html", page), ("md", "\n".join(md)),
                      ("json", json.dumps(summ, indent=2, default=str) + "\n")):
        tmp = paths[key].with_suffix(paths[key].suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(paths[key])
    return paths
