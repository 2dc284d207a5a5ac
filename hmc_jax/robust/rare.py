"""``hmc-jax rare STUDY``: the failure probability by subset simulation.

Failure is ``margin < 0`` (a requirement broken, or a draw not ``ok``). Subset
simulation (Au & Beck 2001, :func:`hmc_jax.robust.subset.subset_simulation`) writes
p_f = P(m < 0) as a product of conditional probabilities of nested events
{m < b_1} ⊃ {m < b_2} ⊃ … ⊃ {m < 0}, each ≈ p0, estimated by Markov chains in the
standard normal space of the dispersions (:mod:`hmc_jax.robust.space`); the engine
flies batches of ``p0 · N``. Independent runs (seeds ``seed, seed + 1, …``) are added
until the pooled estimate's coefficient of variation is at most ``--target-cov`` or the
budget is spent (:func:`hmc_jax.robust.subset.combine`); the manifest says which. The
runs go several at a time (:mod:`hmc_jax.robust.lockstep`): a batch holds the next chain
step of each run in flight and, where room is left (a plateau level's few chains), the
next run's points; the runs pooled and each run's samples are those of one run after
another. A run started that way and then not needed (``cancelled`` in the manifest) is
stopped; its rows stay (``run`` beyond the pooled ones), it is not pooled. The folder
is written as the runs go (:mod:`hmc_jax.robust.output`: one file per batch); killed,
the same command resumes, to the same rows. Every evaluation is a row of
``draws.parquet`` (its parameters, standard normal coordinates ``z_NAME``, metrics,
margin, ``run``, ``level``, ``chain``), in evaluation order; the failing ones are those
with ``passed`` false.

The limit state is the draw margin, or with ``--requirement NAME`` that requirement's
own margin ``margin_NAME`` (failure: it is below 0; the identity then holds
``limit_state``). ``--method form`` estimates the same probability by FORM and
importance sampling at its design point instead (:mod:`hmc_jax.robust.rare_form`); the
identity of such a folder holds ``method = "form"`` (a subset-simulation folder's has
no ``method``, as before the option existed), and a folder of the other method is
refused naming ``--method``.

The rows are not a random sample of the dispersions (the chains concentrate near the
failure domain): their pass rate is not a probability; the estimate is.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd

from ..campaign import folder
from ..errors import CampaignError
from ..study import Study, loads, read_text
from . import lockstep, output, subset
from .evaluate import Evaluator
from .search import objective_name
from .space import Space

DEFAULT_PER_LEVEL, DEFAULT_P0, DEFAULT_BUDGET = 500, 0.1, 100_000
#: ``--method``: subset simulation (the default) or FORM with importance sampling
METHODS = ("subset", "form")
#: the flags that set each identity key, for the message refusing another run's folder
FLAGS = {"seed": "--seed", "chunk": "--per-level × --p0", "budget": "--budget",
         "per_level": "--per-level", "p0": "--p0", "target_cov": "--target-cov",
         "max_levels": "max_levels", "limit_state": "--requirement", "method": "--method",
         "study_sha256": "the study", "study_name": "the study"}


def check_arguments(study, target_cov, per_level, p0, budget, seed, defensive=None):
    """The arguments with defaults, or CampaignError naming the flag (``defensive``:
    FORM's, refused here)."""
    if defensive is not None:
        raise CampaignError(f"--defensive = {defensive!r}: the mixture weight of FORM's "
                            "importance sampling, not used by subset simulation; give it "
                            "with --method form, or leave it out")
    seed = study.campaign.seed if seed is None else seed
    n = DEFAULT_PER_LEVEL if per_level is None else per_level
    p0 = DEFAULT_P0 if p0 is None else p0
    budget = DEFAULT_BUDGET if budget is None else budget
    if isinstance(target_cov, bool) or not isinstance(target_cov, (int, float)) \
            or not 0.0 < target_cov < 1.0 or math.isnan(target_cov):
        raise CampaignError(f"--target-cov = {target_cov!r}: must be a number in (0, 1)")
    if isinstance(p0, bool) or not isinstance(p0, (int, float)) or not 0.0 < p0 <= 0.5 \
            or abs(1.0 / p0 - round(1.0 / p0)) > 1e-9:
        raise CampaignError(f"--p0 = {p0!r}: must be 1/k for an integer k >= 2 "
                            "(0.1, 0.2, 0.25, 0.5)")
    if isinstance(n, bool) or not isinstance(n, int) or n < 2 or \
            abs(n * p0 - round(n * p0)) > 1e-9 or round(n * p0) < 1:
        raise CampaignError(f"--per-level = {n!r}: must be an integer with per-level × p0 "
                            f"a whole number of chains (p0 = {p0:g}), e.g. "
                            f"{max(round(1 / p0), 1) * 50}")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < n:
        raise CampaignError(f"--budget = {budget!r}: must be an integer of at least one "
                            f"level, --per-level = {n} simulations")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 32:
        raise CampaignError(f"--seed = {seed!r}: must be an integer in [0, 2**32)")
    return float(target_cov), n, float(p0), budget, seed


def _level_dict(lv) -> dict:
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v)
            for k, v in asdict(lv).items()}


