"""The campaign folder protocol: what a campaign folder holds, how it is written and read.

Layout of ``hmc-jax campaign STUDY.toml --draws N --out DIR``::

    DIR/manifest.json          identity (study hash, seed, sampler, draws, chunk size,
                               LMI policy) + versions + timings + the LMI path the
                               rows ran in (``lmi_kernel``); written FIRST
    DIR/study.toml             the study file's text (UTF-8, without a byte-order mark;
                               its parsed content hashes to identity.study_sha256)
    DIR/.lock                  the lock (flock) and its holder: PID, host, command
    DIR/chunks/draws-A-B.parquet   one file per finished chunk (draws A..B)
    DIR/draws.parquet          all rows, written once every chunk is done
    DIR/trajectories/draw-I.parquet   full trajectories of selected draws (optional)

Promises, each kept whatever moment a process is killed (SIGKILL included):

- **Every file appears whole or not at all** (:mod:`hmc_jax.files`: temporary name
  with the writer's PID, fsync, rename). Temporaries of dead writers are removed when
  the folder is next opened.
- **Identity first.** The manifest (with the identity) is the first file a fresh
  campaign writes; a folder holding nothing but what this protocol writes before it
  (an empty ``chunks/``, the lock, temporaries) is still a fresh folder to the same
  command, and a ``study.toml`` missing after the manifest is written again. So no
  kill leaves a folder that the same command refuses.
- **One writer.** :func:`open_campaign` takes an exclusive ``flock`` on ``DIR/.lock``
  (released by the kernel when the process ends, however it ends, so a lock is never
  stale; the PID and host of the last holder are in the file for the message a second
  process gets).
- **Same campaign or refused.** Another study, seed, sampler, draw count, chunk size
  or LMI policy is refused with the differences named, before anything is written.
  The chunk size is identity because a draw's rows depend on the batch it ran in
  (bitwise; docs/engine.md).
- **Resume = the chunks present.** The same command runs the draws no chunk file holds;
  every chunk file is checked (readable, draws matching its name, no draw twice)
  before the manifest is touched.
- **Read back verified.** :func:`read_complete` (``report``, ``replay``, ``compare``)
  refuses a folder whose ``study.toml`` no longer hashes to the manifest's identity,
  and names any unreadable file.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import platform
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import CampaignError, HmcError
from ..files import check_output_folder, is_temporary, remove_stale_temporaries, write_json, \
    write_text
from ..study import Study, load

MANIFEST, STUDY, TABLE, LOCK = "manifest.json", "study.toml", "draws.parquet", ".lock"
CHUNKS, TRAJECTORIES = "chunks", "trajectories"
#: ``--gradients``: per-chunk derivative rows (written before the chunk's draws file, so a
#: stored chunk always has them) and the whole table (:mod:`hmc_jax.campaign.gradients`)
GRADIENT_CHUNKS, GRADIENTS = "chunks-gradients", "gradients.parquet"
_CHUNK = re.compile(r"^draws-(\d{6,})-(\d{6,})\.parquet$")


def chunk_path(out: Path, ids, sub: str = CHUNKS) -> Path:
    """File of the finished chunk holding draws ``ids`` (first..last)."""
    return Path(out) / sub / f"draws-{ids[0]:06d}-{ids[-1]:06d}.parquet"


def trajectory_path(out: Path, i: int) -> Path:
    return Path(out) / TRAJECTORIES / f"draw-{i:06d}.parquet"


def study_digest(study: Study) -> str:
    """SHA-256 of the parsed study (so comments and key order do not change it).

    ``dispersions.scale`` is left out at its default 1 (where it changes nothing), so
    folders written before the key existed keep their identity."""
    tree = dataclasses.asdict(study)
    if tree["dispersions"].get("scale") == 1.0:
        del tree["dispersions"]["scale"]
    blob = json.dumps(tree, sort_keys=True, default=str)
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


#: the draws table's column naming the LMI path each row ran in: the C++ CPU kernel
#: (``"ffi/avx2x4"``) or pure JAX (``"jax"``) (:func:`hmc_jax.loops.settings.lmi_kernel`)
KERNEL_COLUMN = "lmi_kernel"
UNKNOWN_KERNEL = "unknown"


def kernel_labels(*tables: pd.DataFrame) -> list[str]:
    """The LMI paths the rows of ``tables`` ran in, sorted: ``"unknown"`` for rows
    without one (a table, or a chunk, written before the column existed)."""
    out = set()
    for df in tables:
        if KERNEL_COLUMN not in df.columns:
            if len(df):
                out.add(UNKNOWN_KERNEL)
        else:
            out.update(df[KERNEL_COLUMN].fillna(UNKNOWN_KERNEL).astype(str))
    return sorted(out)


def kernel_summary(labels: list[str] | None, seen) -> dict:
    """The manifest's ``lmi_kernel``: ``labels`` (the table's :func:`kernel_labels`) and
    the path dicts the processes that ran its rows reported (``seen``). One path: that
    path's dict (``path``, ``lanes``, ``isa``, ``key`` or ``path``, ``reason``) with
    ``labels``; rows of several paths (a resume in another process, Dask workers that
    differ): ``{"path": "several", "labels", "seen"}``."""
    uniq = []
    for d in seen:
        if d and d not in uniq:
            uniq.append(d)
    labels = list(labels) if labels is not None else sorted({d.get("label") for d in uniq})
    if len(labels) != 1:
        return {"path": "several" if labels else UNKNOWN_KERNEL, "labels": labels,
                "seen": uniq}
    mine = [d for d in uniq if d.get("label") == labels[0]]
    if len(mine) == 1:
        return {**mine[0], "labels": labels}
    path = ("mixed" if labels[0].startswith("solve=") else labels[0].partition("/")[0])
    return {"path": path, "label": labels[0], "labels": labels,
            **({"seen": mine} if mine else {})}


def identity(study: Study, draws: int, seed: int, sampler: str, resolve: str,
             chunk: int) -> dict:
    """What makes two campaigns the same campaign (the same rows, bitwise)."""
    return {"study_name": study.study.name, "study_sha256": study_digest(study),
            "draws": draws, "seed": seed, "sampler": sampler, "resolve": resolve,
            "chunk": chunk}


# ----------------------------------------------------------------------------- reading
def read_manifest(out: Path) -> dict | None:
    """The folder's manifest, None if it has none; a corrupt one is a CampaignError."""
    p = Path(out) / MANIFEST
    if not p.exists():
        return None
    try:
        man = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CampaignError(f"{str(p)!r} is unreadable or not JSON ({exc}); the folder's "
                            "identity is lost: run the campaign into a new folder") from None
    if not isinstance(man, dict) or not isinstance(man.get("identity"), dict):
        raise CampaignError(f"{str(p)!r} has no 'identity' object: not a campaign manifest")
    return man


