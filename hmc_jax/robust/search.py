"""``hmc-jax search STUDY --budget N``: the worst case over the dispersion space.

Minimises an objective over the study's search box (:mod:`hmc_jax.robust.space`) with
CMA-ES (:func:`hmc_jax.robust.cmaes.minimize`), one generation of ``population`` points
= one batch of the engine. The objective (``--objective``, recorded per row as
``objective``):

- ``margin`` (default): the draw margin m = min_r m_r
  (:func:`hmc_jax.study.requirements.margins`: the smallest normalised requirement
  margin, negative = a requirement broken);
- ``soft``: :func:`hmc_jax.study.requirements.soft_margin`, negative exactly when m is,
  but ranking draws by every requirement where the minimum sits on a plateau;
- ``--requirement NAME``: that requirement's own margin ``margin_NAME``.

A *failure* of the search is an objective below 0. Every evaluation is a row of the
folder's ``draws.parquet`` (its parameters, search coordinates ``y_NAME``, metrics,
margins, ``generation``, ``objective``), so ``report``, ``replay --draw I`` (the worst
point: ``manifest.search.best.draw``) and ``compare`` work on it. ``baseline.parquet``:
plain Monte Carlo (independent uniforms of the ``mc`` sampler, the same seed) with as
many simulations as the search used, for the report's "margin against simulations"
figure.

The folder is written as the search runs (:mod:`hmc_jax.robust.output`): killed, the
same command resumes it from its stored generations, to the same rows.

``--refine`` (:mod:`hmc_jax.robust.refine`): after the search, L-BFGS-B on the
objective's gradient (flights with derivatives) from the best point, at most
``--refine-budget`` flights, into ``refine.parquet`` and ``refine.json`` beside the
search's own files (its identity and rows unchanged: a finished search can be refined
by the same command with ``--refine``).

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
from ..study import Study, loads, read_text
from ..study.requirements import margin_column, requirements, soft_margin
from . import cmaes, output
from .cmaes import MIN_POPSIZE
from .evaluate import Evaluator
from .space import NORMAL_SEARCH_BOUND, Space

OBJECTIVES = ("margin", "soft")
#: the flags that set each identity key, for the message refusing another search's folder
FLAGS = {"seed": "--seed", "chunk": "--population", "budget": "--budget",
         "objective": "--objective/--requirement", "stop_at_failure": "--stop-at-failure",
         "baseline": "--no-baseline", "study_sha256": "the study",
         "study_name": "the study"}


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


def objective_name(study: Study, objective: str | None, requirement: str | None) -> str:
    """The objective's column: ``margin``, ``soft`` or ``margin_<requirement>``
    (CampaignError naming the flag and what is allowed)."""
    if requirement is not None:
        if objective not in (None, "margin"):
            raise CampaignError(f"--requirement {requirement!r} and --objective {objective!r}: "
                                "give one of them (a requirement's own margin is the objective)")
        names = [r.name for r in requirements(study)]
        if requirement not in names:
            raise CampaignError(f"--requirement = {requirement!r}: not a requirement of the "
                                f"study's plant (sim.plant = {study.sim.plant!r}); allowed: "
                                f"{', '.join(names)}")
        return margin_column(requirement)
    objective = "margin" if objective is None else objective
    if objective not in OBJECTIVES:
        raise CampaignError(f"--objective = {objective!r}: must be one of "
                            f"{', '.join(OBJECTIVES)}")
    return objective


def objective_values(rows: pd.DataFrame, study: Study, name: str) -> np.ndarray:
    """The objective ``name`` of each row (:func:`objective_name`)."""
    if name == "soft":
        return soft_margin(rows, study)
    return rows[name].to_numpy(float)


def best_of(rows: pd.DataFrame, column: str = "margin") -> dict:
    """The row of the lowest ``column`` (first on ties): its draw, value, margin,
    requirement attaining the margin, status."""
    i = int(np.argmin(rows[column].to_numpy()))
    r = rows.iloc[i]
    return {"draw": int(r["draw"]), "objective": float(r[column]), "margin": float(r["margin"]),
            "requirement": str(r["margin_requirement"]), "status": str(r["status"])}


def first_failure(rows: pd.DataFrame, column: str = "margin") -> int | None:
    """Simulations used up to and including the first row whose ``column`` is below 0
    (None: none)."""
    bad = np.flatnonzero(~(rows[column].to_numpy(float) >= 0))
    return int(bad[0]) + 1 if len(bad) else None


def run_search(study_path, out=None, *, budget: int, population: int | None = None,
               seed: int | None = None, stop_at_failure: bool = False,
               baseline: bool = True, progress: bool = True, objective: str | None = None,
               requirement: str | None = None, study: Study | None = None,
               text: str | None = None, refine: bool = False,
               refine_budget: int | None = None) -> Path:
    """Run (or resume) the search and write its folder (default
    ``runs/<name>-search``); returns it. ``study``/``text``: the study already read
    (a caller that checked it), else read once from ``study_path``. ``refine``: then
    refine its best point (:func:`hmc_jax.robust.refine.run_refine`, at most
    ``refine_budget`` flights)."""
    study_path = Path(study_path)
    if study is None:
        text = read_text(study_path)
        study = loads(text, str(study_path))
    space = Space.of(study)
    budget, pop, seed = check_arguments(study, budget, population, seed)
    column = objective_name(study, objective, requirement)
    if refine:
        from . import refine as refine_mod
        refine_budget = refine_mod.check_arguments(study, column, refine_budget)
    elif refine_budget is not None:
        raise CampaignError(f"--refine-budget = {refine_budget!r} without --refine: give "
                            "--refine too, or leave --refine-budget out")
    default = f"{study.study.name}-search" + (f"-{requirement}" if requirement else "")
    out = Path(out) if out is not None else Path("runs") / default
    ident = output.identity("search", study, seed, pop, budget=budget, objective=column,
                            stop_at_failure=bool(stop_at_failure), baseline=bool(baseline))
    with output.open_folder(out, ident, text, FLAGS) as old:
        if not output.complete(old):
            _search(out, study, study_path, space, ident, column, budget, pop, seed,
                    stop_at_failure, baseline, progress)
        if refine:
            refine_mod.run_refine(out, study, column, refine_budget, seed, progress)
        return out


def _search(out, study, study_path, space, ident, column, budget, pop, seed,
            stop_at_failure, baseline, progress) -> Path:
    lower, upper = space.search_bounds()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=budget * (2 if baseline else 1), unit="sim", file=sys.stderr,
                   desc=f"{study.study.name} search")
    ev = Evaluator(study, seed, pop, progress=bar, store=out / output.CHUNKS)
    gens: list[pd.DataFrame] = []
    t0 = time.perf_counter()

    def evaluate(y, generation):
        rows = ev(space.from_search(y))
        rows.insert(2, "generation", generation)
        rows.insert(3, "objective", objective_values(rows, study, column))
        for j, n in enumerate(space.names):
            rows[f"y_{n}"] = y[:, j]
        gens.append(rows)
        return rows["objective"].to_numpy(float)

    res = cmaes.minimize(evaluate, lower, upper, budget=budget, popsize=pop, seed=seed,
                         stop_below=0.0 if stop_at_failure else None)
    rows = pd.concat(gens, ignore_index=True)
    t_search = time.perf_counter() - t0
    tables = {"draws.parquet": rows}
    base_info = None
    if baseline:
        t1 = time.perf_counter()
        n = len(rows)
        ev_b = Evaluator(study, seed, pop, progress=bar, setup=ev._setup,
                         store=out / output.BASELINE_CHUNKS)
        base = ev_b(unit_points("mc", seed, np.arange(n), space.names, n))
        base.insert(2, "objective", objective_values(base, study, column))
        tables["baseline.parquet"] = base
        base_info = {"sampler": "mc", "seed": seed, "draws": n,
                     "best": best_of(base, "objective"),
                     "first_failure_after": first_failure(base, "objective"),
                     "failures": int((~(base["objective"].to_numpy(float) >= 0)).sum()),
                     "seconds": time.perf_counter() - t1, "simulated": ev_b.flown}
    if bar is not None:
        bar.close()
    failing = ~(rows["objective"].to_numpy(float) >= 0)
    manifest = {
        "identity": ident,
        "study_file": str(study_path),
        "search": {"method": "CMA-ES (cma package)", "objective": column, "budget": budget,
                   "population": pop, "evaluations": len(rows),
                   "generations": int(rows["generation"].max()) + 1,
                   "stopped": res.stopped, "restarts": res.restarts,
                   "stop_at_failure": stop_at_failure, "space": list(space.names),
                   "lower": lower.tolist(), "upper": upper.tolist(),
                   "normal_search_bound": NORMAL_SEARCH_BOUND,
                   "best": best_of(rows, "objective"),
                   "first_failure_after": first_failure(rows, "objective"),
                   "failures": int(failing.sum()),
                   "failing_any_requirement": int((~rows["passed"].astype(bool)).sum()),
                   "seconds": t_search, "simulated": ev.flown},
        "baseline": base_info,
    }
    return output.finish(out, manifest, tables, study)


def stored_count(out: Path) -> int:
    """Simulations a (possibly interrupted) search folder holds, for the resume line."""
    return output.stored_count(out) if Path(out).is_dir() else 0


__all__ = ["OBJECTIVES", "best_of", "check_arguments", "first_failure", "objective_name",
           "objective_values", "run_search", "stored_count"]
