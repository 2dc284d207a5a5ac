"""``hmc-jax rare --method form`` (robust.rare_form): FORM by improved HL-RF on the
margin's forward-mode derivatives, then importance sampling at the design point, on
tests/data/rare_tiny.toml (p_f of order 1e-2: the commanded elevator passes its 30°
bound when alpha(0) is about 2.3 standard deviations high, the study's own comment);
the chain rule from standard normal and search coordinates to the dispersed values
against central differences of the draw table; bad input.

One derivative program (batch 4, HL-RF's line search) and one plain program (batch 50,
the importance sampling batch) are compiled for the whole module.
"""
from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hmc_jax.analysis.report import write_report
from hmc_jax.campaign.draws import table_of_points
from hmc_jax.cli import main
from hmc_jax.study import load, loads, read_text
from hmc_jax.robust.space import Space

DATA = Path(__file__).parent / "data"
TINY_RARE = DATA / "rare_tiny.toml"
BATCH = 50  # rare_tiny's chunk: the importance sampling batch
FORM_ARGS = ["--method", "form", "--per-level", str(BATCH), "--target-cov", "0.5", "--quiet"]


# --- the chain rule d value / d coordinate --------------------------------------------

def _three_kinds() -> object:
    """rare_tiny with a normal, a uniform and its truncnormal dispersion."""
    text = read_text(TINY_RARE).replace(
        'disturbance_pitch_rad_s2 = { dist = "uniform", lo = 0.5, hi = 1.5 }',
        'disturbance_pitch_rad_s2 = { dist = "normal", mean = 1.0, std = 0.2 }\n'
        'disturbance_frequency_rad_s = { dist = "uniform", lo = 0.1, hi = 0.3 }')
    st = loads(text)
    assert sorted(Space.of(st).dists) == ["normal", "truncnormal", "uniform"]
    return st


def _central(study, space, to_unit, x, h):
    """Central differences of the draw table's values in each coordinate (diagonal)."""
    def values(y):
        return table_of_points(study, to_unit(y), np.arange(len(y)))[list(space.names)] \
            .to_numpy(float)
    return np.stack([(values(x + h * e) - values(x - h * e))[:, j] / (2 * h)
                     for j, e in enumerate(np.eye(space.d))], axis=1)


def test_normal_derivative_matches_differences_of_the_draw_table():
    """dp/dz at standard normal points (u = Φ(z)) against central differences of
    table_of_points (the samplers' inverse CDFs), out to |z| = 4: relative 1e-6."""
    st = _three_kinds()
    sp = Space.of(st)
    z = np.random.default_rng(3).uniform(-4.0, 4.0, (40, sp.d))
    fd = _central(st, sp, sp.from_normal, z, 1e-5)
    assert np.all(fd > 0)
    np.testing.assert_allclose(sp.normal_derivative(z), fd, rtol=1e-6)


def test_search_derivative_matches_differences_of_the_draw_table():
    """dp/dy in the search box against central differences, |y| ≤ 3 for the normal
    coordinates (farther out Φ(y) rounds: the differences, not the map, lose digits)."""
    st = _three_kinds()
    sp = Space.of(st)
    lo, hi = sp.search_bounds()
    lo, hi = np.maximum(lo, -3.0), np.minimum(hi, 3.0)
    y = lo + (hi - lo) * np.random.default_rng(4).uniform(0.01, 0.99, (40, sp.d))
    fd = _central(st, sp, sp.from_search, y, 1e-5)
    np.testing.assert_allclose(sp.search_derivative(y), fd, rtol=1e-6)


# --- the limit state's gradient, and a start nothing moves -------------------------------

def _derivatives(column):
    """Two synthetic rows of rare_tiny (4 requirements, 2 coefficients): an ok one held
    by input_de, a diverged one."""
    from hmc_jax.robust.derivatives import Differentiator
    diff = Differentiator(load(TINY_RARE), 11, 4, column, flag="--method form")
    rows = pd.DataFrame({"status": ["ok", "diverged"], "margin": [0.2, -np.inf],
                         "margin_requirement": ["input_de", "status"],
                         "margin_alpha_tracking": [0.5, -np.inf],
                         "margin_input_de": [0.2, -np.inf]})
    J = np.arange(16.0).reshape(2, 4, 2)
    J[1] = np.nan
    return diff, rows, J


