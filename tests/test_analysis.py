"""Campaign statistics (hmc_jax.analysis.statistics) against closed forms and scipy.

References: the Clopper-Pearson limits as beta quantiles (Clopper & Pearson 1934:
lower = Beta(α/2; k, n−k+1), upper = Beta(1−α/2; k+1, n−k)) and their k = 0, k = n
closed forms; the 95 %/95 % zero-failure sample size 59 (Wilks 1941); the partial
correlation of three variables from the pairwise correlations,
r_xy·z = (r_xy − r_xz r_yz)/√((1 − r_xz²)(1 − r_yz²)), applied to ranks.
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from hmc_jax.analysis import statistics as analysis
from hmc_jax.study import load
from pathlib import Path

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (497, 1000), (1, 59)])
def test_clopper_pearson_equals_beta_quantiles(k, n):
    lo, hi = analysis.clopper_pearson(k, n)
    ref_lo = 0.0 if k == 0 else stats.beta.ppf(0.025, k, n - k + 1)
    ref_hi = 1.0 if k == n else stats.beta.ppf(0.975, k + 1, n - k)
    assert lo == pytest.approx(ref_lo, abs=1e-12)
    assert hi == pytest.approx(ref_hi, abs=1e-12)
    if k == 0:
        assert hi == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-10)
    if k == n:
        assert lo == pytest.approx(0.025 ** (1 / n), rel=1e-10)


def test_zero_failures_rule_and_sample_size():
    for n in (10, 59, 300, 1000):
        assert analysis.failure_upper_bound(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-10)
    assert analysis.zero_failure_draws(0.95, 0.95) == 59
    assert analysis.zero_failure_draws(0.99, 0.95) == 299
    assert analysis.failure_upper_bound(0, 59) <= 0.05 < analysis.failure_upper_bound(0, 58)
    # one-sided 95 % bound = upper end of the two-sided 90 % exact interval
    hi90 = stats.binomtest(7, 200).proportion_ci(0.90, "exact").high
    assert analysis.failure_upper_bound(7, 200) == pytest.approx(hi90, rel=1e-10)
    with pytest.raises(analysis.AnalysisError, match="reliability"):
        analysis.zero_failure_draws(1.5, 0.95)


def test_tolerance_bound_is_the_wilks_order_statistic():
    rng = np.random.default_rng(0)
    x = rng.normal(size=59)
    assert analysis.tolerance_bound(x, 0.95) == pytest.approx(x.max())  # Wilks: max of 59
    assert analysis.tolerance_bound(x[:58], 0.95) is None
    # coverage by simulation: the bound exceeds the true 90 % quantile in ≥ 95 % of trials
    q = stats.norm.ppf(0.90)
    hits = [analysis.tolerance_bound(rng.normal(size=100), 0.90) >= q for _ in range(2000)]
    assert np.mean(hits) >= 0.94


def test_prcc_matches_the_three_variable_formula():
    rng = np.random.default_rng(1)
    n = 500
    x = rng.normal(size=n)
    z = 0.8 * x + 0.6 * rng.normal(size=n)   # correlated with x
    y = np.exp(x) + 0.3 * rng.normal(size=n)  # monotone in x, not in z given x
    got = analysis.prcc(np.column_stack([x, z]), y)
    rx, rz, ry = (stats.rankdata(v) for v in (x, z, y))
    r = np.corrcoef([rx, rz, ry])
    ref_x = (r[0, 2] - r[0, 1] * r[1, 2]) / np.sqrt((1 - r[0, 1] ** 2) * (1 - r[1, 2] ** 2))
    ref_z = (r[1, 2] - r[0, 1] * r[0, 2]) / np.sqrt((1 - r[0, 1] ** 2) * (1 - r[0, 2] ** 2))
    assert got[0] == pytest.approx(ref_x, abs=1e-10)
    assert got[1] == pytest.approx(ref_z, abs=1e-10)
    assert got[0] > 0.75 and abs(got[1]) < 0.15     # z's Spearman is large, its PRCC is not
    assert stats.spearmanr(z, y)[0] > 0.5


def _table(n=40, seed=0):
    rng = np.random.default_rng(seed)
    kye = rng.uniform(22.79, 25.32, n)
    df = pd.DataFrame({"draw": np.arange(n), "seed": 7, "kye": kye, "status": "ok"})
    df["alpha_err_deg"] = 0.2 + 0.1 * (25.32 - kye)       # > 0.5 for kye < 22.32: none
    df.loc[:4, "alpha_err_deg"] = 0.8                     # 5 planted failures
    df["phi_err_deg"] = 0.01
    df["beta_max_deg"] = df["beta_max_after_settle_deg"] = 0.02
    df["max_abs_alpha_deg"] = 5.0
    for s in ("de", "da", "dr"):
        df[f"max_abs_{s}_deg"] = 10.0
    for w in ("wx", "wy", "wz"):
        df[f"max_abs_{w}_deg_s"] = 20.0
    df.loc[5, "status"] = "diverged"                      # fails every requirement
    df["passed"] = False
    for c in ("lmi_resolves", "lmi_fallback_steps", "lmi_uncertified_steps"):
        df[c] = 1
    return df


def test_requirement_table_counts_planted_failures():
    st = load(TINY)
    df = _table()
    tab = analysis.requirement_table(df, st).set_index("requirement")
    assert tab.loc["alpha_tracking", "passed"] == 40 - 6
    assert tab.loc["phi_tracking", "passed"] == 39 and tab.loc["input_de", "passed"] == 39
    assert tab.loc["all", "passed"] == 34
    lo, hi = analysis.clopper_pearson(34, 40)
    assert tab.loc["all", "ci_low"] == pytest.approx(lo) and tab.loc["all", "ci_high"] == pytest.approx(hi)
    worst = analysis.worst_draws(df, st, "DIR", k=3)
    w = worst[worst.requirement == "alpha_tracking"]
    assert set(w["draw"]) <= {0, 1, 2, 3, 4} and w["replay"].iloc[0].startswith("hmc-jax replay DIR --draw ")


def test_bad_folders_and_tables(tmp_path):
    with pytest.raises(analysis.AnalysisError, match="not found"):
        analysis.load_campaign(tmp_path / "nope")
    with pytest.raises(analysis.AnalysisError, match="not a campaign folder"):
        analysis.load_campaign(tmp_path)
    (tmp_path / "study.toml").write_text(TINY.read_text())
    (tmp_path / "chunks").mkdir()
    (tmp_path / "manifest.json").write_text(json.dumps(
        {"identity": _identity(tmp_path / "study.toml", 6), "status": "running"}))
    _table().iloc[:2].to_parquet(tmp_path / "chunks" / "draws-000000-000001.parquet")
    with pytest.raises(analysis.AnalysisError, match="incomplete: 2 of 6 draws"):
        analysis.load_campaign(tmp_path)
    with pytest.raises(analysis.AnalysisError, match=r"missing columns \['passed'\]"):
        analysis.check_table(_table().drop(columns=["passed"]))
    with pytest.raises(analysis.AnalysisError, match="rows, the manifest says"):
        analysis.check_table(_table(), 41)


def test_saltelli_design_and_sobol_indices_reproduce_ishigami():
    """The 'saltelli' sampler's unit points and analysis.sobol_indices on the Ishigami
    function (a = 7, b = 0.1; Ishigami & Homma 1990; analytic indices from Sobol' &
    Levitan 1999: S1 = 0.3139, 0.4424, 0; ST = 0.5576, 0.4424, 0.2437)."""
    from hmc_jax.campaign import sampling as _sampling
    d, N = 3, 4096
    u = _sampling.unit_points("saltelli", 3, np.arange(N * (d + 2)), ("a", "b", "c"),
                              N * (d + 2))
    x = -np.pi + 2 * np.pi * u
    y = np.sin(x[:, 0]) + 7 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])
    df = pd.DataFrame({"draw": np.arange(len(y)), "x1": x[:, 0], "x2": x[:, 1],
                       "x3": x[:, 2], "y": y})
    si = analysis.sobol_indices(df.sample(frac=1.0, random_state=0), ["x1", "x2", "x3"],
                                ["y"], seed=0).set_index("parameter")
    np.testing.assert_allclose(si["S1"], [0.3139, 0.4424, 0.0], atol=0.03)
    np.testing.assert_allclose(si["ST"], [0.5576, 0.4424, 0.2437], atol=0.03)
    with pytest.raises(ValueError, match="multiple of d . 2 = 5"):
        _sampling.saltelli_base(3, 1001)


def _identity(study_file, n):
    """The identity the campaign command writes (the stored study's hash included)."""
    from hmc_jax.campaign.folder import identity
    from hmc_jax.study import load
    return identity(load(study_file), n, 7, "mc", "every_step", 2)


def _folder(tmp_path, name, df, n):
    d = tmp_path / name
    d.mkdir()
    (d / "study.toml").write_text(TINY.read_text())
    (d / "manifest.json").write_text(json.dumps({"identity": _identity(d / "study.toml", n),
                                                 "status": "complete"}))
    df.to_parquet(d / "draws.parquet")
    return d


def test_compare_finds_a_planted_difference_and_only_it(tmp_path, capsys):
    """B = A with 40 of 200 draws pushed past the α tracking bound: paired McNemar
    finds it (p = 2·0.5⁴⁰), the untouched requirements show no difference."""
    from hmc_jax.cli import main
    from hmc_jax.analysis.compare import compare
    a = _table(200, seed=3)
    b = a.copy()
    b.loc[100:139, "alpha_err_deg"] = 0.9
    da, db = _folder(tmp_path, "a", a, 200), _folder(tmp_path, "b", b, 200)
    res = compare(da, db)
    assert res["paired"]
    req = {r["requirement"]: r for r in res["requirements"]}
    assert req["alpha_tracking"]["significant"] and req["all"]["significant"]
    assert req["alpha_tracking"]["p_value"] == pytest.approx(2 * 0.5 ** 40, rel=1e-9)
    assert req["alpha_tracking"]["difference"] == pytest.approx(-40 / 200)
    assert not req["phi_tracking"]["significant"] and req["phi_tracking"]["p_value"] == 1.0
    met = {m["metric"]: m for m in res["metrics"]}
    assert met["alpha_err_deg"]["significant"] and not met["max_abs_de_deg"]["significant"]
    # unpaired: another draw set (values differ) -> Fisher's exact test
    c = b.copy()
    c["kye"] = c["kye"] + 0.01
    res2 = compare(da, _folder(tmp_path, "c", c, 200))
    assert not res2["paired"] and res2["requirements"][0]["test"] == "Fisher exact"
    ref = stats.fisher_exact([[194, 6], [154, 46]]).pvalue
    assert {r["requirement"]: r for r in res2["requirements"]}["alpha_tracking"]["p_value"] == \
        pytest.approx(ref)
    assert main(["compare", str(da), str(db), "--out", str(tmp_path / "cmp")]) == 0
    assert (tmp_path / "cmp" / "compare.md").exists()


def test_summary_of_a_saltelli_campaign_has_sobol_indices(tmp_path):
    """summary() on a 'saltelli' folder: the table's rows are the design's, the output
    is additive in the ranks of kye (S1 = ST = 1 analytically) and ignores kyy, kxx."""
    from hmc_jax.campaign import sampling as _sampling
    st = load(TINY)
    names = tuple(n for n, d in st.dispersions.items() if d.dist != "fixed")
    N, d = 512, len(names)
    u = _sampling.unit_points("saltelli", 0, np.arange(N * (d + 2)), names, N * (d + 2))
    df = _table(N * (d + 2))
    for j, n in enumerate(names):
        df[n] = u[:, j]
    df["alpha_err_deg"] = 0.1 + 0.2 * df["kye"]
    df["status"] = "ok"
    folder = _folder(tmp_path, "salt", df, len(df))
    man = json.loads((folder / "manifest.json").read_text())
    man["identity"]["sampler"] = "saltelli"
    (folder / "manifest.json").write_text(json.dumps(man))
    summ = analysis.summary(folder)
    si = {(r["output"], r["parameter"]): r for r in summ["sobol"] if r.get("parameter")}
    assert si[("alpha_err_deg", "kye")]["S1"] == pytest.approx(1.0, abs=0.05)
    assert si[("alpha_err_deg", "kye")]["ST"] == pytest.approx(1.0, abs=0.05)
    assert abs(si[("alpha_err_deg", "kyy")]["ST"]) < 0.02


def test_identification_labels_a_held_prior_as_its_mismatch():
    """mc_tiny holds f1, f2, g at the prior (identifier.estimate = "disturbance"): the
    table's rows are the prior's mismatch with the true model, not an identification
    error; with estimate = "all" they are the identification error."""
    import dataclasses
    st = load(TINY)
    assert st.identifier.estimate == "disturbance"
    df = _table(10)
    for ch in st.channels:
        for p, v in (("f1", 2.0), ("f2", -1.0), ("g", 2.4e-3)):
            df[f"{ch}_{p}_hat"], df[f"{ch}_{p}_true"] = v, 1.01 * v
    tab = analysis.identification(df, st)
    assert len(tab) == 9 and set(tab["what"]) == {"prior (held, not identified) − true"}
    assert tab["rel_error_median"].to_numpy() == pytest.approx(0.01 / 1.01)
    ident_all = dataclasses.replace(st.identifier, estimate="all")
    tab = analysis.identification(df, dataclasses.replace(st, identifier=ident_all))
    assert set(tab["what"]) == {"identified − true"}
    none = dataclasses.replace(st.identifier, estimate="none")
    tab = analysis.identification(df, dataclasses.replace(st, identifier=none))
    assert set(tab["what"]) == {"prior (held, not identified) − true"}


def test_single_run_identification_figure_names_a_held_prior(tmp_path, monkeypatch):
    """The identification figure of a run that holds f1, f2, g labels the curve as the
    prior, not as an identified value (the same label as the report's tables)."""
    import dataclasses
    from hmc_jax.analysis import plots
    st = load(TINY)
    labels = []
    real_plot = plots.plt.Axes.plot

    def spy(ax, *args, **kw):
        labels.append(kw.get("label"))
        return real_plot(ax, *args, **kw)

    monkeypatch.setattr(plots.plt.Axes, "plot", spy)
    n = 20
    traj = pd.DataFrame({"t_s": np.arange(n) * 0.01})
    for c in ("alpha", "beta", "phi"):
        traj[f"{c}_deg"] = traj[f"{c}_cmd_deg"] = 0.0
    for s in ("da", "de", "dr"):
        traj[f"{s}_deg"] = traj[f"{s}_cmd_deg"] = 0.0
    for w in ("wx", "wy", "wz"):
        traj[f"{w}_deg_s"] = 0.0
    for ch in st.channels:
        for p in ("f1", "f2", "g"):
            traj[f"{ch}_{p}_hat"] = traj[f"{ch}_{p}_true"] = 1.0
    plots.write_figures(traj, st, tmp_path)
    assert "prior (held, not identified)" in labels and "identified" not in labels
    labels.clear()
    ident_all = dataclasses.replace(st.identifier, estimate="all")
    plots.write_figures(traj, dataclasses.replace(st, identifier=ident_all), tmp_path)
    assert "identified" in labels and "prior (held, not identified)" not in labels
