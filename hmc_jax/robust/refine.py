"""``hmc-jax search STUDY --refine``: the search's worst point refined by a gradient method.

CMA-ES (:mod:`hmc_jax.robust.search`) uses only the ranks of its objective; near its
best point the objective is smooth almost everywhere, and its gradient is one forward
pass of the closed loop. So after the search, L-BFGS-B (``scipy.optimize.minimize(
method="L-BFGS-B", jac=True, bounds=box)``, the search box of
:meth:`hmc_jax.robust.space.Space.search_bounds`) starts from the search's best point
y_0 (its row of lowest objective) and minimises the same objective f(y), the draw
margin m = min_r m_r or with ``--requirement NAME`` that requirement's own margin,
with the gradient

    ∂f/∂y_j = ∂m_a/∂p_j · dp_j/dy_j,

m_a the margin of the requirement attaining the minimum at y (that one's alone with
``--requirement``; :mod:`hmc_jax.robust.derivatives`), dp/dy the derivative of the
search coordinates' map (:meth:`~hmc_jax.robust.space.Space.search_derivative`). Each
function evaluation is one flight with derivatives, a batch of one, flown with the
measurement noise realisation of the best row's draw (so f is one deterministic
function of y, the one the best row sampled). At most ``--refine-budget`` evaluations
(:data:`DEFAULT_BUDGET`): scipy's ``maxfun`` is checked only between iterations, so an
evaluation past the budget stops the minimiser instead; a flight that is not ok (margin
−inf, the worst there is) stops it too, there.

The refined point is the best point evaluated, the start's row of the search included:
the refinement never raises the worst margin. ``soft`` (:func:`~hmc_jax.study.
requirements.soft_margin`) is not refined (its use is ranking plateaus, which the
gradient of one requirement does not need: refine that requirement), and a start whose
objective no dispersion moves (a zero gradient: the margin held by a plant-independent
requirement) is refused naming the requirement and those the dispersions move there
(:func:`~hmc_jax.robust.derivatives.check_moves`); the search itself stays complete.

Files, in the search's folder (its identity and rows unchanged, so a finished search
can be refined later):

- ``refine.parquet``: one row per evaluation, in order (the columns of a search row,
  ``draw`` numbering them after the search's evaluations, ``evaluation``,
  ``objective``, ``y_NAME`` and the gradient ``grad_y_NAME``);
- ``refine.json``, written last: the settings, the start (draw, y, values, objective
  and margin of the search's row, objective of the start's derivative flight), the
  refined point (evaluation, y, coefficient values, objective, margin, requirement),
  flights, and L-BFGS-B's message.

A rerun finding ``refine.json`` with the same settings leaves it; without it (killed
during the refinement) or with other settings, the refinement runs again, whole (at
most ``--refine-budget`` flights; the same flights give the same result).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import optimize

from ..campaign import folder
from ..campaign.draws import table_of_points
from ..campaign.gradients import check_differentiable
from ..errors import CampaignError
from ..files import write_json, write_parquet
from . import output
from .derivatives import Differentiator, check_moves
from .space import Space

REFINE_FILE, REFINE_TABLE = "refine.json", "refine.parquet"
DEFAULT_BUDGET = 20
METHOD = "L-BFGS-B (scipy.optimize.minimize, jac=True, bounds = the search box)"


class Stop(Exception):
    """Ends the minimiser from inside its objective; its argument says why (budget
    spent, a flight not ok)."""


def lbfgsb(fun, y0, lower, upper, budget: int) -> tuple[str, int | None]:
    """L-BFGS-B (``fun`` returns the value and gradient) from ``y0`` in the box
    [``lower``, ``upper``], at most ``budget`` iterations and evaluations (scipy checks
    ``maxfun`` only between iterations, so ``fun`` raises :class:`Stop` past it):
    ``(message, iterations)``, or ``(why, None)`` where ``fun`` raised ``Stop(why)``.
    Shared by ``search --refine`` and ``tune --refine``."""
    try:
        res = optimize.minimize(fun, y0, jac=True, method="L-BFGS-B",
                                bounds=list(zip(lower, upper)),
                                options={"maxfun": budget, "maxiter": budget})
        return str(res.message), int(res.nit)
    except Stop as stop:
        return str(stop), None


def check_arguments(study, column: str, budget) -> int:
    """The refinement budget (default :data:`DEFAULT_BUDGET`), or CampaignError /
    StudyError naming the flag, before anything runs."""
    budget = DEFAULT_BUDGET if budget is None else budget
    if isinstance(budget, bool) or not isinstance(budget, int) or not 1 <= budget <= 10_000:
        raise CampaignError(f"--refine-budget = {budget!r}: must be an integer between 1 "
                            "and 10000 (flights with derivatives)")
    if column == "soft":
        raise CampaignError("--refine and --objective 'soft': not offered together (the "
                            "soft margin ranks plateaus; refine the margin, or one "
                            "requirement's own with --requirement NAME)")
    check_differentiable(study, "--refine")
    return budget


def settings(column: str, budget: int) -> dict:
    """What makes two refinements of one search the same (``refine.json``'s
    ``settings``)."""
    return {"objective": column, "budget": budget, "method": METHOD}


def run_refine(out: Path, study, column: str, budget: int, seed: int,
               progress: bool = True) -> Path:
    """Refine the finished search in ``out`` (module docstring); returns ``out``."""
    out = Path(out)
    done = out / REFINE_FILE
    if done.is_file():
        try:
            if json.loads(done.read_text(encoding="utf-8")).get("settings") == settings(
                    column, budget):
                return out
        except (OSError, ValueError):
            pass  # unreadable: refined again, the file replaced whole
    space = Space.of(study)
    lower, upper = space.search_bounds()
    rows = folder.read_parquet(out / folder.TABLE)
    i0 = int(np.argmin(rows["objective"].to_numpy(float)))
    best = rows.iloc[i0]
    y0 = np.array([best[f"y_{n}"] for n in space.names], float)
    draw0 = int(best["draw"])
    if not np.isfinite(float(best["objective"])):
        return _write(out, study, space, column, budget, best, y0, None,
                      "the search's best point is a flight that is not ok (margin -inf): "
                      "there is nothing lower to refine to", None, time.perf_counter())
    diff = Differentiator(study, seed, 1, column, flag="--refine", noise_draw=draw0,
                          first=int(rows["draw"].max()) + 1)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=budget, unit="sim", file=sys.stderr,
                   desc=f"{study.study.name} refinement")
    frames: list[pd.DataFrame] = []
    t0 = time.perf_counter()

    def fun(y):
        if len(frames) >= budget:
            raise Stop(f"--refine-budget: {budget} flights used")
        y = np.clip(np.asarray(y, float), lower, upper)[None]
        d = diff(space.from_search(y), space.search_derivative(y))
        if not frames:  # the start: refused if nothing moves the objective there
            check_moves(d, 0, "--refine", f"the search's best point (draw {draw0})")
        r = d.rows
        r.insert(1, "evaluation", len(frames))
        r.insert(2, "objective", d.g)
        for j, n in enumerate(space.names):
            r[f"y_{n}"] = y[0, j]
            r[f"grad_y_{n}"] = d.gradient[0, j]
        frames.append(r)
        if bar is not None:
            bar.update(1)
        if not (np.isfinite(d.g[0]) and np.all(np.isfinite(d.gradient[0]))):
            raise Stop("a flight that is not ok (margin -inf): the worst point there is")
        return float(d.g[0]), d.gradient[0].copy()

    try:
        message, nit = lbfgsb(fun, y0, lower, upper, budget)
    finally:
        if bar is not None:
            bar.close()
    return _write(out, study, space, column, budget, best, y0,
                  pd.concat(frames, ignore_index=True), message, nit, t0)


def _write(out, study, space, column, budget, best, y0, table, message, nit, t0) -> Path:
    """``refine.parquet`` (when any flight was flown), then ``refine.json``."""
    lower, upper = space.search_bounds()
    f = table["objective"].to_numpy(float) if table is not None else np.zeros(0)
    k = int(np.argmin(f)) if len(f) else None
    start_f = float(best["objective"])
    improved = bool(k is not None and f[k] < start_f)
    pick = table.iloc[k] if improved else best
    y_best = np.array([pick[f"y_{n}"] for n in space.names], float)
    values = table_of_points(study, space.from_search(y_best[None]), np.zeros(1, int))
    named = lambda a: {n: float(v) for n, v in zip(space.names, a)}  # noqa: E731
    result = {
        "settings": settings(column, budget),
        "objective": column,
        "start": {"draw": int(best["draw"]), "y": named(y0),
                  "values": {n: float(best[n]) for n in space.names},
                  "objective": start_f, "margin": float(best["margin"]),
                  "requirement": str(best["margin_requirement"]),
                  "objective_with_derivatives": float(f[0]) if len(f) else None},
        "refined": {"evaluation": k if improved else None, "improved": improved,
                    "y": named(y_best),
                    "values": {n: float(values[n].iloc[0]) for n in space.names},
                    "objective": float(pick["objective"]), "margin": float(pick["margin"]),
                    "requirement": str(pick["margin_requirement"]),
                    "status": str(pick["status"])},
        "flights": len(f), "iterations": nit, "message": message,
        "lower": lower.tolist(), "upper": upper.tolist(),
        "seconds": time.perf_counter() - t0,
        # the flights with derivatives: forward mode, the pure-JAX LMI iteration
        "lmi_kernel": output.kernel_record(study, *([] if table is None else [table]),
                                           derivative=True),
    }
    if table is not None:
        write_parquet(Path(out) / REFINE_TABLE, table)
    write_json(Path(out) / REFINE_FILE, result)
    return Path(out)


__all__ = ["DEFAULT_BUDGET", "REFINE_FILE", "REFINE_TABLE", "Stop", "check_arguments", "lbfgsb",
           "run_refine"]
