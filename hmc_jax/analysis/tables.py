"""Tables of the reports (Markdown and HTML) and the formatting of their values.

A value is written with four significant digits (floats), as text otherwise, and a
missing value (None, NaN, ±inf) as "—", the same in both formats.
"""
from __future__ import annotations

import html

import numpy as np
import pandas as pd


def format_value(v, digits: int = 4) -> str:
    """One table cell: ``digits`` significant digits for a float, "—" if missing."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def markdown_table(df: pd.DataFrame) -> str:
    """``df`` as a GitHub-flavoured Markdown table (header, then one line per row)."""
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(format_value(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def html_table(df: pd.DataFrame) -> str:
    """``df`` as an HTML ``<table>`` (every cell escaped)."""
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(format_value(r[c]))}</td>"
                                    for c in df.columns) + "</tr>" for _, r in df.iterrows())
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
