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
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from ..campaign import chunks
from ..campaign.draws import table_of_points
from ..loops.settings import engine_setup


class Evaluator:
    """Runs batches of unit-cube points of ``study`` (host side; the engine is jitted)."""

    def __init__(self, study, seed: int, batch: int, progress=None, setup=None):
        self.study, self.seed, self.batch = study, int(seed), int(batch)
        # another evaluator's setup (same study) is re-used: one engine for both
        self.setup = engine_setup(study) if setup is None else setup
        self.count = 0          # evaluations so far: the next row's draw index
        self.progress = progress  # a tqdm bar (or None), advanced per batch

    def __call__(self, u: np.ndarray) -> pd.DataFrame:
        """Rows of points ``u`` ((n, d)), draw indices ``count .. count + n − 1``."""
        u = np.atleast_2d(np.asarray(u, float))
        ids = np.arange(self.count, self.count + len(u))
        table = table_of_points(self.study, u, ids)
        out = []
        for a in range(0, len(ids), self.batch):
            part = ids[a:a + self.batch].tolist()
            out.append(chunks.run_chunk(self.study, table, part, self.batch, self.seed,
                                        self.setup))
            if self.progress is not None:
                self.progress.update(len(part))
        self.count += len(u)
        return pd.concat(out, ignore_index=True)
