"""A campaign as a plan of chunk tasks, and the task that runs one chunk anywhere.

The plan (:class:`Plan`) is what a campaign is: the study's text, the seed, the number
of draws and the chunk size; its chunks are the fixed boundaries
``[0, size), [size, 2 size), ...`` (the last one shorter, padded to ``size`` when run).
The task (:func:`run_chunk_task`) is a pure function of (study text, seed, draws,
chunk's draw indices, chunk size): it samples the chunk's rows of the draw table itself
(row i depends only on the campaign and i: :mod:`hmc_jax.campaign.sampling`), runs them as
one batch of ``size`` and returns the rows as data. Nothing in it touches the campaign
folder, so it runs the same in the driver's process, in a Dask worker on this machine,
or on a cluster node without a shared file system; the driver alone writes the folder
(:mod:`hmc_jax.campaign.run`).

Compile once per process: the study and its engine setup are kept per (study hash,
chunk size), and every chunk has the same shape, so a worker compiles one program per
study structure and re-uses it for every task it gets. ``compile_cache`` turns on JAX's
persistent compilation cache in the process running the task (new workers and reruns
load the program instead of compiling it).
"""
from __future__ import annotations

import hashlib
import os
import socket
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..loops.settings import EngineSetup, engine_setup
from ..study import Study, loads

_CACHE: dict[tuple[str, int], tuple[Study, EngineSetup]] = {}
_COMPILE_CACHE: list[str | None] = [None]


@dataclass(frozen=True)
class Plan:
    """The chunks of a campaign of ``draws`` draws in chunks of ``size``."""

    draws: int
    size: int

    def chunks(self) -> list[list[int]]:
        return [list(range(a, min(a + self.size, self.draws)))
                for a in range(0, self.draws, self.size)]

    def todo(self, done: set[int]) -> list[list[int]]:
        """Chunks holding a draw not yet done (a chunk file holds whole chunks)."""
        return [c for c in self.chunks() if not done.issuperset(c)]


def set_compile_cache(path: str | None) -> None:
    """Turn on JAX's persistent compilation cache at ``path`` in this process."""
    if path is None or _COMPILE_CACHE[0] == path:
        return
    import jax
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _COMPILE_CACHE[0] = path


def _setup(study_text: str, size: int) -> tuple[Study, EngineSetup, bool]:
    key = (hashlib.sha256(study_text.encode()).hexdigest(), size)
    first = key not in _CACHE
    if first:
        study = loads(study_text)
        _CACHE[key] = (study, engine_setup(study))
    return (*_CACHE[key], first)


def run_chunk_task(study_text: str, seed: int, draws: int, ids: Sequence[int], size: int,
                   compile_cache: str | None = None) -> dict:
    """The rows of draws ``ids`` of the campaign (study text, seed, draws), as data.

    Returns ``{"ids", "rows" (DataFrame), "worker", "host", "pid", "seconds",
    "first_in_process"}``: ``first_in_process`` marks the task that paid this process's
    compile (or its load from the persistent cache). A chunk whose engine run raises is
    rows with status ``error`` (:func:`hmc_jax.campaign.chunks.run_chunk`), not an
    exception.
    """
    from . import chunks
    from .draws import sample
    t0 = time.perf_counter()
    set_compile_cache(compile_cache)
    study, setup, first = _setup(study_text, size)
    table = sample(study, list(ids), seed=seed, total=draws)
    rows = chunks.run_chunk(study, table, list(ids), size, seed, setup)
    return {"ids": list(ids), "rows": rows, "worker": _worker_name(), "host": socket.gethostname(),
            "pid": os.getpid(), "seconds": time.perf_counter() - t0, "first_in_process": first}


def _worker_name() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return "in-process"


def versions() -> dict:
    """What a worker runs (compared with the driver's before any chunk is sent)."""
    import jax

    from .. import __version__
    return {"hmc_jax": __version__, "jax": jax.__version__, "numpy": np.__version__,
            "x64": bool(jax.config.jax_enable_x64)}
