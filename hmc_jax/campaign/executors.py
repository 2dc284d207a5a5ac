"""Where a campaign's chunk tasks run: in this process, or on Dask workers.

An executor takes the chunk tasks (:func:`hmc_jax.campaign.plan.run_chunk_task`
arguments) and yields their results as they finish, in any order; the driver writes
each one as it comes (:mod:`hmc_jax.campaign.run`), so what is on disk is always whole
chunks, whoever computed them.

- :class:`InProcess` — one after another, here (the default).
- :class:`DaskExecutor` — on a ``dask.distributed`` cluster: a ``LocalCluster`` of N
  worker processes with one thread each that it starts and closes (``--workers N``;
  worker processes are spawned, never forked: JAX must not be forked), an existing
  scheduler (``--scheduler tcp://HOST:PORT`` or a scheduler file), or a ``Client`` the
  caller holds (a notebook). Before any chunk is sent every worker is asked what it
  runs (hmc_jax, JAX and NumPy versions, float64), and a worker that differs or lacks
  hmc_jax stops the campaign with its address named. A worker that dies mid-task costs
  only its task, which the scheduler reruns elsewhere (``distributed.scheduler.
  allowed-failures`` times); a task that still fails is reported, not written, so the
  same command runs it again. A cluster left with no worker at all (every worker dead
  and none restarted: distributed 2026.11's nanny can miss a restart when its worker
  dies while starting, measured) does not hang the campaign: after ``NO_WORKER_S``
  without a worker its unfinished tasks are reported the same way.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Iterable, Iterator

from .. import interrupt
from ..errors import CampaignError
from . import plan as plan_mod

#: how long to wait for a scheduler and its first worker
CONNECT_TIMEOUT_S = 20.0
#: times a chunk task is retried after its worker died (then it is left for a resume)
RETRIES = 2
#: At most this long, before closing our LocalCluster, for its workers to be up (``_settle``).
SETTLE_S = 30.0
#: a cluster with no worker for this long has its unfinished tasks reported lost
NO_WORKER_S = 60.0
#: how often the driver looks at the cluster while no task finishes
POLL_S = 2.0


class NoWorker(RuntimeError):
    """The cluster had no worker for ``NO_WORKER_S`` while tasks were waiting."""


class ChunkLost(RuntimeError):
    """A chunk task that the cluster could not run (its workers kept dying)."""

    def __init__(self, ids, exc):
        super().__init__(f"draws {ids[0]}..{ids[-1]}: {type(exc).__name__}: {exc}")
        self.ids, self.exc = ids, exc


class InProcess:
    """Run the tasks here, one after another (with the tasks' compilation cache for the
    executor's lifetime only: the caller's process gets its own setting back)."""

    name = "in-process"
    workers = 1

    def __init__(self, compile_cache: str | None = None):
        self._scope = plan_mod.compile_cache_scope(compile_cache)

    def __enter__(self):
        self._scope.__enter__()
        return self

    def __exit__(self, *exc):
        self._scope.__exit__(*exc)
        return False

    def map(self, tasks: Iterable[dict]) -> Iterator[dict]:
        for t in tasks:
            yield plan_mod.run_chunk_task(**t)


class DaskExecutor:
    """Run the tasks on Dask workers (``workers``: start a LocalCluster; ``address``: a
    running scheduler or a scheduler file; ``client``: a Client the caller holds)."""

    name = "dask"

    def __init__(self, *, workers: int | None = None, address: str | None = None,
                 client=None):
        given = [x is not None for x in (workers, address, client)]
        if sum(given) != 1:
            raise CampaignError("give exactly one of --workers N, --scheduler ADDRESS (or a "
                                "Dask client)")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                    or workers < 1):
            raise CampaignError(f"--workers = {workers!r}: must be an integer >= 1")
        self._n, self._address, self.client = workers, address, client
        self._own_client = client is None
        self.cluster = None
        self._config = None  # the dask.config.set context held while the executor runs

    # ------------------------------------------------------------------ lifetime
    def __enter__(self):
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise CampaignError("--workers / --scheduler need Dask: pip install "
                                "'hmc_jax[dask]' (dask[distributed])") from None
        if self.client is None:
            # spawn, never fork: JAX is imported here, and a forked JAX deadlocks. Set for
            # this executor's lifetime only (undone in __exit__), so a library caller's
            # process keeps its own Dask configuration.
            self._config = dask.config.set({
                "distributed.worker.multiprocessing-method": "spawn",
                "distributed.scheduler.allowed-failures": RETRIES})
            if self._n is not None:
                interrupt.on_stop(_kill_children)
                self.cluster = LocalCluster(n_workers=self._n, threads_per_worker=1,
                                            processes=True, dashboard_address=None,
                                            silence_logs=50)
                self.client = Client(self.cluster)
            else:
                self.client = _connect(Client, self._address)
        try:
            self._check_workers()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        try:
            if self.cluster is not None and self.client is not None:
                _settle(self.client, self._n)
            if self._own_client and self.client is not None:
                self.client.close()
            if self.cluster is not None:
                self.cluster.close()
        finally:
            if self._config is not None:
                self._config.__exit__(None, None, None)
                self._config = None
        return False

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info().get("workers", {}))

    def _check_workers(self) -> None:
        try:
            self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - dask raises TimeoutError / OSError variants
            raise CampaignError(f"the Dask scheduler {self._where()} has no worker after "
                                f"{CONNECT_TIMEOUT_S:.0f} s; start one (dask worker ADDRESS)"
                                ) from None
        mine = plan_mod.versions()
        try:
            theirs = self.client.run(_worker_versions)
        except Exception as exc:  # noqa: BLE001 - a worker without hmc_jax, or unpicklable
            raise CampaignError(f"the Dask workers of {self._where()} cannot run hmc_jax "
                                f"({type(exc).__name__}: {exc}); install this version "
                                f"({mine['hmc_jax']}) on every worker") from None
        bad = {w: v for w, v in theirs.items() if v != mine}
        if bad:
            w, v = next(iter(bad.items()))
            raise CampaignError(f"Dask worker {w} runs {v}, this process {mine}: every worker "
                                f"must run the same hmc_jax, JAX and NumPy ({len(bad)} of "
                                f"{len(theirs)} workers differ); nothing was run")

    def _where(self) -> str:
        return repr(self._address) if self._address else "of this campaign"

    # ------------------------------------------------------------------ running
    def map(self, tasks: Iterable[dict]) -> Iterator[dict]:
        """Submit every task, then yield results as they finish; a task the cluster gave
        up (``KilledWorker`` after ``allowed-failures`` dead workers, a lost connection)
        or that waited ``NO_WORKER_S`` on a cluster without any worker is yielded as
        ``{"lost": ChunkLost}``."""
        from distributed import wait
        futures = {}
        for t in tasks:
            # no client-side retries: the scheduler already reruns a task whose worker died
            # (allowed-failures); an exception raised by the task itself would only repeat
            f = self.client.submit(plan_mod.run_chunk_task, **t, pure=False)
            futures[f] = t["ids"]
        pending = set(futures)
        alone_since = None
        while pending:
            try:
                done, _ = wait(list(pending), timeout=POLL_S, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            for f in done:
                pending.discard(f)
                try:
                    yield f.result()
                except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection
                    yield {"lost": ChunkLost(futures[f], exc)}
            if done or self._has_workers():
                alone_since = None
            elif alone_since is None:
                alone_since = time.monotonic()
            elif time.monotonic() - alone_since > NO_WORKER_S:
                exc = NoWorker(f"the cluster had no worker for {NO_WORKER_S:.0f} s")
                for f in sorted(pending, key=lambda f: futures[f][0]):
                    f.cancel()
                    yield {"lost": ChunkLost(futures[f], exc)}
                return

    def _has_workers(self) -> bool:
        try:
            return self.workers > 0
        except Exception:  # noqa: BLE001 - a comm error: as good as no worker
            return False


def _worker_versions():
    """Run on each worker: what it runs (raises ImportError without hmc_jax)."""
    import hmc_jax  # noqa: F401 - its import configures float64, as in the driver
    from hmc_jax.campaign import plan
    return plan.versions()


def _connect(Client, address: str):
    kw = {}
    if address.startswith(("tcp://", "tls://", "inproc://", "ucx://", "ws://", "wss://")):
        kw["address"] = address
    elif Path(address).is_file():
        kw["scheduler_file"] = address
    elif ":" in address:
        kw["address"] = f"tcp://{address}"
    else:
        raise CampaignError(f"--scheduler {address!r}: give tcp://HOST:PORT or the path of a "
                            "scheduler file (dask scheduler --scheduler-file FILE)")
    try:
        return Client(timeout=f"{CONNECT_TIMEOUT_S:.0f}s", **kw)
    except Exception as exc:  # noqa: BLE001 - OSError / TimeoutError from the comm layer
        raise CampaignError(f"--scheduler {address!r}: cannot reach the Dask scheduler within "
                            f"{CONNECT_TIMEOUT_S:.0f} s ({type(exc).__name__}: {exc}); "
                            "nothing was written") from None


def _settle(client, n: int) -> None:
    """Before closing our LocalCluster, let a worker that its nanny is restarting (after
    a task killed the last one) finish starting: closing a worker mid-start races inside
    distributed (2026.11: the worker process prints "RuntimeError: ConnectionPool is
    closed" from ``Worker.close``). Bounded; a cluster that cannot settle is closed anyway."""
    try:
        client.wait_for_workers(n, timeout=SETTLE_S)
    except Exception:  # noqa: BLE001 - TimeoutError, or a comm already gone: close anyway
        pass


def _kill_children() -> None:
    """On Ctrl-C: end the LocalCluster's processes with this one (no orphan workers)."""
    try:
        import psutil
        for p in psutil.Process(os.getpid()).children(recursive=True):
            p.kill()
    except Exception:  # noqa: BLE001 - the process is ending anyway
        pass


def executor(workers: int | None = None, scheduler: str | None = None, client=None,
             compile_cache: str | None = None):
    """The executor the arguments ask for (in-process if none)."""
    if workers is None and scheduler is None and client is None:
        return InProcess(compile_cache)
    return DaskExecutor(workers=workers, address=scheduler, client=client)


__all__ = ["InProcess", "DaskExecutor", "ChunkLost", "NoWorker", "executor"]
