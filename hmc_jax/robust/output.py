"""The folder of a search or subset simulation: the campaign's folder protocol, resumable.

Layout (the campaign folder's, :mod:`hmc_jax.campaign.folder`, so ``report``, ``replay``
and ``compare`` read it)::

    DIR/manifest.json   identity (kind "search" or "rare", study hash, seed, batch size
                        ``chunk`` and every argument that changes the rows) written
                        FIRST; status "created", then "complete" with the method's results
                        and the LMI path its rows ran in (``lmi_kernel``)
    DIR/study.toml      the study as given
    DIR/.lock           the lock (flock) and its holder
    DIR/chunks/draws-A-B.parquet            every engine batch, as it finishes
    DIR/chunks-baseline/draws-A-B.parquet   a search's Monte Carlo baseline batches
    DIR/draws.parquet   one row per evaluation, in evaluation order (draw = index)
    DIR/baseline.parquet   a search's plain Monte Carlo baseline (same budget, same seed)

The unit of resumption is one engine batch (a search's generation, one Markov-chain
step of subset simulation or a slice of its level 0). The algorithms are deterministic
given their seed and the values they are told, so a rerun of the same command runs
them again from the start and *reads* each batch already stored instead of flying it
(:class:`hmc_jax.robust.evaluate.Evaluator`, which checks that a stored batch holds
the very points asked for): killed at any moment, the rerun ends with the rows of an
uninterrupted run, bitwise. The promises are the campaign folder's: identity first,
one writer (the lock), every file whole (temporaries of dead writers removed on
opening), another study or other arguments refused with the differences named and
nothing written.
"""
from __future__ import annotations

import contextlib
import time
from pathlib import Path

from ..campaign import folder
from ..errors import HmcError
from ..files import remove_stale_temporaries, write_json, write_parquet
from ..loops.settings import engine_config, lmi_kernel

#: batch files of the method's own evaluations, and of a search's Monte Carlo baseline
CHUNKS, BASELINE_CHUNKS = folder.CHUNKS, "chunks-baseline"
KINDS = ("search", "rare")


def identity(kind: str, study, seed: int, chunk: int, **arguments) -> dict:
    """What makes two searches (or subset simulations) the same one, row for row: the
    campaign identity without its draw count (the rows a method writes are known only
    at its end) plus every argument the rows depend on."""
    ident = folder.identity(study, 0, seed, kind, study.lmi.resolve, chunk)
    del ident["draws"]
    return {**ident, "kind": kind, **arguments}


def found_manifest(out: Path, ident: dict, flags: dict, what: str) -> dict | None:
    """The manifest already in ``out`` if it is the run ``ident``'s (None: there is
    none), read without the lock: the refusals of :func:`open_folder` (another kind,
    another run) before costly work that precedes opening it (which checks again,
    under the lock)."""
    out = Path(out)
    if not (out / folder.MANIFEST).is_file():
        return None
    found = folder.read_manifest(out) or {}
    kind = found.get("identity", {}).get("kind", "campaign")
    if kind != ident["kind"]:
        raise HmcError(f"--out {str(out)!r}: holds a {kind} folder, not a {ident['kind']} "
                       "one; give a new folder")
    folder.check_identity(out, found["identity"], ident, flags, what)
    return found


def stored_count(out: Path) -> int:
    """Simulations stored in the folder's batch files (names only, cheap)."""
    return folder.done_count(out) + folder.done_count(out, BASELINE_CHUNKS)


@contextlib.contextmanager
def open_folder(out: Path, ident: dict, study_text: str, flags: dict, what: str | None = None):
    """Open ``out`` for the search or subset simulation ``ident`` (the campaign folder
    protocol, :func:`hmc_jax.campaign.folder.open_campaign`); yields the manifest found
    (None for a new folder). A folder of another kind is refused before anything.
    ``what``: the method's name in the refusals (default: from the kind)."""
    out = Path(out)
    kind = ident["kind"]
    if (out / folder.MANIFEST).is_file():
        found = (folder.read_manifest(out) or {}).get("identity", {}).get("kind", "campaign")
        if found != kind:
            raise HmcError(f"--out {str(out)!r}: holds a {found} folder, not a {kind} one; "
                           "give a new folder")
    what = what or {"search": "search", "rare": "subset simulation"}[kind]
    with folder.open_campaign(out, ident, study_text, folder.command_line(), flags=flags,
                              what=what) as (old, _):
        if (out / BASELINE_CHUNKS).is_dir():
            remove_stale_temporaries(out / BASELINE_CHUNKS)
        yield old


def finish(out: Path, manifest: dict, tables: dict, study=None) -> Path:
    """The tables (each whole), then the manifest with status complete: the order that
    lets a kill between them leave a folder the same command finishes. With ``study``
    the manifest also says which LMI path the tables' rows ran in (``lmi_kernel``:
    :func:`kernel_record`)."""
    for name, df in tables.items():
        write_parquet(Path(out) / name, df)
    extra = {} if study is None else {"lmi_kernel": kernel_record(study, *tables.values())}
    write_json(Path(out) / folder.MANIFEST, {
        **manifest, **extra, "status": "complete",
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "versions": folder.versions(), "git_revision": folder.git_revision(),
        "command": folder.command_line()})
    return Path(out)


def kernel_record(study, *tables, derivative: bool = False) -> dict:
    """The ``lmi_kernel`` of a manifest or result file: the labels of the rows of
    ``tables`` (a batch read from the store keeps the label of the process that flew
    it) and this process's path for ``study`` (``derivative``: its forward-mode
    program's), :func:`hmc_jax.campaign.folder.kernel_summary`."""
    return folder.kernel_summary(folder.kernel_labels(*tables),
                                 [lmi_kernel(engine_config(study), derivative=derivative)])


def complete(old: dict | None) -> bool:
    """Whether the manifest found on opening is of a finished run (nothing to do)."""
    return bool(old) and old.get("status") == "complete"
