"""``hmc-jax tune --refine`` (issue 33, item 4): L-BFGS-B from the CMA-ES best on the
gradient of the quantile (or worst) objective, forward mode through the closed loop in
the controller's own parameters.

References: the order statistic against numpy's own ``inverted_cdf`` quantile; the
direction of each parameter in the controls against the study → controls map written
out by hand (Wu = [[R]], the prior's mean); the closed-loop derivative against central
differences of the engine's primal program (the tune's own per-draw program, the
perturbed candidates flown as one generation) on a study under ``resolve = "central"``
(every LMI step a function of its data alone: the map the implicit rule differentiates,
as tests/test_derivatives.py does for the plant's coefficients).
"""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hmc_jax.cli import main
from hmc_jax.errors import CampaignError
from hmc_jax.robust import tunable
from hmc_jax.robust.tune_refine import order_index

DATA = Path(__file__).resolve().parent / "data"


def _study(tmp: Path, resolve: str | None = None) -> Path:
    """mc_tiny flown 0.5 s (as tests/test_tune.py shortens it), ``resolve`` if given."""
    import tomli_w
    t = tomllib.loads((DATA / "mc_tiny.toml").read_text())
    t["sim"].update({"duration_s": 0.5, "settle_s": 0.3})
    t["study"]["name"] = "refine_tiny"
    if resolve is not None:
        t["lmi"]["resolve"] = resolve
    p = tmp / "refine_tiny.toml"
    p.write_text(tomli_w.dumps(t))
    return p


def test_order_statistic_is_numpys_inverted_cdf_quantile():
    rng = np.random.default_rng(0)
    for n in (1, 2, 5, 20, 64, 128):
        for q in (0.01, 0.05, 0.1, 0.25, 0.5, 0.9, 0.99):
            m = rng.normal(size=n)
            m[rng.random(n) < 0.1] = -np.inf
            i = order_index(m, "quantile", q)
            assert m[i] == np.quantile(m, q, method="inverted_cdf"), (n, q)
        assert m[order_index(m, "worst", None)] == np.min(m)
    # an exact multiple (q·N an integer): the (q·N)-th smallest, not the next one
    m = np.arange(20.0)
    assert m[order_index(m, "quantile", 0.05)] == 0.0 == np.quantile(m, 0.05, method="inverted_cdf")


def _flyer(tmp: Path, params: str):
    from hmc_jax.campaign import draws as D
    from hmc_jax.robust.tune import Flyer
    from hmc_jax.study import loads
    path = _study(tmp)
    text = path.read_text()
    st, table = loads(text, str(path)), tomllib.loads(text)
    ps = tunable.parse(params, st, table)
    rows = D.sample(st, range(2), seed=st.campaign.seed, total=2)
    return Flyer(table, {}, rows, st.campaign.seed, tmp / "store"), ps, st


def test_each_parameters_direction_in_the_controls_is_the_maps_own(tmp_path):
    """R = 10 on 1:100:log, the α prior's g on 1e-3:5e-3: dWu/dy = R·ln(100) (log
    coordinate), d mean[α, g]/dy = 4e-3, and nothing else moves."""
    fly, ps, st = _flyer(tmp_path, "mpc.r_weight=1:100:log,model.alpha.g=1e-3:5e-3")
    T = tunable.controls_tangent(fly.controls, ps, tunable.study_values(ps, st))
    assert np.isclose(float(T.Wu[0, 0, 0]), 10.0 * np.log(100.0), rtol=1e-12)
    mean = np.array(T.prior.mean)
    assert np.isclose(mean[1, 0, 2], 4e-3, rtol=1e-12)
    mean[1, 0, 2] = 0.0
    assert not mean.any() and not np.asarray(T.Wu)[1].any()
    for f in ("Wx", "gamma", "dmax", "delta_max", "angle_max", "rate_max", "ridge"):
        assert not np.asarray(getattr(T, f)).any(), f


def test_a_parameter_that_does_not_enter_affinely_is_refused_by_name(tmp_path):
    """The affine check is a check: a map that squares R is refused, naming R."""
    fly, ps, st = _flyer(tmp_path, "mpc.r_weight=1:100:log")

    def squared(values):
        c = fly.controls(values)
        return c._replace(Wu=c.Wu ** 2)

    with pytest.raises(CampaignError, match="'mpc.r_weight' does not enter"):
        tunable.controls_tangent(squared, ps, tunable.study_values(ps, st))


