"""``hmc-jax tune STUDY --params NAME=LOW:HIGH[:log],... --draws N --budget B``: the
controller's own parameters that meet every requirement with the highest probability
over the dispersion, and an honest verdict on fresh draws.

**Common random numbers.** The N tuning draws are the study's sampler at ``--seed``
(:func:`hmc_jax.campaign.draws.sample`): draw i has the same plant, initial state,
command and noise key (``noise.run_key(seed, i)``) for every candidate, so two
candidates differ only by their parameters. One generation of λ candidates is one
engine batch of λ·N flights with per-draw controls (:class:`~hmc_jax.loops.engine.Controls`
with a leading axis, flight j = candidate j // N on draw j mod N): one compiled program
per (λ, N) for the whole tune.

**Search.** CMA-ES (:func:`hmc_jax.robust.cmaes.minimize`, the ``cma`` package) over the
unit box of the parameters (``:log`` ranges uniform in log), the study's own values
the first candidate of the first generation. The objective, minimised (``--objective``):

- ``failure`` (default): the failure fraction k/N over the common draws, ties broken by
  the mean m̄ of the draws' margins (the smallest per-requirement margin; a failed draw's
  −inf counted as −1, twice a bound): f = (k + (1 − tanh m̄)/2)/N, so a candidate with
  fewer failures always ranks first and one with as many ranks by m̄;
- ``quantile:Q``: −(the Q-quantile of the draws' margins), the inverted-CDF quantile
  (no interpolation through −inf);
- ``worst``: −(the smallest margin over the draws).

Structural parameters (``identifier.window=30|50|100``) are tuned over their stated set:
one program and one CMA-ES run of ``--budget`` flights' worth of candidates per value.

**Refinement** (``--refine``, with ``quantile:Q`` or ``worst``): L-BFGS-B from the best
candidate on the forward-mode gradient of the objective in the parameters, within
``--refine-radius`` of it, at most ``--refine-budget`` evaluations of the N common draws
(:mod:`hmc_jax.robust.tune_refine`); the refined point is the tuned one only where it
measured lower than the best.

**Verdict.** The best candidate (lowest objective over every generation, first on ties)
is written into ``tuned.toml`` (the study with the tuned values, runnable by every
command), and it and the study's own parameters are each flown as a campaign on
``--validate-draws`` fresh draws (``--validate-seed``, default seed + 1):
``DIR/validate-study`` and ``DIR/validate-tuned``, ordinary campaign folders, compared
draw by draw by :func:`hmc_jax.analysis.compare.compare` (Clopper-Pearson intervals,
McNemar's exact test per requirement and for all): ``validation.json``.

**Folder** (the campaign folder protocol, :mod:`hmc_jax.robust.output`):
``manifest.json`` (identity first), ``study.toml``, ``chunks/gen-*.parquet`` (every
generation's flights, written as each finishes and read back on a rerun: a killed tune
rerun with the same command ends bitwise as an uninterrupted one), ``flights.parquet``,
``candidates.parquet`` (one row per candidate: generation, values, objective, failures
per requirement), with ``--refine`` ``generations/refine-*.parquet`` and
``refine.parquet`` (one row per evaluation), ``tuned.toml``, the two validation
campaigns, ``validation.json``.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..campaign import draws as draws_mod
from ..campaign import records
from ..campaign.folder import KERNEL_COLUMN, read_manifest, read_parquet
from ..errors import CampaignError
from ..files import remove_stale_temporaries, write_parquet, write_text
from ..study import Study, loads, read_text
from ..study.requirements import margin_column, requirements
from . import cmaes, output, tunable, tune_refine
from .cmaes import MIN_POPSIZE

FLAGS = {"seed": "--seed", "chunk": "--population", "budget": "--budget",
         "objective": "--objective", "params": "--params", "draws": "--draws",
         "validate_draws": "--validate-draws", "validate_seed": "--validate-seed",
         "study_sha256": "the study", "study_name": "the study",
         "refine_budget": "--refine / --refine-budget", "refine_radius": "--refine-radius"}
from ..analysis.tune_report import (CANDIDATES, FLIGHTS, TUNED,  # noqa: E402,F401
                                    VALIDATE_STUDY, VALIDATE_TUNED, VALIDATION)
from ..analysis.tune_report import REFINE as REFINE_TABLE  # noqa: E402
#: the store of every generation's flights (read back on a rerun)
GENERATIONS = "generations"
#: a failed draw's margin (−inf) in the tie-breaking mean: twice a bound
FLOOR_MARGIN = -1.0


def parse_objective(objective: str | None) -> tuple[str, float | None]:
    """``(kind, q)`` of ``--objective``: ``failure``, ``quantile:Q`` (0 < Q < 1), ``worst``."""
    objective = "failure" if objective is None else objective
    if objective in ("failure", "worst"):
        return objective, None
    if objective.startswith("quantile:"):
        try:
            q = float(objective.split(":", 1)[1])
        except ValueError:
            q = math.nan
        if 0.0 < q < 1.0:
            return "quantile", q
    raise CampaignError(f"--objective = {objective!r}: must be failure, quantile:Q with "
                        "0 < Q < 1 (e.g. quantile:0.05), or worst")


def score(margin: np.ndarray, passed: np.ndarray, kind: str, q: float | None) -> dict:
    """The objective of one candidate from its N draws' margins and pass flags."""
    n = len(margin)
    k = int(np.sum(~passed))
    mean = float(np.mean(np.maximum(margin, FLOOR_MARGIN)))
    quant = float(np.quantile(margin, q, method="inverted_cdf")) if q is not None else math.nan
    worst = float(np.min(margin))
    if kind == "failure":
        f = (k + 0.5 * (1.0 - math.tanh(mean))) / n
    elif kind == "quantile":
        f = -quant
    else:
        f = -worst
    return {"objective": f, "failures": k, "failure_probability": k / n,
            "mean_margin": mean, "quantile_margin": quant, "worst_margin": worst}


