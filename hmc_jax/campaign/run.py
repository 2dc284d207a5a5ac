"""``hmc-jax campaign``: thousands of draws in chunks, resumable, one Parquet row per draw.

The driver: validate the arguments, open (or resume) the folder
(:mod:`hmc_jax.campaign.folder`), sample the draw table
(:func:`hmc_jax.campaign.draws.sample`), build the engine's configuration once
(:func:`hmc_jax.loops.settings.engine_setup`), run the chunks no finished chunk file
holds (:func:`hmc_jax.campaign.chunks.run_chunk`), then write the whole table, the
asked-for trajectories and the manifest's totals.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Sequence

import pandas as pd

from ..errors import CampaignError, SamplingError
from ..files import write_json, write_parquet
from ..loops.settings import engine_setup
from ..study import MAX_DRAWS, Study, load
from . import chunks, folder
from .draws import sample
from .sampling import saltelli_base


def _chunks(todo: Sequence[int], size: int):
    for i in range(0, len(todo), size):
        yield list(todo[i:i + size])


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
                 trajectories: Sequence[int] = (), progress: bool = True) -> Path:
    """Run (or resume) a campaign; returns the path of ``draws.parquet``.

    Bad arguments, a folder of another campaign, a folder in use, damaged chunk files:
    CampaignError before anything is written (:mod:`hmc_jax.campaign.folder`).
    """
    study_path, out = Path(study_path), Path(out)
    study = load(study_path)
    n, size, seed, trajectories = check_arguments(study, draws, chunk, seed, trajectories)
    ident = folder.identity(study, n, seed, study.campaign.sampler, study.lmi.resolve, size)
    study_bytes = study_path.read_bytes()
    with folder.open_campaign(out, ident, study_bytes, folder.command_line()) as (old, done):
        return _run(study, study_path, out, ident, old, done, n, size, seed, trajectories,
                    progress)


def _run(study, study_path, out, ident, old, done, n, size, seed, trajectories, progress):
    manifest = {"identity": ident, "study_file": str(study_path), "chunk": size,
                "versions": folder.versions(), "git_revision": folder.git_revision(),
                "status": "running", "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "runs": (old or {}).get("runs", [])}
    write_json(out / folder.MANIFEST, manifest)

    table = sample(study, range(n), seed=seed, total=n)
    todo = [i for i in range(n) if i not in done]
    setup = engine_setup(study)
    t_run = time.perf_counter()
    timings: dict = {"chunks": []}
    bar = None
    if progress and todo:
        from tqdm import tqdm
        bar = tqdm(total=n, initial=n - len(todo), unit="draw", desc=study.study.name,
                   file=sys.stderr, smoothing=0.1)
    for ids in _chunks(todo, size):
        t0 = time.perf_counter()
        rows = chunks.run_chunk(study, table, ids, size, seed, setup)
        dt = time.perf_counter() - t0
        timings.setdefault("first_chunk_s_with_compile", dt)
        timings["chunks"].append({"draws": len(ids), "seconds": dt})
        write_parquet(folder.chunk_path(out, ids), rows)
        if bar is not None:
            bar.update(len(ids))
    if bar is not None:
        bar.close()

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
                write_parquet(p, chunks.run_draw(study, table, i, seed)[1])
    manifest["runs"].append({"draws_run": len(todo), "seconds": time.perf_counter() - t_run,
                             **timings})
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
