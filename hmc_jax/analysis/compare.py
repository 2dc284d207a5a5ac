"""``hmc-jax compare DIR_A DIR_B``: two campaigns' statistics side by side.

Paired when both ran the same draws (same draw indices and the same values of every
dispersed parameter: an ablation pair, or ``cached`` against ``every_step`` on one
study): pass rates by McNemar's exact test (``scipy.stats.binomtest`` on the discordant
draws), metrics by the Wilcoxon signed-rank test. Otherwise independent samples: Fisher's
exact test and the Mann-Whitney U test. Differences are B − A; "significant" means
p < 0.05 (two-sided), per line, without a multiplicity correction (the number of lines is
printed beside it).

What differs between the two campaigns is listed (``differences``): the keys of the two
studies (``dataclasses.asdict`` trees, dotted), the campaign identity (seed, sampler,
draws, LMI policy, study hash) and the requirement definitions. Different studies under
the same requirements are an ordinary comparison (an ablation pair); a requirement defined
in one campaign only, or with another bound, unit or definition, is not compared (its
pass rates are no answer to the same question): it is listed under ``not_comparable``
with the reason, with the requirement ``all`` and the metrics whose definition differs,
``comparable`` is false and ``warnings`` says so, one line each.

The LMI path each campaign's rows ran in (``lmi_kernel``: the C++ CPU kernel or pure
JAX) is read from the rows: where the two differ, a warning says so (not a refusal: the
two paths agree to rounding per step, but a closed loop's discrete decisions can amplify
that, so part of a paired difference may be the path's). Folders written before the
column existed are "unknown" and draw no warning.

The output folder (``compare.json``, strict JSON, and ``compare.md``) is written whole
(:func:`hmc_jax.files.replace_folder`), or not at all.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ..campaign.folder import UNKNOWN_KERNEL, kernel_labels
from ..models.channels import MODEL_PARAMS
from ..study.requirements import requirements
from . import statistics as analysis
from .tables import markdown_table
from ..files import check_replaceable, json_ready, replace_folder, write_json, write_text

ALPHA = 0.05
#: the files of a compare folder (an existing folder holding only these may be replaced)
COMPARE_FILES = ("compare.json", "compare.md")
#: the campaign identity keys (manifest.json) compared besides the study
IDENTITY_KEYS = ("study_name", "study_sha256", "draws", "seed", "sampler", "resolve")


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
    both (p = 1 when every difference is 0, NaN when no pair is finite), else
    Mann-Whitney U on the finite values (NaN when a side has none)."""
    if paired:
        ok = np.isfinite(x) & np.isfinite(y)
        xm, ym = x[ok], y[ok]
        p = (float("nan") if not len(xm) else
             float(stats.wilcoxon(xm, ym).pvalue) if np.any(xm != ym) else 1.0)
        return xm, ym, "Wilcoxon signed-rank", p
    xm, ym = x[np.isfinite(x)], y[np.isfinite(y)]
    p = float(stats.mannwhitneyu(xm, ym).pvalue) if len(xm) and len(ym) else float("nan")
    return xm, ym, "Mann-Whitney U", p


def _flatten(tree, prefix: str = "") -> dict:
    """``{dotted key: leaf}`` of a nested dict (lists and tuples are leaves)."""
    if not isinstance(tree, dict) or not tree:
        return {prefix.rstrip("."): tree}
    out = {}
    for k, v in tree.items():
        out.update(_flatten(v, f"{prefix}{k}."))
    return out


def study_differences(sa, sb) -> list[dict]:
    """``{"what": "study", "key", "a", "b"}`` for every dotted key of the two studies'
    ``dataclasses.asdict`` trees whose values differ (None: the key is absent there)."""
    fa, fb = _flatten(dataclasses.asdict(sa)), _flatten(dataclasses.asdict(sb))
    return [{"what": "study", "key": k, "a": fa.get(k), "b": fb.get(k)}
            for k in list(fa) + [k for k in fb if k not in fa] if fa.get(k) != fb.get(k)]


