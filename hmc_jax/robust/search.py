"""``hmc-jax search STUDY --budget N``: the worst case over the dispersion space.

Minimises the draw margin m(y) (:func:`hmc_jax.study.requirements.margins`: the
smallest normalised requirement margin, negative = a requirement broken) over the
study's search box (:mod:`hmc_jax.robust.space`) with CMA-ES
(:func:`hmc_jax.robust.cmaes.minimize`), one generation of ``population`` points = one
batch of the engine. Every evaluation is a row of the folder's ``draws.parquet`` (its
parameters, search coordinates ``y_NAME``, metrics, margin, ``generation``), so
``report``, ``replay --draw I`` (the worst point: ``manifest.search.best.draw``) and
``compare`` work on it. ``baseline.parquet``: plain Monte Carlo (independent uniforms
of the ``mc`` sampler, the same seed) with as many simulations as the search used,
for the report's "margin against simulations" figure.

The rows of a search are not a random sample of the dispersions: its pass rate is not
a probability (the report says so).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..campaign.sampling import unit_points
from ..errors import CampaignError
from ..study import load, read_text
from . import cmaes, output
from .cmaes import MIN_POPSIZE
from .evaluate import Evaluator
from .space import NORMAL_SEARCH_BOUND, Space


def check_arguments(study, budget, population, seed) -> tuple[int, int, int]:
    """``(budget, population, seed)`` with defaults, or CampaignError naming the flag."""
    # the default: the campaign's batch (one program serves both), at least the smallest
    # population CMA-ES accepts (a study with chunk = 2 used to stop after a generation)
    pop = max(min(study.campaign.chunk, 32), MIN_POPSIZE) if population is None else population
    seed = study.campaign.seed if seed is None else seed
    for flag, v, lo, hi in (("--population", pop, MIN_POPSIZE, 4096),
                            ("--seed", seed, 0, 2 ** 32 - 1)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise CampaignError(f"{flag} = {v!r}: must be an integer between {lo} and {hi}")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < pop:
        raise CampaignError(f"--budget = {budget!r}: must be an integer of at least one "
                            f"generation, --population = {pop} simulations")
    if budget > 10 ** 7:
        raise CampaignError(f"--budget = {budget!r}: must be at most 10000000")
    return budget, pop, seed


def best_of(rows: pd.DataFrame) -> dict:
    """The row of the lowest margin (first on ties): its draw, margin, requirement."""
    i = int(np.argmin(rows["margin"].to_numpy()))
    r = rows.iloc[i]
    return {"draw": int(r["draw"]), "margin": float(r["margin"]),
            "requirement": str(r["margin_requirement"]), "status": str(r["status"])}


def first_failure(rows: pd.DataFrame) -> int | None:
    """Simulations used up to and including the first failing row (None: none failed)."""
    bad = np.flatnonzero(~rows["passed"].to_numpy(bool))
    return int(bad[0]) + 1 if len(bad) else None


def run_search(study_path, out=None, *, budget: int, population: int | None = None,
               seed: int | None = None, stop_at_failure: bool = False,
               baseline: bool = True, progress: bool = True) -> Path:
    """Run the search and write its folder (default ``runs/<name>-search``); returns it."""
    study_path = Path(study_path)
    study = load(study_path)
    text = read_text(study_path)
    space = Space.of(study)
    budget, pop, seed = check_arguments(study, budget, population, seed)
    out = output.check_out(Path(out) if out is not None
                           else Path("runs") / f"{study.study.name}-search")
    lower, upper = space.search_bounds()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=budget * (2 if baseline else 1), unit="sim", file=sys.stderr,
                   desc=f"{study.study.name} search")
    ev = Evaluator(study, seed, pop, progress=bar)
    gens: list[pd.DataFrame] = []
    t0 = time.perf_counter()

    def objective(y, generation):
        rows = ev(space.from_search(y))
        rows.insert(2, "generation", generation)
        for j, n in enumerate(space.names):
            rows[f"y_{n}"] = y[:, j]
        gens.append(rows)
        return rows["margin"].to_numpy(float)

    res = cmaes.minimize(objective, lower, upper, budget=budget, popsize=pop, seed=seed,
                         stop_below=0.0 if stop_at_failure else None)
    rows = pd.concat(gens, ignore_index=True)
    t_search = time.perf_counter() - t0
    tables = {"draws.parquet": rows}
    base_info = None
    if baseline:
        t1 = time.perf_counter()
        n = len(rows)
        ev_b = Evaluator(study, seed, pop, progress=bar, setup=ev.setup)
        u = unit_points("mc", seed, np.arange(n), space.names, n)
        base = ev_b(u)
        tables["baseline.parquet"] = base
        base_info = {"sampler": "mc", "seed": seed, "draws": n, "best": best_of(base),
                     "first_failure_after": first_failure(base),
                     "failures": int((~base["passed"]).sum()),
                     "seconds": time.perf_counter() - t1}
    if bar is not None:
        bar.close()
    manifest = {
        "identity": output.identity("search", study, len(rows), seed, pop),
        "study_file": str(study_path),
        "search": {"method": "CMA-ES (cma package)", "budget": budget, "population": pop,
                   "evaluations": len(rows), "generations": int(rows["generation"].max()) + 1,
                   "stopped": res.stopped, "restarts": res.restarts,
                   "stop_at_failure": stop_at_failure, "space": list(space.names),
                   "lower": lower.tolist(), "upper": upper.tolist(),
                   "normal_search_bound": NORMAL_SEARCH_BOUND,
                   "best": best_of(rows), "first_failure_after": first_failure(rows),
                   "failures": int((~rows["passed"]).sum()), "seconds": t_search},
        "baseline": base_info,
    }
    output.write(out, text, manifest, tables)
    return out
