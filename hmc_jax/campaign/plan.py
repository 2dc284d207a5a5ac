"""A campaign as a plan of chunk tasks, and the task that runs one chunk anywhere.

The plan (:class:`Plan`) is what a campaign is: the study's text, the seed, the number
of draws and the chunk size; its chunks are the fixed boundaries
``[0, size), [size, 2 size), ...`` (the last one shorter, padded to ``size`` when run).
The task (:func:`run_chunk_task`) is a pure function of (study text, seed, draws,
chunk's draw indices, chunk size): it samples the chunk's rows of the draw table itself
(row i depends only on the campaign and i: :mod:`hmc_jax.campaign.sampling`), runs them as
one batch of ``size`` and returns the rows as data, with the per-step trajectories of
the draws asked for among them (the same batch run again by the recording program, so
each trajectory comes from the batch its row came from). Nothing in it touches the campaign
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

import contextlib
import hashlib
import os
import socket
import time
from dataclasses import dataclass
from typing import AbstractSet, Iterator, Sequence

import numpy as np

from ..loops.settings import EngineSetup, engine_setup, lmi_kernel
from ..study import Study, loads

_CACHE: dict[tuple[str, int], "_Programs"] = {}
_COMPILE_CACHE: list[str | None] = [None]


@dataclass(frozen=True)
class Plan:
    """The chunks of a campaign of ``draws`` draws in chunks of ``size``.

    Chunks are ``range`` objects made as they are asked for: a plan of 2**30 draws
    costs no memory until its chunks run."""

    draws: int
    size: int

    def chunks(self) -> Iterator[range]:
        return (range(a, min(a + self.size, self.draws))
                for a in range(0, self.draws, self.size))

    def todo(self, done: AbstractSet[int]) -> Iterator[range]:
        """Chunks holding a draw not yet done (a chunk file holds whole chunks)."""
        return (c for c in self.chunks() if not done.issuperset(c))

    def chunk_of(self, i: int) -> range:
        """The chunk holding draw ``i``."""
        a = i - i % self.size
        return range(a, min(a + self.size, self.draws))


_CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                  "jax_persistent_cache_min_entry_size_bytes")


def set_compile_cache(path: str | None) -> None:
    """Turn on JAX's persistent compilation cache at ``path`` in this process (every
    program cached, however fast it compiled); None leaves the setting as it is."""
    if path is None or _COMPILE_CACHE[0] == path:
        return
    os.makedirs(path, exist_ok=True)
    _set_cache_options((str(path), 0.0, 0))
    _COMPILE_CACHE[0] = path


def _set_cache_options(values) -> None:
    """Set :data:`_CACHE_OPTIONS` to ``values`` and re-open JAX's cache with them."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc
    for name, value in zip(_CACHE_OPTIONS, values):
        jax.config.update(name, value)
    # JAX opens its cache once per process, at the first compile: re-open it at the new
    # folder (the setting alone would not move a cache already in use)
    cc.reset_cache()


@contextlib.contextmanager
def compile_cache_scope(path: str | None):
    """Within the block this process's persistent compilation cache is ``path`` (None:
    unchanged); afterwards the caller's own setting is back. For campaigns run in the
    caller's process (a library call, a notebook), which must leave it as it was."""
    if path is None:
        yield
        return
    import jax
    options, active = [getattr(jax.config, name) for name in _CACHE_OPTIONS], _COMPILE_CACHE[0]
    set_compile_cache(path)
    try:
        yield
    finally:
        _set_cache_options(options)
        _COMPILE_CACHE[0] = active


@dataclass
class _Programs:
    """A process's study and engine setups for one (study text, chunk size); the
    recording setup is made the first time a trajectory is asked for."""

    study: Study
    setup: EngineSetup
    record: EngineSetup | None = None


def _setup(study_text: str, size: int) -> tuple[_Programs, bool]:
    key = (hashlib.sha256(study_text.encode()).hexdigest(), size)
    first = key not in _CACHE
    if first:
        study = loads(study_text)
        _CACHE[key] = _Programs(study, engine_setup(study))
    return _CACHE[key], first


def run_chunk_task(study_text: str, seed: int, draws: int, ids: Sequence[int], size: int,
                   compile_cache: str | None = None, trajectories: Sequence[int] = (),
                   rows: bool = True, gradients: bool = False) -> dict:
    """The rows of draws ``ids`` of the campaign (study text, seed, draws), as data, and
    the per-step trajectories of the draws ``trajectories`` among them.

    Returns ``{"ids", "rows" (DataFrame, or None when ``rows`` is False: a chunk already
    stored whose trajectories were asked for later), "trajectories" ({draw: DataFrame}),
    "trajectory_errors" ({draw: message}), "worker", "host", "pid", "seconds",
    "first_in_process", "lmi_kernel"}``: ``first_in_process`` marks the task that paid
    this process's compile (or its load from the persistent cache); ``lmi_kernel`` the
    LMI path this process ran the rows in (:func:`hmc_jax.loops.settings.lmi_kernel`:
    a Dask worker may differ from the driver, e.g. without a compiler). A chunk whose
    engine run raises is rows with status ``error`` (:func:`hmc_jax.campaign.chunks.run_chunk`), and a
    trajectory that cannot be computed is a message, not an exception. With
    ``gradients`` (and ``rows``) also ``"gradients"``: the chunk's derivative rows
    (:func:`hmc_jax.campaign.gradients.gradient_rows`, the same padded batch run by the
    forward-mode program; NaN with the exception in ``error`` if it raises),
    ``"gradient_seconds"`` and ``"gradient_lmi_kernel"`` (that program's LMI path).
    """
    from . import chunks
    from .draws import sample
    t0 = time.perf_counter()
    set_compile_cache(compile_cache)
    prog, first = _setup(study_text, size)
    study, ids = prog.study, list(ids)
    table = sample(study, ids, seed=seed, total=draws)
    out = None
    if rows:
        out = chunks.run_chunk(study, table, ids, size, seed, prog.setup)
    grads, grad_s = None, 0.0
    if rows and gradients:
        from . import gradients as _grad
        t1 = time.perf_counter()
        try:
            grads = _grad.gradient_rows(study, prog.setup, table, ids, size, seed)
        except Exception as exc:  # noqa: BLE001 - a failed derivative is data, as a chunk is
            grads = _grad.failed_rows(study, ids, f"{type(exc).__name__}: {exc}")
        grad_s = time.perf_counter() - t1
    traj, errors = {}, {}
    mine = set(ids)
    want = [int(i) for i in trajectories if i in mine]
    if want:
        try:
            if prog.record is None:
                prog.record = engine_setup(study, record=True)
            traj = chunks.run_trajectories(study, table, ids, size, seed, want, prog.record)
        except Exception as exc:  # noqa: BLE001 - a failed recording is data, as a chunk is
            errors = {i: f"{type(exc).__name__}: {exc}" for i in want}
    return {"ids": ids, "rows": out, "gradients": grads, "gradient_seconds": grad_s,
            "trajectories": traj, "trajectory_errors": errors,
            "worker": _worker_name(), "host": socket.gethostname(), "pid": os.getpid(),
            "seconds": time.perf_counter() - t0, "first_in_process": first,
            "lmi_kernel": lmi_kernel(prog.setup.config),
            **({"gradient_lmi_kernel": lmi_kernel(prog.setup.config, derivative=True)}
               if rows and gradients else {})}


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