def read_parquet(path: Path, columns=None, error=CampaignError) -> pd.DataFrame:
    """A Parquet file of the folder, or ``error`` naming it (truncated, zeroed, not Parquet)."""
    try:
        return pd.read_parquet(path, columns=columns)
    except FileNotFoundError:
        raise error(f"{str(path)!r}: missing") from None
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several types for a bad file
        raise error(f"{str(path)!r} is not a readable Parquet table "
                    f"({type(exc).__name__}: {exc}); it was damaged after hmc-jax wrote it "
                    "(hmc-jax writes whole files only)") from None


def stored_study(out: Path, manifest: dict, error=CampaignError) -> Study:
    """The folder's ``study.toml``, checked against the manifest's identity hash."""
    p = Path(out) / STUDY
    if not p.is_file():
        raise error(f"{str(p)!r}: missing (the campaign's study)")
    try:
        study = load(p)
    except HmcError as exc:
        raise error(f"{str(p)!r} is not the campaign's study any more: {exc}") from None
    want, got = manifest["identity"].get("study_sha256"), study_digest(study)
    if want != got:
        raise error(f"{str(p)!r} was changed after the campaign ran (its content hashes to "
                    f"{got[:12]}…, the manifest's identity.study_sha256 is {str(want)[:12]}…): "
                    "the folder's rows belong to the original study; restore it, or run the "
                    "changed study as a new campaign")
    return study