class Flyer:
    """Flies generations of candidates on the common draws (one program per structural
    choice), storing each generation in the folder's chunk store."""

    def __init__(self, table: dict, structural: dict, rows: pd.DataFrame, seed: int,
                 store: Path, progress=None):
        self.table, self.structural = table, structural
        self.base = tunable.candidate_study(table, structural)
        self.rows, self.seed = rows, seed
        self.ids = rows["draw"].to_numpy(np.int64)
        self.store, self.progress, self.flown = store, progress, 0
        self._setup = None

    @property
    def setup(self):
        """The base study's engine setup, built on first need (a resumed run may need none)."""
        if self._setup is None:
            from ..loops.settings import engine_setup
            self._setup = engine_setup(self.base)
        return self._setup

    def controls(self, values: dict):
        """One candidate's controls (its own study, validated), the ridge as data; the
        candidate must run the base's program (else the parameter is structural)."""
        from ..loops.settings import controls, engine_config
        st = tunable.candidate_study(self.table, {**self.structural, **values})
        cfg, base = engine_config(st), self.setup.config
        same = cfg._replace(id_config=cfg.id_config._replace(ridge=base.id_config.ridge))
        if same != base:
            raise CampaignError(f"--params {', '.join(values)}: these values change the "
                                "engine's program, not only its data (a structural "
                                "parameter: tune it over a set, NAME=V1|V2|...)")
        import jax.numpy as jnp
        return controls(st)._replace(ridge=jnp.asarray(float(st.identifier.ridge)))

    def name(self, generation: int) -> str:
        tag = "".join(f"{k.split('.')[-1]}{v}-" for k, v in self.structural.items())
        return f"{tag}gen-{generation:04d}.parquet"

    def __call__(self, values: list[dict], generation: int) -> pd.DataFrame:
        """The flights of candidates ``values`` (λ of them) in generation ``generation``."""
        path = self.store / self.name(generation)
        if not path.exists():
            rows = self._fly(values)
            rows.insert(0, "generation", generation)
            self.store.mkdir(parents=True, exist_ok=True)
            write_parquet(path, rows)
            self.flown += len(rows)
        rows = read_parquet(path)  # both cases read back: the same frames, dtypes included
        want = np.repeat(np.array([[v[k] for k in values[0]] for v in values], float),
                         len(self.ids), axis=0)
        if not np.array_equal(rows[list(values[0])].to_numpy(float), want):
            raise CampaignError(f"{str(path)!r} holds other candidates than this tune "
                                f"flies in generation {generation}: the folder holds rows "
                                "of another run; rerun into a new folder")
        if self.progress is not None:
            self.progress.update(len(rows))
        return rows

    def _fly(self, values: list[dict]) -> pd.DataFrame:
        import jax

        from ..loops import engine
        K, N = len(values), len(self.ids)
        padded = np.tile(self.ids, K)
        try:
            ctl = tunable.stack([self.controls(v) for v in values], N)
            batch = draws_mod.engine_draws(
                self.base, self.rows.set_index("draw").loc[padded].reset_index(), self.seed)
            out = jax.tree_util.tree_map(np.asarray,
                                         engine.run_jit(self.setup.config, ctl, batch))
            rows = records.outcome_rows(out, self.base, padded)
        except CampaignError:
            raise
        except Exception as exc:  # noqa: BLE001 - a generation whose program raises is data
            rows = pd.DataFrame({"draw": padded, "status": records.ERROR, "passed": False,
                                 "error": f"{type(exc).__name__}: {exc}"})
            rows = records.with_margin(rows, self.base)
        rows.insert(1, "candidate", np.repeat(np.arange(K), N))
        for j, name in enumerate(values[0]):
            rows.insert(2 + j, name, np.repeat([v[name] for v in values], N))
        for name, v in self.structural.items():
            rows[name] = v
        from ..loops.settings import lmi_kernel
        rows[KERNEL_COLUMN] = lmi_kernel(self.setup.config)["label"]
        return rows


