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
from ..study import load
from . import chunks, folder
from .draws import sample
from .sampling import saltelli_base


def _chunks(todo: Sequence[int], size: int):
    for i in range(0, len(todo), size):
        yield list(todo[i:i + size])


def run_campaign(study_path: str | Path, out: str | Path, *, draws: int | None = None,
                 chunk: int | None = None, seed: int | None = None,
                 trajectories: Sequence[int] = (), progress: bool = True) -> Path:
    """Run (or resume) a campaign; returns the path of ``draws.parquet``."""
    study_path, out = Path(study_path), Path(out)
    study = load(study_path)
    camp = study.campaign
    n = camp.draws if draws is None else draws
    size = min(camp.chunk, n) if chunk is None else chunk
    seed = camp.seed if seed is None else seed
    if n < 1:
        raise CampaignError(f"--draws = {n!r}: must be >= 1")
    if size < 1 or size > n:
        raise CampaignError(f"--chunk = {size!r}: must be between 1 and --draws = {n}")
    if seed < 0:
        raise CampaignError(f"--seed = {seed!r}: must be >= 0")
    if camp.sampler == "saltelli":
        d = len(study.dispersions.random_names())
        try:
            saltelli_base(d, n)
        except SamplingError as exc:
            raise CampaignError(str(exc).replace("campaign.draws", "--draws")) from None
    bad = [i for i in trajectories if not 0 <= i < n]
    if bad:
        raise CampaignError(f"--trajectories {bad!r}: draw indices must lie in [0, {n})")
    ident = folder.identity(study, n, seed, camp.sampler, study.lmi.resolve)
    old = folder.check_folder(out, ident)

    (out / folder.CHUNKS).mkdir(parents=True, exist_ok=True)
    if old is None:
        (out / folder.STUDY).write_text(study_path.read_text())
    manifest = {"identity": ident, "study_file": str(study_path), "chunk": size,
                "versions": folder.versions(), "git_revision": folder.git_revision(),
                "status": "running", "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "runs": (old or {}).get("runs", [])}
    write_json(out / folder.MANIFEST, manifest)

    table = sample(study, range(n), seed=seed, total=n)
    done = folder.done_draws(out)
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

    allrows = pd.concat([pd.read_parquet(f) for f in folder.chunk_files(out)],
                        ignore_index=True).sort_values("draw", ignore_index=True)
    if len(allrows) != n or allrows["draw"].duplicated().any():
        raise RuntimeError(f"campaign {out}: {len(allrows)} rows for {n} draws")  # a bug
    write_parquet(out / folder.TABLE, allrows)
    if trajectories:
        (out / folder.TRAJECTORIES).mkdir(exist_ok=True)
        for i in trajectories:
            write_parquet(folder.trajectory_path(out, i), chunks.run_draw(study, table, i, seed)[1])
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
