"""Simulations needed to (a) find a first failure and (b) estimate p_f to a CoV of 0.3,
by plain Monte Carlo, subset simulation and the worst-case search, on the analytic
problem and on a study (default ``studies/mc/aero_wide.toml``).

    python benchmarks/rare_events.py --json OUT.json [--figure OUT.png]
        [--study studies/mc/aero_wide.toml] [--mc-draws 400] [--per-level 300]
        [--population 32] [--search-budget 320] [--skip-study]
        [--first-failure] [--only first-failure] [--first-failure-seeds 5]
        [--first-failure-studies aero_wide,rare_tiny] [--first-failure-budget 320]
        [--first-failure-population P] [--first-failure-dir DIR]

Analytic problem (Au & Beck 2001's test case form): g(u) = β − Σ u_i / √d, u ~ N(0, I_d),
d = 10, failure g < 0, p_f = Φ(−β) exactly; β = 3 and 4.5. The same algorithms as the
commands (:mod:`hmc_jax.robust.subset`, :mod:`hmc_jax.robust.cmaes`) on it:

- Monte Carlo: (a) the index of the first failing draw of one seeded stream; (b) the
  first n at which the running estimate's CoV sqrt((1 − p̂)/(n p̂)) ≤ 0.3 (with at least
  one failure), and the analytic n = (1 − p)/(p · 0.09) beside it;
- subset simulation (N = 1000 per level, p0 = 0.1): (a) evaluations until the first
  failing sample; (b) evaluations of independent runs pooled until the CoV ≤ 0.3;
- search (CMA-ES on g over |u_i| ≤ 4, population 32): (a) evaluations until g < 0; (b)
  none — a search gives no probability;
- FORM (:mod:`hmc_jax.robust.form`, key ``form``): improved HL-RF from u0 = 0 with the
  exact gradient (−1/√d each), then importance sampling at its design point, batches of
  100, to a CoV of 0.3: β, Φ(−β), the HL-RF evaluations of g (each with its gradient,
  every line-search trial counted), the samples, estimate, CoV and interval of the
  importance sampling, and ``flights`` = HL-RF evaluations + samples. On the study each
  HL-RF evaluation also carries its forward-mode derivative, a cost measured separately
  (a flight with its JVPs is not one flight); here the gradient is free. g is linear, so
  HL-RF is exact after one step and Φ(−β) is the exact p_f; the sampling checks it. Under
  ``openturns`` (when it imports): ot.FORM (AbdoRackwitz, its default tolerances, from the
  origin) on the same g as a SymbolicFunction of ot.Normal(d), its β and calls of the
  optimiser, and ot.ProbabilitySimulationAlgorithm with ImportanceSamplingExperiment at
  its design point, blocks of 100 to a CoV of 0.3 (seed 0): estimate, CoV, samples.

Study: the real commands' code paths (``run_campaign``, ``run_rare`` with
``--target-cov 0.3``, ``run_search --stop-at-failure``) into a temporary folder, the
counts read from their folders: (a) first failing row; (b) for Monte Carlo the
sequential rule above on the campaign's rows (or "not reached" within --mc-draws), for
subset simulation the evaluations it used. Every count is a number of flights; the
seconds are wall time on this machine (the ratio between methods is the point, not the
seconds).

First failures by search objective (``--first-failure``, or ``--only first-failure`` for
these rows alone; the JSON's key ``first_failure``): per study of
``--first-failure-studies`` (a name of :data:`FIRST_FAILURE_STUDIES` or a path) and per
seed s = 1..``--first-failure-seeds``, the simulations to a first failure of (i) plain
Monte Carlo: ``run_campaign(study, draws=B, seed=s)`` (the study's chunk), the first row
in draw order with ``passed`` false, + 1; (ii) ``run_search(..., objective="margin")``
and (iii) ``run_search(..., objective="soft")``, both ``--stop-at-failure
--no-baseline --budget B --seed s``, the manifest's ``first_failure_after``. B =
``--first-failure-budget``, the population ``--first-failure-population`` (default: the
search's own default, the study's chunk capped at 32). A run that finds no failure in its
B simulations gives None; in the median it counts as B + 1 (above every reached value),
and a median that lands on one is reported as the string "> B".
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TARGET = 0.3


def sequential_mc(failed: np.ndarray, target: float = TARGET) -> int | None:
    """Smallest n with ≥ 1 failure among the first n and sqrt((1 − p̂)/(n p̂)) ≤ target."""
    k = np.cumsum(failed)
    n = np.arange(1, len(failed) + 1)
    p = k / n
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = np.sqrt((1 - p) / (n * p))
    hit = np.flatnonzero((k > 0) & (cov <= target))
    return int(hit[0]) + 1 if len(hit) else None


def analytic(beta: float, d: int = 10, seed: int = 0) -> dict:
    from hmc_jax.robust import cmaes, subset
    p = float(stats.norm.cdf(-beta))
    g = lambda z: beta - np.asarray(z).sum(axis=1) / math.sqrt(d)  # noqa: E731
    rng = np.random.default_rng(seed)
    # Monte Carlo, streamed in blocks until the CoV rule is met
    fails, first, n_cov = [], None, None
    while n_cov is None and sum(len(f) for f in fails) < 50_000_000:
        f = g(rng.standard_normal((200_000, d))) < 0
        fails.append(f)
        allf = np.concatenate(fails)
        if first is None and allf.any():
            first = int(np.argmax(allf)) + 1
        n_cov = sequential_mc(allf)
    # subset simulation
    calls, runs = {"n": 0, "first": None}, []

    def counted(z):
        v = g(z)
        if calls["first"] is None and (v < 0).any():
            calls["first"] = calls["n"] + int(np.argmax(v < 0)) + 1
        calls["n"] += len(v)
        return v
    while True:
        runs.append(subset.subset_simulation(counted, d, n_per_level=1000, p0=0.1,
                                             seed=seed + len(runs)))
        est, cov, ci = subset.combine(runs)
        if cov <= TARGET:
            break
    # search
    seen = {"n": 0, "first": None}

    def obj(x, gen):
        v = g(x)
        if seen["first"] is None and (v < 0).any():
            seen["first"] = seen["n"] + int(np.argmax(v < 0)) + 1
        seen["n"] += len(v)
        return v
    cmaes.minimize(obj, -4 * np.ones(d), 4 * np.ones(d), budget=3200, popsize=32, seed=seed,
                   stop_below=0.0)
    return {"problem": f"g = {beta:g} - sum(u)/sqrt({d})", "p_true": p,
            "mc": {"first_failure": first, "cov_0.3": n_cov,
                   "cov_0.3_analytic": math.ceil((1 - p) / (p * TARGET ** 2))},
            "subset": {"first_failure": calls["first"], "cov_0.3": calls["n"],
                       "estimate": est, "cov": cov, "interval": list(ci), "runs": len(runs)},
            "search": {"first_failure": seen["first"], "cov_0.3": None},
            "form": form_part(beta, d, seed)}


def form_part(beta: float, d: int = 10, seed: int = 0) -> dict:
    """FORM (improved HL-RF) and importance sampling at its design point on
    g = β − Σ u_i/√d, and OpenTURNS' FORM and importance sampling beside them (the
    module docstring)."""
    from hmc_jax.robust import form
    g = lambda z: beta - np.asarray(z).sum(axis=1) / math.sqrt(d)  # noqa: E731
    r = form.hlrf(lambda z: (g(z), np.full(np.shape(z), -1.0 / math.sqrt(d))), d)
    s = form.importance_sampling(g, r.design_point, n_per_batch=100, target_cov=TARGET,
                                 seed=seed)
    out = {"beta": r.beta, "pf_form": r.pf, "converged": r.converged,
           "iterations": r.iterations, "evaluations_with_gradient": r.evaluations,
           "is_samples": s.samples, "is_failures": s.failures, "estimate": s.probability,
           "cov": s.cov, "interval": list(s.interval), "is_converged": s.converged,
           "flights": r.evaluations + s.samples, "cov_0.3": r.evaluations + s.samples}
    try:
        import openturns as ot
    except ImportError:
        return out
    f = ot.SymbolicFunction([f"u{i}" for i in range(d)],
                            [f"{beta!r}-({'+'.join(f'u{i}' for i in range(d))})/sqrt({d})"])
    event = ot.ThresholdEvent(ot.CompositeRandomVector(f, ot.RandomVector(ot.Normal(d))),
                              ot.Less(), 0.0)
    solver = ot.AbdoRackwitz()
    solver.setStartingPoint([0.0] * d)
    algo = ot.FORM(solver, event)
    algo.run()
    res = algo.getResult()
    ot.RandomGenerator.SetSeed(seed)
    design = res.getStandardSpaceDesignPoint()
    sim = ot.ProbabilitySimulationAlgorithm(event, ot.ImportanceSamplingExperiment(
        ot.Normal(design, ot.Point([1.0] * d), ot.CorrelationMatrix(d))))
    sim.setBlockSize(100)
    sim.setMaximumOuterSampling(100_000)
    sim.setMaximumCoefficientOfVariation(TARGET)
    sim.run()
    sr = sim.getResult()
    out["openturns"] = {
        "version": ot.__version__, "beta": res.getHasoferReliabilityIndex(),
        "pf_form": res.getEventProbability(),
        "form_calls": res.getOptimizationResult().getCallsNumber(),
        "is_estimate": sr.getProbabilityEstimate(), "is_cov": sr.getCoefficientOfVariation(),
        "is_samples": sr.getOuterSampling() * sr.getBlockSize()}
    return out


def study_part(study: Path, mc_draws: int, per_level: int, population: int,
               budget: int) -> dict:
    from hmc_jax.campaign.run import run_campaign
    from hmc_jax.robust.rare import run_rare
    from hmc_jax.robust.search import run_search
    tmp = Path(tempfile.mkdtemp(prefix="hmc-rare-bench-"))
    out: dict = {"study": str(study)}
    t0 = time.perf_counter()
    run_campaign(study, tmp / "mc", draws=mc_draws, progress=True)
    mc = pd.read_parquet(tmp / "mc" / "draws.parquet").sort_values("draw")
    failed = ~mc["passed"].to_numpy(bool)
    k = int(failed.sum())
    lo, hi = stats.binomtest(k, len(mc)).proportion_ci(0.95, method="exact")
    out["mc"] = {"draws": len(mc), "failures": k, "estimate": k / len(mc),
                 "interval": [lo, hi], "first_failure": (int(np.argmax(failed)) + 1
                                                         if k else None),
                 "cov_0.3": sequential_mc(failed), "seconds": time.perf_counter() - t0}
    t0 = time.perf_counter()
    run_rare(study, tmp / "rare", target_cov=TARGET, per_level=per_level, progress=True)
    man = json.loads((tmp / "rare" / "manifest.json").read_text())["rare"]
    rows = pd.read_parquet(tmp / "rare" / "draws.parquet").sort_values("draw")
    bad = ~rows["passed"].to_numpy(bool)
    out["subset"] = {"estimate": man["probability"], "cov": man["cov"],
                     "interval": man["interval"], "runs": len(man["runs"]),
                     "reached_target": man["reached_target"],
                     "first_failure": int(np.argmax(bad)) + 1 if bad.any() else None,
                     "cov_0.3": man["evaluations"] if man["reached_target"] else None,
                     "evaluations": man["evaluations"], "levels": man["runs"][0]["levels"],
                     "seconds": time.perf_counter() - t0}
    t0 = time.perf_counter()
    run_search(study, tmp / "search", budget=budget, population=population,
               stop_at_failure=True, baseline=False, progress=True)
    s = json.loads((tmp / "search" / "manifest.json").read_text())["search"]
    out["search"] = {"first_failure": s["first_failure_after"], "cov_0.3": None,
                     "evaluations": s["evaluations"], "best": s["best"],
                     "seconds": time.perf_counter() - t0}
    # do the two estimates agree? their 95 % intervals overlap
    a, b = out["mc"]["interval"], out["subset"]["interval"]
    out["agree"] = bool(a[0] <= b[1] and b[0] <= a[1])
    out["folders"] = str(tmp)
    return out


#: short names of ``--first-failure-studies``
FIRST_FAILURE_STUDIES = {"aero_wide": "studies/mc/aero_wide.toml",
                         "rare_tiny": "tests/data/rare_tiny.toml"}
FIRST_FAILURE_METHODS = ("mc", "search_margin", "search_soft")


def median_first(values: list, budget: int):
    """Median of first-failure counts with None (not reached in ``budget``) counted as
    ``budget + 1``; a median at or above that is reported as ``"> budget"``."""
    m = float(np.median([budget + 1 if v is None else v for v in values]))
    return f"> {budget}" if m > budget else m


def first_failure_part(studies: list[str], seeds: int, budget: int, population: int | None,
                       work: Path | None = None) -> dict:
    """Simulations to a first failure of plain Monte Carlo, CMA-ES on the draw margin and
    CMA-ES on the soft margin, per study and seed (the module docstring)."""
    from hmc_jax.campaign.run import run_campaign
    from hmc_jax.robust.search import run_search
    work = Path(tempfile.mkdtemp(prefix="hmc-first-failure-")) if work is None else work
    out: dict = {"budget": budget, "seeds": list(range(1, seeds + 1)),
                 "population": population if population is not None
                 else "the search's default: min(study chunk, 32)",
                 "median_rule": f"None (not reached within the budget) counts as budget + 1; "
                                f"a median above the budget is written '> budget'",
                 "folders": str(work), "studies": {}}
    for name in studies:
        path = ROOT / FIRST_FAILURE_STUDIES.get(name, name)
        tag = Path(path).stem
        res: dict = {"study": str(path.relative_to(ROOT) if path.is_relative_to(ROOT)
                                  else path)}
        for m in FIRST_FAILURE_METHODS:
            res[m] = {"per_seed": {}, "requirement": {}, "seconds": {}}
        for s in out["seeds"]:
            t0 = time.perf_counter()
            folder = work / f"{tag}-mc-seed{s}"
            run_campaign(path, folder, draws=budget, seed=s, progress=False)
            rows = pd.read_parquet(folder / "draws.parquet").sort_values("draw")
            bad = np.flatnonzero(~rows["passed"].to_numpy(bool))
            mc = res["mc"]
            mc["per_seed"][s] = int(bad[0]) + 1 if len(bad) else None
            mc["requirement"][s] = (str(rows["margin_requirement"].iloc[bad[0]])
                                    if len(bad) else None)
            mc["seconds"][s] = time.perf_counter() - t0
            mc["chunk"] = json.loads((folder / "manifest.json").read_text())["identity"]["chunk"]
            for obj in ("margin", "soft"):
                t0 = time.perf_counter()
                folder = work / f"{tag}-search-{obj}-seed{s}"
                run_search(path, folder, budget=budget, population=population, seed=s,
                           stop_at_failure=True, baseline=False, progress=False,
                           objective=obj)
                man = json.loads((folder / "manifest.json").read_text())["search"]
                rows = pd.read_parquet(folder / "draws.parquet")
                # the first row failing any requirement, beside the objective's rule
                bad = np.flatnonzero(~rows["passed"].to_numpy(bool))
                r = res[f"search_{obj}"]
                r["per_seed"][s] = man["first_failure_after"]
                r.setdefault("first_not_passed", {})[s] = int(bad[0]) + 1 if len(bad) else None
                ff = man["first_failure_after"]
                r["requirement"][s] = (None if ff is None
                                       else str(rows["margin_requirement"].iloc[ff - 1]))
                r.setdefault("evaluations", {})[s] = man["evaluations"]
                r.setdefault("stopped", {})[s] = man["stopped"]
                r["population"] = man["population"]
                r["seconds"][s] = time.perf_counter() - t0
            print(f"{tag} seed {s}: " + ", ".join(f"{m} {res[m]['per_seed'][s]}"
                                                   for m in FIRST_FAILURE_METHODS),
                  file=sys.stderr, flush=True)
        for m in FIRST_FAILURE_METHODS:
            v = list(res[m]["per_seed"].values())
            res[m]["median"] = median_first(v, budget)
            res[m]["not_reached"] = sum(x is None for x in v)
        out["studies"][tag] = res
    return out


def figure(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    parts = [(f"analytic β = {b['problem'].split()[2]}", b) for b in res["analytic"]]
    if res.get("study"):
        parts.append((Path(res["study"]["study"]).stem, res["study"]))
    fig, axs = plt.subplots(1, 2, figsize=(11, 3.8), sharey=False)
    for ax, key, title in ((axs[0], "first_failure", "(a) simulations to a first failure"),
                           (axs[1], "cov_0.3", "(b) simulations to estimate p_f, CoV 0.3 (a search gives none)")):
        x = np.arange(len(parts))
        methods = (("mc", "C1"), ("subset", "C0")) + ((("search", "C2"),)
                                                      if key == "first_failure" else ())
        for j, (m, c) in enumerate(methods):
            v = [p[m].get(key) for _, p in parts]
            h = [np.nan if q is None else q for q in v]
            ax.bar(x + (j - 1) * 0.27, h, 0.27, color=c, label={"mc": "plain Monte Carlo",
                   "subset": "subset simulation", "search": "search (CMA-ES)"}[m])
            for xi, q in zip(x + (j - 1) * 0.27, v):
                if q is not None:
                    ax.text(xi, q * 1.15, f"{q:,}", ha="center", fontsize=7, va="bottom")
        ax.set_yscale("log")
        ax.set_ylim(top=ax.get_ylim()[1] * 20)
        ax.set_xticks(x, [n for n, _ in parts], fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel("simulations")
    axs[0].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--figure", default=None)
    ap.add_argument("--study", default=str(ROOT / "studies/mc/aero_wide.toml"))
    ap.add_argument("--mc-draws", type=int, default=400)
    ap.add_argument("--per-level", type=int, default=300)
    ap.add_argument("--population", type=int, default=32)
    ap.add_argument("--search-budget", type=int, default=320)
    ap.add_argument("--skip-study", action="store_true")
    ap.add_argument("--first-failure", action="store_true",
                    help="add the first-failure rows by search objective (key first_failure)")
    ap.add_argument("--only", choices=("first-failure",), default=None,
                    help="run only these rows (not the analytic problem and the study part)")
    ap.add_argument("--first-failure-seeds", type=int, default=5)
    ap.add_argument("--first-failure-studies", default="aero_wide,rare_tiny",
                    help=f"comma-separated: {', '.join(FIRST_FAILURE_STUDIES)} or paths")
    ap.add_argument("--first-failure-budget", type=int, default=320,
                    help="simulations per search and Monte Carlo draws per seed")
    ap.add_argument("--first-failure-population", type=int, default=None,
                    help="CMA-ES population (default: the search's, min(study chunk, 32))")
    ap.add_argument("--first-failure-dir", default=None,
                    help="keep the runs' folders here (a complete one is reused)")
    ap.add_argument("--figure-only", metavar="JSON", default=None,
                    help="redraw --figure from a results file instead of measuring")
    a = ap.parse_args(argv)
    if a.figure_only:
        figure(json.loads(Path(a.figure_only).read_text()), Path(a.figure))
        return 0
    import _machine
    res = {"machine": {**_machine.info(), "python": platform.python_version(),
                       "cpus": __import__("os").cpu_count()}}
    if a.only is None:
        res["analytic"] = [analytic(3.0), analytic(4.5)]
    if a.first_failure or a.only == "first-failure":
        t0 = time.perf_counter()
        res["first_failure"] = first_failure_part(
            [n.strip() for n in a.first_failure_studies.split(",") if n.strip()],
            a.first_failure_seeds, a.first_failure_budget, a.first_failure_population,
            None if a.first_failure_dir is None else Path(a.first_failure_dir))
        res["first_failure"]["seconds"] = time.perf_counter() - t0
    if a.only is None and not a.skip_study:
        res["study"] = study_part(Path(a.study), a.mc_draws, a.per_level, a.population,
                                  a.search_budget)
    Path(a.json).write_text(json.dumps(res, indent=1, default=str))
    if a.figure and "analytic" in res:
        figure(res, Path(a.figure))
    print(json.dumps(res, indent=1, default=str)[:4000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
