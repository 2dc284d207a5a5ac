"""The campaign folder protocol (issue 10): every state a kill can leave is resumable by
the same command, a second process is refused naming the holder, a changed or damaged
folder is refused naming the file, and bad arguments write nothing.

Each test here failed on the code before issue 10 (noted per test). In-process: the
engine compiled by the session's ``tiny_campaign`` fixture is re-used, so each
campaign below costs seconds.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from hmc_jax.campaign import folder
from hmc_jax.campaign.run import run_campaign
from hmc_jax.cli import main
from hmc_jax.errors import CampaignError

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"


def _cli(capsys, *args):
    rc = main([*map(str, args)])
    err = capsys.readouterr().err
    return rc, err


def _one_error_line(err: str):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("hmc-jax: error:"), err
    assert "Traceback" not in err


def _same_rows(out: Path, full: pd.DataFrame):
    df = pd.read_parquet(out / "draws.parquet")
    assert list(df["draw"]) == list(range(len(full)))
    pd.testing.assert_frame_equal(df, full, check_exact=True)


# ------------------------------------------------------------------ states a kill leaves
def _state_empty(out, ref):
    out.mkdir()


def _state_lock_only(out, ref):
    out.mkdir()
    (out / ".lock").write_text("pid 999999 on host gone since 2026-01-01: hmc-jax campaign")


def _state_chunks_dir_and_temporary(out, ref):
    (out / "chunks").mkdir(parents=True)
    (out / ".lock").write_text("")
    (out / ".manifest.json.999999.tmp").write_text("{trunc")
    (out / "chunks" / ".draws-000000-000001.parquet.999999.tmp").write_bytes(b"")


def _state_manifest_without_study(out, ref):
    shutil.copytree(ref, out)
    for p in ("study.toml", "draws.parquet"):
        (out / p).unlink()
    shutil.rmtree(out / "chunks")
    shutil.rmtree(out / "trajectories", ignore_errors=True)
    man = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({"identity": man["identity"],
                                                   "status": "created"}))


def _state_one_chunk_and_stale_tmp(out, ref):
    shutil.copytree(ref, out)
    (out / "draws.parquet").unlink()
    shutil.rmtree(out / "trajectories", ignore_errors=True)
    for f in sorted((out / "chunks").glob("draws-*"))[1:]:
        f.unlink()
    (out / "chunks" / ".draws-000002-000003.parquet.999999.tmp").write_bytes(b"PAR1\0")


STATES = [_state_empty, _state_lock_only, _state_chunks_dir_and_temporary,
          _state_manifest_without_study, _state_one_chunk_and_stale_tmp]


@pytest.mark.parametrize("state", STATES, ids=[s.__name__[7:] for s in STATES])
def test_every_state_a_kill_leaves_is_resumed_by_the_same_command(tiny_campaign, tmp_path,
                                                                   state):
    """Before issue 10 a folder with ``chunks/`` (or an empty study.toml) but no manifest
    was refused ("holds no campaign"); stale temporaries were never removed."""
    ref, full = tiny_campaign
    out = tmp_path / "c"
    state(out, ref)
    run_campaign(TINY, out, progress=False, trajectories=[0, 1, 4])
    _same_rows(out, full)
    leftovers = [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
    assert (out / "study.toml").read_bytes() == TINY.read_bytes()
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"


def test_foreign_files_still_refused(tmp_path):
    out = tmp_path / "c"
    (out / "chunks").mkdir(parents=True)
    (out / "chunks" / "draws-000000-000001.parquet").write_bytes(b"x")  # a chunk, no manifest
    with pytest.raises(CampaignError, match="holds no campaign"):
        run_campaign(TINY, out, progress=False)


# ------------------------------------------------------------------ identity
def test_resume_with_another_chunk_size_is_refused(tiny_campaign, tmp_path, capsys):
    """Before issue 10 a resume with another --chunk was accepted and its rows differed
    (2.3e-4) from an uninterrupted run: a draw's rows depend on its batch."""
    ref, _ = tiny_campaign
    out = tmp_path / "c"
    shutil.copytree(ref, out)
    before = (out / "manifest.json").read_bytes()
    rc, err = _cli(capsys, "campaign", TINY, "--out", out, "--chunk", "3", "--quiet")
    assert rc == 2
    _one_error_line(err)
    assert "--chunk: folder has 2, this run 3" in err
    assert (out / "manifest.json").read_bytes() == before