@pytest.mark.parametrize("args,words", [
    (["--refine"], "--refine with --objective failure: the failure count is piecewise "
                   "constant"),
    (["--refine-budget", "3"], "--refine-budget = 3: only with --refine"),
    (["--refine", "--objective", "worst", "--refine-budget", "0"],
     "--refine-budget = 0: must be an integer between 1 and 10000"),
    (["--refine", "--objective", "worst", "--refine-radius", "0"],
     "--refine-radius = 0.0: must be a number in (0, 1]"),
    (["--refine-radius", "0.1"], "--refine-radius = 0.1: only with --refine"),
])
def test_bad_refine_arguments_are_refused_before_anything(tmp_path, capsys, args, words):
    study = _study(tmp_path)
    out = tmp_path / "out"
    rc = main(["tune", str(study), "--params", "mpc.r_weight=1:100:log", "--draws", "2",
               "--population", "3", "--budget", "6", "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0], err
    assert not out.exists()


# --- the command end to end, and its gradient against central differences ------------
PARAMS = "mpc.r_weight=1:100:log,identifier.ridge=1e-8:1e-4:log"
#: 4 common draws, one generation of 4 candidates (16 flights: the shape the central
#: differences below fly in), 3 refine evaluations, no validation
REFINE = ["--params", PARAMS, "--draws", "4", "--population", "4", "--budget", "16",
          "--objective", "quantile:0.5", "--refine", "--refine-budget", "3",
          "--validate-draws", "0", "--quiet"]


@pytest.fixture(scope="module")
def refined(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("refine")
    study = _study(tmp)
    out = tmp / "tune"
    assert main(["tune", str(study), *REFINE, "--out", str(out)]) == 0
    return study, out


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_refine_writes_its_evaluations_and_keeps_only_a_better_point(refined, capsys):
    study, out = refined
    m = json.loads((out / "manifest.json").read_text())
    r = m["tune"]["refine"]
    ev = pd.read_parquet(out / "refine.parquet")
    assert 1 <= len(ev) <= 3 and r["evaluations"] == len(ev) and r["flights"] == 4 * len(ev)
    # evaluation 0 is the CMA-ES best, flown by the derivative program
    best = m["tune"]["best"]["values"]
    assert ev["mpc.r_weight"].iloc[0] == pytest.approx(best["mpc.r_weight"], rel=1e-12)
    # the refinement stays within --refine-radius (default 0.05) of its start
    y = ev[["y_mpc.r_weight", "y_identifier.ridge"]].to_numpy()
    assert np.all(np.abs(y - y[0]) <= 0.05 + 1e-12) and r["radius"] == 0.05
    # every evaluation's objective is the score of its own stored flights
    for _, e in ev.iterrows():
        f = pd.read_parquet(out / "generations" / f"refine-{int(e.evaluation):04d}.parquet")
        assert len(f) == 4
        assert e["objective"] == -np.quantile(f["margin"], 0.5, method="inverted_cdf")
    t = tomllib.loads((out / "tuned.toml").read_text())
    if r["improved"]:
        k = r["refined"]["evaluation"]
        assert ev["objective"].iloc[k] < min(m["tune"]["best"]["objective"], ev["objective"].iloc[0])
        assert t["mpc"]["r_weight"] == ev["mpc.r_weight"].iloc[k]
    else:
        assert t["mpc"]["r_weight"] == best["mpc.r_weight"]
    assert main(["report", str(out)]) == 0
    assert "## Refinement" in (out / "report" / "report.md").read_text()
    capsys.readouterr()


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_refinement_cut_short_is_finished_by_the_same_command_as_uninterrupted(
        refined, tmp_path):
    """The folder of a tune killed after its first refine evaluation (that file kept,
    the later ones, the tables and the completed manifest gone): the same command ends
    with the uninterrupted run's refine table, candidates and tuned.toml, bitwise;
    --refine-budget changed in the same folder is refused, naming it."""
    import shutil
    study, ref = refined
    out = tmp_path / "cut"
    shutil.copytree(ref, out)
    for f in (out / "generations").glob("refine-*.parquet"):
        if f.name != "refine-0000.parquet":
            f.unlink()
    for name in ("refine.parquet", "candidates.parquet", "flights.parquet", "tuned.toml"):
        (out / name).unlink()
    shutil.rmtree(out / "report", ignore_errors=True)
    m = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({"identity": m["identity"],
                                                   "status": "created"}))
    assert main(["tune", str(study), *REFINE, "--out", str(out)]) == 0
    for name in ("refine.parquet", "candidates.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(out / name), pd.read_parquet(ref / name))
    assert (out / "tuned.toml").read_text() == (ref / "tuned.toml").read_text()
    args = [*REFINE[:REFINE.index("--refine-budget") + 1], "2",
            *REFINE[REFINE.index("--refine-budget") + 2:]]
    assert main(["tune", str(study), *args, "--out", str(out)]) == 2


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_controls_derivative_equals_central_differences_of_the_smooth_reference(tmp_path):
    """The derivative of every requirement's margin in R and in the identifier's ridge
    (:func:`hmc_jax.campaign.gradients.controls_jacobian` along
    :func:`~hmc_jax.robust.tunable.controls_tangent`'s directions) against central
    differences of the engine at h = 1e-4 in y, on mc_tiny (1.5 s, 4 draws) under
    ``resolve="central"`` (every LMI step the central point of its own data: the map the
    implicit rule is the derivative of, as tests/test_derivatives.py checks the
    coefficients on): on the entries |∂m/∂y| > 1e-3, median relative difference ≤ 1e-3
    (measured 2.1e-7 for R, 1.8e-6 for the ridge; a defect planted in the tangent, R's
    direction doubled, gives 0.5) and ≥ 60 % within 1e-3 (measured 62 % and 100 %: the
    others are draws whose certificates change within ±h, 4-15 steps of 150 per draw).

    Under the study's own ``every_step`` the same derivative is not the differences'
    (docs/tuning.md, "--refine": on this study flown 0.5 s, ∂input_da/∂y_R = 0.052
    where the differences give 0.0167 at every h from 1e-3 to 1e-5), which the
    refinement has to live with and this test does not hide."""
    import jax
    from hmc_jax.campaign import draws as D, gradients as G
    from hmc_jax.loops import engine, settings
    from hmc_jax.robust.tune import Flyer
    from hmc_jax.study import loads
    from hmc_jax.study.requirements import requirements
    text = (DATA / "mc_tiny.toml").read_text()
    st, table = loads(text, "mc_tiny.toml"), tomllib.loads(text)
    ps = tunable.parse(PARAMS, st, table)
    rows = D.sample(st, range(4), seed=st.campaign.seed, total=4)
    fly = Flyer(table, {}, rows, st.campaign.seed, tmp_path)
    own = tunable.study_values(ps, st)
    T = tunable.controls_tangent(fly.controls, ps, own)
    setup = settings.engine_setup(st, resolve="central", unroll=False)
    batch = D.engine_draws(st, rows, st.campaign.seed)
    out, J = G.controls_jacobian(st, setup._replace(controls=fly.controls(own)), batch, T)
    assert np.asarray(out.status).tolist() == [engine.DRAW_OK] * 4 and not np.isnan(J).any()
    reqs = requirements(st)
    bounds = np.array([r.bound for r in reqs])
    src = tuple(r.source for r in reqs)

    def margins(values):
        o = engine.run_jit(setup.config, fly.controls(values), batch)
        return (bounds - np.asarray(G._select(o.metrics, src))) / bounds

    y0 = np.array([p.coordinate(own[p.name]) for p in ps])
    h = 1e-4
    for k, p in enumerate(ps):
        yp, ym = y0.copy(), y0.copy()
        yp[k] += h
        ym[k] -= h
        fd = (margins(tunable.values_at(ps, yp)) - margins(tunable.values_at(ps, ym))) / (2 * h)
        big = np.abs(J[:, :, k]) > 1e-3
        rel = np.abs(J[:, :, k] - fd)[big] / np.abs(J[:, :, k][big])
        assert big.sum() >= 8, (p.name, big.sum())
        assert np.median(rel) <= 1e-3, (p.name, np.sort(rel))
        assert np.mean(rel <= 1e-3) >= 0.6, (p.name, np.sort(rel))

