"""LaTeX helpers of the paper tables: number formatting, the booktabs table frame, row lookup.

Every number is formatted by :func:`fmt` / :func:`pct` / :func:`interval`: an undefined value
(NaN, None, a missing row) prints as ``--``, never ``nan``.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import pandas as pd


def finite(x) -> bool:
    """Whether ``x`` is a finite number (None, NaN, ±inf and non-numbers are not)."""
    try:
        return x is not None and not (isinstance(x, float) and math.isnan(x)) and np.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def fmt(x, nd: int = 3) -> str:
    """``x`` with ``nd`` decimals, or ``--`` when undefined."""
    return f"{float(x):.{nd}f}" if finite(x) else "--"


def pct(x, nd: int = 2) -> str:
    """``x`` (already in percent) with ``nd`` decimals and ``\\%``, or ``--``."""
    return f"{float(x):.{nd}f}\\%" if finite(x) else "--"


def rate(k: int, n: int) -> str:
    """``k/n`` as a whole percentage rounded half up (5/40 → 13%, 7/40 → 18%; Python's own
    formatting rounds half to even), or ``--`` when n = 0. Exact: integer arithmetic."""
    if not n:
        return "--"
    q, r = divmod(200 * int(k) + int(n), 2 * int(n))      # floor(100 k / n + 1/2)
    return f"{q}\\%"


def interval(est, lo, hi, nd: int = 3) -> str:
    """``est [lo, hi]``; just ``est`` when the interval is undefined; ``--`` when est is."""
    if not finite(est):
        return "--"
    if not (finite(lo) and finite(hi)):
        return fmt(est, nd)
    return f"{fmt(est, nd)} [{fmt(lo, nd)}, {fmt(hi, nd)}]"


def table(caption: str, label: str, colspec: str, body: Sequence[str], size: str = "\\small",
          tabcolsep: str | None = None) -> str:
    """A floating booktabs table: ``body`` lines between ``\\toprule`` and ``\\bottomrule``."""
    lines = ["\\begin{table}[H]", "  \\centering", f"  {size}"]
    if tabcolsep:
        lines.append(f"  \\setlength{{\\tabcolsep}}{{{tabcolsep}}}")
    lines += [f"  \\caption{{{caption}}}", f"  \\label{{{label}}}", f"  \\begin{{tabular}}{{{colspec}}}",
              "    \\toprule"]
    lines += [f"    {b}" for b in body]
    lines += ["    \\bottomrule", "  \\end{tabular}", "\\end{table}", ""]
    return "\n".join(lines)


def row(df: pd.DataFrame | None, **where):
    """The first row of ``df`` matching every ``column == value`` of ``where`` (None if none)."""
    if df is None:
        return None
    m = df
    for k, v in where.items():
        m = m[m[k] == v]
    return None if len(m) == 0 else m.iloc[0]


def val(r, key):
    """``r[key]`` of a row from :func:`row` (None for a missing row)."""
    return None if r is None else r.get(key)


def first_fold(df: pd.DataFrame) -> str:
    """Fold ``all`` if present, else the first fold (``all`` when the table is empty)."""
    folds = sorted(set(df["fold"])) if "fold" in df.columns else []
    return "all" if "all" in folds or not folds else folds[0]


def main_fold(df: pd.DataFrame) -> str:
    """The fold a metrics table reports: ``pooled`` when the folds were pooled, else ``all``."""
    return "pooled" if "pooled" in set(df["fold"]) else "all"
