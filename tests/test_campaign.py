"""Campaign runner: rows, manifest, resume after a kill, bad input, failures as data."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import private_cache, subprocess_env

from hmc_jax.campaign.run import run_campaign
from hmc_jax.errors import CampaignError
from hmc_jax.cli import main

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"


@pytest.fixture(scope="module")
def campaign(tiny_campaign):
    return tiny_campaign


def test_rows_and_columns(campaign):
    out, df = campaign
    assert list(df["draw"]) == list(range(6))
    for col in ("draw", "seed", "kyy", "kye", "kxx", "status", "alpha_err_deg",
                "max_abs_de_deg", "lmi_fallback_steps", "lmi_uncertified_steps",
                "lmi_resolves", "passed", "lmi_kernel"):
        assert col in df.columns, col
    assert (df["seed"] == 7).all()
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete"
    assert man["identity"]["draws"] == 6 and man["identity"]["sampler"] == "mc"
    assert "jax" in man["versions"]
    assert (out / "trajectories" / "draw-000001.parquet").exists()
    # the LMI health of the whole campaign, summed from the rows (issue 8)
    assert man["lmi"]["uncertified_gains_applied"] == int(df["lmi_uncertified_applied"].sum()) == 0
    assert man["lmi"]["resolves"] == int(df["lmi_resolves"].sum())
    assert man["lmi"]["channel_steps"] == 6 * 150 * 3


def test_dispersed_values_in_rows_match_the_sampler(campaign):
    from hmc_jax.campaign import draws as dispersions
    from hmc_jax import study
    _, df = campaign
    table = dispersions.sample(study.load(TINY), range(6), seed=7, total=6)
    pd.testing.assert_frame_equal(df[["draw", "kyy", "kye", "kxx"]], table[["draw", "kyy", "kye", "kxx"]])


def test_rerun_of_a_complete_campaign_redoes_nothing(campaign):
    out, df = campaign
    before = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()}
    run_campaign(TINY, out, progress=False)
    after = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()}
    assert before == after
    pd.testing.assert_frame_equal(pd.read_parquet(out / "draws.parquet"), df)


def test_folder_of_another_campaign_is_refused(campaign, capsys):
    out, _ = campaign
    rc = main(["campaign", str(TINY), "--out", str(out), "--seed", "8", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "different campaign" in err and "seed" in err
    rc = main(["campaign", str(TINY), "--out", str(out), "--draws", "5", "--quiet"])
    assert rc == 2


@pytest.mark.parametrize("args,word", [(["--chunk", "9"], "--chunk"), (["--draws", "0"], "--draws"),
                                       (["--seed", "-1"], "--seed")])
def test_bad_campaign_arguments(tmp_path, capsys, args, word):
    rc = main(["campaign", str(TINY), "--out", str(tmp_path / "o"), "--quiet", *args])
    assert rc == 2
    assert word in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_nonempty_foreign_folder_is_refused(tmp_path):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "notes.txt").write_text("mine")
    with pytest.raises(CampaignError, match="no campaign"):
        run_campaign(TINY, tmp_path / "o", progress=False)
    assert (tmp_path / "o" / "notes.txt").read_text() == "mine"


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.xdist_group("processes")
def test_killed_campaign_resumes_without_loss_or_duplicates(campaign, tmp_path):
    """Kill the CLI after its first chunk, rerun the same command: every draw exactly
    once, and the rows equal those of an uninterrupted run with the same chunk size
    (each draw runs at the same batch size and position: the same arithmetic)."""
    _, full = campaign
    out = tmp_path / "killed"
    env = subprocess_env(private_cache(tmp_path / "xla"))  # SIGKILLed: its own cache
    cmd = [sys.executable, "-m", "hmc_jax.cli", "campaign", str(TINY), "--out", str(out),
           "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while time.time() - t0 < 600:
        if list((out / "chunks").glob("draws-*.parquet")) if (out / "chunks").exists() else []:
            break
        if proc.poll() is not None:
            pytest.fail("campaign finished before it could be killed: " + proc.stderr.read().decode())
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = list((out / "chunks").glob("draws-*.parquet"))
    assert 1 <= len(partial) < 3
    assert not (out / "draws.parquet").exists()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    df = pd.read_parquet(out / "draws.parquet")
    assert list(df["draw"]) == list(range(6))
    cols = [c for c in full.columns]
    pd.testing.assert_frame_equal(df[cols], full[cols], check_exact=False, rtol=1e-12)


def test_a_chunk_that_raises_is_recorded_as_data(monkeypatch):
    """One failing chunk never stops a campaign: its draws get status "error", the
    exception in the error column, passed False, and their dispersed values."""
    from hmc_jax import study
    from hmc_jax.campaign import chunks, draws, records
    from hmc_jax.loops import engine
    from hmc_jax.loops.settings import engine_setup
    st = study.load(TINY)
    table = draws.sample(st, range(6), seed=7, total=6)

    def boom(*args, **kw):
        raise FloatingPointError("planted failure")

    monkeypatch.setattr(engine, "run_jit", boom)
    rows = chunks.run_chunk(st, table, [4, 5], 2, 7, engine_setup(st))
    assert rows["draw"].tolist() == [4, 5]
    assert (rows["status"] == records.ERROR).all() and not rows["passed"].any()
    assert rows["error"].tolist() == ["FloatingPointError: planted failure"] * 2
    np.testing.assert_array_equal(rows["kye"], table["kye"].iloc[4:6])
    assert records.ROW_STATUS.message(records.ERROR).startswith("the chunk holding")


# ----------------------------------------------------------------------------- issue 18
def test_trajectories_come_from_the_batch_their_row_came_from(campaign):
    """--trajectories are recorded in the chunk tasks (on the workers under Dask), by the
    draw's own chunk run again with the recording program: the same batch size and
    position, so a stored trajectory's largest commanded deflections are its row's to
    1e-9 (what a replay guarantees). Before, the driver reran each draw as a batch of
    one afterwards, which agrees only to about 1e-5 rad (3e-5 of 20°)."""
    out, df = campaign
    rows = df.set_index("draw")
    for i in (0, 1, 4):
        tr = pd.read_parquet(out / "trajectories" / f"draw-{i:06d}.parquet")
        for s in ("de", "da", "dr"):
            np.testing.assert_allclose(tr[f"{s}_cmd_deg"].abs().max(),
                                       rows.loc[i, f"max_abs_{s}_deg"], rtol=1e-9, atol=0)


@pytest.mark.slow
def test_trajectories_asked_for_after_the_campaign_are_recorded_alone(campaign, tmp_path):
    """The same command with another --trajectories on a complete folder records the new
    draws' chunks only (no row is recomputed, the table stays as it was)."""
    import shutil
    src, df = campaign
    out = tmp_path / "c"
    shutil.copytree(src, out, ignore=shutil.ignore_patterns("report", "replay", "compare"))
    run_campaign(TINY, out, progress=False, trajectories=[0, 1, 3, 4])
    pd.testing.assert_frame_equal(pd.read_parquet(out / "draws.parquet"), df, check_exact=True)
    man = json.loads((out / "manifest.json").read_text())
    assert man["runs"][-1]["draws_run"] == 0 and man["status"] == "complete"
    assert sorted(p.name for p in (out / "trajectories").iterdir()) == [
        f"draw-{i:06d}.parquet" for i in (0, 1, 3, 4)]
    tr = pd.read_parquet(out / "trajectories" / "draw-000003.parquet")
    np.testing.assert_allclose(tr["de_cmd_deg"].abs().max(),
                               df.set_index("draw").loc[3, "max_abs_de_deg"], rtol=1e-9)