def test_the_gradient_is_the_active_requirement_s():
    diff, rows, J = _derivatives("margin")
    assert diff.requirements == ("alpha_tracking", "input_de", "rate_wy", "alpha_bound")
    g, grad = diff.limit_state(rows, J)
    assert g[0] == 0.2 and g[1] == -np.inf
    np.testing.assert_array_equal(grad[0], J[0, 1])  # input_de's row
    assert np.isnan(grad[1]).all()
    diff, rows, J = _derivatives("margin_alpha_tracking")
    g, grad = diff.limit_state(rows, J)
    assert g[0] == 0.5
    np.testing.assert_array_equal(grad[0], J[0, 0])


def test_a_start_no_coefficient_moves_is_refused_naming_the_requirement():
    from hmc_jax.errors import CampaignError
    from hmc_jax.robust.derivatives import Derivatives, check_moves
    diff, rows, J = _derivatives("margin")
    J[0, 1] = 0.0   # input_de, which holds the margin, moves with nothing
    J[0, 3] = 0.0
    g, grad = diff.limit_state(rows, J)
    d = Derivatives(rows, g, grad, J, "margin", diff.requirements)
    with pytest.raises(CampaignError, match=r"--method form: at z = 0 the margin \(0.2\) "
                       r"is held by requirement 'input_de'.*--requirement NAME.*: "
                       r"alpha_tracking, rate_wy$"):
        check_moves(d, 0, "--method form", "z = 0")
    check_moves(d, 1, "--method form", "z = 0")  # not ok: no gradient, not refused here
    J[0, 1] = 1e-30  # moved, however little
    d = Derivatives(rows, *diff.limit_state(rows, J), J, "margin", diff.requirements)
    check_moves(d, 0, "--method form", "z = 0")


# --- end to end --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def form_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("form") / "rare-form"
    assert main(["rare", str(TINY_RARE), *FORM_ARGS, "--out", str(out)]) == 0
    return out


def test_form_writes_the_design_point_and_the_estimate(form_folder):
    res = json.loads((form_folder / "form.json").read_text())
    man = json.loads((form_folder / "manifest.json").read_text())
    assert man["status"] == "complete" and man["identity"]["method"] == "form"
    assert math.isfinite(res["beta"]) and res["beta"] > 0  # the nominal flight passes
    assert res["pf_form"] == pytest.approx(0.5 * math.erfc(res["beta"] / math.sqrt(2)))
    # the failure is alpha(0) high (the study's comment): the design point is there. The
    # importance factors are a unit vector; alpha(0)'s share is not fixed: HL-RF on this
    # piecewise smooth margin stops by its line search after 2-4 iterations (measured),
    # and at the point where it stopped the disturbance's factor was the larger (0.86
    # against 0.51), so only a substantial share is asserted
    dp = res["design_point"]
    assert dp["z"]["initial_alpha_deg"] > 1.0 and dp["values"]["initial_alpha_deg"] > 5.7
    alpha = np.array(list(res["alpha"].values()), float)
    assert np.linalg.norm(alpha) == pytest.approx(1.0, abs=1e-9)
    assert abs(res["alpha"]["initial_alpha_deg"]) > 0.3
    assert dp["distance"] == pytest.approx(abs(res["beta"]))
    assert res["derivative_evaluations"] >= 1 + res["iterations"]
    assert res["stopped"] in ("converged", "max_iter", "zero_gradient", "nonfinite",
                              "line_search")
    s = res["importance_sampling"]
    assert s["converged"] and 0 < s["cov"] <= 0.5 and s["failures"] > 0
    assert s["interval"][0] < s["probability"] < s["interval"][1]
    assert 1e-3 < s["probability"] < 1e-1  # p_f of order 1e-2 (subset simulation, MC)
    rows = pd.read_parquet(form_folder / "draws.parquet")
    assert len(rows) == s["samples"] and len(rows) % BATCH == 0
    assert rows["draw"].tolist() == list(range(len(rows)))
    assert int((rows["margin"] < 0).sum()) == s["failures"]
    # the estimate is the weighted failure rate of the rows
    w = np.where(rows["margin"] < 0, rows["weight"], 0.0)
    assert w.mean() == pytest.approx(s["probability"], rel=1e-12)
    wf = rows.loc[rows["margin"] < 0, "weight"].to_numpy()
    assert s["failing_weight_ess"] == pytest.approx(wf.sum() ** 2 / np.sum(wf ** 2))
    assert s["largest_weight_share"] == pytest.approx(wf.max() / wf.sum())
    assert 1.0 <= s["failing_weight_ess"] <= s["failures"]


