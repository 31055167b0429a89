"""The layer figure: two panels (AUROC, AUPRC) over layers, one marker per monitor.

Each registered monitor the metrics hold is drawn with its registered marker and colour
(:data:`earlywarn.analysis.monitors.MONITORS`: circles for the mean direction, squares for the
logistic probe); a thin grey segment joins the monitors at each layer (their difference).
Dashed line: action disagreement (drawn only when defined); dotted: chance (0.5 for AUROC, the
positive prevalence for AUPRC). Undefined points are left out. One shared legend sits below the
panels. Uses the pooled fold when there are several folds.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.evaluate import TRACE_SCORES
from earlywarn.analysis.monitors import MONITORS
from earlywarn.paper.latex import main_fold

DISAGREEMENT_COLOR = "#3d3d3d"


def layer_figure(metrics: pd.DataFrame, layers: Sequence[int], shift: str, K: int, outputs: Sequence[str],
                 variant: str = "failed") -> list[str]:
    """Draw the figure into every path of ``outputs`` (format from the suffix); returns the
    legend's entries as (label, marker) pairs (marker ``"None"`` for lines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fold = main_fold(metrics)
    m = metrics[(metrics["fold"] == fold) & (metrics["shift"] == shift) & (metrics["variant"] == variant)]
    layers = list(layers)
    x = np.arange(len(layers)) if len(layers) <= 12 else np.asarray(layers, float)
    width = max(6.4, min(12.0, 3.2 + 0.28 * len(layers)))
    plt.rcParams.update({"font.size": 9, "axes.spines.top": False, "axes.spines.right": False})
    fig, axes = plt.subplots(1, 2, figsize=(width, 3.3), constrained_layout=True)

    def vals(kind, metric):
        out = []
        for l in layers:
            r = m[(m["monitor"] == kind) & (m["layer"] == l)]
            out.append(float(r[metric].iloc[0]) if len(r) else np.nan)
        return np.asarray(out)

    kinds = [k for k in MONITORS if k in set(m["monitor"])]
    dis = m[m["monitor"] == "disagreement"]
    prev = vals(kinds[-1], "prevalence") if kinds else np.full(len(layers), np.nan)
    for ax, metric, title in ((axes[0], "auroc", "AUROC"), (axes[1], "auprc", "AUPRC")):
        per = np.array([vals(k, metric) for k in kinds]).reshape(len(kinds), len(layers))
        for xi, col in zip(x, per.T):
            fin = col[np.isfinite(col)]
            if len(fin) >= 2 and len(fin) == len(col):
                ax.plot([xi] * len(fin), fin, color="#b0b0b0", lw=1.2, zorder=1)
        for k, v in zip(kinds, per):
            cls = MONITORS[k]
            ax.plot(x, v, cls.marker, ms=6, color=cls.color, label=cls.name, zorder=3)
        if len(dis) and np.isfinite(dis[metric].iloc[0]):
            v = float(dis[metric].iloc[0])
            ax.axhline(v, ls="--", lw=1.2, color=DISAGREEMENT_COLOR, label=TRACE_SCORES["disagreement"], zorder=2)
            ax.annotate(f"{v:.3f}", (1.0, v), xycoords=("axes fraction", "data"), xytext=(-2, 2),
                        textcoords="offset points", ha="right", va="bottom", fontsize=7,
                        color=DISAGREEMENT_COLOR)
        if metric == "auroc":
            ax.axhline(0.5, ls=":", lw=1.0, color="#888888", label="Chance (AUROC 0.5, AUPRC prevalence)", zorder=0)
            lo = np.nanmin(np.r_[per.ravel(), 0.5]) if np.isfinite(per).any() else 0.4
            ax.set_ylim(max(0.0, min(0.45, lo - 0.05)), 1.0)
        else:
            p = np.nanmean(prev) if np.isfinite(prev).any() else np.nan
            if np.isfinite(p):
                ax.axhline(p, ls=":", lw=1.0, color="#888888", label="Chance (AUROC 0.5, AUPRC prevalence)", zorder=0)
            hi = np.nanmax(np.r_[per.ravel(), p if np.isfinite(p) else 0, 0.1]) if np.isfinite(per).any() else 1
            ax.set_ylim(0.0, min(1.0, hi * 1.15 + 0.02))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("Decoder layer")
        ax.set_xticks(x)
        ax.set_xticklabels([str(l) for l in layers], fontsize=8 if len(layers) <= 16 else 6)
        ax.grid(axis="y", color="#e6e6e6", lw=0.8, zorder=0)
        ax.set_axisbelow(True)
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    entries = [(lab, str(h.get_marker())) for h, lab in zip(handles, labels)]
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 4), frameon=False, fontsize=7)
    fig.suptitle(f"Layer-wise discrimination on failed {shift} episodes (K={K})", fontsize=10)
    for out in outputs:
        fig.savefig(out, dpi=200, metadata={"CreationDate": None} if str(out).endswith(".pdf") else {"Software": None})
    plt.close(fig)
    return entries