def test_damaged_chunk_is_named_and_the_manifest_untouched(tiny_campaign, tmp_path, capsys):
    """Before: a truncated chunk gave a pyarrow traceback after the manifest was rewritten."""
    ref, _ = tiny_campaign
    out = tmp_path / "c"
    shutil.copytree(ref, out)
    (out / "draws.parquet").unlink()
    before = (out / "manifest.json").read_bytes()
    f = sorted((out / "chunks").glob("draws-*"))[1]
    f.write_bytes(f.read_bytes()[:100])
    rc, err = _cli(capsys, "campaign", TINY, "--out", out, "--quiet")
    assert rc == 2
    _one_error_line(err)
    assert f.name in err and "delete it" in err or "Parquet" in err
    assert (out / "manifest.json").read_bytes() == before


def test_corrupt_manifest_is_named(tiny_campaign, tmp_path, capsys):
    ref, _ = tiny_campaign
    out = tmp_path / "c"
    shutil.copytree(ref, out)
    (out / "manifest.json").write_text('{"identity": ')
    for cmd in (["campaign", TINY, "--out", out, "--quiet"], ["report", out],
                ["replay", out, "--draw", "0", "--alone"]):
        rc, err = _cli(capsys, *cmd)
        assert rc == 2, (cmd, err)
        _one_error_line(err)
        assert "manifest.json" in err


def test_study_edited_after_the_campaign_is_refused_by_report_replay_compare(
        tiny_campaign, tmp_path, capsys):
    """Before: ``report`` trusted an edited study.toml (0 of 6 passed against a table that
    said all 6 did)."""
    ref, _ = tiny_campaign
    out = tmp_path / "c"
    shutil.copytree(ref, out)
    shutil.rmtree(out / "report", ignore_errors=True)
    text = (out / "study.toml").read_text()
    assert "gamma = 1.0e5" in text
    (out / "study.toml").write_text(text.replace("gamma = 1.0e5", "gamma = 2.0e5"))
    for cmd in (["report", out], ["replay", out, "--draw", "0", "--alone"],
                ["compare", ref, out]):
        rc, err = _cli(capsys, *cmd)
        assert rc == 2, (cmd, err)
        _one_error_line(err)
        assert "study.toml" in err and "changed after the campaign" in err
    assert not (out / "report").exists()


def test_comment_only_edit_of_the_study_is_accepted(tiny_campaign, tmp_path):
    """The hash is of the parsed study: a comment does not change what ran."""
    from hmc_jax.analysis.statistics import load_campaign
    ref, full = tiny_campaign
    out = tmp_path / "c"
    shutil.copytree(ref, out)
    (out / "study.toml").write_text("# reviewed\n" + (out / "study.toml").read_text())
    df, _, _ = load_campaign(out)
    pd.testing.assert_frame_equal(df, full)


# ------------------------------------------------------------------ one writer
def test_second_process_is_refused_naming_the_holder(tiny_campaign, tmp_path, capsys):
    """Before: no lock; two processes both computed everything (or corrupted the folder)."""
    ref, _ = tiny_campaign
    out = tmp_path / "c"
    shutil.copytree(ref, out)
    (out / "draws.parquet").unlink()
    with folder.lock(out, "hmc-jax campaign other"):
        rc, err = _cli(capsys, "campaign", TINY, "--out", out, "--quiet")
        assert rc == 2
        _one_error_line(err)
        assert f"pid {os.getpid()}" in err and "in use by another hmc-jax process" in err
    assert not (out / "draws.parquet").exists()
    rc, err = _cli(capsys, "campaign", TINY, "--out", out, "--quiet")  # released: resumes
    assert rc == 0, err