def chunk_files(out: Path, sub: str = CHUNKS) -> list[Path]:
    """The chunk files of ``out/sub`` (a search keeps its baseline's in another sub-folder)."""
    return sorted(p for p in (Path(out) / sub).glob("draws-*.parquet") if _CHUNK.match(p.name))


def done_draws(out: Path, n: int | None = None, chunk: int | None = None) -> set[int]:
    """Draw indices held by the finished chunk files, each file checked.

    A file that is unreadable, holds draws other than its name says, more than
    ``chunk`` rows, draws outside ``[0, n)`` or a draw another file holds is refused
    (CampaignError naming it): the folder was changed by something else than hmc-jax.
    """
    done: set[int] = set()
    for f in chunk_files(out):
        lo, hi = (int(g) for g in _CHUNK.match(f.name).groups())
        d = read_parquet(f, columns=["draw"])["draw"].to_numpy()
        bad = (len(d) == 0 or d.min() != lo or d.max() != hi or len(set(d.tolist())) != len(d)
               or (chunk is not None and len(d) > chunk) or (n is not None and hi >= n))
        if bad or done.intersection(d.tolist()):
            raise CampaignError(
                f"{str(f)!r} holds draws {d.tolist()[:8]}{'…' if len(d) > 8 else ''} which do "
                f"not fit its name, the campaign (draws < {n}, chunks of {chunk}) or the other "
                "chunk files; delete it and rerun the same command to recompute its draws")
        done.update(int(x) for x in d)
    return done


def done_count(out: Path, sub: str = CHUNKS) -> int:
    """Draws held by the chunk files, counted from their names only (cheap, unchecked)."""
    k = 0
    for f in chunk_files(out, sub):
        lo, hi = (int(g) for g in _CHUNK.match(f.name).groups())
        k += hi - lo + 1
    return k


def read_complete(out: str | Path, error=CampaignError) -> tuple[pd.DataFrame, Study, dict]:
    """``(draws table, study, manifest)`` of a complete campaign folder, all verified.

    Refused (``error`` naming the file): not a folder, no manifest, a corrupt manifest
    or table, a ``study.toml`` that no longer hashes to the identity, an incomplete
    campaign (with how many draws are done and how to finish it).
    """
    out = Path(out)
    if not out.is_dir():
        raise error(f"campaign folder {str(out)!r}: " + ("not found" if not out.exists()
                                                           else "not a folder"))
    try:
        man = read_manifest(out)
    except CampaignError as exc:
        raise error(str(exc)) from None
    if man is None:
        raise error(f"campaign folder {str(out)!r}: no manifest.json, not a campaign folder "
                    "(hmc-jax campaign writes one)")
    study = stored_study(out, man, error)
    n = man["identity"].get("draws")
    if man.get("status") != "complete" or not (out / TABLE).exists():
        raise error(f"campaign folder {str(out)!r} is incomplete: {done_count(out)} of {n} "
                    "draws finished; rerun the same hmc-jax campaign command to finish it (no "
                    "analysis is built from partial data)")
    return read_parquet(out / TABLE, error=error), study, man


# ----------------------------------------------------------------------------- writing
def _foreign(out: Path) -> list[str]:
    """Entries of ``out`` that this protocol does not write before the manifest."""
    bad = []
    for p in out.iterdir():
        if p.name in (LOCK, STUDY) or is_temporary(p.name):
            continue
        if p.name == CHUNKS and p.is_dir() and not chunk_files(out):
            continue
        bad.append(p.name)
    return bad


