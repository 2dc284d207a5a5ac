"""Atomic writes: a file or a folder appears whole under its name, or not at all.

Each writer writes to a temporary name beside the target (same file system, so the
final ``os.replace`` is atomic) and removes the temporary on any failure, so an
interrupted or failing write never leaves a half-written output or a stray temporary.
Every output of hmc_jax goes through here.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable


def write_atomic(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary sibling of ``path``, then rename it to ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_text(path: str | Path, text: str) -> Path:
    """``path`` holds ``text`` (UTF-8), written atomically."""
    return write_atomic(path, lambda p: p.write_text(text, encoding="utf-8"))


def write_json(path: str | Path, obj, **kw) -> Path:
    """``path`` holds ``obj`` as indented JSON (``default=str`` unless given)."""
    kw.setdefault("default", str)
    return write_text(path, json.dumps(obj, indent=2, **kw) + "\n")


def write_parquet(path: str | Path, df) -> Path:
    """``path`` holds the DataFrame ``df`` as Parquet (no index)."""
    return write_atomic(path, lambda p: df.to_parquet(p, index=False))


def replace_folder(out: str | Path, fill: Callable[[Path], object]):
    """Fill a temporary sibling folder with ``fill(tmp)``, then put it in place of ``out``.

    An existing ``out`` is replaced only after ``fill`` succeeded; on failure ``out`` is
    left as it was and the temporary folder removed. Returns what ``fill`` returned.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        result = fill(tmp)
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
    return result
