"""``hmc-jax campaign``: thousands of draws in chunks, resumable, one Parquet row per draw.

The driver: validate the arguments, start the executor (:mod:`hmc_jax.campaign.executors`:
this process, or Dask workers), open (or resume) the folder
(:mod:`hmc_jax.campaign.folder`), send the chunks of the plan that no chunk file holds
(:mod:`hmc_jax.campaign.plan`: each task samples its own rows and runs them, and records
the trajectories asked for among its draws), write each chunk's rows and trajectories as
they come back, then the whole table and the manifest's totals (with which worker ran
each chunk, how long it took and which LMI path it ran in: ``lmi_kernel``, per chunk,
per run and for the whole table). The driver alone writes the folder: workers need no
shared file system.
"""
from __future__ import annotations

import itertools
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import pandas as pd

from ..errors import CampaignError, CampaignIncomplete, SamplingError
from ..files import write_json, write_parquet
from ..study import MAX_DRAWS, Study, loads, read_text
from . import executors, folder
from .plan import Plan
from .sampling import check_design_size, saltelli_base


def check_arguments(study: Study, draws: int | None, chunk: int | None, seed: int | None,
                    trajectories: Sequence[int]) -> tuple[int, int, int, list[int]]:
    """``(draws, chunk, seed, trajectories)`` with the study's defaults, or CampaignError.

    Everything a campaign's arguments must satisfy is checked here, before anything is
    written. A campaign whose draws would all be the same flight (no random dispersion
    and no measurement noise, the per-draw random source) is refused: N identical
    draws would report a pass rate with an interval it does not have.
    """
    camp = study.campaign
    n = camp.draws if draws is None else draws
    seed = camp.seed if seed is None else seed
    _integer("--draws", n, 1, MAX_DRAWS)
    size = min(camp.chunk, n) if chunk is None else chunk
    _integer("--chunk", size, 1, n, f"--draws = {n}")
    _integer("--seed", seed, 0, 2 ** 32 - 1)
    if not study.dispersions.random_names() and study.noise.variance_deg2 == 0.0:
        raise CampaignError(
            f"study {study.study.name!r} has no random dispersion (a [dispersions] entry "
            "with dist 'uniform', 'normal', ...) and no measurement noise: every draw would "
            "be the same flight; run it once with hmc-jax run, or add a dispersion")
    d = len(study.dispersions.random_names())
    try:
        if camp.sampler == "saltelli":
            saltelli_base(d, n)
        check_design_size(camp.sampler, d, n, "--draws")
    except SamplingError as exc:
        raise CampaignError(str(exc).replace("campaign.draws", "--draws")) from None
    traj = list(trajectories)
    for i in traj:
        if isinstance(i, bool) or not isinstance(i, int):
            raise CampaignError(f"--trajectories {traj!r}: draw indices must be integers")
    bad = [i for i in traj if not 0 <= i < n]
    if bad:
        raise CampaignError(f"--trajectories {bad!r}: draw indices must lie in [0, {n})")
    return n, size, seed, sorted(set(traj))


def _integer(flag: str, v, lo: int, hi: int, hi_name: str | None = None) -> None:
    if isinstance(v, bool) or not isinstance(v, int):
        raise CampaignError(f"{flag} = {v!r}: must be an integer")
    if not lo <= v <= hi:
        raise CampaignError(f"{flag} = {v!r}: must be between {lo} and {hi_name or hi}")


