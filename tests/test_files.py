"""Atomic writes' temporaries and the in-process compilation-cache scope (issue 18): one
rule for a stale temporary, and a library call that leaves the caller's JAX settings
as they were.

A temporary is ``.NAME.PID.tmp``. It is being written exactly when its writer runs and
writes it: for another PID, when that process runs; for this PID, when this process has
it registered (every temporary it makes is, while it exists). So one naming this PID
that is not registered was left by a dead process whose PID this one reuses, as
happens after a container restarts its PIDs.
"""
from __future__ import annotations

import os
import subprocess
import sys

import jax

from hmc_jax import files, interrupt
from hmc_jax.campaign import plan


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temporaries_one_rule(tmp_path):
    me, dead = os.getpid(), _dead_pid()
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        names = {"reused": f".a.parquet.{me}.tmp", "mine": f".b.parquet.{me}.tmp",
                 "dead": f".c.parquet.{dead}.tmp", "alive": f".d.parquet.{alive.pid}.tmp",
                 "folder": f".runs.{dead}.tmp", "other": "notes.txt"}
        for key, name in names.items():
            (tmp_path / name).mkdir() if key == "folder" else (tmp_path / name).write_text(key)
        interrupt.discard_on_interrupt(tmp_path / names["mine"])  # this process writes it
        try:
            removed = {p.name for p in files.remove_stale_temporaries(tmp_path)}
        finally:
            interrupt.keep(tmp_path / names["mine"])
        assert removed == {names["reused"], names["dead"], names["folder"]}
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            [names["mine"], names["alive"], names["other"]])
    finally:
        alive.kill()
        alive.wait()


def test_an_atomic_write_registers_its_temporary_while_it_exists(tmp_path):
    """So a second opener in this process (or an interrupt) knows it is being written."""
    seen = []

    def write(tmp):
        seen.append(tmp in interrupt.discardable())
        # a folder opened meanwhile keeps it: its writer (this process) is writing it
        tmp.write_text("x")
        assert files.remove_stale_temporaries(tmp.parent) == []

    files.write_atomic(tmp_path / "f.txt", write)
    assert seen == [True]
    assert not any(p in interrupt.discardable() for p in tmp_path.iterdir())
    assert (tmp_path / "f.txt").read_text() == "x"


def test_the_compile_cache_scope_restores_the_callers_setting(tmp_path):
    """run_campaign(compile_cache=...) in this process (a notebook, a library caller)
    sets JAX's cache for its own chunks and puts the caller's setting back after."""
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    before = [getattr(jax.config, n) for n in names]
    with plan.compile_cache_scope(str(tmp_path / "c")):
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
        # a program compiled now is cached there, whatever the caller had set
        jax.jit(lambda x: x * 3.0 + 1.0)(jax.numpy.arange(3.0)).block_until_ready()
        assert any((tmp_path / "c").iterdir())
    assert [getattr(jax.config, n) for n in names] == before
    with plan.compile_cache_scope(None):  # no folder asked for: nothing changes
        assert [getattr(jax.config, n) for n in names] == before
