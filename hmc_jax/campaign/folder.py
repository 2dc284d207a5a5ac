"""The campaign folder protocol: what a campaign folder holds and how it is written.

Layout of ``hmc-jax campaign STUDY.toml --draws N --out DIR``::

    DIR/manifest.json          identity (study, seed, sampler, draws) + versions + timings
    DIR/study.toml             the study file as given
    DIR/chunks/draws-A-B.parquet   one file per finished chunk (draws A..B), atomic
    DIR/draws.parquet          all rows, written once every chunk is done
    DIR/trajectories/draw-I.parquet   full trajectories of selected draws (optional)

Every file is written to a temporary name and renamed (:mod:`hmc_jax.files`), so an
interrupted campaign (Ctrl-C, killed) leaves only whole chunks; the same command again
runs the draws that no chunk holds yet, never redoing, duplicating or losing one. A
folder holding a different campaign (another study, seed, sampler or draw count) is
refused. Reading a complete folder for analysis: :func:`hmc_jax.analysis.statistics.load_campaign`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import CampaignError
from ..study import Study

MANIFEST, STUDY, TABLE = "manifest.json", "study.toml", "draws.parquet"
CHUNKS, TRAJECTORIES = "chunks", "trajectories"


def chunk_path(out: Path, ids) -> Path:
    """File of the finished chunk holding draws ``ids`` (first..last)."""
    return Path(out) / CHUNKS / f"draws-{ids[0]:06d}-{ids[-1]:06d}.parquet"


def trajectory_path(out: Path, i: int) -> Path:
    return Path(out) / TRAJECTORIES / f"draw-{i:06d}.parquet"


def study_digest(study: Study) -> str:
    blob = json.dumps(dataclasses.asdict(study), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def git_revision() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict:
    import cvxpy
    import jax
    import jaxlib
    import scipy
    v = {"hmc_jax": __version__, "python": platform.python_version(), "jax": jax.__version__,
         "jaxlib": jaxlib.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
         "cvxpy": cvxpy.__version__, "pandas": pd.__version__}
    try:
        import clarabel
        v["clarabel"] = getattr(clarabel, "__version__", "unknown")
    except ImportError:
        pass
    v["devices"] = [str(d) for d in jax.devices()]
    return v


def identity(study: Study, draws: int, seed: int, sampler: str, resolve: str) -> dict:
    """What makes two campaigns the same campaign."""
    return {"study_name": study.study.name, "study_sha256": study_digest(study),
            "draws": draws, "seed": seed, "sampler": sampler, "resolve": resolve}


def check_folder(out: Path, ident: dict) -> dict | None:
    """Existing manifest of the same campaign, None for a fresh folder; else refuse."""
    man = Path(out) / MANIFEST
    if not out.exists():
        return None
    if not man.exists():
        if any(out.iterdir()):
            raise CampaignError(f"--out {str(out)!r}: the folder exists, is not empty and holds "
                                "no campaign (no manifest.json); choose a new or empty folder")
        return None
    old = json.loads(man.read_text())
    diff = {k: (old.get("identity", {}).get(k), v) for k, v in ident.items()
            if old.get("identity", {}).get(k) != v}
    if diff:
        what = "; ".join(f"{k}: folder has {a!r}, this run {b!r}" for k, (a, b) in diff.items())
        raise CampaignError(f"--out {str(out)!r} holds a different campaign ({what}); "
                            "nothing was overwritten")
    return old


def chunk_files(out: Path) -> list[Path]:
    return sorted((Path(out) / CHUNKS).glob("draws-*.parquet"))


def done_draws(out: Path) -> set[int]:
    """Draw indices held by the finished chunk files."""
    done: set[int] = set()
    for f in chunk_files(out):
        done.update(int(d) for d in pd.read_parquet(f, columns=["draw"])["draw"])
    return done
