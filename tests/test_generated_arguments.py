"""Generated command-line arguments (issue 10): every argument list of ``campaign``,
``report``, ``replay`` and ``compare`` ends in exit 0 with a complete folder, or exit 2
with one line ``hmc-jax: error: ...`` naming the argument, and nothing written.

What is generated: integers at and beyond every bound (negative, 0, 2**30 + 1, 2**32,
10**20), non-integers, empty strings, text, comma lists with holes; output locations
that are an existing file, inside a file, or fine; several arguments at once.

The engine is not what is tested here (tests/test_engine.py, test_campaign.py,
test_faults.py run it): ``campaign`` examples that are accepted run with
``chunks.run_chunk`` replaced by a stub returning one row per draw, so that hundreds of
valid argument lists cost seconds instead of one compile per chunk size. Run with
``-s`` to see the counts.
"""
from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections import Counter
from pathlib import Path

import pandas as pd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmc_jax.cli import main

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"
COUNTS: Counter = Counter()

_INTS = st.one_of(st.integers(-3, 12), st.sampled_from([2 ** 30 + 1, 2 ** 31, 2 ** 32,
                                                        2 ** 32 - 1, 10 ** 20, -(2 ** 63)]))
_WORDS = st.sampled_from(["", " ", "x", "1.5", "1e3", "0x10", "nan", "-", "--quiet", "٣"])
_VALUE = st.one_of(_INTS.map(str), _WORDS)
_TRAJ = st.one_of(st.lists(st.integers(-2, 8), max_size=4).map(lambda v: ",".join(map(str, v))),
                  _WORDS, st.just("0,,1"), st.just("a,b"), st.just("1;2"))


def _stub_chunk(study, table, ids, size, seed, setup):
    """One row per draw with the columns a complete table needs (not engine results)."""
    rows = pd.DataFrame({"draw": list(ids), "seed": seed, "status": "ok", "passed": True})
    rows["batch_size"] = size
    return rows


def _one_line(err: str):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("hmc-jax: error:"), err
    assert "Traceback" not in err


def _stub_trajectories(study, table, ids, size, seed, want, setup=None):
    return {i: pd.DataFrame({"t_s": [0.0]}) for i in want}


@contextlib.contextmanager
def _stub_engine():
    # not a module fixture: the session's tiny_campaign must be built by the real engine
    from hmc_jax.campaign import chunks
    real = chunks.run_chunk, chunks.run_trajectories
    chunks.run_chunk, chunks.run_trajectories = _stub_chunk, _stub_trajectories
    try:
        yield
    finally:
        chunks.run_chunk, chunks.run_trajectories = real


@settings(max_examples=150, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(opts=st.dictionaries(st.sampled_from(["--draws", "--chunk", "--seed", "--trajectories"]),
                            st.none(), max_size=4).flatmap(
           lambda keys: st.fixed_dictionaries(
               {k: (_TRAJ if k == "--trajectories" else _VALUE) for k in keys})),
       where=st.sampled_from(["new", "file", "inside_file", "nested_new"]))
def test_campaign_arguments(capsys, opts, where):
    tmp = Path(tempfile.mkdtemp())
    try:
        (tmp / "afile").write_text("mine")
        out = {"new": tmp / "o", "file": tmp / "afile", "inside_file": tmp / "afile" / "o",
               "nested_new": tmp / "a" / "b" / "o"}[where]
        argv = ["campaign", str(TINY), "--out", str(out), "--quiet"]
        for k, v in opts.items():
            argv += [f"{k}={v}"]
        with _stub_engine():
            rc = main(argv)
        err = capsys.readouterr().err
        assert (tmp / "afile").read_text() == "mine"
        if rc == 0:
            COUNTS["campaign accepted"] += 1
            df = pd.read_parquet(out / "draws.parquet")
            assert list(df["draw"]) == list(range(len(df)))
            assert (out / "manifest.json").exists() and (out / "study.toml").exists()
        else:
            COUNTS["campaign refused"] += 1
            assert rc == 2, (argv, err)
            _one_line(err)
            named = [k for k in opts if k in err] + [w for w in ("--out", "afile") if w in err]
            assert named or "argument" in err, (argv, err)
            left = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*"))
            assert left == ["afile"], (argv, left)
    finally:
        shutil.rmtree(tmp)


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(cmd=st.sampled_from(["report", "replay", "compare"]),
       draw=st.one_of(st.sampled_from(["-1", "6", "99", str(2 ** 63), "x", "", "1.0"])),
       target=st.sampled_from(["campaign", "missing", "file", "plain_dir", "chunks_dir"]))
def test_analysis_arguments(tiny_campaign, capsys, cmd, draw, target):
    """Bad folders and out-of-range draws (valid replays are tested in test_analysis)."""
    ref, _ = tiny_campaign
    tmp = Path(tempfile.mkdtemp())
    try:
        (tmp / "afile").write_text("mine")
        (tmp / "plain").mkdir()
        d = {"campaign": ref, "missing": tmp / "nope", "file": tmp / "afile",
             "plain_dir": tmp / "plain", "chunks_dir": ref / "chunks"}[target]
        if cmd == "report":
            if target == "campaign":
                return  # a valid report: test_report.py
            argv = ["report", str(d), "--out", str(tmp / "r")]
        elif cmd == "replay":
            argv = ["replay", str(d), "--draw", draw, "--alone", "--out", str(tmp / "r")]
        else:
            if target == "campaign":
                return  # a valid comparison: test_analysis.py
            argv = ["compare", str(ref), str(d), "--out", str(tmp / "r")]
        before = sorted(p.name for p in ref.iterdir())
        rc = main(argv)
        err = capsys.readouterr().err
        COUNTS[f"{cmd} refused"] += 1
        assert rc == 2, (argv, err)
        _one_line(err)
        assert sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*")) == \
            ["afile", "plain"], argv
        assert sorted(p.name for p in ref.iterdir()) == before
    finally:
        shutil.rmtree(tmp)


def test_print_counts():
    print("generated arguments:", dict(COUNTS))