def _requirement_defs(study) -> dict[str, dict]:
    return {r.name: {"column": r.column, "bound": r.bound, "unit": r.unit,
                     "definition": r.text} for r in requirements(study)}


def _metric_defs(study) -> dict[str, dict]:
    """What each requirement metric measures (not its bound): column, unit, quantity and,
    for a metric taken after settling, the settling time."""
    return {r.column: {"unit": r.unit, "quantity": r.quantity,
                       "after_s": study.sim.settle_s if r.after_settle else None}
            for r in requirements(study)}


def _not_same(a: dict | None, b: dict | None) -> str | None:
    """Why two definitions differ, or None if they are the same."""
    if a is None or b is None:
        return f"defined in campaign {'B' if a is None else 'A'} only"
    keys = [k for k in a if a[k] != b.get(k)]
    return "; ".join(f"{k} {a[k]!r} in A, {b.get(k)!r} in B" for k in keys) or None


def kernel_difference(labels_a: list[str], labels_b: list[str]) -> str | None:
    """The warning when campaigns A and B ran in different LMI paths (their rows'
    :func:`hmc_jax.campaign.folder.kernel_labels`); None when they are the same or
    either side's path is unknown."""
    ka = [x for x in labels_a if x != UNKNOWN_KERNEL]
    kb = [x for x in labels_b if x != UNKNOWN_KERNEL]
    if not ka or not kb or ka == kb:
        return None
    return (f"the LMI path differs: A ran {', '.join(ka)}, B ran {', '.join(kb)} (the C++ "
            "CPU kernel and pure JAX agree to rounding per step, which closed-loop "
            "decisions can amplify: part of a difference between A and B may be the "
            "path's)")


def compare(dir_a: str | Path, dir_b: str | Path) -> dict:
    """The comparison, JSON-ready (``requirements`` and ``metrics`` lists, what differs
    and what is not comparable: module docstring)."""
    da, sa, ma = analysis.load_campaign(dir_a)
    db, sb, mb = analysis.load_campaign(dir_b)
    ia, ib = ma.get("identity", {}) or {}, mb.get("identity", {}) or {}
    diffs = [{"what": "campaign", "key": k, "a": ia.get(k), "b": ib.get(k)}
             for k in IDENTITY_KEYS if ia.get(k) != ib.get(k)]
    la, lb = kernel_labels(da), kernel_labels(db)
    if la != lb:
        diffs.append({"what": "campaign", "key": "lmi_kernel", "a": la, "b": lb})
    key_a, key_b = ((m.get("lmi_kernel") or {}).get("key") for m in (ma, mb))
    if la == lb and key_a and key_b and key_a != key_b:  # the same path, another build
        diffs.append({"what": "campaign", "key": "lmi_kernel.key", "a": key_a, "b": key_b})
    diffs += study_differences(sa, sb)
    ra, rb = _requirement_defs(sa), _requirement_defs(sb)
    not_comparable = []
    for name in list(ra) + [n for n in rb if n not in ra]:
        why = _not_same(ra.get(name), rb.get(name))
        if why:
            diffs.append({"what": "requirement", "key": name, "a": ra.get(name),
                          "b": rb.get(name)})
            not_comparable.append({"kind": "requirement", "name": name, "reason": why})
    if not_comparable:
        not_comparable.append({"kind": "requirement", "name": "all",
                               "reason": "the two campaigns' requirement sets differ"})
    skip = {n["name"] for n in not_comparable}
    pa, pb = analysis.dispersed_columns(da, sa), analysis.dispersed_columns(db, sb)
    paired = _paired(da, db, pa, pb)
    da, db = da.sort_values("draw", ignore_index=True), db.sort_values("draw", ignore_index=True)
    fa, fb = analysis.requirement_flags(da, sa), analysis.requirement_flags(db, sb)
    for n in not_comparable:  # each side's own pass rate, without a test or a difference
        n["pass_rate_a"] = float(fa[n["name"]].mean()) if n["name"] in fa else None
        n["pass_rate_b"] = float(fb[n["name"]].mean()) if n["name"] in fb else None
    reqs = []
    for name in [c for c in fa.columns if c in fb.columns and c not in skip]:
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
    mda, mdb = _metric_defs(sa), _metric_defs(sb)
    cols = []
    for c in list(mda) + [c for c in mdb if c not in mda]:
        why = _not_same(mda.get(c), mdb.get(c))
        if why:
            not_comparable.append({"kind": "metric", "name": c, "reason": why})
        else:
            cols.append(c)
    cols += ["lmi_resolves", "lmi_fallback_steps", "lmi_uncertified_steps"]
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
    warnings = [f"{n['kind']} {n['name']} not compared: {n['reason']}" for n in not_comparable]
    path_note = kernel_difference(la, lb)
    if path_note:
        warnings.append(path_note)
    return {"a": str(dir_a), "b": str(dir_b), "study_a": sa.study.name, "study_b": sb.study.name,
            "lmi_kernel": {"a": la, "b": lb, "differs": path_note is not None},
            "comparable": not any(n["kind"] == "requirement" for n in not_comparable),
            "differences": diffs, "not_comparable": not_comparable, "warnings": warnings,
            "paired": paired, "draws_a": len(da), "draws_b": len(db), "alpha": ALPHA,
            "lines_tested": len(reqs) + len(mets) + len(ident), "requirements": reqs,
            "metrics": mets, "identification": ident}


