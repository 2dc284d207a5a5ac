"""``hmc-jax compare DIR_A DIR_B``: two campaigns' statistics side by side.

Paired when both ran the same draws (same draw indices and the same values of every
dispersed parameter: an ablation pair, or ``cached`` against ``every_step`` on one
study): pass rates by McNemar's exact test (``scipy.stats.binomtest`` on the discordant
draws), metrics by the Wilcoxon signed-rank test. Otherwise independent samples: Fisher's
exact test and the Mann-Whitney U test. Differences are B − A; "significant" means
p < 0.05 (two-sided), per line, without a multiplicity correction (the number of lines is
printed beside it).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ..models.channels import MODEL_PARAMS
from . import statistics as analysis
from .tables import markdown_table
from ..files import write_json, write_text

ALPHA = 0.05


def _paired(a: pd.DataFrame, b: pd.DataFrame, params_a, params_b) -> bool:
    if len(a) != len(b) or set(params_a) != set(params_b):
        return False
    a, b = a.sort_values("draw"), b.sort_values("draw")
    if not np.array_equal(a["draw"].to_numpy(), b["draw"].to_numpy()):
        return False
    return all(np.allclose(a[p].to_numpy(float), b[p].to_numpy(float), rtol=0, atol=0)
               for p in params_a)


def _location_test(x, y, paired: bool):
    """``(x used, y used, test name, p)``: Wilcoxon signed-rank on the pairs finite in
    both (p = 1 when every difference is 0), else Mann-Whitney U on the finite values."""
    if paired:
        ok = np.isfinite(x) & np.isfinite(y)
        xm, ym = x[ok], y[ok]
        p = float(stats.wilcoxon(xm, ym).pvalue) if np.any(xm != ym) else 1.0
        return xm, ym, "Wilcoxon signed-rank", p
    xm, ym = x[np.isfinite(x)], y[np.isfinite(y)]
    p = float(stats.mannwhitneyu(xm, ym).pvalue) if len(xm) and len(ym) else float("nan")
    return xm, ym, "Mann-Whitney U", p


def compare(dir_a: str | Path, dir_b: str | Path) -> dict:
    """The comparison, JSON-ready (``requirements`` and ``metrics`` lists)."""
    da, sa, ma = analysis.load_campaign(dir_a)
    db, sb, mb = analysis.load_campaign(dir_b)
    pa, pb = analysis.dispersed_columns(da, sa), analysis.dispersed_columns(db, sb)
    paired = _paired(da, db, pa, pb)
    da, db = da.sort_values("draw", ignore_index=True), db.sort_values("draw", ignore_index=True)
    fa, fb = analysis.requirement_flags(da, sa), analysis.requirement_flags(db, sb)
    reqs = []
    for name in [c for c in fa.columns if c in fb.columns]:
        x, y = fa[name].to_numpy(), fb[name].to_numpy()
        ka, kb = int(x.sum()), int(y.sum())
        if paired:
            b01, b10 = int(np.sum(~x & y)), int(np.sum(x & ~y))
            p = 1.0 if b01 + b10 == 0 else float(stats.binomtest(b01, b01 + b10, 0.5).pvalue)
            test = f"McNemar exact ({b10} A-only, {b01} B-only passes)"
        else:
            table = [[ka, len(x) - ka], [kb, len(y) - kb]]
            p = float(stats.fisher_exact(table).pvalue)
            test = "Fisher exact"
        lo_a, hi_a = analysis.clopper_pearson(ka, len(x))
        lo_b, hi_b = analysis.clopper_pearson(kb, len(y))
        reqs.append({"requirement": name, "pass_rate_a": ka / len(x), "ci_a": [lo_a, hi_a],
                     "pass_rate_b": kb / len(y), "ci_b": [lo_b, hi_b],
                     "difference": kb / len(y) - ka / len(x), "test": test, "p_value": p,
                     "significant": bool(p < ALPHA)})
    mets = []
    cols = [c for c in analysis.metric_columns(da, sa) if c in db.columns] + \
        [c for c in ("lmi_resolves", "lmi_fallback_steps", "lmi_uncertified_steps")]
    for c in cols:
        xm, ym, test, p = _location_test(da[c].to_numpy(float), db[c].to_numpy(float), paired)
        mets.append({"metric": c, "median_a": float(np.median(xm)) if len(xm) else None,
                     "median_b": float(np.median(ym)) if len(ym) else None,
                     "p90_a": float(np.percentile(xm, 90)) if len(xm) else None,
                     "p90_b": float(np.percentile(ym, 90)) if len(ym) else None,
                     "test": test, "p_value": p, "significant": bool(p < ALPHA)})
    # identification accuracy side by side: |θ̂ − θ| of (f1, f2, g) per channel (the
    # prior's mismatch, not an identification error, where a study holds them)
    ident = []
    for ch in [c for c in sa.channels if c in sb.channels]:
        for p_ in MODEL_PARAMS:
            h, t = f"{ch}_{p_}_hat", f"{ch}_{p_}_true"
            if not all(c in d.columns for d in (da, db) for c in (h, t)):
                continue
            ea, eb = (np.abs(d[h] - d[t]).to_numpy(float) for d in (da, db))
            _, _, test, pv = _location_test(ea, eb, paired)
            ident.append({"channel": ch, "parameter": p_,
                          "what_a": analysis.model_error_label(sa),
                          "what_b": analysis.model_error_label(sb),
                          "abs_error_median_a": float(np.nanmedian(ea)),
                          "abs_error_median_b": float(np.nanmedian(eb)), "test": test,
                          "p_value": pv, "significant": bool(pv < ALPHA)})
    return {"a": str(dir_a), "b": str(dir_b), "study_a": sa.study.name, "study_b": sb.study.name,
            "paired": paired, "draws_a": len(da), "draws_b": len(db), "alpha": ALPHA,
            "lines_tested": len(reqs) + len(mets) + len(ident), "requirements": reqs,
            "metrics": mets, "identification": ident}


def write_compare(dir_a, dir_b, out: str | Path | None = None) -> dict[str, Path]:
    """Write ``compare.json`` and ``compare.md`` (default folder: DIR_B/compare)."""
    res = compare(dir_a, dir_b)
    out = Path(out) if out is not None else Path(dir_b) / "compare"
    out.mkdir(parents=True, exist_ok=True)
    req = pd.DataFrame(res["requirements"])
    met = pd.DataFrame(res["metrics"])
    md = [f"# {res['study_a']} (A) against {res['study_b']} (B)", "",
          f"{'Paired (the same draws)' if res['paired'] else 'Independent samples'}; "
          f"differences B − A; significant: p < {ALPHA} two-sided, "
          f"{res['lines_tested']} lines, no multiplicity correction.", "",
          "## Requirements", "", markdown_table(req.drop(columns=["ci_a", "ci_b"])), "",
          "## Metrics", "", markdown_table(met), "",
          "## Characteristic model: |model − true| at the end of the run (what_a, what_b: "
          "identified or the held prior)", "",
          (markdown_table(pd.DataFrame(res["identification"])) if res["identification"]
           else "(none)"),
          ""]
    paths = {"json": out / "compare.json", "md": out / "compare.md"}
    write_json(paths["json"], res)
    write_text(paths["md"], "\n".join(md))
    return paths
