"""The failure region of each requirement (hmc_jax.analysis.regions) on synthetic draw
tables whose failing sets are known by construction (no engine run).

References, independent of the module: the failing set itself (a box, or a union of
two, of uniform draws from numpy with a fixed seed) and direct numpy counts of the
stated thresholds on the table. The sampling resolution of a threshold: the tree splits
halfway between two observed values, so a threshold that separates the failures
exactly lies in the gap between the last failing value and the next observed one.
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from sklearn.tree import DecisionTreeClassifier

from hmc_jax.analysis.regions import (MAX_DEPTH, RANDOM_STATE, Condition, failure_regions,
                                      in_region)
from hmc_jax.files import json_ready

N = 400
PARAMS = ["a", "b", "c"]


def _table(seed: int = 7) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame({"draw": np.arange(N), **{p: rng.uniform(size=N) for p in PARAMS}})


def _margin(fail: np.ndarray, rng_seed: int = 0) -> np.ndarray:
    """Margins in [−0.5, −0.01] where ``fail``, [0.01, 0.5] elsewhere."""
    rng = np.random.default_rng(rng_seed)
    m = rng.uniform(0.01, 0.5, size=len(fail))
    return np.where(fail, -m, m)


def _by_parameter(box) -> dict[str, Condition]:
    return {c.parameter: c for c in box}


def test_a_box_of_failures_is_recovered_with_its_counts():
    df = _table()
    a, b = df["a"].to_numpy(), df["b"].to_numpy()
    fail = (a < 0.3) & (b > 0.6)
    df["margin_box"] = _margin(fail)
    (r,) = failure_regions(df, ["box"], PARAMS)
    assert r.requirement == "box" and r.draws == N and r.failures == fail.sum() > 20
    (box,) = r.boxes
    cond = _by_parameter(box)
    assert set(cond) == {"a", "b"}
    ta, tb = cond["a"].hi, cond["b"].lo
    assert cond["a"].lo is None and cond["b"].hi is None
    # within the sampling resolution: between the last failing value and the next
    # observed one of a passing draw that is on the failing side of the other bound
    assert a[fail].max() < ta < a[(a > a[fail].max()) & (b > 0.6)].min()
    assert b[(b < b[fail].min()) & (a < 0.3)].max() < tb < b[fail].min()
    assert abs(ta - 0.3) < 0.02 and abs(tb - 0.6) < 0.02
    # the counts are direct numpy counts of the stated thresholds
    inside = (a <= ta) & (b > tb)
    assert r.in_region == inside.sum()
    assert r.failures_in == (inside & fail).sum() == fail.sum()
    assert r.failures_outside == (~inside & fail).sum() == 0
    assert np.array_equal(in_region(r.boxes, df), inside)
    # the worst draw is the lowest margin, with its coordinates
    w = int(np.argmin(df["margin_box"]))
    assert r.worst_draw == w and r.worst_margin == df["margin_box"].min()
    assert r.worst_point == {p: df[p].iloc[w] for p in PARAMS}
    # the sentence carries the counts; the rule the rounded thresholds
    assert r.sentence() == (f"{r.rule}: {fail.sum()} of {fail.sum()} failures of box, "
                            f"{inside.sum()} draws of {N} in the region")
    assert f"a ≤ {ta:.3g}" in r.rule and f"b > {tb:.3g}" in r.rule


def test_the_region_is_the_trees_fail_leaves_and_is_deterministic():
    """A noisy failing set (not a box): the region is exactly where the same tree,
    fitted here, predicts failure; a second call gives the same rule."""
    df = _table(3)
    rng = np.random.default_rng(11)
    p = np.clip(1.2 - 2 * df["a"] - df["c"], 0, 1) ** 3
    fail = rng.uniform(size=N) < p
    df["margin_noisy"] = _margin(fail)
    (r,) = failure_regions(df, ["noisy"], PARAMS)
    tree = DecisionTreeClassifier(max_depth=MAX_DEPTH, class_weight="balanced",
                                  random_state=RANDOM_STATE).fit(df[PARAMS].to_numpy(), fail)
    predicted = tree.predict(df[PARAMS].to_numpy()).astype(bool)
    assert np.array_equal(in_region(r.boxes, df), predicted)
    assert r.failures_in + r.failures_outside == r.failures == fail.sum()
    assert r.failures_in == (predicted & fail).sum()
    assert failure_regions(df, ["noisy"], PARAMS) == [r]


def test_failures_in_two_separate_regions_give_two_boxes():
    df = _table(5)
    a, b = df["a"].to_numpy(), df["b"].to_numpy()
    fail = (a < 0.2) | (b > 0.85)
    far = (a > 0.25) & (b < 0.8)
    df["margin_two"] = _margin(fail)
    (r,) = failure_regions(df, ["two"], PARAMS)
    assert len(r.boxes) == 2 and " or " in r.rule
    # the greedy root split need not fall exactly on a = 0.2, but near it, and every
    # failure is inside; the counts are those of the stated boxes, counted here
    first, second = (_by_parameter(box) for box in r.boxes)
    ta = first["a"].hi if "b" not in first else second["a"].hi
    tb = (second if "b" in second else first)["b"].lo
    assert abs(ta - 0.2) < 0.02 and abs(tb - 0.85) < 0.02
    inside = (a <= ta) | (b > tb)
    assert np.array_equal(in_region(r.boxes, df), inside)
    assert r.in_region == inside.sum() and r.failures_in == (inside & fail).sum()
    assert r.failures_outside == (~inside & fail).sum() == 0
    for box in r.boxes:  # each box holds failures, and none of the draws far from both
        one = in_region((box,), df)
        assert (one & fail).any() and not (one & far).any()


def test_a_requirement_without_failures_gives_no_row():
    df = _table()
    df["margin_fine"] = _margin(np.zeros(N, bool))
    df["margin_bad"] = _margin(df["c"].to_numpy() > 0.9)
    rows = failure_regions(df, ["fine", "bad", "absent"], PARAMS)
    assert [r.requirement for r in rows] == ["bad"]
    (box,) = rows[0].boxes
    assert [c.parameter for c in box] == ["c"] and box[0].hi is None


def test_one_failure_only():
    df = _table()
    fail = np.zeros(N, bool)
    fail[123] = True
    df["margin_once"] = _margin(fail)
    (r,) = failure_regions(df, ["once"], PARAMS)
    assert r.failures == 1 and r.failures_in == 1 and r.failures_outside == 0
    assert r.worst_draw == 123 and in_region(r.boxes, df)[123]
    assert r.in_region == in_region(r.boxes, df).sum() >= 1


def test_an_interval_prints_its_two_ends_apart():
    """A box about one draw: more digits until its ends differ in the text."""
    assert Condition("k", 4.3801, 4.3804).text() == "4.3801 < k ≤ 4.3804"
    assert Condition("k", None, 23.14).text() == "k ≤ 23.1"
    assert Condition("k", 2.2061, None).text() == "k > 2.21"


def test_not_ok_draws_fail_every_requirement():
    """−inf margins (a draw that is not ok has −inf in every margin column): failures of
    each requirement, counted as unmeasured, the worst draw the first of them; the JSON
    row is strict (−inf → null)."""
    df = _table()
    bad = df["draw"].isin([10, 40, 300]).to_numpy()
    fail = df["a"].to_numpy() > 0.95
    df["margin_x"] = np.where(bad, -np.inf, _margin(fail))
    df["margin_y"] = np.where(bad, -np.inf, _margin(np.zeros(N, bool)))
    rx, ry = failure_regions(df, ["x", "y"], PARAMS)
    assert rx.failures == (fail | bad).sum() and rx.unmeasured == 3
    assert ry.failures == ry.unmeasured == 3
    # the worst is the lowest finite margin; −inf only where every failure is −inf
    finite = np.where(bad, np.inf, df["margin_x"])
    assert rx.worst_draw == int(np.argmin(finite)) and rx.worst_margin == finite.min() < 0
    assert ry.worst_draw == 10 and ry.worst_margin == -np.inf
    assert ry.failures_in + ry.failures_outside == 3
    assert ry.failures_in == (in_region(ry.boxes, df) & bad).sum()
    text = json.dumps(json_ready(ry.to_json()), allow_nan=False)
    assert json.loads(text)["worst_margin"] is None


def test_every_draw_failing_is_everywhere():
    df = _table()
    df["margin_every"] = -np.inf
    (r,) = failure_regions(df, ["every"], PARAMS)
    assert r.boxes == ((),) and r.rule == "everywhere"
    assert r.in_region == r.failures_in == N and r.failures_outside == 0


def test_a_missing_or_non_finite_parameter_is_refused():
    df = _table()
    df["margin_r"] = _margin(df["a"].to_numpy() < 0.1)
    with pytest.raises(ValueError, match="not in the table"):
        failure_regions(df, ["r"], ["a", "zz"])
    df.loc[3, "b"] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        failure_regions(df, ["r"], PARAMS)


def test_the_all_row_reads_the_draws_own_margin():
    """``all``: the region of every failure, from the ``margin`` column (the minimum)."""
    df = _table()
    df["margin_p"] = _margin(df["a"].to_numpy() < 0.1)
    df["margin_q"] = _margin(df["b"].to_numpy() > 0.9, rng_seed=1)
    df["margin"] = np.minimum(df["margin_p"], df["margin_q"])
    rp, rq, rall = failure_regions(df, ["p", "q", "all"], PARAMS)
    assert rall.requirement == "all" and rall.failures == (df["margin"] < 0).sum()
    assert rall.failures == ((df["a"] < 0.1) | (df["b"] > 0.9)).sum()
    assert rall.worst_margin == df["margin"].min() == min(rp.worst_margin, rq.worst_margin)