@contextlib.contextmanager
def lock(out: Path, command: str):
    """Hold the exclusive lock of ``out`` (flock on ``out/.lock``) for the block.

    A second process gets a CampaignError naming the holder (PID, host, command,
    since when). The kernel releases a flock when its process ends, however it ends,
    so a lock left by a killed process never blocks: its file's text is just stale.
    """
    p = Path(out) / LOCK
    fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip() or "unknown"
            raise CampaignError(f"--out {str(out)!r} is in use by another hmc-jax process "
                                f"({holder}); wait for it to finish or stop it, then rerun")
        info = (f"pid {os.getpid()} on host {socket.gethostname()} since "
                f"{time.strftime('%Y-%m-%dT%H:%M:%S')}: {command}")
        os.ftruncate(fd, 0)
        os.pwrite(fd, info.encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextlib.contextmanager
def open_campaign(out: Path, ident: dict, study_text: str, command: str,
                  flags: dict | None = None, what: str = "campaign"):
    """Open ``out`` for writing the campaign ``ident``: yields ``(manifest or None, done)``.

    Holds the lock for the block, removes stale temporaries, refuses a folder of another
    campaign or of other files, checks the chunk files present, and writes the manifest
    and the study for a fresh campaign, in that order, before yielding.

    A search or subset simulation (:mod:`hmc_jax.robust.output`) opens its folder here
    too: ``what`` names it in the refusals, ``flags`` maps its identity keys to the
    command-line flags that set them; its identity has no ``draws`` (how many rows it
    writes is known only at its end), so its chunk files are checked without that bound.
    """
    out = Path(out)
    check_output_folder(out, "--out")
    created = not out.exists()
    if not created:
        _refuse_foreign(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        with lock(out, command):
            for d in (out, out / CHUNKS, out / TRAJECTORIES, out / GRADIENT_CHUNKS):
                remove_stale_temporaries(d)
            old = read_manifest(out)
            if old is None:
                _refuse_foreign(out)
                done: set[int] = set()
            else:
                check_identity(out, old["identity"], ident, flags, what)
                done = done_draws(out, ident.get("draws"), ident["chunk"])
            if old is None:
                write_json(out / MANIFEST, {"identity": ident, "status": "created",
                                            "created": time.strftime("%Y-%m-%dT%H:%M:%S")})
            if old is None or not (out / STUDY).exists():
                write_text(out / STUDY, study_text)
            (out / CHUNKS).mkdir(exist_ok=True)
            yield old, done
    except CampaignError:
        if created:  # refused before anything of the campaign was written: leave no folder
            _remove_if_only_lock(out)
        raise


def _refuse_foreign(out: Path) -> None:
    if (out / MANIFEST).exists():
        return
    bad = _foreign(out)
    if bad:
        raise CampaignError(f"--out {str(out)!r}: the folder exists, is not empty and holds "
                            f"no campaign (no manifest.json; it holds {sorted(bad)[:5]!r}); "
                            "choose a new or empty folder")


def check_identity(out: Path, old: dict, ident: dict, flags: dict | None = None,
                   what: str = "campaign") -> None:
    """CampaignError naming every key (by its flag) where the folder's identity ``old``
    differs from this run's ``ident``."""
    keys = list(ident) + [k for k in old if k not in ident]
    diff = {k: (old.get(k), ident.get(k)) for k in keys if old.get(k) != ident.get(k)}
    if diff:
        flags = flags or {"draws": "--draws", "seed": "--seed", "chunk": "--chunk"}
        named = "; ".join(f"{flags.get(k, k)}: folder has {a!r}, this run {b!r}"
                          for k, (a, b) in diff.items())
        raise CampaignError(f"--out {str(out)!r} holds a different {what} ({named}); "
                            "nothing was overwritten (to resume it, repeat its command: "
                            f"same study and {', '.join(f for f in dict.fromkeys(flags.values()) if f.startswith('--'))})")


def _remove_if_only_lock(out: Path) -> None:
    try:
        left = [p.name for p in out.iterdir()]
        if set(left) <= {LOCK, CHUNKS} and not any((out / CHUNKS).iterdir() if
                                                  (out / CHUNKS).exists() else []):
            for name in left:
                p = out / name
                p.rmdir() if p.is_dir() else p.unlink()
            out.rmdir()
    except OSError:
        pass


def command_line() -> str:
    """This process's command line, quoted, for the lock file and the resume message."""
    import shlex
    argv = list(sys.argv)
    if argv and argv[0].endswith(("cli.py", "__main__.py")):
        argv[0] = "hmc-jax"
    else:
        argv[0] = Path(argv[0]).name if argv else "hmc-jax"
    return " ".join(shlex.quote(a) for a in argv)