def run_campaign(study_path: str | Path, out: str | Path, *, draws: int | None = None,
                 chunk: int | None = None, seed: int | None = None,
                 trajectories: Sequence[int] = (), progress: bool = True,
                 workers: int | None = None, scheduler: str | None = None, client=None,
                 compile_cache: str | Path | None = None, gradients: bool = False) -> Path:
    """Run (or resume) a campaign; returns the path of ``draws.parquet``.

    Chunks run in this process (default), on ``workers`` Dask worker processes started
    for the campaign, on the Dask scheduler at ``scheduler``, or through a Dask
    ``client`` the caller holds (:mod:`hmc_jax.campaign.executors`); the rows are the same
    whatever runs them. ``compile_cache``: JAX's persistent compilation cache folder, in
    this process and in every worker. Bad arguments, an unreachable scheduler, workers
    that run another hmc_jax, a folder of another campaign, a folder in use, damaged
    chunk files: CampaignError before anything is written (:mod:`hmc_jax.campaign.folder`).
    ``gradients``: also the derivative of every requirement's margin with respect to
    every dispersed value, per draw, into ``gradients.parquet``
    (:mod:`hmc_jax.campaign.gradients`); part of the campaign's identity; a study with a
    dispersion that cannot be differentiated is refused (StudyError) before anything is
    written.
    """
    study_path, out = Path(study_path), Path(out)
    # read once: the text the tasks parse is the text whose parse is checked here
    text = read_text(study_path)
    study = loads(text, str(study_path))
    n, size, seed, trajectories = check_arguments(study, draws, chunk, seed, trajectories)
    ident = folder.identity(study, n, seed, study.campaign.sampler, study.lmi.resolve, size)
    if gradients:
        from .gradients import check_differentiable
        check_differentiable(study)
        ident["gradients"] = True  # only when asked: older folders keep their identity
    cache = None if compile_cache is None else str(Path(compile_cache).resolve())
    with executors.executor(workers, scheduler, client, cache) as ex, \
            folder.open_campaign(out, ident, text, folder.command_line()) as (old, done):
        return _run(_Context(study=study, study_path=study_path, study_text=text, out=out,
                             ident=ident, old=old, done=frozenset(done), plan=Plan(n, size),
                             seed=seed, trajectories=tuple(trajectories), executor=ex,
                             compile_cache=cache, gradients=gradients), progress)


@dataclass(frozen=True)
class _Context:
    """One campaign run: what the driver opened and decided before the first chunk."""

    study: Study
    study_path: Path
    study_text: str           # the text every task parses (hashes to ident's study)
    out: Path                 # the opened, locked folder
    ident: dict               # folder.identity(...): the chunk size lives here only
    old: dict | None          # the manifest found (a resume), or None
    done: frozenset[int]      # draws the chunk files hold
    plan: Plan
    seed: int
    trajectories: tuple[int, ...]
    executor: object          # executors.InProcess or DaskExecutor
    compile_cache: str | None
    gradients: bool = False

    def task(self, ids: range, rows: bool = True) -> dict:
        """The arguments of :func:`hmc_jax.campaign.plan.run_chunk_task` for chunk ``ids``."""
        want = tuple(i for i in self.trajectories if i in ids
                     and not folder.trajectory_path(self.out, i).exists())
        return {"study_text": self.study_text, "seed": self.seed, "draws": self.plan.draws,
                "ids": list(ids), "size": self.plan.size, "compile_cache": self.compile_cache,
                "trajectories": want, "rows": rows, "gradients": self.gradients}


