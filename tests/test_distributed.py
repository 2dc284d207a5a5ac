"""Campaigns on Dask (issue 11): the same rows whatever runs the chunks, every draw
exactly once when a worker dies or the command is interrupted, an existing scheduler,
and the bad inputs of the executor options.

The reference is the session's in-process ``tiny_campaign``. Worker processes compile
the engine once each; a module-wide persistent compilation cache (``--compile-cache``)
lets later workers load it instead.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
from conftest import subprocess_env

pytest.importorskip("distributed")

from hmc_jax.campaign.run import run_campaign  # noqa: E402
from hmc_jax.cli import main  # noqa: E402

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"
# one xdist group with the other tests that start and time their own processes
pytestmark = [pytest.mark.timeout(1200), pytest.mark.xdist_group("processes")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("xla-cache")


@pytest.fixture(scope="module")
def env():
    return subprocess_env()  # the session's compilation cache; --compile-cache overrides


def _same_rows(out: Path, ref: pd.DataFrame):
    df = pd.read_parquet(out / "draws.parquet")
    assert list(df["draw"]) == list(range(len(ref)))  # every draw exactly once
    pd.testing.assert_frame_equal(df, ref, check_exact=True)


def _chunks_record(out: Path) -> list[dict]:
    return json.loads((out / "manifest.json").read_text())["runs"][-1]["chunks"]


@pytest.mark.slow
def test_two_workers_give_the_in_process_rows(tiny_campaign, tmp_path, capsys, cache):
    """The rows of --workers 2 are the in-process rows, bitwise; the workers compile into
    the --compile-cache folder (cold here: the module's folder starts empty); and the
    caller's Dask configuration is left as it was (the executor sets spawn and its
    retries for its own cluster only, in a context)."""
    import dask
    ref, full = tiny_campaign
    out = tmp_path / "c"
    with dask.config.set({"distributed.scheduler.allowed-failures": 7}):
        rc = main(["campaign", str(TINY), "--out", str(out), "--workers", "2", "--quiet",
                   "--compile-cache", str(cache)])
        assert dask.config.get("distributed.scheduler.allowed-failures") == 7
    assert rc == 0, capsys.readouterr().err
    _same_rows(out, full)
    run = json.loads((out / "manifest.json").read_text())["runs"][-1]
    assert run["executor"] == {"kind": "dask", "workers": 2, "compile_cache": str(cache)}
    assert sorted(r["first"] for r in run["chunks"]) == [0, 2, 4]
    assert all(r["worker"].startswith("tcp://") for r in run["chunks"])
    assert len(run["first_chunk_s_per_process"]) in (1, 2)
    assert any(cache.iterdir()), "the workers wrote no compiled program to the cache"


@pytest.mark.slow
def test_a_worker_killed_mid_task_costs_only_its_task(tiny_campaign, tmp_path):
    """Library use with the caller's Client; one worker SIGKILLed while it runs a chunk
    (cold: it is compiling), the nanny restarts it, the scheduler reruns the task."""
    import dask
    from distributed import Client, LocalCluster
    _, full = tiny_campaign
    out = tmp_path / "c"
    # the kill must land inside the task: a cold compile (about a minute), so these
    # workers get an empty compilation cache, not the session's
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=50,
                               env={"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cold")})
    client = Client(cluster)
    try:
        pids = client.run(os.getpid)
        result: dict = {}

        def go():
            try:
                result["path"] = run_campaign(TINY, out, progress=False, client=client)
            except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
                result["exc"] = exc
        t = threading.Thread(target=go)
        t.start()
        victim = None
        t0 = time.time()
        while victim is None and time.time() - t0 < 300:
            busy = [w for w, tasks in client.processing().items() if tasks]
            if busy:
                victim = busy[0]
            time.sleep(0.2)
        assert victim is not None, "no task started"
        time.sleep(3.0)  # inside the task (a cold compile takes about a minute)
        assert client.processing().get(victim), "the task ended before the kill"
        os.kill(pids[victim], signal.SIGKILL)
        t.join(timeout=900)
        assert "exc" not in result, result.get("exc")
        _same_rows(out, full)
        assert pids[victim] not in {r["pid"] for r in _chunks_record(out)}
    finally:
        client.close()
        cluster.close()


@pytest.mark.slow
def test_a_task_that_kills_every_worker_is_lost_and_the_campaign_resumes(tiny_campaign,
                                                                        tmp_path, env, cache):
    """The path "task lost after the retries → exit 1, resumable": a worker preload makes
    every chunk task SIGKILL its worker as it starts (before any compile, so the test
    costs a few worker restarts). The scheduler gives each task up after
    ``allowed-failures`` dead workers (the executor sets 2), or, when distributed's nanny
    misses a restart and leaves no worker (measured: it happens under load), the
    executor gives the waiting tasks up after ``NO_WORKER_S``; the command exits 1 naming
    the lost draws, writes no chunk and no draws table, marks the manifest incomplete
    and says the same command runs them; rerun in this process, the campaign ends with
    the reference rows."""
    _, full = tiny_campaign
    pre = tmp_path / "die_in_every_task.py"
    pre.write_text(
        "import os, signal\n"
        "from hmc_jax.campaign import plan\n"
        "if not hasattr(plan.run_chunk_task, 'dies'):  # a preload may be imported twice\n"
        "    def run_chunk_task(*args, **kw):\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    run_chunk_task.dies = True\n"
        "    plan.run_chunk_task = run_chunk_task\n")
    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "hmc_jax.cli", "campaign", str(TINY), "--out", str(out),
           "--quiet", "--compile-cache", str(cache)]
    res = subprocess.run(cmd + ["--workers", "1"], capture_output=True, text=True, timeout=600,
                         env=dict(env, DASK_DISTRIBUTED__WORKER__PRELOAD=json.dumps([str(pre)])))
    assert res.returncode == 1, res.stderr
    assert _foreign_tracebacks_only(res.stderr), res.stderr
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("hmc-jax: error: ")]
    assert len(errors) == 1, res.stderr
    assert "3 chunk(s) could not be run by the cluster (draws " in errors[0]
    assert re.search(r"KilledWorker|NoWorker: the cluster had no worker for", errors[0])
    assert "the same command runs them" in errors[0]
    assert list((out / "chunks").glob("draws-*.parquet")) == []
    assert not (out / "draws.parquet").exists()
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    assert main(cmd[3:]) == 0  # the same command, in this process and without the preload
    _same_rows(out, full)
    assert [r["first"] for r in _chunks_record(out)] == [0, 2, 4]


def test_a_cluster_left_without_workers_reports_its_tasks_lost(monkeypatch):
    """A cluster whose workers are all gone (and none restarted) does not hang the
    campaign: after ``NO_WORKER_S`` each waiting task comes back as lost, in draw order,
    naming the reason. An in-process cluster, scaled to no worker before the tasks are
    sent, so that none of them can run."""
    from distributed import Client, LocalCluster

    from hmc_jax.campaign import executors
    monkeypatch.setattr(executors, "NO_WORKER_S", 1.0)
    monkeypatch.setattr(executors, "POLL_S", 0.2)
    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cl, \
            Client(cl) as client, executors.DaskExecutor(client=client) as ex:
        cl.scale(0)
        t0 = time.monotonic()
        while client.scheduler_info()["workers"] and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        assert not client.scheduler_info()["workers"]
        t0 = time.monotonic()
        out = list(ex.map([{"ids": [2, 3]}, {"ids": [0, 1]}]))
        waited = time.monotonic() - t0
    assert [r["lost"].ids for r in out] == [[0, 1], [2, 3]]
    assert all(isinstance(r["lost"].exc, executors.NoWorker) for r in out)
    assert "the cluster had no worker for 1 s" in str(out[0]["lost"])
    assert 1.0 <= waited < 30


def _foreign_tracebacks_only(stderr: str) -> bool:
    """No traceback of the hmc-jax process: every traceback in ``stderr`` has only frames
    of distributed, asyncio or multiprocessing. A worker process that its nanny was
    restarting when the cluster closed can print one from ``Worker.close`` (a race inside
    distributed 2026.11, seen once in CI with two test workers; the executor's ``_settle``
    narrows it) — Dask's process, not ours; an error of ours would show an hmc_jax frame."""
    frames = re.findall(r'^\s*File "([^"]+)"', stderr, flags=re.M)
    if "Traceback" in stderr and not frames:
        return False
    ours = [f for f in frames if not re.search(r"/(distributed|asyncio|multiprocessing|"
                                                 r"tornado|concurrent)/", f)]
    return not ours


