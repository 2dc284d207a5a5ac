"""``hmc-jax campaign``: thousands of draws in chunks, resumable, one Parquet row per draw.

The driver: validate the arguments, start the executor (:mod:`hmc_jax.campaign.executors`:
this process, or Dask workers), open (or resume) the folder
(:mod:`hmc_jax.campaign.folder`), send the chunks of the plan that no chunk file holds
(:mod:`hmc_jax.campaign.plan`: each task samples its own rows and runs them), write each
chunk's rows as it comes back, then the whole table, the asked-for trajectories and
the manifest's totals (with which worker ran each chunk and how long it took). The
driver alone writes the folder: workers need no shared file system.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Sequence

import pandas as pd

from ..errors import CampaignError, CampaignIncomplete, SamplingError
from ..files import write_json, write_parquet
from ..study import MAX_DRAWS, Study, load
from . import chunks, executors, folder
from .draws import sample
from .plan import Plan
from .sampling import saltelli_base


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
    if camp.sampler == "saltelli":
        d = len(study.dispersions.random_names())
        try:
            saltelli_base(d, n)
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
                 compile_cache: str | Path | None = None) -> Path:
    """Run (or resume) a campaign; returns the path of ``draws.parquet``.

    Chunks run in this process (default), on ``workers`` Dask worker processes started
    for the campaign, on the Dask scheduler at ``scheduler``, or through a Dask
    ``client`` the caller holds (:mod:`hmc_jax.campaign.executors`); the rows are the same
    whatever runs them. ``compile_cache``: JAX's persistent compilation cache folder, in
    this process and in every worker. Bad arguments, an unreachable scheduler, workers
    that run another hmc_jax, a folder of another campaign, a folder in use, damaged
    chunk files: CampaignError before anything is written (:mod:`hmc_jax.campaign.folder`).
    """
    study_path, out = Path(study_path), Path(out)
    study = load(study_path)
    n, size, seed, trajectories = check_arguments(study, draws, chunk, seed, trajectories)
    ident = folder.identity(study, n, seed, study.campaign.sampler, study.lmi.resolve, size)
    study_bytes = study_path.read_bytes()
    cache = None if compile_cache is None else str(Path(compile_cache).resolve())
    with executors.executor(workers, scheduler, client) as ex, \
            folder.open_campaign(out, ident, study_bytes, folder.command_line()) as (old, done):
        return _run(study, study_path, study_bytes.decode("utf-8-sig"), out, ident, old, done,
                    n, size, seed, trajectories, progress, ex, cache)


def _run(study, study_path, study_text, out, ident, old, done, n, size, seed, trajectories,
         progress, ex, cache):
    manifest = {"identity": ident, "study_file": str(study_path), "chunk": size,
                "versions": folder.versions(), "git_revision": folder.git_revision(),
                "status": "running", "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "runs": (old or {}).get("runs", [])}
    write_json(out / folder.MANIFEST, manifest)

    todo = Plan(n, size).todo(done)
    tasks = ({"study_text": study_text, "seed": seed, "draws": n, "ids": ids, "size": size,
              "compile_cache": cache} for ids in todo)
    t_run = time.perf_counter()
    record: list[dict] = []
    lost: list[executors.ChunkLost] = []
    bar = None
    if progress and todo:
        from tqdm import tqdm
        bar = tqdm(total=n, initial=len(done), unit="draw", desc=study.study.name,
                   file=sys.stderr, smoothing=0.1)
    for res in ex.map(tasks):
        if "lost" in res:
            lost.append(res["lost"])
            continue
        ids = res["ids"]
        write_parquet(folder.chunk_path(out, ids), res["rows"])
        record.append({"first": ids[0], "last": ids[-1], "worker": res["worker"],
                       "host": res["host"], "pid": res["pid"], "seconds": res["seconds"],
                       "first_in_process": res["first_in_process"]})
        if bar is not None:
            bar.update(len(ids))
    if bar is not None:
        bar.close()
    run_info = {"draws_run": sum(r["last"] - r["first"] + 1 for r in record),
                "seconds": time.perf_counter() - t_run,
                "executor": {"kind": ex.name, "workers": ex.workers,
                             "compile_cache": cache},
                "chunks": sorted(record, key=lambda r: r["first"]),
                # the first task of each process paid its compile (or cache load)
                "first_chunk_s_per_process": {f"{r['host']}:{r['pid']}": r["seconds"]
                                              for r in record if r["first_in_process"]}}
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
    write_parquet(out / folder.TABLE, allrows)
    if trajectories:
        (out / folder.TRAJECTORIES).mkdir(exist_ok=True)
        for i in trajectories:
            p = folder.trajectory_path(out, i)
            if not p.exists():  # written whole by an earlier, interrupted run
                table = sample(study, [i], seed=seed, total=n)
                write_parquet(p, chunks.run_draw(study, table, i, seed)[1])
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
                         "budget_hits": _total(allrows, "lmi_budget_hits")})
    write_json(out / folder.MANIFEST, manifest)
    return out / folder.TABLE


def _total(rows: pd.DataFrame, column: str) -> int | None:
    """Sum of an integer column (None for a folder written before it existed)."""
    return int(rows[column].sum()) if column in rows.columns else None
