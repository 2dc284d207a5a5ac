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
from ..errors import HmcError
from ..files import check_replaceable, replace_folder, write_json, write_parquet, write_text

#: what a search or subset-simulation folder holds (an earlier one may be replaced)
FILES = (folder.MANIFEST, folder.STUDY, folder.TABLE, "baseline.parquet", folder.LOCK)


#: sub-folders other commands write into such a folder (replaced with it)
OWNED_FOLDERS = ("report", "replay", "compare")


def check_out(out: str | Path) -> Path:
    """``--out`` if a search/rare folder may be written there (HmcError otherwise): a new
    folder, or an earlier search/rare folder with its reports and replays."""
    out = Path(out)
    if out.is_dir() and (out / folder.MANIFEST).is_file():
        kind = (folder.read_manifest(out) or {}).get("identity", {}).get("kind")
        if kind not in ("search", "rare"):
            raise HmcError(f"--out {str(out)!r}: holds a campaign (kind {kind or 'campaign'!r}),"
                           " not a search or subset simulation; give a new folder")
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir()
                       if (p.name not in OWNED_FOLDERS if p.is_dir() else p.name not in FILES))
        if other:
            raise HmcError(f"--out {str(out)!r}: the folder holds {', '.join(other[:5])}, "
                           "which this command does not write and would be replaced whole; "
                           "give a new folder or an earlier search/rare folder")
        return out
    return check_replaceable(out, "--out", FILES)  # a file, or nothing yet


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
