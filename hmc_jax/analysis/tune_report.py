"""The report of an ``hmc-jax tune`` folder (:mod:`hmc_jax.robust.tune`): the verdict
on fresh draws first, then how the search got there.

- headline: the tuned parameters against the study's own, their pass rates on the
  validation draws with Clopper-Pearson intervals and McNemar's exact test;
- the validation table per requirement (and for all), from ``validation.json``;
- the per-requirement margins of both controllers on the validation draws (the
  5 % quantile, the median and the smallest of each ``margin_<requirement>``), and
  their distributions side by side;
- the objective per generation (every candidate, the best so far, the study's own);
- each parameter's path over the generations;
- the objective's landscape per parameter (every candidate's objective against the
  parameter's value): where the best lies inside the range, or on its edge.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402,F401
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from ..campaign.folder import read_parquet  # noqa: E402
from ..errors import AnalysisError  # noqa: E402
from ..study import load  # noqa: E402
from ..study.requirements import margin_column, requirements  # noqa: E402
from .robust_report import png_base64  # noqa: E402
from .tables import html_table, markdown_table  # noqa: E402

#: the files of a tune folder (hmc_jax.robust.tune writes them, this module reads them)
CANDIDATES, FLIGHTS, TUNED, VALIDATION = ("candidates.parquet", "flights.parquet",
                                          "tuned.toml", "validation.json")
#: the refinement's evaluations (``--refine``)
REFINE = "refine.parquet"
VALIDATE_STUDY, VALIDATE_TUNED = "validate-study", "validate-tuned"


def _log(spec: str) -> bool:
    return spec.endswith(":log")


def _log_if_positive(ax, f) -> None:
    """A log scale where every objective is positive (the failure objective): a
    candidate that fails every draw (objective ≈ 1) would flatten the others."""
    f = f[np.isfinite(f)]
    if len(f) and np.all(f > 0):
        ax.set_yscale("log")


def _generation_axis(ax, g) -> None:
    """Generations on the x axis at integer ticks, half a generation of margin each side
    (with one generation, a locator alone would tick at fractions of it)."""
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True, min_n_ticks=1))
    ax.set_xlim(g.min() - 0.5, g.max() + 0.5)


def fig_objective(cand: pd.DataFrame, study_row: dict, best: dict) -> tuple[str, str]:
    fig, ax = plt.subplots(figsize=(7, 3.6))
    f = cand["objective"].to_numpy(float)
    g = cand["generation"].to_numpy()
    ax.scatter(g, f, s=10, alpha=0.5, label="candidates")
    order = np.argsort(g, kind="stable")
    ax.step(g[order], np.minimum.accumulate(np.where(np.isnan(f[order]), np.inf, f[order])),
            where="post", color="C1", label="best so far")
    ax.scatter([study_row["generation"]], [study_row["objective"]], marker="s", color="k",
               zorder=3, label="study's own")
    ax.scatter([best["generation"]], [best["objective"]], marker="*", s=120, color="C3",
               zorder=3, label="best")
    ax.set_xlabel("generation")
    _generation_axis(ax, g)
    ax.set_ylabel("objective (lower is better)")
    _log_if_positive(ax, f)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return png_base64(fig), ("The objective of every candidate per generation (CMA-ES), the "
                             "best so far, the study's own parameters (generation 0, first "
                             "candidate) and the best.")


def fig_paths(cand: pd.DataFrame, specs: list[str], best: dict) -> tuple[str, str]:
    names = [s.split("=")[0] for s in specs if "|" not in s]
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.2 * len(names)), squeeze=False)
    for ax, name, spec in zip(axes[:, 0], names, [s for s in specs if "|" not in s]):
        ax.scatter(cand["generation"], cand[name], s=8, alpha=0.5)
        mean = cand.groupby("generation")[name].median()
        ax.plot(mean.index, mean.to_numpy(), color="C1", label="median of the generation")
        ax.axhline(best["values"][name], color="C3", ls="--", lw=1, label="best")
        if _log(spec):
            ax.set_yscale("log")
        lo, hi = (float(v) for v in spec.split("=")[1].split(":")[:2])
        ax.set_ylim(lo, hi) if not _log(spec) else ax.set_ylim(lo * 0.9, hi * 1.1)
        ax.set_ylabel(name, fontsize=8)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("generation")
    for ax in axes[:, 0]:
        _generation_axis(ax, cand["generation"].to_numpy())
    fig.tight_layout()
    return png_base64(fig), ("Each parameter's candidates per generation over its range "
                             "(the y axis), the generation's median and the best value.")


def fig_landscape(cand: pd.DataFrame, specs: list[str], own: dict, best: dict) -> tuple[str, str]:
    cont = [s for s in specs if "|" not in s]
    fig, axes = plt.subplots(1, len(cont), figsize=(max(3.4 * len(cont), 5.0), 3.2),
                             squeeze=False)
    for ax, spec in zip(axes[0], cont):
        name = spec.split("=")[0]
        ax.scatter(cand[name], cand["objective"], s=8, alpha=0.5)
        ax.axvline(own[name], color="k", lw=1, label="study's own")
        ax.axvline(best["values"][name], color="C3", ls="--", lw=1, label="best")
        lo, hi = (float(v) for v in spec.split("=")[1].split(":")[:2])
        if _log(spec):
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlim(lo, hi)
        ax.set_xlabel(name, fontsize=8)
    for ax in axes[0]:
        _log_if_positive(ax, cand["objective"].to_numpy(float))
    axes[0, 0].set_ylabel("objective")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return png_base64(fig), ("The objective's landscape per parameter: every candidate's "
                             "objective against that parameter's value (the other "
                             "parameters vary too), the study's own value and the best.")


def margin_table(a: pd.DataFrame, b: pd.DataFrame, study) -> pd.DataFrame:
    rows = []
    for r in requirements(study):
        c = margin_column(r.name)
        if c not in a or c not in b:
            continue
        for who, df in (("study", a), ("tuned", b)):
            m = df[c].to_numpy(float)
            rows.append({"requirement": r.name, "controller": who,
                         "q05": float(np.quantile(m, 0.05, method="inverted_cdf")),
                         "median": float(np.median(m)), "min": float(np.min(m)),
                         "failing": int(np.sum(~(m >= 0)))})
    return pd.DataFrame(rows)


def fig_margins(a: pd.DataFrame, b: pd.DataFrame, study) -> tuple[str, str] | None:
    reqs = [r for r in requirements(study) if margin_column(r.name) in a]
    if not reqs:
        return None
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(reqs)), 3.6))
    data, pos = [], []
    for i, r in enumerate(reqs):
        for j, df in enumerate((a, b)):
            m = df[margin_column(r.name)].to_numpy(float)
            data.append(np.maximum(m[np.isfinite(m) | (m < 0)], -1.0))
            pos.append(3 * i + j)
    bp = ax.boxplot(data, positions=pos, widths=0.8, patch_artist=True, showfliers=True)
    for k, patch in enumerate(bp["boxes"]):
        patch.set_facecolor("C0" if k % 2 == 0 else "C2")
    ax.set_xticks([3 * i + 0.5 for i in range(len(reqs))], [r.name for r in reqs],
                  rotation=30, fontsize=8)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("margin (clipped at -1)")
    ax.legend([bp["boxes"][0], bp["boxes"][1]], ["study's own", "tuned"], fontsize=8)
    fig.tight_layout()
    return png_base64(fig), ("Per-requirement margins on the validation draws, the study's "
                             "own parameters (blue) beside the tuned ones (green); below 0 "
                             "the requirement is broken (a failed draw's -inf drawn at -1).")


def write_tune_report(folder: Path, out: Path, manifest: dict) -> tuple[str, list[str], dict]:
    """``(html page, markdown lines, summary)`` of the tune folder ``folder``."""
    try:
        t = manifest["tune"]
        cand = read_parquet(folder / CANDIDATES)
        val = manifest.get("validation")
        cmp = json.loads((folder / VALIDATION).read_text()) if val else None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise AnalysisError(f"{str(folder)!r}: not a complete tune folder "
                            f"({type(exc).__name__}: {exc})") from None
    study = load(folder / "study.toml")
    own, best = t["study"], t["best"]
    ref = t.get("refine")
    improved = bool(ref and ref["improved"])
    title = f"Controller tuning: {study.study.name}"
    vals = pd.DataFrame([{"parameter": k, "range": next(s.split('=', 1)[1] for s in t["parameters"]
                                                          if s.startswith(k + "=")),
                          "study's own": own["values"][k], "tuned": v}
                         for k, v in t.get("tuned_values", best["values"]).items()])
    search = pd.DataFrame([{"": "study's own", **{k: own[k] for k in
                                                  ("objective", "failures", "mean_margin",
                                                   "worst_margin")}},
                           {"": "CMA-ES best" if improved else "tuned", **{k: best[k] for k in
                                            ("objective", "failures", "mean_margin",
                                             "worst_margin")}}]
                          + ([{"": "refined (tuned)", **{k: ref["refined"][k] for k in
                                                        ("objective", "failures", "mean_margin",
                                                         "worst_margin")}}] if improved else []))
    headline = (f"On {t['draws']} common draws: {own['failures']} failing with the study's "
                f"parameters, {best['failures']} with the "
                f"{'CMA-ES best' if improved else 'tuned ones'} "
                f"({t['flights']} flights, {t['generations']} generations of "
                f"{t['population']}).")
    ref_tab = None
    if ref:
        rt = read_parquet(folder / REFINE)
        cols = ["evaluation", *[c for c in rt.columns if c in best["values"]], "objective",
                "failures", "quantile_margin", "worst_margin", "order_draw",
                "order_requirement"]
        ref_tab = rt[[c for c in cols if c in rt.columns]]
        headline += (f" Refinement (L-BFGS-B, forward-mode gradient, {ref['evaluations']} "
                     f"evaluations of {t['draws']} draws: {ref['message']}): "
                     + (f"objective {ref['start']['objective']:.5g} -> "
                        f"{ref['refined']['objective']:.5g}, {ref['refined']['failures']} "
                        "failing; the tuned values are the refined ones."
                        if ref["improved"] else "no point better than the CMA-ES best."))
    figs = [fig_objective(cand, own, best)]
    if any("|" not in s for s in t["parameters"]):
        figs += [fig_paths(cand, t["parameters"], best),
                 fig_landscape(cand, t["parameters"], own["values"], best)]
    val_tab = marg = None
    if cmp:
        a = next((r for r in cmp["requirements"] if r["requirement"] == "all"), None)
        if a:
            headline += (f" Validation on {val['draws']} fresh draws (seed {val['seed']}): "
                         f"pass rate {a['pass_rate_a']:.4f} [{a['ci_a'][0]:.4f}, "
                         f"{a['ci_a'][1]:.4f}] with the study's parameters, "
                         f"{a['pass_rate_b']:.4f} [{a['ci_b'][0]:.4f}, {a['ci_b'][1]:.4f}] "
                         f"tuned; {a['test']}, p = {a['p_value']:.3g}"
                         + (" (significant)." if a["significant"] else " (not significant)."))
        val_tab = pd.DataFrame([{"requirement": r["requirement"],
                                 "study's own": r["pass_rate_a"],
                                 "95 % interval (own)": f"[{r['ci_a'][0]:.4f}, {r['ci_a'][1]:.4f}]",
                                 "tuned": r["pass_rate_b"],
                                 "95 % interval (tuned)": f"[{r['ci_b'][0]:.4f}, {r['ci_b'][1]:.4f}]",
                                 "test": r["test"], "p": r["p_value"]}
                                for r in cmp["requirements"]])
        da = read_parquet(folder / VALIDATE_STUDY / "draws.parquet")
        db = read_parquet(folder / VALIDATE_TUNED / "draws.parquet")
        marg = margin_table(da, db, study)
        mf = fig_margins(da, db, study)
        if mf:
            figs.append(mf)
    else:
        headline += " Not validated (--validate-draws 0): the common draws chose the " \
                    "tuned parameters, so their pass rate there is optimistic."
    md = [f"# {title}", "", f"**{headline}**", "", f"Command: `{manifest.get('command')}`", "",
          "## Parameters", "", markdown_table(vals), ""]
    parts = [f"<h1>{html.escape(title)}</h1><p><b>{html.escape(headline)}</b></p>",
             f"<p>Command: <code>{html.escape(str(manifest.get('command')))}</code>. The "
             "search ran CMA-ES on common draws (every candidate meets the same plants, "
             "noise and disturbances); the verdict is the two validation campaigns "
             f"({html.escape(', '.join(val['folders']) if val else 'none')}), ordinary "
             "campaign folders with their own reports.</p>",
             f"<h2>Parameters</h2>{html_table(vals)}"]
    if val_tab is not None:
        md += ["## Validation on fresh draws", "", markdown_table(val_tab), ""]
        parts.append(f"<h2>Validation on fresh draws</h2><div class='wide'>{html_table(val_tab)}</div>")
        if marg is not None and len(marg):
            md += ["## Per-requirement margins (validation draws)", "", markdown_table(marg), ""]
            parts.append("<h2>Per-requirement margins (validation draws)</h2>"
                         f"<div class='wide'>{html_table(marg)}</div>")
    md += ["## On the common draws", "", markdown_table(search), ""]
    parts.append(f"<h2>On the common draws</h2>{html_table(search)}")
    if ref_tab is not None:
        cap = ("Refinement from the CMA-ES best: one row per L-BFGS-B evaluation on the "
               "common draws (evaluation 0 is the best itself, flown by the derivative "
               "program); order_draw and order_requirement: the draw and requirement whose "
               "margin is the objective there, whose gradient the step followed.")
        md += ["## Refinement", "", cap, "", markdown_table(ref_tab), ""]
        parts.append(f"<h2>Refinement</h2><p>{html.escape(cap)}</p>"
                     f"<div class='wide'>{html_table(ref_tab)}</div>")
    for png, cap in figs:
        md += [f"- {cap}"]
        parts.append(f"<figure><img alt=\"{html.escape(cap, quote=True)}\" "
                     f"src='data:image/png;base64,{png}'/><figcaption>"
                     f"{html.escape(cap)}</figcaption></figure>")
    summ = {"headline": headline, "tune": t, "validation": val,
            "validation_requirements": cmp["requirements"] if cmp else None,
            "margins": marg.to_dict("records") if marg is not None else None}
    return "".join(parts), md, summ


__all__ = ["write_tune_report"]
