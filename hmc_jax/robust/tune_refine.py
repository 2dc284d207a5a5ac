"""``hmc-jax tune --refine``: the CMA-ES best refined by a gradient method on the smooth
objective, over the same common draws.

The tune's ``failure`` objective is piecewise constant in the parameters (a count); its
smooth surrogates are ``quantile:Q`` and ``worst`` (:func:`hmc_jax.robust.tune.score`),

    f(y) = −m_(i*)(y),    m_i = min_r m_ir (the draw margin),

i* the draw at the order statistic (the Q-quantile by the inverted CDF: the
⌈Q·N⌉-th smallest margin; ``worst``: the smallest). f is differentiable wherever one
draw attains the order statistic and one requirement its margin, with

    ∂f/∂y_k = −∂m_(i*),r*/∂C · ∂C/∂y_k,

∂C/∂y_k the direction of parameter k in the engine's controls (every tunable parameter
enters them affinely: :func:`hmc_jax.robust.tunable.controls_tangent`), and the
derivative of the margin along it one forward pass of the closed loop over the N
common draws (:func:`hmc_jax.campaign.gradients.controls_jacobian`: ``jax.jvp``, the LMI
steps by their implicit rule, discrete decisions held; the pure-JAX LMI iteration, one
derivative program per (study, N)). L-BFGS-B (``scipy.optimize.minimize(method=
"L-BFGS-B", jac=True)``) starts at the CMA-ES best y₀ and stays in the box
|y − y₀| ≤ ``--refine-radius`` (each coordinate, default 0.05 of its unit range, within
the unit box), for at most ``--refine-budget`` evaluations of N flights each. The box
keeps the refinement local: L-BFGS-B's first step runs along −∇f to the edge of its
bounds, and on aero_wide the unit box's edge in R lies past the cliff where every draw
diverges (measured: from R = 60.6 to R = 862, 32 of 32 draws diverged; docs/tuning.md). An evaluation whose order statistic
is a flight that is not ok (margin −inf) stops it there (no gradient), as
:mod:`hmc_jax.robust.refine` does for the search.

**What is kept.** The refined point replaces the CMA-ES best only where its objective
on the common draws is lower than the best's *as CMA-ES measured it* (the primal
program): the derivative program's primal is another program of the same flights,
equal up to rounding that the closed loop's decisions can amplify, so the start's
derivative flight is recorded beside it (``objective_with_derivatives``) and a refined
point must beat both.

**Budget.** Each evaluation is N flights with K tangents; ``manifest.json`` counts them
apart (``refine.flights``) and times them (``refine.seconds``): a flight with tangents
costs several primal flights (docs/tuning.md measures how many), which is the price the
comparison "CMA-ES alone at the same number of flights" has to charge.

**Resume.** Every evaluation is a file ``generations/[TAG]refine-EEEE.parquet`` (its N
rows, the point y, and per draw the gradient of its margin), written whole as it
finishes and read back by a rerun that reaches the same point (refused, naming the
file, if it holds another): L-BFGS-B is deterministic, so a killed tune rerun with the
same command follows the same path and ends bitwise as an uninterrupted one.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pandas as pd

from ..campaign import draws as draws_mod
from ..campaign import records
from ..campaign.folder import KERNEL_COLUMN, read_parquet
from ..errors import CampaignError
from ..files import write_parquet
from ..study.requirements import requirements
from . import tunable
from .refine import Stop, lbfgsb

OK = records.ROW_STATUS.name(records.ROW_STATUS.OK)
#: evaluations of N flights with derivatives, by default
DEFAULT_BUDGET = 8
#: the refinement's box: ± this much of each parameter's unit range around the start
DEFAULT_RADIUS = 0.05
METHOD = ("L-BFGS-B (scipy.optimize.minimize, jac=True, bounds = the unit box within "
          "--refine-radius of the start)")


def check_arguments(kind: str, refine: bool, budget, radius=None) -> tuple[int, float] | None:
    """``(budget, radius)`` of the refinement (None without ``--refine``), or
    CampaignError naming the flag and what is allowed, before anything runs."""
    if not refine:
        for flag, v in (("--refine-budget", budget), ("--refine-radius", radius)):
            if v is not None:
                raise CampaignError(f"{flag} = {v!r}: only with --refine")
        return None
    radius = DEFAULT_RADIUS if radius is None else radius
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) \
            or not 0.0 < radius <= 1.0:
        raise CampaignError(f"--refine-radius = {radius!r}: must be a number in (0, 1] (a "
                            "fraction of each parameter's unit range)")
    if kind == "failure":
        raise CampaignError("--refine with --objective failure: the failure count is "
                            "piecewise constant in the parameters (no gradient); refine "
                            "a smooth objective: --objective quantile:Q or worst")
    budget = DEFAULT_BUDGET if budget is None else budget
    if isinstance(budget, bool) or not isinstance(budget, int) or not 1 <= budget <= 10_000:
        raise CampaignError(f"--refine-budget = {budget!r}: must be an integer between 1 "
                            "and 10000 (evaluations of --draws flights with derivatives)")
    return budget, float(radius)


def order_index(margin: np.ndarray, kind: str, q: float | None) -> int:
    """The draw whose margin is the objective's order statistic: the ⌈q·N⌉-th smallest
    (numpy's ``inverted_cdf`` quantile; ties: the first draw in a stable sort), or the
    smallest (``worst``)."""
    order = np.argsort(margin, kind="stable")
    if kind == "worst":
        return int(order[0])
    return int(order[max(math.ceil(q * len(margin) - 1e-12), 1) - 1])


class Refiner:
    """f(y) and ∇f(y) on the common draws of ``fly`` (a :class:`hmc_jax.robust.tune.Flyer`,
    its structural choice fixed), each evaluation stored and read back."""

    def __init__(self, fly, params, kind: str, q: float | None, progress=None):
        self.fly, self.kind, self.q, self.progress = fly, kind, q, progress
        self.cont = [p for p in params if not p.structural]
        self.frames: list[pd.DataFrame] = []
        self.flown = 0
        self._batch = None

    def name(self, evaluation: int) -> str:
        return self.fly.name(evaluation).replace("gen-", "refine-")

    def __call__(self, y: np.ndarray) -> tuple[float, np.ndarray, pd.DataFrame]:
        e = len(self.frames)
        path = self.fly.store / self.name(e)
        values = tunable.values_at(self.cont, y)
        if not path.exists():
            rows = self._fly(values)
            rows.insert(0, "evaluation", e)
            self.fly.store.mkdir(parents=True, exist_ok=True)
            write_parquet(path, rows)
            self.flown += len(rows)
        rows = read_parquet(path)
        want = np.array([values[p.name] for p in self.cont], float)
        if not np.array_equal(rows[[p.name for p in self.cont]].to_numpy(float)[0], want):
            raise CampaignError(f"{str(path)!r} holds another point than this tune's "
                                f"refinement reaches at evaluation {e}: the folder holds rows "
                                "of another run; rerun into a new folder")
        self.frames.append(rows)
        if self.progress is not None:
            self.progress.update(1)
        margin = rows["margin"].to_numpy(float)
        i = order_index(margin, self.kind, self.q)
        grad = -rows[[f"grad_y_{p.name}" for p in self.cont]].to_numpy(float)[i]
        return -float(margin[i]), grad, rows

    def _fly(self, values: dict) -> pd.DataFrame:
        from ..campaign.gradients import controls_jacobian
        fly, ids = self.fly, self.fly.ids
        base = fly.base
        try:
            if self._batch is None:
                self._batch = draws_mod.engine_draws(base, fly.rows, fly.seed)
            ctl = fly.controls(values)
            T = tunable.controls_tangent(fly.controls, self.cont, values)
            out, J = controls_jacobian(base, fly.setup._replace(controls=ctl),
                                       self._batch, T)
            import jax
            out = jax.tree_util.tree_map(np.asarray, out)
            rows = records.outcome_rows(out, base, ids)
            names = [r.name for r in requirements(base)]
            at = rows["margin_requirement"].map({n: k for k, n in enumerate(names)})
            ok = at.notna().to_numpy() & (rows["status"] == OK).to_numpy()
            idx = np.where(ok, at.fillna(0).to_numpy(int), 0)
            g = np.where(ok[:, None], J[np.arange(len(ids)), idx], np.nan)  # (N, K)
        except CampaignError:
            raise
        except Exception as exc:  # noqa: BLE001 - an evaluation whose program raises is data
            rows = pd.DataFrame({"draw": ids, "status": records.ERROR, "passed": False,
                                 "error": f"{type(exc).__name__}: {exc}"})
            rows = records.with_margin(rows, base)
            g = np.full((len(ids), len(self.cont)), np.nan)
        for j, p in enumerate(self.cont):
            rows.insert(1 + j, p.name, values[p.name])
        for j, p in enumerate(self.cont):
            rows[f"grad_y_{p.name}"] = g[:, j]
        for name, v in fly.structural.items():
            rows[name] = v
        from ..loops.settings import lmi_kernel
        rows[KERNEL_COLUMN] = lmi_kernel(fly.setup.config, derivative=True)["label"]
        return rows


def refine(fly, params, y0: np.ndarray, kind: str, q: float | None, budget: int,
           radius: float = DEFAULT_RADIUS, progress=None) -> dict:
    """L-BFGS-B from ``y0`` (the CMA-ES best's coordinates) within ``radius`` of it (each
    coordinate, clipped to the unit box) for at most ``budget`` evaluations:
    ``{"frames", "objectives", "y", "message", "iterations", "flown", "seconds",
    "bounds"}`` (one frame and objective per evaluation, in order)."""
    y0 = np.asarray(y0, float)
    lower, upper = np.maximum(y0 - radius, 0.0), np.minimum(y0 + radius, 1.0)
    ev = Refiner(fly, params, kind, q, progress)
    ys, fs = [], []
    t0 = time.perf_counter()

    def fun(y):
        if len(ev.frames) >= budget:
            raise Stop(f"--refine-budget: {budget} evaluations used")
        y = np.clip(np.asarray(y, float), lower, upper)
        f, g, rows = ev(y)
        ys.append(y.copy())
        fs.append(f)
        if "error" in rows and (rows["status"] == records.ERROR).all():
            raise Stop("the derivative program raised: "
                       + str(rows["error"].iloc[0]).splitlines()[0][:300])
        if not (np.isfinite(f) and np.all(np.isfinite(g))):
            raise Stop("the objective's order statistic is a flight that is not ok "
                       "(margin -inf): no gradient there")
        if len(ys) == 1 and not np.any(g):
            i = order_index(rows["margin"].to_numpy(float), kind, q)
            raise Stop(f"at the start the objective is draw {int(rows['draw'].iloc[i])}'s "
                       f"margin of {rows['margin_requirement'].iloc[i]}, which no tuned "
                       "parameter moves (a zero gradient): nothing to refine")
        return f, g

    message, nit = lbfgsb(fun, y0, lower, upper, budget)
    return {"frames": ev.frames, "objectives": fs, "y": ys, "message": message,
            "iterations": nit, "flown": ev.flown, "seconds": time.perf_counter() - t0,
            "bounds": [lower.tolist(), upper.tolist()]}


__all__ = ["DEFAULT_BUDGET", "METHOD", "Refiner", "check_arguments", "order_index", "refine"]
