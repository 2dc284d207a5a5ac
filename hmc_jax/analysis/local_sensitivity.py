"""Local sensitivities of a ``--gradients`` campaign (``gradients.parquet``), beside PRCC.

For requirement r and dispersed parameter j, draw i's **normalised sensitivity** is

    s_ij = ∂m_r/∂p_j (draw i) · w_j,

the change of the margin m_r (a fraction of the bound) across the parameter's range
width w_j: ``hi − lo`` of a uniform or truncated normal dispersion, 4σ of an
untruncated normal (±2σ). The table gives, per (r, j), the median and the 5-95 %
band over the ok draws with finite derivatives, and the PRCC of the same parameter
with the margin (−PRCC of the requirement's metric: the margin falls as the metric
rises) from the campaign's own draws. They measure different things (a local slope
at each draw, against a global rank association), so they are compared by sign only:
``agree`` is ``yes`` or ``NO`` where both have a clear sign — the 5-95 % band of s
excludes 0 and |median s| ≥ 10⁻³ (a tenth of a per cent of the bound across the range);
the PRCC differs from 0 at the 1 % level, by its t statistic r·√((n − 2 − q)/(1 − r²)),
q = d − 1 parameters partialled out — and ``—`` where one of them has none.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..campaign.folder import GRADIENTS, read_parquet
from ..study.requirements import requirements
from .statistics import prcc

#: A local sensitivity smaller than this (fraction of the bound across the range) has
#: no clear sign for ``agree``; a PRCC needs p < PRCC_LEVEL.
LOCAL_CLEAR, PRCC_LEVEL = 1e-3, 0.01


def read(folder: str | Path) -> pd.DataFrame | None:
    """``gradients.parquet`` of a campaign folder, or None where the campaign has none."""
    path = Path(folder) / GRADIENTS
    return read_parquet(path) if path.is_file() else None


def widths(study, names) -> dict[str, float]:
    """Range width of each dispersion (module docstring)."""
    out = {}
    for n in names:
        d = getattr(study.dispersions, n)
        out[n] = 4.0 * d.std if d.dist == "normal" else float(d.hi - d.lo)
    return out


def table(grads: pd.DataFrame, df: pd.DataFrame, study) -> pd.DataFrame:
    """One row per (requirement, parameter): width, draws, median, p5, p95 of the
    normalised sensitivity, PRCC with the margin, agree (module docstring)."""
    names = [c for c in study.dispersions.random_names() if c in grads.columns]
    w = widths(study, names)
    ok = set(df.loc[df["status"] == "ok", "draw"].tolist())
    rows = []
    for r in requirements(study):
        g = grads[(grads["requirement"] == r.name) & grads["draw"].isin(ok)]
        sub = df.set_index("draw").loc[g["draw"]]
        y = -sub[r.column].to_numpy(float) if r.column in sub else np.full(len(g), np.nan)
        X = sub[names].to_numpy(float)
        good = np.isfinite(y) & np.all(np.isfinite(X), axis=1)
        pr = (prcc(X[good], y[good]) if good.sum() > len(names) + 2 and np.ptp(y[good]) > 0
              else np.full(len(names), np.nan))
        pval = _prcc_p(pr, int(good.sum()), len(names))
        for j, n in enumerate(names):
            s = g[n].to_numpy(float) * w[n]
            s = s[np.isfinite(s)]
            if len(s):
                med, lo, hi = np.median(s), np.percentile(s, 5), np.percentile(s, 95)
            else:
                med = lo = hi = np.nan
            rows.append({"requirement": r.name, "parameter": n, "width": w[n],
                         "draws": int(len(s)), "median": med, "p5": lo, "p95": hi,
                         "prcc_margin": float(pr[j]), "prcc_p": float(pval[j]),
                         "agree": _agree(med, lo, hi, pr[j], pval[j])})
    return pd.DataFrame(rows)


def _prcc_p(r, n: int, d: int) -> np.ndarray:
    """Two-sided p-values of partial correlations ``r`` (n samples, d − 1 controlled)."""
    from scipy import stats
    df = n - 2 - (d - 1)
    r = np.asarray(r, float)
    if df < 1:
        return np.full(r.shape, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = r * np.sqrt(df / np.maximum(1.0 - r * r, 1e-300))
    return 2.0 * stats.t.sf(np.abs(t), df)


def _agree(med, lo, hi, p, pval) -> str:
    clear_s = bool(np.isfinite(med) and (lo > 0 or hi < 0) and abs(med) >= LOCAL_CLEAR)
    clear_p = bool(np.isfinite(p) and np.isfinite(pval) and pval < PRCC_LEVEL)
    if not (clear_s and clear_p):
        return "—"
    return "yes" if np.sign(med) == np.sign(p) else "NO"


def moving(tab: pd.DataFrame) -> list[str]:
    """Requirements some parameter moves (a nonzero median or band)."""
    m = tab.assign(size=np.maximum(tab["p95"].abs(), tab["p5"].abs()))
    keep = m.groupby("requirement", sort=False)["size"].max()
    return [r for r, v in keep.items() if np.isfinite(v) and v > 0]


def figure(tab: pd.DataFrame):
    """Per moving requirement a panel of median normalised sensitivities with their
    5-95 % bands (a matplotlib Figure), or None."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator
    reqs = moving(tab)
    if not reqs:
        return None
    names = list(dict.fromkeys(tab["parameter"]))
    cols = min(3, len(reqs))
    rows = -(-len(reqs) // cols)
    fig, axs = plt.subplots(rows, cols, figsize=(4.4 * cols, 0.28 * len(names) * rows + 1.4 * rows),
                            squeeze=False)
    for ax in axs.flat[len(reqs):]:
        ax.set_visible(False)
    for ax, r in zip(axs.flat, reqs):
        t = tab[tab["requirement"] == r].set_index("parameter").loc[names]
        yy = np.arange(len(names))
        ax.barh(yy, t["median"], color=np.where(t["median"] > 0, "C2", "C3"), alpha=0.8)
        ax.errorbar(t["median"], yy, xerr=[t["median"] - t["p5"], t["p95"] - t["median"]],
                    fmt="none", ecolor="k", lw=0.8, capsize=2)
        ax.axvline(0, color="k", lw=0.6)
        ax.set_yticks(yy, names, fontsize=8)
        ax.set_title(r, fontsize=9)
        ax.set_xlabel("Δ margin across the range", fontsize=8)
        ax.tick_params(axis="x", labelsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(4))  # long tick labels overlapped
    fig.tight_layout()
    return fig


CAPTION = ("Normalised local sensitivity of each requirement's margin: ∂margin/∂parameter × "
           "the parameter's range width (the change of the margin, as a fraction of the "
           "bound, across the range, to first order), by forward-mode derivatives through the "
           "closed loop at every ok draw: bar = median, whiskers = 5-95 % of the draws "
           "(green: the margin grows with the parameter); each panel on its own scale. "
           "Requirements no parameter moves "
           "are left out.")
NOTE = ("Local sensitivities: forward-mode derivatives of every margin through the closed "
        "loop (each LMI step by the implicit function theorem on its central path; "
        "docs/derivatives.md), × the parameter's range width (hi − lo; 4σ for a normal), "
        "median and 5-95 % band over the ok draws, beside the PRCC of the parameter with the "
        "margin; 'agree' compares their signs where both are clear (|median| ≥ 1e-3 with a "
        "5-95 % band excluding 0; PRCC significant at 1 %): yes, NO, or — (one has no "
        "clear sign).")

__all__ = ["read", "widths", "table", "moving", "figure", "CAPTION", "NOTE", "LOCAL_CLEAR",
           "PRCC_LEVEL"]
