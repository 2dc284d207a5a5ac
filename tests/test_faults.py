"""Faults injected into real ``hmc-jax campaign`` processes (issue 10): SIGKILL at random
moments (the first seconds included) then resume until done, bit-identical rows;
Ctrl-C and SIGTERM (exit 130 / 143, one line, never a crash, resumable); two processes
on one folder; a full disk and a read-only folder on real tmpfs mounts (as root only).

The processes share a JAX persistent compilation cache (the module's own copy of the
session's, tests/conftest.py), so each restart loads the engine instead of compiling
it. Every test here failed, or could not be written, before issue 10.
"""
from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from conftest import private_cache, subprocess_env

ROOT = Path(__file__).resolve().parents[1]
TINY = Path(__file__).parent / "data" / "mc_tiny.toml"
# one xdist group with the other tests that start and time their own processes, so
# they never run at the same time as each other (tests/conftest.py, docs/testing.md)
pytestmark = [pytest.mark.timeout(1800), pytest.mark.xdist_group("processes")]


@pytest.fixture(scope="module")
def env(tiny_campaign, tmp_path_factory):
    # the processes are SIGKILLed at any moment, also while writing the cache: their own
    # copy of the session's cache, never the shared one; taken once the session's tiny
    # campaign is built, so it holds this module's program
    return subprocess_env(private_cache(tmp_path_factory.mktemp("xla")))


def _cmd(out, *extra):
    return [sys.executable, "-m", "hmc_jax.cli", "campaign", str(TINY), "--out", str(out),
            "--quiet", *extra]