def default_out(study: Study, method: str = "subset", requirement: str | None = None) -> Path:
    """``runs/<name>-rare``, ``-form`` for FORM, ``-<requirement>`` for one's own margin."""
    return Path("runs") / (f"{study.study.name}-rare" + ("-form" if method == "form" else "")
                           + (f"-{requirement}" if requirement else ""))


def check_method(out: Path, method: str) -> None:
    """CampaignError naming ``--method`` for an unknown method, or a folder ``out`` that
    holds a run of the other method (read without the lock, before anything runs)."""
    if method not in METHODS:
        raise CampaignError(f"--method = {method!r}: must be one of {', '.join(METHODS)}")
    man = folder.read_manifest(out) if (Path(out) / folder.MANIFEST).is_file() else None
    ident = (man or {}).get("identity", {})
    if man is not None and ident.get("kind") == "rare":
        found = ident.get("method", "subset")
        if found != method:
            raise CampaignError(f"--method = {method!r}: --out {str(out)!r} holds a rare "
                                f"folder of --method {found}, which is not resumed as "
                                f"--method {method}; give a new folder (or repeat its "
                                f"command, with --method {found})")


def run_rare(study_path, out=None, *, target_cov: float = 0.2, per_level: int | None = None,
             p0: float | None = None, budget: int | None = None, seed: int | None = None,
             max_levels: int = 20, progress: bool = True, study: Study | None = None,
             text: str | None = None, method: str = "subset",
             requirement: str | None = None, defensive: float | None = None) -> Path:
    """Estimate p_f and write (or resume) the folder (default :func:`default_out`);
    returns it. ``study``/``text``: the study already read, else read once. ``method``:
    one of :data:`METHODS`; ``requirement``: the limit state is that requirement's own
    margin instead of the draw margin; ``defensive``: FORM's importance sampling mixture
    weight of the nominal density (:func:`hmc_jax.robust.form.importance_sampling`)."""
    study_path = Path(study_path)
    if study is None:
        text = read_text(study_path)
        study = loads(text, str(study_path))
    space = Space.of(study)
    column = objective_name(study, None, requirement)
    out = Path(out) if out is not None else default_out(study, method, requirement)
    check_method(out, method)
    if method == "form":
        from .rare_form import run_form
        return run_form(study_path, out, study, text, target_cov=target_cov,
                        per_level=per_level, p0=p0, budget=budget, seed=seed, column=column,
                        progress=progress, defensive=defensive)
    target_cov, n, p0, budget, seed = check_arguments(study, target_cov, per_level, p0,
                                                      budget, seed, defensive)
    chains = int(round(n * p0))
    # limit_state only when it is not the draw margin: older folders keep their identity
    extra = {} if column == "margin" else {"limit_state": column}
    ident = output.identity("rare", study, seed, chains, budget=budget, per_level=n, p0=p0,
                            target_cov=target_cov, max_levels=max_levels, **extra)
    with output.open_folder(out, ident, text, FLAGS) as old:
        if output.complete(old):
            return out
        return _rare(out, study, study_path, space, ident, target_cov, n, p0, budget, seed,
                     chains, max_levels, progress, column)


