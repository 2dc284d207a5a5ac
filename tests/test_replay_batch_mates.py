"""A replayed draw reruns beside the draws it ran with (issue 19, item 8).

Under ``tracking`` (and ``cached``) a (draw, channel) pair's re-solves are gathered into
slices with its batch-mates', and its position in the slice moves the last bits of the
result; the carried iterate keeps them. Measured on studies/mc/aero_uniform.toml (1,000
draws, chunks of 250, draw 998): rerun among 250 copies of itself, the row differed by
4.3e-9 (``phi_m2_hat``: above the 1e-9 of ``hmc-jax replay``); rerun among its own
chunk, by 0. So replay runs the draw's own chunk."""
from __future__ import annotations

import tomllib
from pathlib import Path

import pandas as pd
import pytest

from hmc_jax.analysis.replay import _mates, replay
from hmc_jax.campaign.run import run_campaign

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"

pytestmark = pytest.mark.timeout(1200)


def test_mates_are_the_rows_of_one_batch():
    # a campaign of 5 draws in chunks of 2: batches (0, 1), (2, 3), (4 + padding)
    df = pd.DataFrame({"draw": range(5), "batch_index": [0, 1, 0, 1, 0]})
    assert _mates(df, 0, 2, 0) == [0, 1]
    assert _mates(df, 3, 2, 1) == [2, 3]
    assert _mates(df, 4, 2, 0) == [4]
    # a table that does not show the batch whole (rows of two numberings): no mates
    dup = pd.concat([df, df], ignore_index=True)
    assert _mates(dup, 1, 2, 1) is None
    # more rows claim the batch than it held: no mates
    assert _mates(pd.DataFrame({"draw": range(3), "batch_index": range(3)}), 2, 2, 2) is None


@pytest.mark.slow
def test_a_tracking_campaign_replays_exactly(tmp_path):
    text = TINY.read_text().replace('resolve = "every_step"', 'resolve = "tracking"')
    assert tomllib.loads(text)["lmi"]["resolve"] == "tracking"
    study = tmp_path / "tiny_tracking.toml"
    study.write_text(text)
    out = tmp_path / "camp"
    run_campaign(study, out, draws=4, progress=False)
    df = pd.read_parquet(out / "draws.parquet")
    assert df["lmi_resolves"].sum() > 0  # re-solves were gathered in this campaign
    for d in (1, 2):  # second of the first chunk, first of the second
        r = replay(out, d, tmp_path / f"replay-{d}", figures=False)
        assert r["reproduced"] and r["max_abs_diff"] == 0.0, (d, r["max_abs_diff_column"],
                                                            r["max_abs_diff"])