def _cell(v) -> str:
    """A difference's value as text for its Markdown cell."""
    return v if isinstance(v, str) else json.dumps(json_ready(v), ensure_ascii=False)


def _table_or(rows: list[dict], drop=(), none: str = "(none)") -> str:
    if not rows:
        return none
    return markdown_table(pd.DataFrame(rows).drop(columns=list(drop), errors="ignore"))


def write_compare(dir_a, dir_b, out: str | Path | None = None) -> dict[str, Path]:
    """Write ``compare.json`` and ``compare.md`` into the folder ``out`` (default
    DIR_B/compare), both at once; return their paths."""
    out = check_replaceable(out if out is not None else Path(dir_b) / "compare",
                    "--out" if out is not None else "--out (default DIR_B/compare)",
                    COMPARE_FILES)
    res = compare(dir_a, dir_b)
    head = []
    if not res["comparable"]:
        head = ["**Not comparable as a whole: the two campaigns' requirement sets differ. "
                "Not compared:**", ""] + [f"- {w}" for w in res["warnings"]] + [""]
    elif res["warnings"]:
        head = [f"- {w}" for w in res["warnings"]] + [""]
    diffs = [{"what": d["what"], "key": d["key"], "a": _cell(d["a"]), "b": _cell(d["b"])}
             for d in res["differences"]]
    md = [f"# {res['study_a']} (A) against {res['study_b']} (B)", ""] + head + [
          f"{'Paired (the same draws)' if res['paired'] else 'Independent samples'}; "
          f"differences B − A; significant: p < {ALPHA} two-sided, "
          f"{res['lines_tested']} lines, no multiplicity correction.", "",
          "## What differs between A and B", "",
          _table_or(diffs, none="(nothing: the same study and campaign identity)"), "",
          "## Requirements", "", _table_or(res["requirements"], drop=("ci_a", "ci_b")), "",
          "## Metrics", "", _table_or(res["metrics"]), "",
          "## Not compared", "", _table_or(res["not_comparable"]), "",
          "## Characteristic model: |model − true| at the end of the run (what_a, what_b: "
          "identified or the held prior)", "",
          _table_or(res["identification"]), ""]
    paths = {"json": out / "compare.json", "md": out / "compare.md"}

    def fill(tmp: Path):
        write_json(tmp / "compare.json", res)
        write_text(tmp / "compare.md", "\n".join(md))

    replace_folder(out, fill)  # the compare folder appears whole, or not at all
    return paths
