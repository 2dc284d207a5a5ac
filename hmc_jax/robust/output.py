"""The folder of a search or subset simulation: a campaign folder, written whole at the end.

Layout (the campaign folder's, :mod:`hmc_jax.campaign.folder`, so ``report``, ``replay``
and ``compare`` read it)::

    DIR/manifest.json   identity (kind "search" or "rare", study hash, seed, draws =
                        rows, ...), status "complete", the method's results
    DIR/study.toml      the study as given
    DIR/draws.parquet   one row per evaluation, in evaluation order (draw = index)
    DIR/baseline.parquet   a search's plain Monte Carlo baseline (same budget, same seed)

The folder appears whole when the method ends (:func:`hmc_jax.files.replace_folder`);
an interrupted search or subset simulation leaves nothing (it does not resume).
"""
from __future__ import annotations

import time
from pathlib import Path

from ..campaign import folder
from ..files import check_replaceable, replace_folder, write_json, write_parquet, write_text

#: what a search or subset-simulation folder holds (an earlier one may be replaced)
FILES = (folder.MANIFEST, folder.STUDY, folder.TABLE, "baseline.parquet", folder.LOCK)


def check_out(out: str | Path) -> Path:
    """``--out`` if a search/rare folder may be written there (HmcError otherwise)."""
    return check_replaceable(out, "--out", FILES)


def identity(kind: str, study, rows: int, seed: int, chunk: int) -> dict:
    """The identity of a search or subset simulation folder (``sampler`` = kind)."""
    ident = folder.identity(study, rows, seed, kind, study.lmi.resolve, chunk)
    ident["kind"] = kind
    return ident


def write(out: Path, study_text: str, manifest: dict, tables: dict) -> Path:
    """Write the folder whole: manifest (status complete), study, the tables."""
    manifest = {**manifest, "status": "complete",
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "versions": folder.versions(), "git_revision": folder.git_revision(),
                "command": folder.command_line()}

    def fill(tmp: Path):
        write_text(tmp / folder.STUDY, study_text)
        for name, df in tables.items():
            write_parquet(tmp / name, df)
        write_json(tmp / folder.MANIFEST, manifest)

    replace_folder(out, fill)
    return out