def test_a_killed_holders_lock_does_not_block(tmp_path):
    """flock is released by the kernel when its holder dies (here: SIGKILLed)."""
    out = tmp_path / "c"
    out.mkdir()
    code = ("import sys, time; from pathlib import Path; from hmc_jax.campaign import folder\n"
            "with folder.lock(Path(sys.argv[1]), 'x'):\n print('held', flush=True); time.sleep(60)")
    proc = subprocess.Popen([os.sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE,
                            text=True, cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(CampaignError, match=f"pid {proc.pid}"):
        with folder.lock(out, "y"):
            pass
    proc.kill()
    proc.wait()
    with folder.lock(out, "y"):  # the stale lock file does not block
        assert f"pid {os.getpid()}" in (out / ".lock").read_text()


# ------------------------------------------------------------------ bad arguments
@pytest.mark.parametrize("args,words", [
    (["--seed", str(2 ** 32)], ["--seed", "4294967296", "4294967295"]),
    (["--draws", str(2 ** 30 + 1)], ["--draws", "1073741825"]),
    (["--trajectories", "a,b"], ["--trajectories", "'a,b'", "integers"]),
    (["--trajectories", "0,99"], ["--trajectories", "[99]"]),
    (["--chunk", "0"], ["--chunk", "0"]),
    (["--draws", "x"], ["--draws", "'x'"]),
])
def test_bad_campaign_argument_is_one_line_and_writes_nothing(tmp_path, capsys, args, words):
    """Before: --seed >= 2**32 and --draws >= 2**30 gave tracebacks after writing a
    manifest (after which the valid command was refused); --trajectories a,b too."""
    out = tmp_path / "o"
    rc, err = _cli(capsys, "campaign", TINY, "--out", out, "--quiet", *args)
    assert rc == 2
    _one_error_line(err)
    for w in words:
        assert w in err, (w, err)
    assert list(tmp_path.iterdir()) == []


def test_campaign_without_random_dispersion_is_refused(tmp_path, capsys):
    """Before: N identical draws, rc 0, no word (also for an empty study file)."""
    fixed = tmp_path / "fixed.toml"
    text = TINY.read_text()
    for name in ("kyy", "kye", "kxx"):
        text = text.replace(f'{name} = {{ dist = "uniform" }}', "")
    fixed.write_text(text.replace("[dispersions]", '[dispersions]\nkyy = { dist = "fixed", '
                                  'value = -0.1 }'))
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    for p in (fixed, empty):
        rc, err = _cli(capsys, "campaign", p, "--out", tmp_path / "o", "--quiet")
        assert rc == 2, err
        _one_error_line(err)
        assert "no random dispersion" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.toml", "fixed.toml"]


@pytest.mark.parametrize("cmd", ["run", "campaign"])
def test_out_that_is_a_file_is_refused_and_kept(tmp_path, capsys, cmd):
    """Before: ``run --out FILE`` renamed the user's file to .FILE.old and replaced it."""
    f = tmp_path / "precious.txt"
    f.write_text("mine")
    study = TINY if cmd == "campaign" else Path(__file__).resolve().parents[1] / \
        "studies" / "paper" / "case1.toml"
    for out in (f, f / "sub"):
        rc, err = _cli(capsys, cmd, study, "--out", out, "--quiet")
        assert rc == 2, err
        _one_error_line(err)
        assert "precious.txt" in err and "file" in err
    assert f.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["precious.txt"]


def test_report_and_compare_out_that_is_a_file(tiny_campaign, tmp_path, capsys):
    ref, _ = tiny_campaign
    f = tmp_path / "precious.txt"
    f.write_text("mine")
    for cmd in (["report", ref, "--out", f], ["compare", ref, ref, "--out", f]):
        rc, err = _cli(capsys, *cmd)
        assert rc == 2, (cmd, err)
        _one_error_line(err)
        assert "precious.txt" in err
    assert f.read_text() == "mine"


# ------------------------------------------------------------------ I/O failures
def test_full_disk_mid_campaign_is_one_line_and_resumable(tiny_campaign, tmp_path, capsys,
                                                          monkeypatch):
    """A write that fails with ENOSPC (simulated: the second chunk file) ends the command
    with exit 1 and one line naming the path; no temporary is left and the same command,
    with space again, finishes with the same rows."""
    from hmc_jax import files
    ref, full = tiny_campaign
    out = tmp_path / "c"
    real = files.write_atomic
    calls = {"n": 0}

    def full_disk(path, write):
        if Path(path).parent.name == "chunks":
            calls["n"] += 1
            if calls["n"] == 2:
                def partial(tmp):
                    tmp.write_bytes(b"PAR1")  # a part written, then the disk is full
                    raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
                return real(path, partial)
        return real(path, write)

    monkeypatch.setattr(files, "write_atomic", full_disk)
    rc, err = _cli(capsys, "campaign", TINY, "--out", out, "--quiet")
    assert rc == 1
    _one_error_line(err)
    assert "No space left on device" in err and ".tmp" in err
    assert [p for p in out.rglob("*.tmp")] == []
    assert len(list((out / "chunks").glob("draws-*"))) == 1
    monkeypatch.setattr(files, "write_atomic", real)
    rc, err = _cli(capsys, "campaign", TINY, "--out", out, "--quiet")
    assert rc == 0, err
    _same_rows(out, full)


def test_strict_json_everywhere(tmp_path):
    """NaN/inf are written as null (strict JSON parsers reject NaN)."""
    from hmc_jax.files import write_json
    import numpy as np
    p = write_json(tmp_path / "x.json", {"a": float("nan"), "b": [np.float64("inf"), 1.0],
                                         "c": {"d": np.nan, "e": np.int64(3)}})

    def reject(c):
        raise ValueError(c)
    assert json.loads(p.read_text(), parse_constant=reject) == \
        {"a": None, "b": [None, 1.0], "c": {"d": None, "e": 3}}


@pytest.mark.parametrize("damage", ["truncated", "zeroed"])
def test_damaged_table_is_named_by_report_replay_compare(tiny_campaign, tmp_path, capsys,
                                                         damage):
    """Before: a pyarrow traceback (exit 1) from report, replay and compare."""
    ref, _ = tiny_campaign
    out = tmp_path / "c"
    shutil.copytree(ref, out)
    shutil.rmtree(out / "report", ignore_errors=True)
    t = out / "draws.parquet"
    t.write_bytes(t.read_bytes()[:200] if damage == "truncated" else b"\0" * t.stat().st_size)
    for cmd in (["report", out], ["replay", out, "--draw", "0", "--alone"],
                ["compare", ref, out]):
        rc, err = _cli(capsys, *cmd)
        assert rc == 2, (cmd, err)
        _one_error_line(err)
        assert "draws.parquet" in err and "not a readable Parquet table" in err
    assert not (out / "report").exists() and not (out / "replay").exists()


def test_replace_folder_recovers_from_a_killed_writer(tmp_path):
    """A writer killed while filling leaves its temporary; killed between its two
    renames, it leaves the previous folder under a temporary name: the next writer
    removes the first and restores the second (PID 999999: not running)."""
    from hmc_jax.files import replace_folder
    out = tmp_path / "r"
    (tmp_path / ".r.999999.tmp").mkdir()
    (tmp_path / ".r.999999.tmp" / "half.png").write_bytes(b"\x89PNG")
    (tmp_path / ".r.old.999999.tmp").mkdir()
    (tmp_path / ".r.old.999999.tmp" / "metrics.json").write_text("{}")
    (tmp_path / ".other.999999.tmp").write_text("not ours")

    def fill(tmp):
        assert (out / "metrics.json").read_text() == "{}"  # the previous folder is back
        (tmp / "metrics.json").write_text('{"new": 1}')
    replace_folder(out, fill)
    assert (out / "metrics.json").read_text() == '{"new": 1}'
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.999999.tmp", "r"]
