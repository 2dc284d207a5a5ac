"""Which requirement breaks first, and where (issue 20 items 2-4): the soft margin's
promises, ``hmc-jax search --each-requirement`` on the tiny study against the rows it
wrote, and the margin per requirement against scale.

References: the soft margin's definition (:func:`hmc_jax.study.requirements.soft_margin`)
recomputed by hand and its bounds min/R^(1/p) ≤ soft ≤ min as a property over generated
margins; the worst-case table against an independent minimum over each folder's rows;
the plant-independent requirements of mc_tiny against its own trajectory (its initial
α of 5° and the first step's commands, which no aerodynamic coefficient changes).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmc_jax.analysis.replay import replay
from hmc_jax.analysis.robust_report import WORST_FILE, worst_table
from hmc_jax.campaign import folder
from hmc_jax.robust.margin import per_requirement, requirement_scales
from hmc_jax.robust.worst import FLAT, run_each
from hmc_jax.study import load
from hmc_jax.study.requirements import requirement_margins, requirements, soft_margin

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"
STUDY = load(TINY)
REQS = requirements(STUDY)


def _rows(margins: np.ndarray, status=None) -> pd.DataFrame:
    """A draw table whose requirement r has margin ``margins[:, r]``: value = bound(1 − m)."""
    margins = np.atleast_2d(margins)
    df = pd.DataFrame({r.column: r.bound * (1.0 - margins[:, i]) for i, r in enumerate(REQS)})
    df["status"] = ["ok"] * len(df) if status is None else status
    return df


# --------------------------------------------------------------------- the soft margin

def test_soft_margin_by_hand():
    R = len(REQS)
    m = np.full((3, R), 0.5)
    m[1, 2] = -0.25          # one requirement broken: the soft margin is the minimum
    m[2, 4] = 0.0            # one on its bound: 0
    s = soft_margin(_rows(m), STUDY, p=1.0)
    assert s[0] == pytest.approx(0.5 / R, rel=1e-15)  # 1 / Σ 1/0.5 = 0.5 / R
    assert s[1] == pytest.approx(-0.25, rel=1e-15) and s[2] == 0.0
    m2 = np.full((1, R), 0.5)
    m2[0, 0] = 0.1
    assert soft_margin(_rows(m2), STUDY, p=2.0)[0] == pytest.approx(
        (0.1 ** -2 + (R - 1) * 0.5 ** -2) ** -0.5, rel=1e-14)
    assert soft_margin(_rows(m, ["ok", "diverged", "ok"]), STUDY)[1] == -math.inf


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(st.floats(-2.0, 1.0, allow_nan=False), min_size=len(REQS),
                         max_size=len(REQS)), min_size=1, max_size=8),
       st.sampled_from([0.5, 1.0, 4.0]))
def test_soft_margin_keeps_the_sign_and_lies_between_min_over_root_r_and_min(m, p):
    m = np.array(m)
    df = _rows(m)
    low = np.min(np.stack(list(requirement_margins(df, STUDY).values()), axis=1), axis=1)
    s = soft_margin(df, STUDY, p=p)
    assert np.array_equal(s < 0, low < 0) and np.array_equal(s == 0, low == 0)
    assert np.array_equal(s[low < 0], low[low < 0])
    ok = low > 0
    assert np.all(s[ok] <= low[ok] * (1 + 1e-12))
    assert np.all(s[ok] >= low[ok] / len(REQS) ** (1 / p) * (1 - 1e-12))


def test_soft_margin_ranks_where_the_minimum_ties():
    """aero_uniform's case: the minimum held by one requirement at 0.15 in every row; the
    soft margin orders the rows by how near the others come to their bounds."""
    R = len(REQS)
    m = np.full((3, R), 0.8)
    m[:, 4] = 0.15
    m[1, 0], m[2, 0] = 0.3, 0.6
    df = _rows(m)
    low = np.min(np.stack(list(requirement_margins(df, STUDY).values()), axis=1), axis=1)
    assert np.all(low == low[0])
    s = soft_margin(df, STUDY)
    assert s[1] < s[2] < s[0]


# --------------------------------------------------------- margin per requirement vs scale

def _scale_row(scale, worst):
    return {"scale": scale, "requirements": {n: {"worst_margin": w, "holds": w >= 0}
                                             for n, w in worst.items()}}


def test_requirement_scales_is_the_largest_holding_scale_below_the_first_failure():
    rows = [_scale_row(1.0, {"a": 0.5, "b": 0.2, "c": 0.1}),
            _scale_row(1.5, {"a": 0.4, "b": -0.1, "c": 0.05}),
            _scale_row(2.0, {"a": 0.3, "b": 0.1, "c": -0.2})]
    got = {r["requirement"]: r for r in requirement_scales(rows)}
    assert got["a"]["holds_up_to_scale"] == 2.0 and not got["a"]["bounded"]
    # b fails at 1.5 and holds again at 2 (another draw set): the first failure bounds it
    assert got["b"]["holds_up_to_scale"] == 1.0 and got["b"]["first_failing_scale"] == 1.5
    assert got["c"]["holds_up_to_scale"] == 1.5 and got["c"]["first_failing_scale"] == 2.0
    rows[0]["requirements"]["a"].update(worst_margin=-1.0, holds=False)
    assert requirement_scales(rows)[0]["holds_up_to_scale"] is None


def test_per_requirement_is_the_minimum_over_both_tables():
    R = len(REQS)
    a, b = np.full((2, R), 0.5), np.full((3, R), 0.6)
    a[1, 3], b[2, 3], b[0, 5] = 0.2, 0.1, -0.3
    got = per_requirement(_rows(a), _rows(b), STUDY)
    r3, r5 = REQS[3].name, REQS[5].name
    assert got[r3]["mc_worst_margin"] == pytest.approx(0.2)
    assert got[r3]["search_worst_margin"] == pytest.approx(0.1) and got[r3]["holds"]
    assert got[r5]["worst_margin"] == pytest.approx(-0.3) and not got[r5]["holds"]


# ----------------------------------------------------------------- --each-requirement

@pytest.fixture(scope="module")
def each(tiny_campaign, tmp_path_factory):
    out = tmp_path_factory.mktemp("each") / "worst"
    return run_each(TINY, out, budget=6, population=3, progress=False)


def test_each_requirement_table_against_the_folders_rows(each):
    res = json.loads((each / WORST_FILE).read_text())
    assert [r["requirement"] for r in res["requirements"]] == [r.name for r in REQS]
    mc = pd.read_parquet(each / "mc" / "draws.parquet")
    assert len(mc) == 6
    searched = 0
    for r, row in zip(REQS, res["requirements"]):
        col = f"margin_{r.name}"
        spread = np.ptp(mc.loc[mc["status"] == "ok", col])
        assert row["plant_independent"] == bool(spread <= FLAT), r.name
        assert row["monte_carlo"]["margin"] == mc[col].min()
        i = int(mc[col].to_numpy().argmin())
        assert row["monte_carlo"]["draw"] == int(mc["draw"].iloc[i])
        assert row["monte_carlo"]["value"] == mc[r.column].iloc[i]
        if row["plant_independent"]:
            assert row["search"] is None and not (each / r.name).exists()
            continue
        searched += 1
        found = pd.read_parquet(each / r.name / "draws.parquet")
        man = json.loads((each / r.name / "manifest.json").read_text())
        assert man["identity"]["objective"] == col and len(found) == 6
        assert np.array_equal(found["objective"].to_numpy(), found[col].to_numpy())
        assert row["search"]["margin"] == found[col].min()
        assert row["worst_margin"] == min(found[col].min(), mc[col].min())
        w = row["search"] if row["worst_from"] == "search" else row["monte_carlo"]
        assert w["replay"].startswith("hmc-jax replay ")
    assert res["simulations"] == 6 * (1 + searched)
    tab = worst_table(res)
    assert list(tab["requirement"]) == [r.name for r in REQS]


def test_each_requirement_names_the_first_step_commands_plant_independent(each):
    """mc_tiny disperses kxx, kyy, kye only: the first step's commanded δa and δe and
    the initial α of 5° (alpha_bound) do not move; the step that decides them is 0."""
    res = {r["requirement"]: r for r in json.loads((each / WORST_FILE).read_text())
           ["requirements"]}
    for name in ("input_da", "input_de", "alpha_bound"):
        assert res[name]["plant_independent"], name
        assert res[name]["decided_by"]["step"] == 0 and res[name]["decided_by"]["t_s"] == 0.0
    traj = pd.read_parquet(each / "mc" / "trajectories" / "draw-000000.parquet")
    assert res["input_da"]["decided_by"]["value"] == abs(traj["da_cmd_deg"].iloc[0])
    assert res["alpha_bound"]["decided_by"]["value"] == pytest.approx(5.0)
    assert not res["alpha_tracking"]["plant_independent"]


def test_each_requirement_worst_row_is_reproduced_by_its_replay_command(each, tmp_path):
    row = next(r for r in json.loads((each / WORST_FILE).read_text())["requirements"]
               if r["requirement"] == "alpha_tracking")
    w = row["search"] if row["worst_from"] == "search" else row["monte_carlo"]
    _, where, _, draw = w["replay"].split()[1:]
    r = replay(Path(where), int(draw), tmp_path / "r", figures=False)
    assert r["reproduced"] and r["max_abs_diff"] == 0.0, r


def test_each_requirement_rerun_is_a_no_op_and_reports(each, capsys):
    from hmc_jax.cli import main
    # the searches are not run again (their files untouched); the finished campaign
    # rewrites its table, as a campaign rerun does, with the same content
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in each.rglob("*.parquet")
              if p != each / "mc" / "draws.parquet"}
    table = pd.read_parquet(each / "mc" / "draws.parquet")
    rc = main(["search", str(TINY), "--budget", "6", "--population", "3",
               "--each-requirement", "--out", str(each), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "plant-independent" in err and "hmc-jax replay" in err
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in each.rglob("*.parquet")
            if p != each / "mc" / "draws.parquet"} == before
    pd.testing.assert_frame_equal(pd.read_parquet(each / "mc" / "draws.parquet"), table,
                                  check_exact=True)
    assert main(["report", str(each)]) == 0
    html = (each / "report" / "report.html").read_text()
    assert html.index("Worst case per requirement") < html.index("<figure")
    assert folder.read_manifest(each / "mc")["status"] == "complete"


def test_worst_table_reads_a_null_margin_as_minus_inf():
    """worst-cases.json is strict JSON: a draw that is not ok has margin null, which the
    table and figure must show as −inf (it showed a blank and drew no bar)."""
    from hmc_jax.analysis.robust_report import fig_worst_cases
    w = {"value": 2454.0, "margin": None, "draw": 4, "status": "diverged",
         "coefficients": {"kxx": -1.0}, "replay": "hmc-jax replay D/mc --draw 4"}
    res = {"budget_per_requirement": 32, "requirements": [
        {"requirement": "alpha_tracking", "definition": "x", "plant_independent": False,
         "decided_by": None, "search": dict(w), "monte_carlo": dict(w), "worst_margin": None,
         "worst_from": "mc", "holds": False}]}
    tab = worst_table(res)
    for c in ("search margin", "MC margin", "worst margin"):
        assert tab[c].iloc[0] == -math.inf
    png, cap = fig_worst_cases(res)
    assert len(png) > 1000 and "−inf" in cap
