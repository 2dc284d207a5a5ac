"""Tables of the reports (Markdown and HTML), the formatting of their values, and the
output side shared by ``report``, ``compare`` and ``replay``.

A value is written with four significant digits (floats), as text otherwise, a missing
value (None, NaN) as "—" and an infinite one as "inf" or "-inf", the same in both
formats. In the JSON outputs a missing or infinite value is ``null``
(:func:`hmc_jax.files.json_ready`: strict JSON, no NaN or Infinity token). Output
folders: :func:`hmc_jax.files.replace_folder`, :func:`hmc_jax.files.check_replaceable`.
"""
from __future__ import annotations

import html

import numpy as np
import pandas as pd

from ..errors import AnalysisError


def check_metric_columns(df: pd.DataFrame, study, where: str) -> None:
    """Refuse a draws table lacking the metric column of a requirement of its study's
    plant: each of its draws would silently count as failing it."""
    from ..study.requirements import requirements
    missing = [f"{r.column} ({r.name})" for r in requirements(study) if r.column not in df.columns]
    if missing:
        raise AnalysisError(f"{where}: missing the metric columns {', '.join(missing)} of the "
                            f"requirements of a {study.sim.plant!r} plant; the table is not "
                            "this study's campaign table (rerun the campaign)")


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
