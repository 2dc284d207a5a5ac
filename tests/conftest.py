"""Shared test configuration: every hmc_jax test runs in float64."""
import jax

jax.config.update("jax_enable_x64", True)

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

TINY = Path(__file__).parent / "data" / "mc_tiny.toml"


@pytest.fixture(scope="session")
def tiny_campaign(tmp_path_factory):
    """The 6-draw campaign of tests/data/mc_tiny.toml (chunks of 2), trajectories of
    draws 0, 1 and 4 stored; shared by the campaign, replay and report tests."""
    import pandas as pd

    from hmc_jax.campaign.run import run_campaign
    out = tmp_path_factory.mktemp("camp") / "tiny"
    path = run_campaign(TINY, out, progress=False, trajectories=[0, 1, 4])
    return out, pd.read_parquet(path)