def test_the_chunk_size_is_written_once_in_the_manifest(campaign):
    man = json.loads((campaign[0] / "manifest.json").read_text())
    assert man["identity"]["chunk"] == 2 and "chunk" not in man


def test_a_plan_of_the_largest_campaign_costs_nothing_until_it_runs():
    """mc and sobol sample each chunk alone: a plan of MAX_DRAWS draws is made lazily
    (its chunks are ranges made when asked for), and the last chunk's rows are sampled
    without the others (row i depends only on the campaign and i)."""
    import itertools
    from hmc_jax.campaign import draws, plan
    from hmc_jax.study import MAX_DRAWS, load
    p = plan.Plan(MAX_DRAWS, 250)
    first = list(itertools.islice(p.todo(set()), 2))
    assert first == [range(0, 250), range(250, 500)]
    last = p.chunk_of(MAX_DRAWS - 1)
    assert last == range(MAX_DRAWS - MAX_DRAWS % 250, MAX_DRAWS)
    st = load(TINY)
    tail = draws.sample(st, last, seed=7, total=MAX_DRAWS)
    assert tail["draw"].tolist() == list(last)
    alone = draws.sample(st, [MAX_DRAWS - 1], seed=7, total=MAX_DRAWS)
    pd.testing.assert_frame_equal(tail.iloc[[-1]].reset_index(drop=True), alone)


@pytest.mark.parametrize("sampler,draws_", [("lhs", 2 ** 30), ("saltelli", 5 * 2 ** 27)])
def test_a_whole_design_that_cannot_be_held_is_refused_up_front(tmp_path, capsys, sampler,
                                                                draws_):
    """lhs and saltelli build their whole design in memory: a draw count whose design
    exceeds MAX_DESIGN_VALUES is refused before anything is written, naming --draws, the
    value and the largest feasible one (before, it was accepted and ended in a
    MemoryError after the folder was written)."""
    from hmc_jax.campaign.sampling import MAX_DESIGN_VALUES, max_design_draws
    study = tmp_path / "s.toml"
    study.write_text(TINY.read_text().replace('sampler = "mc"', f'sampler = "{sampler}"'))
    rc = main(["campaign", str(study), "--out", str(tmp_path / "o"), "--quiet",
               "--draws", str(draws_)])
    err = capsys.readouterr().err
    assert rc == 2, err
    most = max_design_draws(sampler, 3)
    assert most * 3 <= MAX_DESIGN_VALUES < (most + 5) * 3
    assert f"--draws = {draws_}" in err and f"at most {most} draws" in err and "'mc'" in err
    assert not (tmp_path / "o").exists()
    # the largest feasible count passes the same check
    from hmc_jax.campaign.run import check_arguments
    from hmc_jax.study import load
    check_arguments(load(study), most, 256, 0, [])