@pytest.fixture(scope="module")
def reference(env, tmp_path_factory):
    """An uninterrupted campaign run by the same kind of process (it fills the cache)."""
    out = tmp_path_factory.mktemp("ref") / "tiny"
    res = subprocess.run(_cmd(out), env=env, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr
    return pd.read_parquet(out / "draws.parquet")


def _assert_complete_and_identical(out: Path, ref: pd.DataFrame):
    df = pd.read_parquet(out / "draws.parquet")
    assert list(df["draw"]) == list(range(len(ref)))
    pd.testing.assert_frame_equal(df, ref, check_exact=True)
    assert [p for p in out.rglob("*.tmp")] == []


def _no_crash(res_rc: int, err: str):
    assert "Traceback" not in err, err
    assert res_rc not in (-signal.SIGSEGV, 139, -signal.SIGABRT, 134), (res_rc, err)


def test_sigkill_at_random_moments_then_resume(env, reference, tmp_path):
    """Kill at uniformly random moments in [0, 12] s after start (imports, folder
    creation, compile-cache load, chunks, the final table), rerun the same command,
    repeat; the last attempt is not killed. Rows bitwise equal to the reference."""
    rng = random.Random(20261217)
    out = tmp_path / "killed"
    kills = []
    for attempt in range(8):
        proc = subprocess.Popen(_cmd(out), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        t = rng.uniform(0.0, 12.0) if attempt < 7 else None
        try:
            proc.wait(timeout=t if t is not None else 900)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            kills.append(round(t, 2))
            continue
        err = proc.stderr.read().decode()
        assert proc.returncode == 0, err
        break
    print(f"killed at {kills} s; finished on attempt {attempt + 1}")
    assert kills, "no kill happened: the test tested nothing"
    _assert_complete_and_identical(out, reference)


def test_kill_in_the_first_seconds_leaves_a_resumable_folder(env, reference, tmp_path):
    """SIGKILL as soon as the folder appears (before or just after the manifest)."""
    out = tmp_path / "early"
    for delay in (0.0, 0.02, 0.2):
        proc = subprocess.Popen(_cmd(out), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        t0 = time.time()
        while not out.exists() and time.time() - t0 < 120 and proc.poll() is None:
            time.sleep(0.002)
        time.sleep(delay)
        proc.kill()
        proc.wait()
    res = subprocess.run(_cmd(out), env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr
    _assert_complete_and_identical(out, reference)


@pytest.mark.slow
@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_during_the_first_compile(env, tmp_path, sig, code):
    """Before: Ctrl-C printed a KeyboardInterrupt traceback and, during the first
    compile, the process then segfaulted (3 of 3). Here no compile cache: the signal
    arrives while XLA compiles; one line, the exit code, no crash, resumable."""
    out = tmp_path / "c"
    cold = dict(env, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cold"))
    proc = subprocess.Popen(_cmd(out), env=cold, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (out / "manifest.json").exists() and time.time() - t0 < 300:
        time.sleep(0.05)
    time.sleep(4.0)  # sampling done, the engine is compiling (a cold compile takes ~1 min)
    assert proc.poll() is None, "finished before the signal: " + proc.stderr.read()
    t_sig = time.time()
    proc.send_signal(sig)
    err = proc.communicate(timeout=120)[1]
    waited = time.time() - t_sig
    assert proc.returncode == code, (proc.returncode, err)
    _no_crash(proc.returncode, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"hmc-jax: interrupted by {sig.name}"), err
    assert "the same command resumes" in err and str(out) in err
    assert waited < 30, f"the process took {waited:.1f} s to stop"
    assert [p for p in out.rglob("*.tmp")] == []


def test_interrupt_between_chunks_then_resume(env, reference, tmp_path):
    """SIGINT once the first chunk is stored: exit 130; the same command finishes."""
    out = tmp_path / "c"
    proc = subprocess.Popen(_cmd(out, "--chunk", "2"), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 600 and proc.poll() is None:
        if (out / "chunks").exists() and list((out / "chunks").glob("draws-*.parquet")):
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    if proc.returncode == 0:
        pytest.skip("the campaign finished before the signal arrived")
    assert proc.returncode == 130, err
    _no_crash(proc.returncode, err)
    assert "draws are stored in" in err
    res = subprocess.run(_cmd(out, "--chunk", "2"), env=env, capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr
    _assert_complete_and_identical(out, reference)


def test_two_processes_on_one_folder(env, reference, tmp_path):
    """Before: no lock; both computed everything, and with different --chunk values the
    folder was corrupted for good. Now the second is refused naming the first."""
    out = tmp_path / "c"
    first = subprocess.Popen(_cmd(out), env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 120:
        lock = out / ".lock"
        if lock.exists() and lock.read_text().strip():
            break
        time.sleep(0.01)
    second = subprocess.run(_cmd(out, "--chunk", "3"), env=env, capture_output=True,
                            text=True, timeout=300)
    assert second.returncode == 2, second.stderr
    assert f"pid {first.pid}" in second.stderr and "in use" in second.stderr
    _no_crash(second.returncode, second.stderr)
    err = first.communicate(timeout=900)[1]
    assert first.returncode == 0, err
    _assert_complete_and_identical(out, reference)


def _mount(path: Path, *options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(path)],
                         capture_output=True)
    return res.returncode == 0


def test_full_disk_on_a_real_tmpfs(env, reference, tmp_path):
    """A 96 KiB tmpfs fills up during the campaign: exit 1, one line naming the path,
    no temporary left; remounted larger, the same command finishes identically."""
    mnt = tmp_path / "small"
    if not _mount(mnt, "size=96k"):
        pytest.skip("mounting a tmpfs needs root")
    try:
        out = mnt / "c"
        res = subprocess.run(_cmd(out), env=env, capture_output=True, text=True, timeout=900)
        assert res.returncode == 1, res.stderr
        _no_crash(res.returncode, res.stderr)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "No space left on device" in lines[0], res.stderr
        assert [p for p in mnt.rglob("*.tmp")] == []
        subprocess.run(["mount", "-o", "remount,size=16m", str(mnt)], check=True)
        res = subprocess.run(_cmd(out), env=env, capture_output=True, text=True, timeout=900)
        assert res.returncode == 0, res.stderr
        _assert_complete_and_identical(out, reference)
    finally:
        subprocess.run(["umount", str(mnt)])


def test_read_only_out(env, tmp_path):
    """A read-only file system (as root, permissions do not stop writes; a read-only
    mount does): exit 2 before any computing, one line naming the folder."""
    mnt = tmp_path / "ro"
    if not _mount(mnt, "size=1m", "ro"):
        pytest.skip("mounting a tmpfs needs root")
    try:
        for cmd in (_cmd(mnt / "c"),
                    [sys.executable, "-m", "hmc_jax.cli", "run",
                     str(ROOT / "studies" / "paper" / "case1.toml"), "--out", str(mnt / "r")]):
            res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
            assert res.returncode == 2, res.stderr
            lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
            assert len(lines) == 1 and "not writable" in lines[0] and str(mnt) in lines[0]
    finally:
        subprocess.run(["umount", str(mnt)])
