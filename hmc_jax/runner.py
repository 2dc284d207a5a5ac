"""Run a study and write its outputs: trajectory.parquet, metrics.json, figures.

Outputs are written into a temporary sibling folder and moved into place only when
everything succeeded, so an output folder is never left half-written.
"""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from . import __version__
from .analysis import metrics, plots
from .loops.reference import simulate
from .study import Study


def run_study(study: Study, out: str | Path, progress=None) -> dict:
    """Simulate ``study``, write its outputs to ``out`` (replaced atomically), return metrics."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    run = simulate(study, progress=progress)
    m = metrics.compute(run.trajectory, study)
    m["hmc_jax_version"] = __version__
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        run.trajectory.to_parquet(tmp / "trajectory.parquet", index=False)
        m["figures"] = plots.write_figures(run.trajectory, study, tmp)
        (tmp / "metrics.json").write_text(json.dumps(m, indent=2, allow_nan=False) + "\n")
        old = None
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            if old.exists():
                shutil.rmtree(old)
            out.rename(old)
        tmp.rename(out)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return m