def test_foreign_tracebacks_only_tells_dask_noise_from_ours():
    dask_noise = ('Traceback (most recent call last):\n'
                  '  File "/v/site-packages/distributed/worker.py", line 1473, in close\n'
                  'RuntimeError: ConnectionPool is closed\n')
    ours = ('Traceback (most recent call last):\n'
            '  File "/w/hmc_jax/cli.py", line 10, in main\n'
            '  File "/v/site-packages/distributed/client.py", line 5, in close\n'
            'RuntimeError: boom\n')
    assert _foreign_tracebacks_only("hmc-jax: error: x\n")
    assert _foreign_tracebacks_only(dask_noise + "hmc-jax: error: x\n")
    assert not _foreign_tracebacks_only(dask_noise + ours)
    assert not _foreign_tracebacks_only("Traceback (most recent call last):\nKeyError\n")


def _wait_for_chunk(out: Path, proc, timeout=600):
    t0 = time.time()
    while time.time() - t0 < timeout and proc.poll() is None:
        if (out / "chunks").exists() and list((out / "chunks").glob("draws-*.parquet")):
            return
        time.sleep(0.05)


@pytest.mark.slow
def test_interrupted_on_workers_resumed_in_process_and_back(tiny_campaign, tmp_path, env,
                                                            cache):
    """Ctrl-C a --workers 2 campaign after its first chunk: exit 130, its worker
    processes end with it; the rest runs in-process. Then the other way round."""
    import psutil
    _, full = tiny_campaign
    out = tmp_path / "a"
    cmd = [sys.executable, "-m", "hmc_jax.cli", "campaign", str(TINY), "--out", str(out),
           "--quiet", "--compile-cache", str(cache)]
    proc = subprocess.Popen(cmd + ["--workers", "2"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    _wait_for_chunk(out, proc)
    children = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    if proc.returncode == 0:
        pytest.skip("finished before the signal")
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, f"worker processes left running: {alive}"
    assert len(list((out / "chunks").glob("draws-*"))) < 3
    run_campaign(TINY, out, progress=False)  # in-process
    _same_rows(out, full)

    back = tmp_path / "b"
    proc = subprocess.Popen(cmd[:6] + [str(back)] + cmd[7:], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for_chunk(back, proc)
    proc.kill()
    proc.wait()
    assert main([*cmd[3:6], str(back), *cmd[7:], "--workers", "2"]) == 0
    _same_rows(back, full)


@contextlib.contextmanager
def _scheduler_and_worker(tmp_path: Path, env: dict, *worker_args: str):
    """``dask scheduler`` and one ``dask worker`` (one thread) as processes on 127.0.0.1;
    yields the scheduler file. Both are terminated on exit."""
    dask_cli = Path(sys.executable).with_name("dask")
    sched_file = tmp_path / "scheduler.json"
    sched = subprocess.Popen([str(dask_cli), "scheduler", "--host", "127.0.0.1", "--port", "0",
                              "--no-dashboard", "--scheduler-file", str(sched_file)], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        t0 = time.time()
        while not sched_file.exists() and time.time() - t0 < 60:
            time.sleep(0.1)
        worker = subprocess.Popen([str(dask_cli), "worker", "--scheduler-file", str(sched_file),
                                   "--nthreads", "1", "--no-dashboard", *worker_args], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        yield sched_file
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                p.wait(timeout=60)


@pytest.mark.slow
def test_an_existing_scheduler_and_worker(tiny_campaign, tmp_path, env, cache):
    """``dask scheduler`` and ``dask worker`` started as processes on 127.0.0.1."""
    _, full = tiny_campaign
    with _scheduler_and_worker(tmp_path, env) as sched_file:
        address = json.loads(sched_file.read_text())["address"]
        out = tmp_path / "c"
        res = subprocess.run([sys.executable, "-m", "hmc_jax.cli", "campaign", str(TINY),
                              "--out", str(out), "--quiet", "--scheduler", address,
                              "--compile-cache", str(cache)], env=env, capture_output=True,
                             text=True, timeout=900)
        assert res.returncode == 0, res.stderr
        _same_rows(out, full)
        assert len({r["worker"] for r in _chunks_record(out)}) == 1  # the one worker
        # a scheduler file works too
        out2 = tmp_path / "c2"
        assert main(["campaign", str(TINY), "--out", str(out2), "--quiet", "--scheduler",
                     str(sched_file), "--compile-cache", str(cache)]) == 0
        _same_rows(out2, full)


@pytest.mark.slow
def test_workers_running_another_version_are_named(tmp_path, env):
    """A worker whose hmc_jax reports another version (a --preload changes it) is
    detected and named before any chunk runs; nothing is written."""
    pre = tmp_path / "other_version.py"
    pre.write_text("import hmc_jax\nhmc_jax.__version__ = '0.0.0-other'\n")
    with _scheduler_and_worker(tmp_path, env, "--preload", str(pre)) as sched_file:
        res = subprocess.run([sys.executable, "-m", "hmc_jax.cli", "campaign", str(TINY),
                              "--out", str(tmp_path / "o"), "--quiet", "--scheduler",
                              str(sched_file)], env=env, capture_output=True, text=True,
                             timeout=300)
        assert res.returncode == 2, res.stderr
        assert "0.0.0-other" in res.stderr and "tcp://127.0.0.1" in res.stderr
        assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args,words", [
    (["--workers", "0"], ["--workers", "0", ">= 1"]),
    (["--workers", "-2"], ["--workers", "-2"]),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], ["--workers", "--scheduler",
                                                                  "one of them"]),
    (["--scheduler", "nowhere"], ["--scheduler", "'nowhere'", "tcp://HOST:PORT"]),
    (["--scheduler", "tcp://127.0.0.1:9"], ["--scheduler", "cannot reach"]),
])
def test_bad_executor_arguments(tmp_path, capsys, args, words):
    rc = main(["campaign", str(TINY), "--out", str(tmp_path / "o"), "--quiet", *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("hmc-jax: error:"), err
    for w in words:
        assert w in err, (w, err)
    assert list(tmp_path.iterdir()) == []
