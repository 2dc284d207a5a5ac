"""Atomic writes: a file or a folder appears whole under its name, or not at all.

Each writer writes to a temporary name beside the target (same file system, so the
final ``os.replace`` is atomic), flushes it to disk (``fsync`` of the file, then of the
folder, so a power cut after the rename cannot leave an empty file under the final
name) and removes the temporary on any failure. A temporary's name carries the
writer's PID, ``.NAME.PID.tmp``, so one left by a killed process is recognised as
stale (its PID is not running, or it is this process's PID but not one of this
process's registered temporaries) and removed by :func:`remove_stale_temporaries`.

While a rename is in progress a Ctrl-C or SIGTERM waits for it
(:func:`hmc_jax.interrupt.critical`); a folder being filled is registered with
:func:`hmc_jax.interrupt.discard_on_interrupt`, so an interrupted command leaves
neither a half-written output nor its temporary. Every output of hmc_jax goes through here.
"""
from __future__ import annotations

import errno
import fnmatch
import json
import math
import os
import re
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from . import interrupt
from .errors import HmcError

_TMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some file systems do not open folders; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary sibling of ``path``, fsync it, rename it to ``path``."""
    path = Path(path)
    if path.is_dir():
        raise HmcError(f"{str(path)!r} is a folder; a file of that name cannot be written")
    tmp = _tmp_name(path)
    interrupt.discard_on_interrupt(tmp)
    try:
        write(tmp)
        _fsync_file(tmp)
        with interrupt.critical():
            os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        interrupt.keep(tmp)
        if tmp.exists():
            tmp.unlink()
    return path


def write_text(path: str | Path, text: str) -> Path:
    """``path`` holds ``text`` (UTF-8), written atomically."""
    return write_atomic(path, lambda p: p.write_text(text, encoding="utf-8"))


def json_ready(obj):
    """``obj`` with numpy scalars and arrays as Python values, tuples as lists and every
    non-finite float (NaN, ±inf) as None: what ``json.dumps(..., allow_nan=False)`` takes."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_ready(v) for v in obj.tolist()]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    if obj is pd.NA or obj is pd.NaT:
        return None
    return str(obj)


def write_json(path: str | Path, obj, **kw) -> Path:
    """``path`` holds ``obj`` as indented, strict JSON (:func:`json_ready`: NaN/inf as null)."""
    kw.setdefault("default", str)
    kw["allow_nan"] = False
    text = json.dumps(json_ready(obj), indent=2, **kw)
    return write_text(path, text + "\n")


def write_parquet(path: str | Path, df) -> Path:
    """``path`` holds the DataFrame ``df`` as Parquet (no index)."""
    return write_atomic(path, lambda p: df.to_parquet(p, index=False))


def replace_folder(out: str | Path, fill: Callable[[Path], object]):
    """Fill a temporary sibling folder with ``fill(tmp)``, then put it in place of ``out``.

    An existing ``out`` folder is replaced only after ``fill`` succeeded; on failure (or
    Ctrl-C) ``out`` is left as it was and the temporary folder removed. ``out`` naming
    an existing file is refused before anything is written: a user's file is never
    replaced by a folder. Returns what ``fill`` returned.
    """
    out = Path(out)
    check_output_folder(out, "--out")
    out.parent.mkdir(parents=True, exist_ok=True)
    _recover(out)
    tmp = _tmp_name(out)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    interrupt.discard_on_interrupt(tmp)
    try:
        result = fill(tmp)
        for f in tmp.rglob("*"):
            if f.is_file():
                _fsync_file(f)
        old = out.with_name(f".{out.name}.old.{os.getpid()}.tmp")
        # The two renames are one step for an interrupt: a Ctrl-C between them
        # would leave neither the old nor the new folder under the name.
        with interrupt.critical():
            if out.exists():
                out.rename(old)
            tmp.rename(out)
        _fsync_dir(out.parent)
        if old.exists():
            shutil.rmtree(old)
    finally:
        interrupt.keep(tmp)
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def _recover(out: Path) -> None:
    """Clean up after a writer of ``out`` that was killed (SIGKILL, power cut).

    Its temporaries (``.OUT.PID.tmp``, ``.OUT.old.PID.tmp`` with PID not running) are
    removed; if it died between its two renames, ``out`` is missing and the previous
    folder is put back first.
    """
    for p in sorted(out.parent.iterdir()):
        m = _TMP.match(p.name)
        if m is None or _being_written(p, int(m["pid"])) or \
                m["name"] not in (out.name, f"{out.name}.old"):
            continue
        if m["name"] == f"{out.name}.old" and not out.exists():
            p.rename(out)
        else:
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def check_output_folder(path: str | Path, what: str) -> Path:
    """Refuse an output folder that cannot be one, before anything is computed.

    ``path`` must be an existing folder or not exist; every existing ancestor must be a
    folder, and the nearest one writable. The message names ``what`` (the argument).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise HmcError(f"{what} {str(path)!r} is an existing file, not a folder; "
                       "choose a folder name (the file is left as it is)")
    anc = path
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if anc.exists() and not anc.is_dir():
        raise HmcError(f"{what} {str(path)!r}: {str(anc)!r} is a file, so no folder can be "
                       "created under it")
    target = path if path.exists() else anc
    if not os.access(target, os.W_OK | os.X_OK):
        raise HmcError(f"{what} {str(path)!r}: {str(target)!r} is not writable")
    return path


def check_replaceable(out: str | Path, what: str, owned: tuple[str, ...]) -> Path:
    """``out`` as a Path, if it may be replaced whole by this command's output folder.

    ``what`` names the path in the message (``"--out"``, or the default's description);
    ``owned`` are the file names (glob patterns) the command writes there. Refused
    (HmcError, nothing written): a path that exists and is not a folder, one that cannot
    be created or written (:func:`check_output_folder`), and a folder holding anything
    else (it would be lost with the replaced folder).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise HmcError(f"{what} {str(out)!r}: is a file, not a folder; give the path of "
                            "a folder (created, or replaced whole if it holds an earlier "
                            "output)")
    check_output_folder(out, what)
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir()
                       if p.is_dir() or not any(fnmatch.fnmatch(p.name, g) for g in owned))
        if other:
            shown = ", ".join(other[:5]) + (", ..." if len(other) > 5 else "")
            raise HmcError(f"{what} {str(out)!r}: the folder holds {len(other)} "
                                f"entr{'y' if len(other) == 1 else 'ies'} this command does "
                                f"not write ({shown}) and would be replaced whole; give a new "
                                f"folder or an earlier output folder (holding only "
                                f"{', '.join(owned)})")
    return out



def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove temporaries (``.NAME.PID.tmp``) in ``folder`` whose writer is not running."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TMP.match(p.name)
        if m is None or _being_written(p, int(m["pid"])):
            continue
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _being_written(p: Path, pid: int) -> bool:
    """Whether temporary ``p`` (named with writer ``pid``) is still being written.

    One rule: its writer is running and writing it. Every temporary this process makes is
    registered with :func:`hmc_jax.interrupt.discard_on_interrupt` while it exists, so for
    this PID the registry says; one naming this PID that is not registered was left by a
    dead process whose PID this one reuses (a container restarts its PIDs). For another
    PID, whether that process runs."""
    return p in interrupt.discardable() if pid == os.getpid() else pid_alive(pid)


def is_temporary(name: str) -> bool:
    """Whether ``name`` is one of this module's temporaries."""
    return _TMP.match(name) is not None


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (one of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError as exc:  # pragma: no cover
        return exc.errno != errno.ESRCH
    return True
