"""Points chosen by an algorithm → table rows, through the batched engine.

:class:`Evaluator` is the one place the worst-case search, subset simulation and the
Monte Carlo baselines run flights: a call takes unit-cube points
(:mod:`hmc_jax.robust.space` maps search or standard normal points there), gives each
the next evaluation index as its ``draw``, builds their draw table
(:func:`hmc_jax.campaign.draws.table_of_points`) and runs it in batches of the fixed
size ``batch`` (the last one padded, so nothing recompiles) with
:func:`hmc_jax.campaign.chunks.run_chunk`: the rows are those a campaign would write
for the same values (status, metrics, ``passed``, ``margin``, ``batch_size``,
``batch_index``), so ``report``, ``replay`` and ``compare`` read them unchanged. A
batch whose program raises gives rows of status ``error`` (margin −inf), as in a
campaign. Measurement noise of evaluation i uses ``noise.run_key(seed, i)``.

With a ``store`` folder every batch is a file ``draws-A-B.parquet`` there, written as it
finishes (whole or not at all) and read back, so a rerun that asks for the same points
reads it instead of flying them: this is how a killed search or subset simulation
resumes (:mod:`hmc_jax.robust.output`). A stored batch whose points are not the ones
asked for is refused (the folder holds another run's rows).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..campaign import chunks
from ..campaign.draws import table_of_points
from ..campaign.folder import read_parquet
from ..errors import CampaignError
from ..files import write_parquet
from ..loops.settings import engine_setup


class Evaluator:
    """Runs batches of unit-cube points of ``study`` (host side; the engine is jitted)."""

    def __init__(self, study, seed: int, batch: int, progress=None, setup=None,
                 store: str | Path | None = None):
        self.study, self.seed, self.batch = study, int(seed), int(batch)
        self._setup = setup     # another evaluator's (same study): one engine for both
        self.count = 0          # evaluations so far: the next row's draw index
        self.progress = progress  # a tqdm bar (or None), advanced per batch
        self.store = None if store is None else Path(store)
        self.flown = 0          # simulations this process ran (not read from the store)

    @property
    def setup(self):
        """The engine's setup, built on first need (a resumed run may need none)."""
        if self._setup is None:
            self._setup = engine_setup(self.study)
        return self._setup

    def __call__(self, u: np.ndarray) -> pd.DataFrame:
        """Rows of points ``u`` ((n, d)), draw indices ``count .. count + n − 1``."""
        u = np.atleast_2d(np.asarray(u, float))
        ids = np.arange(self.count, self.count + len(u))
        table = table_of_points(self.study, u, ids)
        out = []
        for a in range(0, len(ids), self.batch):
            part = ids[a:a + self.batch].tolist()
            out.append(self._batch(table, part))
            if self.progress is not None:
                self.progress.update(len(part))
        self.count += len(u)
        return pd.concat(out, ignore_index=True)

    def _batch(self, table: pd.DataFrame, part: list[int]) -> pd.DataFrame:
        if self.store is None:
            self.flown += len(part)
            return chunks.run_chunk(self.study, table, part, self.batch, self.seed, self.setup)
        path = self.store / f"draws-{part[0]:06d}-{part[-1]:06d}.parquet"
        if not path.exists():
            rows = chunks.run_chunk(self.study, table, part, self.batch, self.seed, self.setup)
            self.store.mkdir(parents=True, exist_ok=True)
            write_parquet(path, rows)
            self.flown += len(part)
        # read back in both cases: a resumed run and an uninterrupted one return the
        # same frames, dtypes included
        rows = read_parquet(path)
        self._check_stored(path, rows, table, part)
        return rows

    def _check_stored(self, path: Path, rows: pd.DataFrame, table: pd.DataFrame,
                      part: list[int]) -> None:
        """The stored batch must hold exactly the draws and parameter values asked for."""
        names = [c for c in self.study.dispersions.names() if c in rows.columns]
        check_stored(path, rows, part, names,
                     table.set_index("draw").loc[part, names].to_numpy(float))


def check_stored(path: Path, rows: pd.DataFrame, part: list[int], names: list[str],
                 want: np.ndarray) -> None:
    """CampaignError unless the batch ``rows`` read from ``path`` holds evaluations
    ``part`` (its ``draw`` column) at the parameter values ``want`` (columns ``names``):
    a stored batch of another run is refused, never used."""
    same = (rows["draw"].tolist() == part and
            np.array_equal(rows[names].to_numpy(float), want, equal_nan=True))
    if not same:
        raise CampaignError(
            f"{str(path)!r} holds other points than this run evaluates as draws "
            f"{part[0]}..{part[-1]}: the folder holds rows of another run (another "
            "hmc_jax version or a changed file); rerun into a new folder")
