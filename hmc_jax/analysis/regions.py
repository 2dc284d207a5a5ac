"""Where each requirement fails: a shallow classification tree per requirement.

For every requirement with at least one failing draw (``margin_<name> < 0``; a draw
that is not ``ok``, or whose metric is missing, has −inf there and so fails every
requirement, as in :mod:`hmc_jax.analysis.statistics`), a classification tree of depth
at most :data:`MAX_DEPTH` over the dispersed parameters separates that requirement's
failing draws from the others: scikit-learn's ``DecisionTreeClassifier`` with

- ``class_weight="balanced"``: each class weighs ``n / (2 n_class)``, so a handful of
  failures among hundreds of passes still pulls the splits (unweighted, every leaf
  would predict "pass" and the region would be empty). A leaf is predicted "fail" when
  its weighted failures outweigh its weighted passes, i.e. when its passes are fewer
  than ``(n_pass / n_fail)`` times its failures;
- ``random_state`` fixed (:data:`RANDOM_STATE`): ties between equally good splits are
  broken by a seeded feature order, so the same table gives the same rule.

The **region** of a requirement is the union of the leaves predicted "fail", each leaf a
box (the conditions on its path, two on one parameter merged into one interval),
stated in the parameters' own units. scikit-learn's split is ``x ≤ t`` to the left,
``x > t`` to the right, with ``t`` halfway between two observed values, so no draw lies
on a threshold. Its counts (draws in the region, failures in it, failures outside) are
counted from those boxes on the table, with the exact thresholds, in float64 (the tree
compares in float32: the two agree unless two draws' values of a parameter agree to
float32's 1e-7 relative); the rule's text rounds them (:data:`DIGITS` significant
digits), the JSON keeps them.

What a region is: a description of where this table's failures lie, fitted to the
same draws it is counted on, not a boundary proven for the dispersions. Its counts
say how well it describes them; a new campaign can move its thresholds.

The row :data:`ALL` is the same for the draw's own ``margin`` (the minimum over the
requirements): the region of every failure, whichever requirement it breaks.

Pure: a DataFrame in, :class:`Region` rows out; no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd
from sklearn.tree import DecisionTreeClassifier

from ..study.requirements import margin_column, requirements
from .statistics import dispersed_columns

#: the depth of each requirement's tree: at most two conditions per leaf, readable
MAX_DEPTH = 2
#: the tree's seed (ties between equally good splits)
RANDOM_STATE = 0
#: significant digits of a threshold in a rule's text (the JSON keeps the exact value)
DIGITS = 3
#: the name of the row of any failure (column ``margin``), as in the requirement table
ALL = "all"


@dataclass(frozen=True)
class Condition:
    """``lo < parameter ≤ hi`` (``lo`` None: no lower bound; ``hi`` None: no upper)."""

    parameter: str
    lo: float | None = None
    hi: float | None = None

    def holds(self, x: np.ndarray) -> np.ndarray:
        """Which of the values ``x`` of the parameter meet the condition."""
        ok = np.ones(len(x), bool)
        if self.lo is not None:
            ok &= x > self.lo
        if self.hi is not None:
            ok &= x <= self.hi
        return ok

    def text(self) -> str:
        """The condition with :data:`DIGITS` significant digits, more where an interval's
        two ends would otherwise print alike (a box about one draw)."""
        d = DIGITS
        g = lambda v: f"{v:.{d}g}"  # noqa: E731
        if self.lo is not None and self.hi is not None:
            while g(self.lo) == g(self.hi) and d < 17:
                d += 1
            return f"{g(self.lo)} < {self.parameter} ≤ {g(self.hi)}"
        if self.hi is not None:
            return f"{self.parameter} ≤ {g(self.hi)}"
        return f"{self.parameter} > {g(self.lo)}"


#: a box: conditions that hold together (the empty box is every draw)
Box = tuple[Condition, ...]


@dataclass(frozen=True)
class Region:
    """The failure region of one requirement and the counts behind it.

    ``boxes``: the union of the leaves predicted "fail" (``()``: no leaf is, the region
    is empty; ``((),)``: the whole space). ``failures``: draws failing the requirement
    (``margin_<name> < 0``), ``unmeasured`` of them with margin −inf (not ok, or the
    metric missing). ``in_region``: draws in the region, ``failures_in`` of them failing,
    ``failures_outside = failures − failures_in``. ``worst_*``: the failing draw with the
    lowest finite margin of the requirement, the one measured to fail by most (a −inf
    one, the first by table order, only when every failure is −inf: a draw that is not
    ok is −inf in every row and would name itself worst everywhere), and its dispersed
    parameters.
    """

    requirement: str
    draws: int
    failures: int
    unmeasured: int
    boxes: tuple[Box, ...]
    in_region: int
    failures_in: int
    failures_outside: int
    worst_draw: int
    worst_margin: float
    worst_point: dict

    @property
    def rule(self) -> str:
        """The region in words: boxes joined by "or", conditions by "and"."""
        if not self.boxes:
            return "none (no leaf of the tree predicts failure)"
        if self.boxes == ((),):
            return "everywhere"
        return " or ".join(" and ".join(c.text() for c in b) if len(self.boxes) == 1
                           else "(" + " and ".join(c.text() for c in b) + ")"
                           for b in self.boxes)

    @property
    def parameters(self) -> list[str]:
        """The parameters the rule names, in order of first appearance."""
        return list(dict.fromkeys(c.parameter for b in self.boxes for c in b))

    def sentence(self) -> str:
        """``"kxa ≤ 23.1 and kzr ≤ 2.21: 6 of 7 failures of input_da, 9 draws of 300 in
        the region"``."""
        return (f"{self.rule}: {self.failures_in} of {self.failures} failures of "
                f"{self.requirement}, {self.in_region} draws of {self.draws} in the region")

    def to_json(self) -> dict:
        return {"requirement": self.requirement, "draws": self.draws,
                "failures": self.failures, "unmeasured": self.unmeasured,
                "rule": self.rule, "sentence": self.sentence(),
                "boxes": [[{"parameter": c.parameter, "lo": c.lo, "hi": c.hi} for c in b]
                          for b in self.boxes],
                "in_region": self.in_region, "failures_in": self.failures_in,
                "failures_outside": self.failures_outside, "worst_draw": self.worst_draw,
                "worst_margin": self.worst_margin, "worst_point": self.worst_point}


