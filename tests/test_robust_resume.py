"""``hmc-jax search`` and ``hmc-jax rare`` folders survive a kill (issue 20 item 5), and
their refusals of bad input (issue 20's bad input).

Before issue 20 both wrote their folder whole at the end: a kill lost everything, and
a rerun into an earlier folder with other arguments silently replaced it. Here real
``hmc-jax`` processes are SIGKILLed at three random moments (from start-up to the final
tables: once a random number of batches is stored, plus a random fraction of a second) and the same command
is rerun each time; the rows must equal the uninterrupted run's bitwise. The processes
share a private copy of the session's compilation cache (tests/conftest.py), since a
killed process may be writing it.
"""
from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from conftest import private_cache, subprocess_env

from hmc_jax.campaign import folder
from hmc_jax.cli import main
from hmc_jax.robust import output
from hmc_jax.robust.search import FLAGS
from hmc_jax.study import load

DATA = Path(__file__).parent / "data"
TINY = DATA / "mc_tiny.toml"
RARE = DATA / "rare_tiny.toml"
pytestmark = [pytest.mark.timeout(1800), pytest.mark.xdist_group("processes")]

SEARCH = ["search", str(TINY), "--budget", "24", "--population", "3", "--quiet"]
RARE_ARGS = ["rare", str(RARE), "--per-level", "100", "--p0", "0.5", "--budget", "300",
             "--target-cov", "0.5", "--quiet"]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    return subprocess_env(private_cache(tmp_path_factory.mktemp("xla")))


def _cmd(args, out):
    return [sys.executable, "-m", "hmc_jax.cli", *args, "--out", str(out)]


def _reference(env, args, out) -> None:
    res = subprocess.run(_cmd(args, out), env=env, capture_output=True, text=True,
                         timeout=1200)
    assert res.returncode == 0, res.stderr


def _same_tables(out: Path, ref: Path, names=("draws.parquet",)):
    for name in names:
        pd.testing.assert_frame_equal(pd.read_parquet(out / name), pd.read_parquet(ref / name),
                                      check_exact=True)
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    assert [p for p in out.rglob("*.tmp")] == []


def _batches(out: Path) -> int:
    return sum(len(list((out / d).glob("draws-*.parquet")))
               for d in (output.CHUNKS, output.BASELINE_CHUNKS))


def _kill_three_times_then_finish(env, args, out, ref: Path, seed):
    """Three SIGKILLs at random moments, then the same command to the end. Each moment:
    once a random number of new batch files are stored (0: during start-up, the
    compile-cache load, reading the stored batches back or the first new batch; up to
    all the reference's: the final tables), plus a random fraction of a second. Returns
    the kills as (batches wanted, simulations stored when killed)."""
    rng = random.Random(seed)
    total = _batches(ref)
    killed = []
    for attempt in range(8):
        have = _batches(out) if out.is_dir() else 0
        want = have + rng.randint(0, total - have) if len(killed) < 3 else None
        proc = subprocess.Popen(_cmd(args, out), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        if want is not None:
            while proc.poll() is None and not (out.is_dir() and _batches(out) >= want):
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.5))
            if proc.poll() is None:
                proc.kill()
                proc.wait()
                killed.append((want, output.stored_count(out) if out.is_dir() else 0))
                continue
        err = proc.communicate(timeout=900)[1].decode()
        assert proc.returncode == 0, err
        if want is None:
            break
    print(f"kills (batches wanted, simulations stored) {killed}")
    assert len(killed) == 3, f"only {len(killed)} kills landed: {killed}"
    return killed


@pytest.fixture(scope="module")
def search_ref(env, tmp_path_factory):
    """An uninterrupted search by the same kind of process (it fills the cache)."""
    ref = tmp_path_factory.mktemp("search") / "ref"
    _reference(env, SEARCH, ref)
    return ref


@pytest.mark.slow
def test_search_killed_three_times_then_resumed_is_bitwise_the_uninterrupted_run(
        env, search_ref, tmp_path):
    """mc_tiny, 8 generations of 3 and the Monte Carlo baseline: both tables equal."""
    out = tmp_path / "killed"
    _kill_three_times_then_finish(env, SEARCH, out, search_ref, seed=20261221)
    _same_tables(out, search_ref, ("draws.parquet", "baseline.parquet"))


@pytest.mark.slow
def test_rare_killed_three_times_then_resumed_is_bitwise_the_uninterrupted_run(env, tmp_path):
    """rare_tiny, 100 per level, p0 0.5 (batches of 50): the rows equal."""
    ref = tmp_path / "ref"
    _reference(env, RARE_ARGS, ref)
    out = tmp_path / "killed"
    _kill_three_times_then_finish(env, RARE_ARGS, out, ref, seed=7)
    _same_tables(out, ref)
    a = json.loads((out / "manifest.json").read_text())["rare"]
    b = json.loads((ref / "manifest.json").read_text())["rare"]
    assert a["runs"] == b["runs"] and a["probability"] == b["probability"]


