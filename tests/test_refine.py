"""``hmc-jax search --refine`` (robust.refine): L-BFGS-B from the search's best point on
the objective's forward-mode gradient, on tests/data/mc_tiny.toml.

mc_tiny's draw margin is held by the first step's commanded aileron (input_da, 0.151 in
every flight: the prior model and the initial state set it, no coefficient moves it), so
refining it is refused; its rudder bound's own margin (input_dr) moves with the three
coefficients and is refined. One plain program (batch 3, the population) and one
derivative program (batch 1) are compiled for the module.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hmc_jax.analysis.report import write_report
from hmc_jax.cli import main
from hmc_jax.robust.search import run_search
from hmc_jax.study import load

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"
SEARCH = ["--budget", "6", "--population", "3", "--no-baseline", "--quiet"]
REQ = "input_dr"
BUDGET = 8


@pytest.fixture(scope="module")
def margin_search(tmp_path_factory):
    """A finished 2-generation search of the draw margin (no refinement)."""
    out = tmp_path_factory.mktemp("refine") / "margin"
    return run_search(TINY, out, budget=6, population=3, baseline=False, progress=False)


@pytest.fixture(scope="module")
def refined(tmp_path_factory):
    """A search of input_dr's own margin, refined in the same command."""
    out = tmp_path_factory.mktemp("refine") / REQ
    assert main(["search", str(TINY), *SEARCH, "--requirement", REQ, "--refine",
                 "--refine-budget", str(BUDGET), "--out", str(out)]) == 0
    return out


def test_refinement_does_not_raise_the_margin_and_stays_in_the_box(refined):
    res = json.loads((refined / "refine.json").read_text())
    rows = pd.read_parquet(refined / "draws.parquet")
    table = pd.read_parquet(refined / "refine.parquet")
    col = f"margin_{REQ}"
    assert res["objective"] == col
    # the start is the search's best row; its derivative flight is the same flight (in
    # a batch of another size: agreement to the engine's batch-size rounding)
    best = rows.loc[rows["objective"].idxmin()]
    assert res["start"]["draw"] == int(best["draw"])
    assert res["start"]["objective"] == float(best["objective"])
    assert table["objective"].iloc[0] == pytest.approx(best["objective"], abs=1e-5)
    assert 1 <= res["flights"] == len(table) <= BUDGET
    assert (table["objective"] == table[col]).all()
    # never higher than where it started; the best evaluated point when it improved
    assert res["refined"]["objective"] <= res["start"]["objective"]
    assert res["refined"]["objective"] == min(res["start"]["objective"],
                                              table["objective"].min())
    space = load(TINY).dispersions.random_names()
    y = table[[f"y_{n}" for n in space]].to_numpy()
    assert np.all(y >= np.array(res["lower"])) and np.all(y <= np.array(res["upper"]))
    assert np.all(np.isfinite(table[[f"grad_y_{n}" for n in space]].to_numpy()))
    # the draw indices follow the search's, every flight with the best row's noise draw
    assert table["draw"].tolist() == list(range(len(rows), len(rows) + len(table)))
    assert (table["noise_draw"] == res["start"]["draw"]).all()
    for n in space:  # the values where it ended lie inside each uniform's range
        d = getattr(load(TINY).dispersions, n)
        assert d.lo <= res["refined"]["values"][n] <= d.hi


def test_report_states_the_refinement(refined, tmp_path):
    res = json.loads((refined / "refine.json").read_text())
    md = write_report(refined, tmp_path / "report")["md"].read_text()
    a, b = res["start"]["objective"], res["refined"]["objective"]
    said = (f"lowered the worst margin_{REQ} from {a:.4g} to {b:.4g} in {res['flights']} "
            "flights" if res["refined"]["improved"] else "did not lower")
    assert said in md and "Refinement of the worst point" in md


def test_rerun_keeps_a_finished_refinement(refined):
    before = (refined / "refine.json").read_bytes()
    assert main(["search", str(TINY), *SEARCH, "--requirement", REQ, "--refine",
                 "--refine-budget", str(BUDGET), "--out", str(refined)]) == 0
    assert (refined / "refine.json").read_bytes() == before


def test_refining_a_margin_no_coefficient_moves_is_refused(margin_search, capsys):
    """The draw margin at the search's best point is input_da's: zero gradient. Exit 2,
    one line naming it and --requirement; the finished search stays, nothing of the
    refinement is written."""
    man = json.loads((margin_search / "manifest.json").read_text())
    assert man["search"]["best"]["requirement"] == "input_da"
    before = sorted(p.name for p in margin_search.iterdir())
    rc = main(["search", str(TINY), *SEARCH, "--refine", "--out", str(margin_search)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err, err
    assert "'input_da'" in err and "--requirement" in err and "zero" in err, err
    assert REQ in err  # named among the requirements the coefficients move
    assert sorted(p.name for p in margin_search.iterdir()) == before


BAD = [
    (["--refine", "--refine-budget", "0"], "--refine-budget"),
    (["--refine-budget", "5"], "--refine-budget"),
    (["--refine", "--objective", "soft"], "--objective"),
    (["--refine", "--each-requirement"], "--each-requirement"),
]


@pytest.mark.parametrize("args, flag", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_refine_arguments_exit_2_and_write_nothing(args, flag, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["search", str(TINY), *SEARCH, *args, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and flag in err, err
    assert not out.exists()


def test_refine_refuses_a_noise_level_dispersion(tmp_path, capsys):
    path = tmp_path / "noisy.toml"
    path.write_text(TINY.read_text().replace(
        'kxx = { dist = "uniform" }',
        'kxx = { dist = "uniform" }\nnoise_variance_deg2 = { dist = "uniform", lo = 0.0, '
        'hi = 1e-4 }'), encoding="utf-8")
    out = tmp_path / "out"
    rc = main(["search", str(path), *SEARCH, "--refine", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "--refine" in err and "noise_variance_deg2" in err
    assert not out.exists()