def in_region(boxes: Sequence[Box], X: pd.DataFrame) -> np.ndarray:
    """Which rows of ``X`` (a column per parameter) lie in the union of ``boxes``."""
    out = np.zeros(len(X), bool)
    for b in boxes:
        inside = np.ones(len(X), bool)
        for c in b:
            inside &= c.holds(X[c.parameter].to_numpy(float))
        out |= inside
    return out


def failure_regions(df: pd.DataFrame, requirement_names: Sequence[str],
                    parameters: Sequence[str]) -> list[Region]:
    """One :class:`Region` per requirement of ``requirement_names`` (in that order) that
    at least one row of ``df`` fails (``margin_<name> < 0``; for :data:`ALL`,
    ``margin < 0``), fitted over the columns ``parameters``; a requirement without a
    failure, or without its margin column in ``df``, gives no row. ValueError for a parameter column that is missing or not
    finite (dispersed values are always drawn)."""
    params = list(parameters)
    missing = [p for p in params if p not in df.columns]
    if missing:
        raise ValueError(f"failure regions: parameter columns {missing!r} not in the table")
    X = df[params].astype(float)
    if not np.isfinite(X.to_numpy()).all():
        raise ValueError("failure regions: a dispersed parameter is not finite")
    draws = df["draw"].to_numpy() if "draw" in df.columns else np.arange(len(df))
    out = []
    for name in requirement_names:
        col = "margin" if name == ALL else margin_column(name)
        if col not in df.columns:
            continue
        m = df[col].to_numpy(float)
        fail = m < 0  # −inf (not ok, or not measured) fails too; NaN never occurs
        if not fail.any():
            continue
        boxes = _fail_boxes(X, fail)
        inside = in_region(boxes, X)
        finite = np.isfinite(m)
        w = int(np.argmin(np.where(finite, m, np.inf))) if (fail & finite).any() \
            else int(np.argmax(fail))
        out.append(Region(
            requirement=name, draws=len(df), failures=int(fail.sum()),
            unmeasured=int(np.isneginf(m).sum()), boxes=boxes,
            in_region=int(inside.sum()), failures_in=int((inside & fail).sum()),
            failures_outside=int((~inside & fail).sum()), worst_draw=int(draws[w]),
            worst_margin=float(m[w]),
            worst_point={p: float(X[p].iloc[w]) for p in params}))
    return out