@pytest.mark.slow
def test_ctrl_c_prints_the_resume_command_and_the_same_command_finishes(env, search_ref,
                                                                        tmp_path):
    """SIGINT once a generation is stored: exit 130, one line naming the folder, how many
    simulations it holds and the command; the rerun completes it, to the same rows."""
    out = tmp_path / "c"
    proc = subprocess.Popen(_cmd(SEARCH, out), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not list((out / "chunks").glob("draws-*.parquet")) and time.time() - t0 < 600:
        if proc.poll() is not None:
            pytest.fail("finished before the signal: " + proc.stderr.read())
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("hmc-jax: interrupted by SIGINT"), err
    assert "the same command resumes the search" in err and str(out) in err
    assert "simulations are stored" in err
    res = subprocess.run(_cmd(SEARCH, out), env=env, capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr
    _same_tables(out, search_ref, ("draws.parquet", "baseline.parquet"))


# ---------------------------------------------------------------- refusals (no engine run)

def _cli(capsys, *args):
    rc = main([*map(str, args)])
    return rc, capsys.readouterr().err


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("hmc-jax: error:"), err
    assert "Traceback" not in err
    return lines[0]


def _fake_search_folder(out: Path, study_path: Path, **change) -> dict:
    """A folder as a search of ``study_path`` leaves it once its identity is written
    (budget 24, population 3, objective margin), with ``change`` applied."""
    st = load(study_path)
    ident = output.identity("search", st, st.campaign.seed, 3, budget=24, objective="margin",
                            stop_at_failure=False, baseline=True)
    ident.update(change)
    out.mkdir(parents=True)
    (out / "manifest.json").write_text(json.dumps({"identity": ident, "status": "created"}))
    (out / "study.toml").write_text(study_path.read_text())
    return ident


def _snapshot(out: Path) -> dict:
    return {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != ".lock"}


@pytest.mark.parametrize("change,named", [
    ({"study_sha256": "0" * 64}, "the study: folder has"),
    ({"budget": 48}, "--budget: folder has 48, this run 24"),
    ({"chunk": 6}, "--population: folder has 6, this run 3"),
    ({"objective": "margin_rate_wx"}, "--objective/--requirement: folder has 'margin_rate_wx'"),
])
def test_a_folder_of_another_search_is_refused_naming_the_difference(tmp_path, capsys,
                                                                     change, named):
    out = tmp_path / "s"
    _fake_search_folder(out, TINY, **change)
    before = _snapshot(out)
    rc, err = _cli(capsys, *SEARCH, "--out", out)
    assert rc == 2
    line = _one_line(err)
    assert "holds a different search" in line and named in line, line
    assert _snapshot(out) == before  # nothing written


def test_a_rare_folder_with_another_p0_is_refused(tmp_path, capsys):
    st = load(RARE)
    out = tmp_path / "r"
    ident = output.identity("rare", st, st.campaign.seed, 50, budget=300, per_level=100,
                            p0=0.25, target_cov=0.5, max_levels=20)
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"identity": ident, "status": "created"}))
    before = _snapshot(out)
    rc, err = _cli(capsys, *RARE_ARGS, "--out", out)
    assert rc == 2
    line = _one_line(err)
    assert "holds a different subset simulation" in line and "--p0: folder has 0.25" in line
    assert _snapshot(out) == before


def test_a_search_into_a_rare_or_campaign_folder_is_refused(tiny_campaign, tmp_path, capsys):
    ref, _ = tiny_campaign
    rc, err = _cli(capsys, *SEARCH, "--out", ref)
    assert rc == 2 and "holds a campaign folder, not a search one" in _one_line(err)


def test_a_second_process_on_the_folder_is_refused_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "s"
    _fake_search_folder(out, TINY)
    with folder.lock(out, "hmc-jax search (the test's holder)"):
        rc, err = _cli(capsys, *SEARCH, "--out", out)
    assert rc == 2
    line = _one_line(err)
    assert "in use by another hmc-jax process" in line and "the test's holder" in line


@pytest.mark.parametrize("args,words", [
    (["--requirement", "rate_wq"], ["--requirement = 'rate_wq'", "allowed: alpha_tracking",
                                    "rate_wz", "alpha_bound"]),
    (["--each-requirement", "--requirement", "rate_wx"], ["--each-requirement and "
                                                          "--requirement 'rate_wx'"]),
    (["--each-requirement", "--objective", "soft"], ["--each-requirement and --objective"]),
    (["--each-requirement", "--stop-at-failure"], ["--each-requirement and --stop-at-failure"]),
    (["--objective", "mean"], ["--objective = 'mean'", "margin, soft"]),
    (["--requirement", "rate_wx", "--objective", "soft"], ["--requirement 'rate_wx' and "
                                                           "--objective 'soft'"]),
    (["--population", "2"], ["--population = 2", "between 3 and"]),
])
def test_bad_search_arguments_are_one_line_and_write_nothing(tmp_path, capsys, args, words):
    out = tmp_path / "never"
    rc, err = _cli(capsys, *SEARCH, *args, "--out", out)
    assert rc == 2
    line = _one_line(err)
    for w in words:
        assert w in line, line
    assert not out.exists()


def test_the_characteristic_plant_offers_only_its_requirements():
    """The characteristic plant simulates the α channel only: rate_wx is not one of its
    requirements, and the message lists the four it has (requirements.table)."""
    import dataclasses

    from hmc_jax.errors import CampaignError
    from hmc_jax.robust.search import objective_name
    st = load(TINY)
    char = dataclasses.replace(st, sim=dataclasses.replace(st.sim, plant="characteristic"))
    assert objective_name(st, None, "rate_wx") == "margin_rate_wx"
    with pytest.raises(CampaignError) as e:
        objective_name(char, None, "rate_wx")
    assert "sim.plant = 'characteristic'" in str(e.value)
    assert "allowed: alpha_tracking, input_de, rate_wy, alpha_bound" in str(e.value)


def test_flags_name_every_identity_key_a_user_sets():
    st = load(TINY)
    ident = output.identity("search", st, 1, 3, budget=24, objective="margin",
                            stop_at_failure=False, baseline=True)
    user_set = set(ident) - {"sampler", "resolve", "kind"}
    assert user_set <= set(FLAGS), user_set - set(FLAGS)