def check_arguments(study: Study, draws, budget, population, seed, validate_draws,
                    validate_seed) -> tuple[int, int, int, int, int, int]:
    """``(draws, budget, population, seed, validate_draws, validate_seed)`` with defaults,
    or CampaignError naming the flag and what is allowed."""
    seed = study.campaign.seed if seed is None else seed
    pop = 16 if population is None else population
    vseed = seed + 1 if validate_seed is None and isinstance(seed, int) else validate_seed
    for flag, v, lo, hi in (("--draws", draws, 1, 100000), ("--population", pop, MIN_POPSIZE, 4096),
                            ("--seed", seed, 0, 2 ** 32 - 1),
                            ("--validate-draws", validate_draws, 0, 1000000),
                            ("--validate-seed", vseed, 0, 2 ** 32 - 1)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise CampaignError(f"{flag} = {v!r}: must be an integer between {lo} and {hi}")
    if vseed == seed and validate_draws > 0:
        raise CampaignError(f"--validate-seed = {vseed}: must differ from --seed = {seed} "
                            "(the verdict is on fresh draws)")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < pop * draws:
        raise CampaignError(f"--budget = {budget!r}: must be an integer of at least one "
                            f"generation, --population × --draws = {pop} × {draws} = "
                            f"{pop * draws} flights")
    if budget > 10 ** 8:
        raise CampaignError(f"--budget = {budget!r}: must be at most 100000000 flights")
    return draws, budget, pop, seed, validate_draws, vseed


def default_out(study: Study) -> Path:
    return Path("runs") / f"{study.study.name}-tune"


def run_tune(study_path, out=None, *, params: str, draws: int, budget: int,
             population: int | None = None, seed: int | None = None,
             objective: str | None = None, validate_draws: int = 1000,
             validate_seed: int | None = None, progress: bool = True,
             study: Study | None = None, text: str | None = None,
             refine: bool = False, refine_budget: int | None = None,
             refine_radius: float | None = None) -> Path:
    """Run (or resume) the tune and write its folder (default ``runs/<name>-tune``)."""
    import tomllib
    study_path = Path(study_path)
    if study is None:
        text = read_text(study_path)
        study = loads(text, str(study_path))
    table = tomllib.loads(text.removeprefix("\ufeff"))
    if study.campaign.sampler == "saltelli":
        text, study, table = _sobol_instead_of_saltelli(table, study_path)
    ps = tunable.parse(params, study, table)
    kind, q = parse_objective(objective)
    refine_args = tune_refine.check_arguments(kind, refine, refine_budget, refine_radius)
    draws, budget, pop, seed, vdraws, vseed = check_arguments(
        study, draws, budget, population, seed, validate_draws, validate_seed)
    out = Path(out) if out is not None else default_out(study)
    ident = output.identity("tune", study, seed, pop, budget=budget,
                            objective=objective or "failure",
                            params=",".join(p.spec() for p in ps), draws=draws,
                            validate_draws=vdraws, validate_seed=vseed,
                            # only with --refine: a tune without it keeps its identity
                            **({"refine_budget": refine_args[0], "refine_radius": refine_args[1]}
                               if refine_args is not None else {}))
    with output.open_folder(out, ident, text, FLAGS, what="tune") as old:
        if (out / GENERATIONS).is_dir():
            remove_stale_temporaries(out / GENERATIONS)
        if not output.complete(old):
            _tune(out, study, study_path, table, ps, kind, q, draws, budget, pop, seed,
                  vdraws, vseed, ident, progress, refine_args)
        return out


def _sobol_instead_of_saltelli(table: dict, study_path):
    """A Saltelli design (N(d+2) draws in blocks, for Sobol indices) is not a sample to
    estimate a failure probability on, nor to cut at any ``--draws``: the tune flies the
    same study on the scrambled Sobol sequence over the same dispersions (Saltelli's own
    base sequence), for its common draws, its validation and its tuned.toml, and says
    so. ``(text, study, table)`` of that study."""
    import copy

    import tomli_w
    t = copy.deepcopy(table)
    t["campaign"]["sampler"] = "sobol"
    text = (f"# {study_path} with campaign.sampler = \"sobol\" for hmc-jax tune (its "
            "sampler was \"saltelli\", a design for Sobol indices)\n" + tomli_w.dumps(t))
    print(f"{study_path}: campaign.sampler = 'saltelli' is a design for Sobol indices; "
          "tune draws from the Sobol sequence over the same dispersions instead",
          file=sys.stderr)
    return text, loads(text, str(study_path)), t


def _tune(out, study, study_path, table, ps, kind, q, draws, budget, pop, seed, vdraws,
          vseed, ident, progress, refine_args=None) -> Path:
    cont = [p for p in ps if not p.structural]
    struct = [p for p in ps if p.structural]
    own = tunable.study_values(ps, study)
    y0 = np.array([p.coordinate(own[p.name]) for p in cont])
    rows = draws_mod.sample(study, range(draws), seed=seed, total=draws)
    gens = budget // (pop * draws)
    choices = [dict(zip([p.name for p in struct], c))
               for c in _product([p.choices for p in struct])]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=gens * pop * draws * len(choices), unit="flight", file=sys.stderr,
                   desc=f"{study.study.name} tune")
    t0 = time.perf_counter()
    flights, cands, runs, flyers = [], [], [], []
    for choice in choices:
        fly = Flyer(table, choice, rows, seed, out / GENERATIONS, bar)
        flyers.append(fly)

        def evaluate(y, generation, fly=fly, choice=choice):
            values = [{**tunable.values_at(ps, yk)} for yk in y]
            if generation == 0:  # the study's own values, exactly (no log round trip)
                values[0] = {p.name: own[p.name] for p in cont}
            f = fly(values, generation)
            flights.append(f)
            res = []
            for k in range(len(values)):
                fk = f[f["candidate"] == k]
                s = score(fk["margin"].to_numpy(float), fk["passed"].to_numpy(bool), kind, q)
                fails = {f"failures_{r.name}": int(np.sum(~(fk[margin_column(r.name)]
                                                            .to_numpy(float) >= 0)))
                         for r in requirements(fly.base)}
                cands.append({"generation": generation, "candidate": k, **choice,
                              KERNEL_COLUMN: str(fk[KERNEL_COLUMN].iloc[0]),
                              **values[k], **{f"y_{p.name}": float(v) for p, v in zip(cont, y[k])},
                              **s, **fails})
                res.append(s["objective"])
            return np.asarray(res)

        res = cmaes.minimize(evaluate, np.zeros(len(cont)), np.ones(len(cont)),
                             budget=gens * pop, popsize=pop, seed=seed, x0=y0,
                             first=True)
        runs.append({**choice, "restarts": res.restarts, "stopped": res.stopped,
                     "flown": fly.flown})
    if bar is not None:
        bar.close()
    cand = pd.DataFrame(cands)
    study_row = _study_row(cand, own, struct)
    best = int(np.argmin(np.where(np.isnan(cand["objective"]), np.inf, cand["objective"])))
    best_values = {p.name: cand.iloc[best][p.name] for p in ps}
    best_values = {k: (int(v) if k in tunable.STRUCTURAL else float(v))
                   for k, v in best_values.items()}
    refined = None
    if refine_args is not None and cont:
        refined, ref_table = _refine(cand, best, flyers, choices, struct, cont, kind, q,
                                     refine_args, progress, study)
        if refined["improved"]:
            best_values = {**best_values, **refined["refined"]["values"]}
    tuned_text = _tuned_toml(table, best_values, study_path, ps, ident)
    write_text(out / TUNED, tuned_text)
    t_tune = time.perf_counter() - t0
    validation = _validate(out, vdraws, vseed, progress) if vdraws else None
    manifest = {
        "identity": ident, "study_file": str(study_path),
        "tune": {"method": "CMA-ES (cma package) over the unit box of the parameters",
                 "objective": ident["objective"], "parameters": [p.spec() for p in ps],
                 "draws": draws, "population": pop, "generations": gens,
                 "budget": budget, "flights": int(sum(len(f) for f in flights)),
                 "runs": runs, "seconds": t_tune,
                 "study": _summary(cand.iloc[study_row], ps),
                 "best": {**_summary(cand.iloc[best], ps), "index": best},
                 "tuned_file": TUNED},
        "validation": validation,
    }
    tables = {CANDIDATES: cand, FLIGHTS: pd.concat(flights, ignore_index=True)}
    if refined is not None:
        manifest["tune"]["refine"] = refined
        manifest["tune"]["tuned_values"] = best_values
        tables[REFINE_TABLE] = ref_table
    return output.finish(out, manifest, tables, study)