def _rare(out, study, study_path, space, ident, target_cov, n, p0, budget, seed, chains,
          max_levels, progress, column="margin") -> Path:
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(unit="sim", file=sys.stderr, desc=f"{study.study.name} subset simulation")
    ev = Evaluator(study, seed, chains, progress=bar, store=out / output.CHUNKS)
    t0 = time.perf_counter()
    frames: list[pd.DataFrame] = []

    def g(z, run, level, chain):
        """One engine batch: the points of the runs in flight (robust.lockstep)."""
        rows = ev(space.from_normal(z))
        for j, name in enumerate(space.names):
            rows[f"z_{name}"] = z[:, j]
        rows.insert(2, "run", run)
        rows.insert(3, "level", level)
        rows.insert(4, "chain", chain)
        frames.append(rows)
        return rows[column].to_numpy(float)

    # runs seed, seed + 1, … until the pooled CoV reaches the target (or a run stops
    # short, or the budget), several in flight so that a plateau level's batches are full
    pool = lockstep.run_pooled(g, space.d, batch=chains, n_per_level=n, p0=p0, seed=seed,
                               max_levels=max_levels, budget=budget, target_cov=target_cov)
    runs = list(pool.runs)
    if bar is not None:
        bar.close()
    if not runs:
        raise CampaignError(f"--budget = {budget!r}: too small for one level")  # unreachable
    rows = pd.concat(frames, ignore_index=True)
    zs, of = rows[[f"z_{m}" for m in space.names]].to_numpy(), rows["run"].to_numpy()
    for k, r in enumerate(runs):
        mine = of == k
        if not (np.array_equal(zs[mine], r.z) and np.array_equal(
                rows["level"].to_numpy()[mine], r.level) and np.array_equal(
                rows["chain"].to_numpy()[mine], r.chain)):
            raise RuntimeError("subset simulation: rows and evaluations disagree")  # a bug
    done = [r for r in runs if r.converged]
    p, cov, ci = subset.combine(done) if done else (math.nan, math.inf, (math.nan, math.nan))
    manifest = {
        "identity": ident,
        "study_file": str(study_path),
        "rare": {"method": "subset simulation (Au & Beck 2001), modified Metropolis",
                 "limit_state": column, "probability": p, "cov": cov,
                 "interval": list(ci), "confidence": 0.95,
                 "target_cov": target_cov, "reached_target": bool(cov <= target_cov),
                 "per_level": n, "p0": p0, "budget": budget, "evaluations": len(rows),
                 "failing": int((~(rows[column].to_numpy(float) >= 0)).sum()),
                 "space": list(space.names),
                 "seconds": time.perf_counter() - t0, "simulated": ev.flown,
                 "batches": pool.batches,
                 "cancelled": [{"run": len(runs) + i, "seed": seed + len(runs) + i,
                                "evaluations": e} for i, e in enumerate(pool.cancelled)],
                 "runs": [{"seed": seed + k, "probability": r.probability, "cov": r.cov,
                           "interval": list(r.interval), "evaluations": r.evaluations,
                           "converged": r.converged, "stopped": r.stopped,
                           "levels": [_level_dict(lv) for lv in r.levels]}
                          for k, r in enumerate(runs)]},
    }
    return output.finish(out, manifest, {"draws.parquet": rows}, study)