def _run(ctx: _Context, progress: bool) -> Path:
    out, n, study = ctx.out, ctx.plan.draws, ctx.study
    manifest = {"identity": ctx.ident, "study_file": str(ctx.study_path),
                "versions": folder.versions(), "git_revision": folder.git_revision(),
                "status": "running", "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "runs": (ctx.old or {}).get("runs", [])}
    write_json(out / folder.MANIFEST, manifest)

    todo = ctx.plan.todo(ctx.done)
    # trajectories asked for in chunks an earlier run stored without them: recorded only
    stored = sorted({ctx.plan.chunk_of(i).start for i in ctx.trajectories
                     if ctx.done.issuperset(ctx.plan.chunk_of(i))
                     and not folder.trajectory_path(out, i).exists()})
    tasks = itertools.chain((ctx.task(ids) for ids in todo),
                            (ctx.task(ctx.plan.chunk_of(a), rows=False) for a in stored))
    t_run = time.perf_counter()
    record: list[dict] = []
    kernels: list[dict] = []       # the LMI paths the processes that ran chunks reported
    grad_kernels: list[dict] = []  # ... and their derivative programs' (--gradients)
    lost: list[executors.ChunkLost] = []
    traj_errors: dict[int, str] = {}
    bar = None
    if progress and len(ctx.done) < n:
        from tqdm import tqdm
        bar = tqdm(total=n, initial=len(ctx.done), unit="draw", desc=study.study.name,
                   file=sys.stderr, smoothing=0.1)
    for res in ctx.executor.map(tasks):
        if "lost" in res:
            lost.append(res["lost"])
            continue
        ids = res["ids"]
        # every process that ran a task (a stored chunk's trajectories too)
        for key, into in (("lmi_kernel", kernels), ("gradient_lmi_kernel", grad_kernels)):
            if res.get(key) and res[key] not in into:
                into.append(res[key])
        if res.get("trajectories"):
            (out / folder.TRAJECTORIES).mkdir(exist_ok=True)
            for i, traj in res["trajectories"].items():
                write_parquet(folder.trajectory_path(out, i), traj)
        traj_errors.update(res.get("trajectory_errors") or {})
        if res["rows"] is None:  # a stored chunk's trajectories only
            continue
        if ctx.gradients:  # before the draws file: a stored chunk has its derivatives
            (out / folder.GRADIENT_CHUNKS).mkdir(exist_ok=True)
            write_parquet(folder.chunk_path(out, ids, folder.GRADIENT_CHUNKS), res["gradients"])
        write_parquet(folder.chunk_path(out, ids), res["rows"])
        record.append({"first": ids[0], "last": ids[-1], "worker": res["worker"],
                       "host": res["host"], "pid": res["pid"], "seconds": res["seconds"],
                       "first_in_process": res["first_in_process"],
                       "lmi_kernel": (res.get("lmi_kernel") or {}).get("label"),
                       **({"gradient_seconds": res.get("gradient_seconds")}
                          if ctx.gradients else {})})
        if bar is not None:
            bar.update(len(ids))
    if bar is not None:
        bar.close()
    run_info = {"draws_run": sum(r["last"] - r["first"] + 1 for r in record),
                "seconds": time.perf_counter() - t_run,
                "executor": {"kind": ctx.executor.name, "workers": ctx.executor.workers,
                             "compile_cache": ctx.compile_cache},
                "chunks": sorted(record, key=lambda r: r["first"]),
                "lmi_kernel": kernels,
                # the first task of each process paid its compile (or cache load)
                "first_chunk_s_per_process": {f"{r['host']}:{r['pid']}": r["seconds"]
                                              for r in record if r["first_in_process"]}}
    if ctx.gradients:
        run_info["gradient_lmi_kernel"] = grad_kernels
    if traj_errors:
        run_info["trajectory_errors"] = {str(i): m for i, m in sorted(traj_errors.items())}
    manifest["runs"].append(run_info)
    if lost:
        manifest["status"] = "incomplete"
        write_json(out / folder.MANIFEST, manifest)
        raise CampaignIncomplete(
            f"{len(lost)} chunk(s) could not be run by the cluster ({lost[0]}); the "
            f"{n - folder.done_count(out)} draws they hold are not in {str(out)!r}: the same "
            "command runs them")

    allrows = pd.concat([folder.read_parquet(f) for f in folder.chunk_files(out)],
                        ignore_index=True).sort_values("draw", ignore_index=True)
    if len(allrows) != n or allrows["draw"].duplicated().any():
        raise RuntimeError(f"campaign {out}: {len(allrows)} rows for {n} draws")  # a bug
    if ctx.gradients:
        grads = pd.concat([folder.read_parquet(f) for f in
                           folder.chunk_files(out, folder.GRADIENT_CHUNKS)], ignore_index=True)
        grads = grads.sort_values(["draw"], kind="stable", ignore_index=True)
        if set(grads["draw"]) != set(allrows["draw"]):
            raise RuntimeError(f"campaign {out}: gradient rows do not match the draws")  # a bug
        write_parquet(out / folder.GRADIENTS, grads)
    write_parquet(out / folder.TABLE, allrows)
    C = len(study.channels)
    channel_steps = n * study.n_steps * C
    manifest.update(status="complete", finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
                    passed=int(allrows["passed"].sum()),
                    # the LMI layer's health over the whole campaign (issue 8): an
                    # applied gain without a certificate must never happen
                    lmi={"channel_steps": channel_steps,
                         "uncertified_gains_applied": _total(allrows, "lmi_uncertified_applied"),
                         "fallback_steps": _total(allrows, "lmi_fallback_steps"),
                         "resolves": _total(allrows, "lmi_resolves"),
                         "budget_hits": _total(allrows, "lmi_budget_hits")},
                    lmi_kernel=folder.kernel_summary(
                        folder.kernel_labels(allrows),
                        [d for r in manifest["runs"] for d in r.get("lmi_kernel") or []]))
    if ctx.gradients:
        manifest["lmi_kernel"]["gradients"] = folder.kernel_summary(
            None, [d for r in manifest["runs"] for d in r.get("gradient_lmi_kernel") or []])
    write_json(out / folder.MANIFEST, manifest)
    return out / folder.TABLE


def _total(rows: pd.DataFrame, column: str) -> int | None:
    """Sum of an integer column (None for a folder written before it existed)."""
    return int(rows[column].sum()) if column in rows.columns else None