def study_failure_regions(df: pd.DataFrame, study) -> list[Region]:
    """:func:`failure_regions` over the requirements of the study's plant, then
    :data:`ALL`, and its dispersed parameters
    (:func:`~hmc_jax.analysis.statistics.dispersed_columns`)."""
    return failure_regions(df, [r.name for r in requirements(study)] + [ALL],
                           dispersed_columns(df, study))


def _fail_boxes(X: pd.DataFrame, fail: np.ndarray) -> tuple[Box, ...]:
    """The leaves of the fitted tree that predict "fail", as boxes (module docstring)."""
    if fail.all():
        return ((),)  # one class only: the tree is one leaf, and it fails
    if X.shape[1] == 0:
        return ()  # nothing to split on; the root's balanced tie predicts "pass"
    tree = DecisionTreeClassifier(max_depth=MAX_DEPTH, class_weight="balanced",
                                  random_state=RANDOM_STATE)
    tree.fit(X.to_numpy(), fail)
    t = tree.tree_
    fail_class = list(tree.classes_).index(True)

    def walk(node: int, path: tuple) -> list | None:
        """The fail boxes under ``node``; None when the whole subtree predicts fail."""
        left, right = t.children_left[node], t.children_right[node]
        if left == right:  # a leaf
            return None if int(np.argmax(t.value[node][0])) == fail_class else []
        f, thr = X.columns[t.feature[node]], float(t.threshold[node])
        lo = walk(left, path + ((f, None, thr),))
        hi = walk(right, path + ((f, thr, None),))
        if lo is None and hi is None:
            return None  # both sides fail: the split says nothing
        return ([path + ((f, None, thr),)] if lo is None else lo) + \
               ([path + ((f, thr, None),)] if hi is None else hi)

    paths = walk(0, ())
    return ((),) if paths is None else tuple(_merge(p) for p in paths)


def _merge(path) -> Box:
    """A path's conditions as one interval per parameter, in order of first appearance."""
    bounds: dict[str, list] = {}
    for f, lo, hi in path:
        b = bounds.setdefault(f, [None, None])
        if lo is not None:
            b[0] = lo if b[0] is None else max(b[0], lo)
        if hi is not None:
            b[1] = hi if b[1] is None else min(b[1], hi)
    return tuple(Condition(f, lo, hi) for f, (lo, hi) in bounds.items())


#: what the report says of its table of regions
METHOD = (
    "Failure regions per requirement: for each requirement that at least one draw fails "
    "(margin_<name> < 0; 'all': margin < 0, any requirement), a classification tree of "
    f"depth at most {MAX_DEPTH} over the dispersed parameters (scikit-learn "
    "DecisionTreeClassifier, balanced class weights, random_state "
    f"{RANDOM_STATE}) separates its failing draws from the others; the region is the "
    "union of the leaves predicted to fail, thresholds in the parameters' own units. "
    "It describes where this campaign's failures lie, fitted to the same draws it counts, "
    "not a proven boundary; a region of one or two failures is a box around them. A draw "
    "that is not ok fails every requirement, so it is in every row (column −inf margin); "
    "the worst draw is the one measured to fail by most (lowest finite margin).")


def region_table(rows: Sequence[Region]) -> pd.DataFrame:
    """The report's table: one row per region, the worst draw's coordinates in the
    parameters its rule names (all of them for a rule that names none)."""
    def at(r: Region) -> str:
        names = r.parameters or list(r.worst_point)
        return ", ".join(f"{p} = {r.worst_point[p]:.4g}" for p in names)

    return pd.DataFrame([{
        "requirement": r.requirement, "failures": r.failures,
        "−inf margin": r.unmeasured, "region (leaves predicted fail)": r.rule,
        "draws in region": r.in_region, "failures in region": r.failures_in,
        "failures outside": r.failures_outside, "worst draw": r.worst_draw,
        "worst margin": r.worst_margin, "worst draw at": at(r)} for r in rows])


#: what the report says instead, for rows an algorithm chose (a search, a subset simulation)
LEFT_OUT = (
    "No failure regions here: the evaluations were chosen by the search or the subset "
    "simulation (they crowd where the margin is low), so a tree over them would map the "
    "algorithm's path, not where the dispersions fail; a Monte Carlo campaign of the "
    "study gives them.")
