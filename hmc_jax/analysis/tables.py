"""Tables of the reports (Markdown and HTML), the formatting of their values, and the
output side shared by ``report``, ``compare`` and ``replay``.

A value is written with four significant digits (floats), as text otherwise, a missing
value (None, NaN) as "—" and an infinite one as "inf" or "-inf", the same in both
formats. In the JSON outputs a missing or infinite value is ``null`` (:func:`json_ready`:
strict JSON, no NaN or Infinity token).

An output folder is written whole (:func:`hmc_jax.files.replace_folder`), so an existing
one is replaced: :func:`check_out` refuses, before any work, a path that is a file or a
folder holding anything but an earlier output of the same command (the campaign
folder itself, a home folder, ...).
"""
from __future__ import annotations

import fnmatch
import html
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import AnalysisError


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


def check_metric_columns(df: pd.DataFrame, study, where: str) -> None:
    """Refuse a draws table lacking the metric column of a requirement of its study's
    plant: each of its draws would silently count as failing it."""
    from ..study.requirements import requirements
    missing = [f"{r.column} ({r.name})" for r in requirements(study) if r.column not in df.columns]
    if missing:
        raise AnalysisError(f"{where}: missing the metric columns {', '.join(missing)} of the "
                            f"requirements of a {study.sim.plant!r} plant; the table is not "
                            "this study's campaign table (rerun the campaign)")


def check_out(out: str | Path, what: str, owned: tuple[str, ...]) -> Path:
    """``out`` as a Path, if it may be replaced whole by this command's output folder.

    ``what`` names the path in the message (``"--out"``, or the default's description);
    ``owned`` are the file names (glob patterns) the command writes there. Refused
    (AnalysisError, nothing written): a path that exists and is not a folder, and a folder
    holding anything else (it would be lost with the replaced folder).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise AnalysisError(f"{what} {str(out)!r}: is a file, not a folder; give the path of "
                            "a folder (created, or replaced whole if it holds an earlier "
                            "output)")
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir()
                       if p.is_dir() or not any(fnmatch.fnmatch(p.name, g) for g in owned))
        if other:
            shown = ", ".join(other[:5]) + (", ..." if len(other) > 5 else "")
            raise AnalysisError(f"{what} {str(out)!r}: the folder holds {len(other)} "
                                f"entr{'y' if len(other) == 1 else 'ies'} this command does "
                                f"not write ({shown}) and would be replaced whole; give a new "
                                f"folder or an earlier output folder (holding only "
                                f"{', '.join(owned)})")
    return out


def format_value(v, digits: int = 4) -> str:
    """One table cell: ``digits`` significant digits for a float, "—" if missing."""
    if v is None or v is pd.NA or (isinstance(v, float) and np.isnan(v)):
        return "—"
    if isinstance(v, float) and np.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def markdown_table(df: pd.DataFrame) -> str:
    """``df`` as a GitHub-flavoured Markdown table (header, then one line per row; a ``|``
    or a line break in a cell is escaped, so the cell stays one cell)."""
    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")
    cols = list(df.columns)
    lines = ["| " + " | ".join(cell(str(c)) for c in cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(cell(format_value(r[c])) for c in cols) + " |")
    return "\n".join(lines)


def html_table(df: pd.DataFrame) -> str:
    """``df`` as an HTML ``<table>`` (every cell escaped)."""
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(format_value(r[c]))}</td>"
                                    for c in df.columns) + "</tr>" for _, r in df.iterrows())
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