def test_report_of_a_form_folder(form_folder, tmp_path):
    paths = write_report(form_folder, tmp_path / "report")
    md = paths["md"].read_text()
    res = json.loads((form_folder / "form.json").read_text())
    assert f"β = {res['beta']:.4g}" in md
    # HL-RF stops by its line search here (measured, above): the report says β is then
    # not a reliability index; a converged run's gives p_f(FORM) = Φ(−β)
    assert ("p_f(FORM) = Φ(−β)" in md) if res["converged"] else (
        "HL-RF did NOT converge" in md and "not a reliability index" in md)
    at = "design point" if res["converged"] else "last iterate"
    assert f"Importance sampling at the {at}: failure probability" in md
    assert f"Flights used: {res['derivative_evaluations']} with derivatives" in md
    s = res["importance_sampling"]
    assert (f"the failing samples' weights have an effective size of "
            f"{s['failing_weight_ess']:.3g} of {s['failures']}") in md
    assert "initial_alpha_deg = " in md and "FORM design point" in md
    assert "form" in json.loads(paths["json"].read_text())["figures"]


def test_form_resumes_from_its_stored_batches(form_folder, tmp_path):
    """Killed after the importance sampling batches were stored: the rerun runs HL-RF
    again on the stored derivative flights (none flown) and reads every importance
    sampling batch instead of flying it: the same design point, the same rows."""
    out = tmp_path / "resumed"
    shutil.copytree(form_folder, out)
    for name in ("draws.parquet", "form.json"):
        (out / name).unlink()
    man = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({"identity": man["identity"],
                                                   "status": "created"}))
    assert main(["rare", str(TINY_RARE), *FORM_ARGS, "--out", str(out)]) == 0
    again = json.loads((out / "manifest.json").read_text())["rare"]
    assert again["simulated"] == 0
    first, res = (json.loads((d / "form.json").read_text()) for d in (form_folder, out))
    assert res["derivative_flights_flown"] == 0 < first["derivative_flights_flown"]
    assert res["derivative_flights"] == first["derivative_flights"]
    assert res["design_point"] == first["design_point"] and res["beta"] == first["beta"]
    stored = sorted(p.name for p in (form_folder / "chunks-derivatives").iterdir())
    assert len(stored) == first["derivative_calls"] and stored[0].startswith("derivs-000000")
    pd.testing.assert_frame_equal(pd.read_parquet(out / "draws.parquet"),
                                  pd.read_parquet(form_folder / "draws.parquet"))