def _refine(cand, best, flyers, choices, struct, cont, kind, q, refine_args, progress, study):
    """The refinement from the CMA-ES best (:mod:`hmc_jax.robust.tune_refine`): the
    manifest's ``refine`` section and the table of its evaluations (one row each)."""
    row = cand.iloc[best]
    choice = {p.name: int(row[p.name]) for p in struct}
    fly = flyers[choices.index(choice)]
    y0 = np.array([float(row[f"y_{p.name}"]) for p in cont])
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=refine_args[0], unit="evaluation", file=sys.stderr,
                   desc=f"{study.study.name} refine")
    try:
        r = tune_refine.refine(fly, tuple(cont), y0, kind, q, *refine_args, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    evals = []
    for e, (frame, y, f) in enumerate(zip(r["frames"], r["y"], r["objectives"])):
        s = score(frame["margin"].to_numpy(float), frame["passed"].to_numpy(bool), kind, q)
        fails = {f"failures_{rq.name}": int(np.sum(~(frame[margin_column(rq.name)]
                                                    .to_numpy(float) >= 0)))
                 for rq in requirements(fly.base)}
        i = tune_refine.order_index(frame["margin"].to_numpy(float), kind, q)
        evals.append({"evaluation": e, **choice,
                      KERNEL_COLUMN: str(frame[KERNEL_COLUMN].iloc[0]),
                      **{p.name: float(frame[p.name].iloc[0]) for p in cont},
                      **{f"y_{p.name}": float(v) for p, v in zip(cont, y)},
                      **s, "order_draw": int(frame["draw"].iloc[i]),
                      "order_requirement": str(frame["margin_requirement"].iloc[i]),
                      **{f"grad_y_{p.name}": float(frame[f"grad_y_{p.name}"].iloc[i])
                         for p in cont}, **fails})
    table = pd.DataFrame(evals)
    f = table["objective"].to_numpy(float) if len(table) else np.zeros(0)
    k = int(np.argmin(np.where(np.isnan(f), np.inf, f))) if len(f) else None
    start = float(row["objective"])
    # a refined point must beat the best as CMA-ES measured it and as the derivative
    # program measured the same point (two programs, equal up to rounding)
    improved = bool(k is not None and k > 0 and f[k] < start and f[k] < f[0])
    pick = table.iloc[k] if improved else None
    return {
        "method": tune_refine.METHOD, "budget": refine_args[0], "radius": refine_args[1],
        "bounds": r["bounds"], "objective": kind if q is None
        else f"quantile:{q:g}",
        "start": {**_summary(row, cont + struct), "objective_with_derivatives":
                  float(f[0]) if len(f) else None},
        "evaluations": len(table), "flights": int(len(table) * len(fly.ids)),
        "flown": r["flown"], "iterations": r["iterations"], "message": r["message"],
        "seconds": r["seconds"], "improved": improved,
        "refined": ({"evaluation": int(pick["evaluation"]),
                     "values": {p.name: float(pick[p.name]) for p in cont},
                     "objective": float(pick["objective"]), "failures": int(pick["failures"]),
                     "failure_probability": float(pick["failure_probability"]),
                     "mean_margin": float(pick["mean_margin"]),
                     "worst_margin": float(pick["worst_margin"])} if improved else None),
        "lmi_kernel": str(table[KERNEL_COLUMN].iloc[0]) if len(table) else None,
    }, table


def _product(lists):
    import itertools
    return list(itertools.product(*lists)) if lists else [()]


def _study_row(cand: pd.DataFrame, own: dict, struct) -> int:
    """The row of the study's own values: generation 0, candidate 0 of its structural
    choice (the first run whose choice is the study's)."""
    sel = (cand["generation"] == 0) & (cand["candidate"] == 0)
    for p in struct:
        sel &= cand[p.name] == own[p.name]
    return int(np.flatnonzero(sel.to_numpy())[0])


def _summary(row: pd.Series, ps) -> dict:
    return {"generation": int(row["generation"]), "candidate": int(row["candidate"]),
            "values": {p.name: (int(row[p.name]) if p.structural else float(row[p.name]))
                       for p in ps},
            "objective": float(row["objective"]), "failures": int(row["failures"]),
            "failure_probability": float(row["failure_probability"]),
            "mean_margin": float(row["mean_margin"]),
            "worst_margin": float(row["worst_margin"])}


def _tuned_toml(table: dict, values: dict, study_path, ps, ident) -> str:
    import tomli_w
    head = (f"# tuned by hmc-jax tune from {study_path} (study sha256 "
            f"{ident['study_sha256'][:12]}): {', '.join(p.spec() for p in ps)}; objective "
            f"{ident['objective']} over {ident['draws']} common draws, seed {ident['seed']}\n"
            "# tuned values: " + ", ".join(f"{k} = {v:g}" for k, v in values.items()) + "\n")
    t = tunable.with_values(table, values)
    # its own name: its campaigns, reports and comparisons say which controller flew
    t.setdefault("study", {})["name"] = f"{t['study'].get('name', 'study')}_tuned"
    return head + tomli_w.dumps(t)


def _validate(out: Path, n: int, seed: int, progress: bool) -> dict:
    """The study's own parameters and the tuned ones, each a campaign of ``n`` fresh
    draws (seed ``seed``), compared draw by draw."""
    from ..analysis.compare import compare
    from ..campaign.run import run_campaign
    t0 = time.perf_counter()
    for src, name in ((out / "study.toml", VALIDATE_STUDY), (out / TUNED, VALIDATE_TUNED)):
        run_campaign(src, out / name, draws=n, seed=seed, progress=progress)
    cmp = compare(out / VALIDATE_STUDY, out / VALIDATE_TUNED)
    from ..files import write_json
    write_json(out / VALIDATION, cmp)
    req = {r["requirement"]: r for r in cmp["requirements"]}
    return {"draws": n, "seed": seed, "folders": [VALIDATE_STUDY, VALIDATE_TUNED],
            "paired": cmp["paired"], "all": req.get("all"), "seconds": time.perf_counter() - t0,
            "file": VALIDATION}


def stored_count(out: Path) -> int:
    """Flights a (possibly interrupted) tune folder holds (file names only, cheap)."""
    out = Path(out)
    ident = (read_manifest(out) or {}).get("identity", {}) if out.is_dir() else {}
    per = int(ident.get("chunk", 0)) * int(ident.get("draws", 0))
    return per * len(list((out / GENERATIONS).glob("*gen-*.parquet"))) if per else 0


__all__ = ["FLAGS", "Flyer", "check_arguments", "parse_objective", "run_tune", "score",
           "stored_count"]
