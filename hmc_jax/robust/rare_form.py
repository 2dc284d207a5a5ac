"""``hmc-jax rare STUDY --method form``: the failure probability by FORM and importance
sampling at its design point.

The limit state is g(z) = a margin of the flight whose dispersed values are those of the
standard normal point z (u = Φ(z), :meth:`hmc_jax.robust.space.Space.from_normal`): the
draw margin m = min_r m_r (the limit state of subset simulation), or with
``--requirement NAME`` that requirement's own margin ``margin_NAME``; failure is g < 0.

1. **Design point** (:func:`hmc_jax.robust.form.hlrf`, improved HL-RF, from the
   nominal point z_0 = 0): each call of g is one batch of :data:`HLRF_STEPS` flights with
   derivatives (:class:`hmc_jax.robust.derivatives.Differentiator`: forward mode through
   the closed loop; the trial step lengths of one line search fill the batch, a single
   point is padded; every one with the measurement noise realisation of draw 0, so g is
   one deterministic function of z). The gradient is

       ∂g/∂z_j = ∂m_a/∂p_j · dp_j/dz_j,

   m_a the margin of the requirement attaining the minimum at that point (the minimum
   is differentiable almost everywhere, with the active one's derivative), dp/dz the
   derivative of the dispersion's inverse CDF at Φ(z)
   (:meth:`~hmc_jax.robust.space.Space.normal_derivative`).
   It gives β (signed: negative when the nominal flight fails), p_f(FORM) = Φ(−β), the
   design point z* and the importance factors α = −∇g/‖∇g‖ at z*. A start whose gradient
   is zero (the margin held by a requirement no dispersion moves) is refused before
   anything is written (:func:`hmc_jax.robust.derivatives.check_moves`).
2. **Importance sampling** (:func:`hmc_jax.robust.form.importance_sampling`): draws
   z ~ N(z*, I) weighted by φ(z)/φ(z − z*), ``--per-level`` flights per batch (here the
   importance sampling batch, default :data:`DEFAULT_BATCH`; no derivatives, the ordinary
   :class:`~hmc_jax.robust.evaluate.Evaluator`) until the estimate's CoV is at most
   ``--target-cov`` with a failure, or ``--budget`` flights. It is unbiased whatever the
   curvature of the limit state (Φ(−β) is exact only for a linear one) and whether or
   not HL-RF converged (a poor centre costs samples, not correctness).

The folder (:mod:`hmc_jax.robust.output`, kind ``rare``, identity with ``method =
"form"``: a subset-simulation folder is not resumed as this, nor this as one):
``draws.parquet`` holds the importance sampling rows in evaluation order (parameters,
``z_NAME``, metrics, margins, ``weight`` = φ(z)/q(z), ``batch``; with ``--defensive λ``
also ``from_nominal``, the draws of the mixture's nominal component), so ``report``,
``replay`` and ``compare`` read it; ``form.json`` the design point and the estimate
(:func:`run_form`). Resuming: the HL-RF derivative flights (``chunks-derivatives/``) and the
importance sampling batches (``chunks/``) are stored as they finish and read back on a
rerun, which runs HL-RF again from the start on the stored values (deterministic: the
same points give the same design point, hence the same importance sampling draws, each
stored batch checked to hold the very points asked for). The start's derivative flights
are flown before the folder is opened (the refusal of a start that nothing moves writes
nothing) and stored once it is.

The rows are not a random sample of the dispersions (they crowd about z*): their pass
rate is not a probability; the weighted estimate is.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..campaign.draws import table_of_points
from ..errors import CampaignError
from ..files import remove_stale_temporaries, write_json
from ..study import Study
from . import form, output
from .derivatives import Differentiator, check_moves
from .evaluate import Evaluator
from .space import Space

FORM_FILE = "form.json"
#: the HL-RF derivative flights' batch files (:class:`~hmc_jax.robust.derivatives.Differentiator`)
DERIVATIVE_CHUNKS = "chunks-derivatives"
DEFAULT_BATCH, DEFAULT_BUDGET = 100, 100_000
#: HL-RF settings (:func:`hmc_jax.robust.form.hlrf`), part of the folder's identity
HLRF_TOL, HLRF_MAX_ITER, HLRF_STEPS, HLRF_LINE_SEARCH_CALLS = 1e-3, 30, 4, 3
FLAGS = {"seed": "--seed", "chunk": "--per-level (the importance sampling batch)",
         "budget": "--budget", "target_cov": "--target-cov", "method": "--method",
         "limit_state": "--requirement", "hlrf": "the hmc_jax version (HL-RF settings)",
         "defensive": "--defensive",
         "study_sha256": "the study", "study_name": "the study"}


def check_arguments(study, target_cov, per_level, p0, budget, seed, defensive=None):
    """``(target_cov, batch, budget, seed, defensive)`` with defaults, or CampaignError
    naming the flag."""
    if p0 is not None:
        raise CampaignError(f"--p0 = {p0!r}: not used by --method form (it is subset "
                            "simulation's level probability); leave it out")
    seed = study.campaign.seed if seed is None else seed
    n = DEFAULT_BATCH if per_level is None else per_level
    budget = DEFAULT_BUDGET if budget is None else budget
    if isinstance(target_cov, bool) or not isinstance(target_cov, (int, float)) \
            or not 0.0 < target_cov < 1.0 or math.isnan(target_cov):
        raise CampaignError(f"--target-cov = {target_cov!r}: must be a number in (0, 1)")
    if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= 4096:
        raise CampaignError(f"--per-level = {n!r}: with --method form, the importance "
                            "sampling batch (flights per engine batch): must be an integer "
                            "between 2 and 4096")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < n:
        raise CampaignError(f"--budget = {budget!r}: must be an integer of at least one "
                            f"importance sampling batch, --per-level = {n} simulations")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 32:
        raise CampaignError(f"--seed = {seed!r}: must be an integer in [0, 2**32)")
    lam = 0.0 if defensive is None else defensive
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0.0 <= lam < 1.0 \
            or math.isnan(lam):
        raise CampaignError(f"--defensive = {defensive!r}: the nominal density's share of "
                            "the importance sampling mixture: must be a number in [0, 1)")
    return float(target_cov), n, budget, seed, float(lam)


def identity(study, seed, n, budget, target_cov, column, defensive=0.0) -> dict:
    """The folder identity of a FORM run (``limit_state`` only for a requirement's own
    margin, as subset simulation's; ``defensive`` only when > 0: older folders keep
    theirs)."""
    extra = {} if column == "margin" else {"limit_state": column}
    if defensive > 0:
        extra["defensive"] = defensive
    return output.identity("rare", study, seed, n, method="form", budget=budget,
                           target_cov=target_cov, **extra,
                           hlrf={"tol": HLRF_TOL, "max_iter": HLRF_MAX_ITER,
                                 "steps": HLRF_STEPS,
                                 "line_search_calls": HLRF_LINE_SEARCH_CALLS,
                                 "start": "origin"})


def run_form(study_path: Path, out: Path, study: Study, text: str, *, target_cov: float,
             per_level, p0, budget, seed, column: str, progress: bool,
             defensive: float | None = None) -> Path:
    """FORM, then importance sampling, into ``out`` (a new folder or this run's, to
    resume). ``form.json``: ``beta``, ``pf_form``, ``design_point`` (``z`` and the
    coefficient ``values`` there, by name), ``alpha`` (importance factors by name),
    ``iterations``, ``derivative_evaluations`` (points evaluated with derivatives),
    ``derivative_flights`` (engine batch slots, padding included; of them
    ``derivative_flights_flown`` by this process, the others read back), ``stopped`` (the HL-RF
    stop reason), ``beta_is_reliability_index`` (HL-RF converged) and ``warning`` (why
    not, else null), ``history``; ``importance_sampling``: ``probability``, ``cov``,
    ``interval`` (95 %; with no failing sample (0, a one-sided upper bound):
    ``one_sided``, ``bound_basis``, :func:`hmc_jax.robust.form.zero_failure_bound`),
    ``samples``, ``failures``, ``converged``, ``defensive`` (λ) and
    ``from_nominal`` (the draws of the nominal component),
    ``failing_weight_ess`` ((Σw)²/Σw² over the failing samples: how many of them carry
    the estimate) and ``largest_weight_share`` (the largest failing weight over their
    sum)."""
    space = Space.of(study)
    target_cov, n, budget, seed, lam = check_arguments(study, target_cov, per_level, p0,
                                                       budget, seed, defensive)
    diff = Differentiator(study, seed, HLRF_STEPS, column, flag="--method form",
                          noise_draw=0)
    ident = identity(study, seed, n, budget, target_cov, column, lam)
    # refused (another run's folder) or done before the costly design point
    found = output.found_manifest(out, ident, FLAGS, "FORM run")
    if output.complete(found):
        return out
    # stored derivative flights are read back (resuming); until the lock is held the
    # ones flown are only held (a new folder: nothing to read)
    diff.attach(out / DERIVATIVE_CHUNKS, write=False)

    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(unit="sim", file=sys.stderr, desc=f"{study.study.name} FORM design point")
    first: list = []  # HL-RF's first call (the start), flown before opening

    def g(z):
        if first and np.array_equal(first[0][0], z):
            d = first.pop()[1]
        else:
            first.clear()
            d = diff(space.from_normal(z), space.normal_derivative(z))
        if bar is not None:
            bar.update(len(z))
        return d.g, d.gradient

    # the start (HL-RF's first call), refused before anything is written if nothing
    # moves the limit state there
    z0 = np.zeros((1, space.d))
    d0 = diff(space.from_normal(z0), space.normal_derivative(z0))
    check_moves(d0, 0, "--method form", "the nominal point (z = 0)")
    first.append((z0, d0))
    with output.open_folder(out, ident, text, FLAGS, what="FORM run") as old:
        if output.complete(old):
            return out
        remove_stale_temporaries(out / DERIVATIVE_CHUNKS)  # of a writer killed mid-file
        diff.attach(out / DERIVATIVE_CHUNKS)
        res = form.hlrf(g, space.d, tol=HLRF_TOL, max_iter=HLRF_MAX_ITER, steps=HLRF_STEPS,
                        line_search_calls=HLRF_LINE_SEARCH_CALLS)
        if bar is not None:
            bar.close()
        t_form = time.perf_counter() - t0
        return _sample(out, study, study_path, space, ident, res, diff, column, target_cov,
                       n, budget, seed, t_form, progress, lam)


def _sample(out, study, study_path, space, ident, res, diff, column, target_cov, n, budget,
            seed, t_form, progress, lam) -> Path:
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(unit="sim", file=sys.stderr,
                   desc=f"{study.study.name} importance sampling")
    ev = Evaluator(study, seed, n, progress=bar, store=out / output.CHUNKS)
    frames: list[pd.DataFrame] = []
    t0 = time.perf_counter()

    def g_values(z):
        rows = ev(space.from_normal(z))
        for j, name in enumerate(space.names):
            rows[f"z_{name}"] = z[:, j]
        rows.insert(2, "batch", len(frames))
        frames.append(rows)
        return rows[column].to_numpy(float)

    isr = form.importance_sampling(g_values, res.design_point, n_per_batch=n,
                                   target_cov=target_cov, max_samples=budget, seed=seed,
                                   defensive=lam)
    if bar is not None:
        bar.close()
    rows = pd.concat(frames, ignore_index=True)
    zs = rows[[f"z_{m}" for m in space.names]].to_numpy()
    if not np.array_equal(zs, isr.z):
        raise RuntimeError("importance sampling: rows and evaluations disagree")  # a bug
    rows["weight"] = isr.weights
    if lam > 0:
        rows["from_nominal"] = isr.nominal
    failing = ~(rows[column].to_numpy(float) >= 0)
    wf = isr.weights[failing]
    # how many failing samples carry the estimate (Kish): a few large weights mean the
    # design point is not where most of the failure probability lies
    ess = float(wf.sum() ** 2 / np.sum(wf ** 2)) if wf.size else 0.0
    share = float(wf.max() / wf.sum()) if wf.size else 0.0
    z_star = res.design_point
    values = table_of_points(study, space.from_normal(z_star[None]), np.zeros(1, int))
    nominal = table_of_points(study, space.from_normal(np.zeros((1, space.d))),
                              np.zeros(1, int))
    named = lambda a: {m: float(v) for m, v in zip(space.names, a)}  # noqa: E731
    result = {
        "limit_state": column,
        "beta": res.beta, "pf_form": res.pf,
        "design_point": {"z": named(z_star),
                         "values": {m: float(values[m].iloc[0]) for m in space.names},
                         "nominal": {m: float(nominal[m].iloc[0]) for m in space.names},
                         "distance": float(np.linalg.norm(z_star))},
        "alpha": named(res.alpha),
        "iterations": res.iterations, "converged": res.converged, "stopped": res.stopped,
        # β is a reliability index only at a design point: a stopped run's is the
        # distance of its last iterate, and Φ(−β) no FORM estimate (issue 30)
        "beta_is_reliability_index": res.converged,
        "warning": (None if res.converged else
                    f"HL-RF did not converge (stopped: {res.stopped}, after "
                    f"{res.iterations} iterations): beta is the distance of its last "
                    "iterate, not a reliability index, and pf_form = Phi(-beta) is not a "
                    "FORM estimate; the importance sampling estimate does not rely on it"),
        "derivative_evaluations": res.evaluations, "derivative_calls": res.calls,
        "derivative_flights": diff.batches * diff.batch,
        "derivative_flights_flown": diff.flown, "derivative_batch": diff.batch,
        "history": [{"iteration": k, "z": named(z), "g": gk, "gradient_norm": gn,
                     "step": (res.steps[k - 1] if k else None)}
                    for k, (z, gk, gn) in enumerate(res.history)],
        "settings": ident["hlrf"], "seconds": t_form,
        "importance_sampling": {
            "probability": isr.probability, "cov": isr.cov, "interval": list(isr.interval),
            "confidence": 0.95, "samples": isr.samples, "failures": isr.failures,
            "converged": isr.converged, "one_sided": isr.one_sided,
            "bound_basis": isr.bound_basis, "target_cov": target_cov, "batch": n,
            "budget": budget, "seed": seed, "seconds": time.perf_counter() - t0,
            "simulated": ev.flown, "failing_weight_ess": ess,
            "largest_weight_share": share, "defensive": lam,
            "from_nominal": int(isr.nominal.sum())},
    }
    write_json(out / FORM_FILE, result)
    manifest = {
        "identity": ident,
        "study_file": str(study_path),
        "rare": {"method": "FORM (improved HL-RF) and importance sampling at the design "
                           "point",
                 "limit_state": column, "probability": isr.probability, "cov": isr.cov,
                 "interval": list(isr.interval), "confidence": 0.95,
                 "target_cov": target_cov, "reached_target": bool(isr.converged),
                 "defensive": lam,
                 "one_sided": isr.one_sided, "bound_basis": isr.bound_basis,
                 "beta": res.beta, "pf_form": res.pf, "hlrf_stopped": res.stopped,
                 "hlrf_converged": res.converged,
                 "iterations": res.iterations,
                 "derivative_evaluations": res.evaluations,
                 "batch": n, "budget": budget, "evaluations": len(rows),
                 "failing": int(failing.sum()), "space": list(space.names),
                 "seconds": t_form + time.perf_counter() - t0, "simulated": ev.flown,
                 "form_file": FORM_FILE},
    }
    return output.finish(out, manifest, {"draws.parquet": rows}, study)


__all__ = ["DEFAULT_BATCH", "DEFAULT_BUDGET", "FORM_FILE", "check_arguments", "run_form"]