def test_a_folder_of_the_other_method_is_refused_naming_method(form_folder, tmp_path,
                                                               capsys):
    before = sorted(p.name for p in form_folder.iterdir())
    assert main(["rare", str(TINY_RARE), "--out", str(form_folder), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--method" in err and "form" in err, err
    assert sorted(p.name for p in form_folder.iterdir()) == before
    # a subset-simulation folder (its identity has no method) is not resumed as FORM
    sub = tmp_path / "subset"
    sub.mkdir()
    (sub / "manifest.json").write_text(json.dumps({"identity": {"kind": "rare", "seed": 11},
                                                   "status": "created"}))
    assert main(["rare", str(TINY_RARE), *FORM_ARGS, "--out", str(sub)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--method subset" in err, err
    assert sorted(p.name for p in sub.iterdir()) == ["manifest.json"]


def test_a_folder_of_another_mixture_is_refused_naming_defensive(form_folder, capsys):
    """The FORM folder (λ = 0) asked to resume with ``--defensive 0.3``: exit 2, one
    line naming ``--defensive`` and both values, before any flight; nothing changed."""
    before = {p.name: p.stat().st_mtime_ns for p in form_folder.iterdir()}
    assert main(["rare", str(TINY_RARE), *FORM_ARGS, "--defensive", "0.3", "--out",
                 str(form_folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--defensive: folder has None, this run 0.3" in err, err
    assert {p.name: p.stat().st_mtime_ns for p in form_folder.iterdir()} == before


@pytest.mark.slow
def test_form_of_one_requirement(tmp_path):
    """``--requirement input_de`` (the elevator bound, rare_tiny's failure mode): the
    limit state is its own margin; the default folder name says so."""
    out = tmp_path / "one"
    assert main(["rare", str(TINY_RARE), *FORM_ARGS, "--requirement", "input_de", "--out",
                 str(out)]) == 0
    res = json.loads((out / "form.json").read_text())
    man = json.loads((out / "manifest.json").read_text())
    assert res["limit_state"] == "margin_input_de" == man["identity"]["limit_state"]
    assert res["beta"] > 0 and res["design_point"]["z"]["initial_alpha_deg"] > 1.0
    rows = pd.read_parquet(out / "draws.parquet")
    fail = rows["margin_input_de"] < 0
    assert int(fail.sum()) == res["importance_sampling"]["failures"]
    assert np.mean(np.where(fail, rows["weight"], 0.0)) == pytest.approx(
        res["importance_sampling"]["probability"], rel=1e-12)
    from hmc_jax.robust.rare import default_out
    assert default_out(load(TINY_RARE), "form", "input_de").name == "rare_tiny-rare-form-input_de"


@pytest.mark.slow
def test_form_with_a_defensive_mixture(tmp_path):
    """``--defensive 0.3``: about 30 % of the importance samples come from the nominal
    density (``from_nominal``), every weight is φ(z)/q(z) ≤ 1/0.3 with
    q = 0.3 φ(z) + 0.7 φ(z − z*) (computed here from the rows' z and form.json's z*), the
    estimate is their weighted failure rate, and the identity, form.json and the report
    name the mixture."""
    out = tmp_path / "mix"
    assert main(["rare", str(TINY_RARE), *FORM_ARGS, "--defensive", "0.3", "--out",
                 str(out)]) == 0
    res = json.loads((out / "form.json").read_text())
    man = json.loads((out / "manifest.json").read_text())
    s = res["importance_sampling"]
    assert man["identity"]["defensive"] == s["defensive"] == man["rare"]["defensive"] == 0.3
    rows = pd.read_parquet(out / "draws.parquet")
    assert int(rows["from_nominal"].sum()) == s["from_nominal"] > 0
    names = man["rare"]["space"]
    z = rows[[f"z_{n}" for n in names]].to_numpy(float)
    zs = np.array([res["design_point"]["z"][n] for n in names])
    phi = lambda x: np.exp(-0.5 * np.sum(x ** 2, axis=1))  # noqa: E731 (same constant)
    np.testing.assert_allclose(rows["weight"], phi(z) / (0.3 * phi(z) + 0.7 * phi(z - zs)),
                               rtol=1e-10)
    assert rows["weight"].max() <= 1 / 0.3 + 1e-12
    fail = rows["margin"] < 0
    assert np.mean(np.where(fail, rows["weight"], 0.0)) == pytest.approx(s["probability"],
                                                                         rel=1e-12)
    assert 1e-3 < s["probability"] < 1e-1
    md = write_report(out, tmp_path / "report")["md"].read_text()
    assert "defensive mixture: 30% of the draws from the nominal density" in md
    nominal = fail & rows["from_nominal"]
    share = rows.loc[nominal, "weight"].sum() / rows.loc[fail, "weight"].sum()
    assert (f"{int(nominal.sum())} of the failing samples come from the nominal draws and "
            f"carry {share:.0%} of the estimate") in md


@pytest.mark.slow
def test_a_run_that_stops_short_says_so_and_no_failure_gives_a_bound(tmp_path, capsys):
    """Issue 30's two defects. ``--requirement alpha_tracking``: HL-RF stops by its line
    search (measured: after 3 iterations, at β = 4.75): form.json, the terminal and the
    report say it did not converge and that β is then not a reliability index (they
    printed β and Φ(−β) as a design point's). An importance sample with no failing row
    (the manifest's and form.json's estimate doctored to none, as a run whose samples
    all pass writes them: :func:`hmc_jax.robust.form.zero_failure_bound`): the terminal
    and the report give the one-sided 95 % bound and its basis, or say plainly that
    none can be given, never "n/a"."""
    from hmc_jax.cli import rare_summary
    out = tmp_path / "short"
    assert main(["rare", str(TINY_RARE), *FORM_ARGS, "--budget", str(BATCH), "--requirement",
                 "alpha_tracking", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    res = json.loads((out / "form.json").read_text())
    assert not res["converged"] and res["stopped"] == "line_search", res["stopped"]
    assert res["beta_is_reliability_index"] is False
    assert "not a reliability index" in res["warning"] and "line_search" in res["warning"]
    assert "HL-RF did NOT converge (stopped: line_search" in err
    assert "not a reliability index" in err and "last iterate" in err and "n/a" not in err
    s = res["importance_sampling"]
    if s["failures"]:
        assert not s["one_sided"] and s["bound_basis"] == "lognormal"
    else:
        assert s["one_sided"] and s["bound_basis"] in ("effective_sample_size", "none")
    md = write_report(out, tmp_path / "report")["md"].read_text()
    lead = md.split("\n\n")[1]  # the report's lead, after its title
    assert "HL-RF did NOT converge" in lead and "not a reliability index" in lead
    assert "n/a" not in lead

    # no failing sample, as the sampler reports it (λ = 0: the effective-size estimate)
    r = json.loads((out / "manifest.json").read_text())["rare"]
    none = dict(r, probability=0.0, cov=None, interval=[0.0, 0.0731], one_sided=True,
                bound_basis="effective_sample_size", failing=0, reached_target=False)
    line = rare_summary(out, none, "form")
    assert "n/a" not in line and "one-sided 95 % upper bound 0.0731" in line
    assert "effective sample size" in line and "CoV undefined" in line
    line = rare_summary(out, dict(none, interval=[0.0, 1.0], bound_basis="none"), "form")
    assert "no upper bound can be given" in line and "n/a" not in line
    res["importance_sampling"].update(probability=0.0, cov=None, interval=[0.0, 0.0731],
                                      one_sided=True, bound_basis="effective_sample_size",
                                      failures=0, converged=False)
    (out / "form.json").write_text(json.dumps(res))
    md = write_report(out, tmp_path / "report2")["md"].read_text()
    lead = md.split("\n\n")[1]
    assert "no failing sample: one-sided 95 % upper bound 0.0731" in lead and "n/a" not in lead


@pytest.mark.slow
def test_subset_simulation_of_one_requirement(tmp_path):
    """``rare --requirement input_de`` (subset simulation, 50 chains: the importance
    sampling's batch size, no new program): the limit state is that margin, named in
    the identity and the manifest; the failing samples are those below 0 in it."""
    from hmc_jax.robust.rare import run_rare
    out = run_rare(TINY_RARE, tmp_path / "subset", per_level=200, p0=0.25, target_cov=0.9,
                   budget=2000, requirement="input_de", progress=False)
    man = json.loads((out / "manifest.json").read_text())
    r = man["rare"]
    assert man["identity"]["limit_state"] == r["limit_state"] == "margin_input_de"
    assert "method" not in man["identity"]  # a subset folder's identity, as before
    rows = pd.read_parquet(out / "draws.parquet")
    assert r["failing"] == int((rows["margin_input_de"] < 0).sum()) > 0
    assert 1e-3 < r["probability"] < 1e-1


# --- bad input -------------------------------------------------------------------------

def _noisy(tmp_path) -> Path:
    text = read_text(TINY_RARE).replace(
        'disturbance_pitch_rad_s2 = { dist = "uniform", lo = 0.5, hi = 1.5 }',
        'disturbance_pitch_rad_s2 = { dist = "uniform", lo = 0.5, hi = 1.5 }\n'
        'noise_variance_deg2 = { dist = "uniform", lo = 0.0, hi = 1e-4 }')
    path = tmp_path / "noisy.toml"
    path.write_text(text, encoding="utf-8")
    assert "noise_variance_deg2" in load(path).dispersions.random_names()
    return path


BAD = [
    (["--method", "nope"], "--method"),
    (["--method", "form", "--p0", "0.1"], "--p0"),
    (["--method", "form", "--per-level", "1"], "--per-level"),
    (["--method", "form", "--budget", "10", "--per-level", "50"], "--budget"),
    (["--method", "form", "--target-cov", "0"], "--target-cov"),
    (["--method", "form", "--requirement", "nope"], "--requirement"),
    (["--requirement", "nope"], "--requirement"),
    (["--method", "form", "--defensive", "1"], "--defensive"),
    (["--method", "form", "--defensive", "-0.5"], "--defensive"),
    (["--defensive", "0.2"], "--defensive"),  # subset simulation has no mixture
]


@pytest.mark.parametrize("args, flag", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_arguments_exit_2_naming_the_flag(args, flag, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["rare", str(TINY_RARE), *args, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and flag in err, err
    assert not out.exists()


def test_form_refuses_a_noise_level_dispersion(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["rare", str(_noisy(tmp_path)), *FORM_ARGS, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err, err
    assert re.search(r"--method form.*noise_variance_deg2", err), err
    assert not out.exists()
