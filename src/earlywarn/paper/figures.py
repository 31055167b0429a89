"""The paper figures: the layer figure and the score-trace figure.

Layer figure: two panels (AUROC, AUPRC) over layers, one marker per monitor.
Each registered monitor the metrics hold is drawn with its registered marker and colour
(:data:`earlywarn.analysis.monitors.MONITORS`: circles for the mean direction, squares for the
logistic probe); a thin grey segment joins the monitors at each layer (their difference).
Dashed line: action disagreement (drawn only when defined); dotted: chance (0.5 for AUROC, the
positive prevalence for AUPRC). Undefined points are left out. One shared legend sits below the
panels. Uses the pooled fold when there are several folds. With a held-out bootstrap table the
held-out estimates sit beside each layer's points (open markers, right of the filled ones) with
their bootstrap interval as a vertical bar, and the held-out task × time prior (a clock that reads
no observation) is a grey reference band: its estimate (line) and interval (shaded).

Time-matched figure (:func:`time_matched_figure`): held-out ROC-AUC against the time quantile q
(every episode scored by its running maximum up to t_q), one panel per family (activations;
observations and the policy's output; clocks), one line per monitor with its bootstrap interval
shaded, the task × time prior as a grey dashed reference in the other panels, chance at 0.5.

Score-trace figure (:func:`score_traces_figure`): small multiples of the per-step score of a few
failed (top row) and successful (bottom row) held-out episodes, with the percentile threshold,
the conformal band, the failure step τ, the label window [τ − K, τ] and the warning onsets.

Both save with fixed metadata (no creation date, no software string), so equal inputs give
equal bytes.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.evaluate import TRACE_SCORES
from earlywarn.analysis.monitors import MONITORS, sweep_kinds
from earlywarn.paper.latex import main_fold

DISAGREEMENT_COLOR = "#3d3d3d"


def plain_name(kind: str) -> str:
    """A monitor's or trace score's display name without its LaTeX (``$\\times$`` → x, ``$t$`` →
    t), for matplotlib legends: the tables' names are LaTeX, the figures' plain text."""
    cls = MONITORS.get(kind)
    name = cls.name if cls is not None else TRACE_SCORES.get(kind, kind)
    return name.replace("$\\times$", "x").replace("$t$", "t")


def _styled(**rc):
    """Draw the decorated figure inside ``plt.rc_context(rc)``: its style never leaks into the
    next figure of the same process (the paper rule runs several writers in one Snakemake
    process, in an order that differs between a local and a cluster run)."""
    import functools

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            with plt.rc_context({"axes.spines.top": False, "axes.spines.right": False, **rc}):
                return fn(*args, **kwargs)
        return inner
    return wrap


def _save(fig, outputs: Sequence[str]) -> None:
    for out in outputs:
        fig.savefig(out, dpi=200, metadata={"CreationDate": None} if str(out).endswith(".pdf") else {"Software": None})


@_styled(**{"font.size": 9})
def layer_figure(metrics: pd.DataFrame, layers: Sequence[int], shift: str, K: int, outputs: Sequence[str],
                 variant: str = "failed", boot: pd.DataFrame | None = None, protocol: str = "matched_reset",
                 boot_protocol: str = "heldout") -> list[str]:
    """Draw the figure into every path of ``outputs`` (format from the suffix); returns the
    legend's entries as (label, marker) pairs (marker ``"None"`` for lines).

    ``boot``: a bootstrap table (:func:`earlywarn.analysis.bootstrap.bootstrap_table`) of protocol
    ``boot_protocol``; its ``episodes`` rows are drawn beside the ``metrics`` points (of
    ``protocol``) with their intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matplotlib.lines import Line2D

    fold = main_fold(metrics)
    m = metrics[(metrics["fold"] == fold) & (metrics["shift"] == shift) & (metrics["variant"] == variant)]
    b = None
    if boot is not None and len(boot):
        b = boot[(boot["group"] == "episodes") & (boot["shift"] == shift) & (boot["variant"] == variant)]
    layers = list(layers)
    x = np.arange(len(layers)) if len(layers) <= 12 else np.asarray(layers, float)
    step = float(np.min(np.diff(x))) if len(x) > 1 else 1.0
    dx = 0.17 * step if b is not None else 0.0
    width = max(6.4, min(12.0, 3.2 + 0.28 * len(layers)))
    fig, axes = plt.subplots(1, 2, figsize=(width, 3.3), constrained_layout=True)

    def vals(kind, metric, src=None):
        src = m if src is None else src
        out = []
        for l in layers:
            r = src[(src["monitor"] == kind) & (src["layer"] == l)]
            out.append(float(r[metric].iloc[0]) if len(r) and np.isfinite(r[metric].iloc[0]) else np.nan)
        return np.asarray(out)

    kinds = sweep_kinds([k for k in MONITORS if k in set(m["monitor"])])   # the baselines: tab_baselines
    dis = m[m["monitor"] == "disagreement"]
    prev = vals(kinds[-1], "prevalence") if kinds else np.full(len(layers), np.nan)
    for ax, metric, title in ((axes[0], "auroc", "AUROC"), (axes[1], "auprc", "AUPRC")):
        per = np.array([vals(k, metric) for k in kinds]).reshape(len(kinds), len(layers))
        for xi, col in zip(x - dx, per.T):
            fin = col[np.isfinite(col)]
            if len(fin) >= 2 and len(fin) == len(col):
                ax.plot([xi] * len(fin), fin, color="#b0b0b0", lw=1.2, zorder=1)
        for k, v in zip(kinds, per):
            cls = MONITORS[k]
            ax.plot(x - dx, v, cls.marker, ms=6, color=cls.color, label=cls.name, zorder=3)
        bounds = [per.ravel()]
        if b is not None:
            for k in kinds:
                cls = MONITORS[k]
                v, lo, hi = (vals(k, c, b) for c in (metric, f"{metric}_lo", f"{metric}_hi"))
                ok = np.isfinite(v)
                both = ok & np.isfinite(lo) & np.isfinite(hi)
                if both.any():       # the interval as drawn from its ends: a percentile bootstrap
                    xs = x[both] + dx    # interval need not contain the point estimate
                    ax.vlines(xs, lo[both], hi[both], colors=cls.color, lw=1.0, zorder=2)
                    ax.plot(np.r_[xs, xs], np.r_[lo[both], hi[both]], "_", ms=5, mew=1.0, color=cls.color, zorder=2)
                ax.plot(x[ok] + dx, v[ok], cls.marker, ms=5.5, color=cls.color, mfc="white", mew=1.3, zorder=3)
                bounds += [lo, hi, v]
        if b is not None:
            clock = b[(b["monitor"] == "taskclock") & (b["layer"] == -1)]
            if len(clock) and np.isfinite(clock[metric].iloc[0]):
                v, lo, hi = (float(clock[c].iloc[0]) for c in (metric, f"{metric}_lo", f"{metric}_hi"))
                if np.isfinite(lo) and np.isfinite(hi):
                    ax.axhspan(lo, hi, color="#9e9e9e", alpha=0.18, lw=0, zorder=0)
                    bounds += [np.array([lo, hi])]
                clock_name = plain_name("taskclock")
                ax.axhline(v, color="#7a7a7a", lw=1.1, zorder=1, label=f"{clock_name}, {_proto(boot_protocol)}")
                bounds += [np.array([v])]
        own = m[(m["monitor"] == "taskclock") & (m["layer"] == -1)]
        if len(own) and np.isfinite(own[metric].iloc[0]):     # the prior of the filled points' own protocol
            v = float(own[metric].iloc[0])
            ax.axhline(v, ls="-.", color="#7a7a7a", lw=1.1, zorder=1,
                       label=f"{plain_name('taskclock')}, {_proto(protocol)}")
            bounds += [np.array([v])]
        allv = np.concatenate(bounds)
        if len(dis) and np.isfinite(dis[metric].iloc[0]):
            v = float(dis[metric].iloc[0])
            allv = np.r_[allv, v]
            ax.axhline(v, ls="--", lw=1.2, color=DISAGREEMENT_COLOR, label=TRACE_SCORES["disagreement"], zorder=2)
            ax.annotate(f"{v:.3f}", (1.0, v), xycoords=("axes fraction", "data"), xytext=(-2, 2),
                        textcoords="offset points", ha="right", va="bottom", fontsize=7,
                        color=DISAGREEMENT_COLOR)
        if metric == "auroc":
            ax.axhline(0.5, ls=":", lw=1.0, color="#888888", label="Chance (AUROC 0.5, AUPRC prevalence)", zorder=0)
            lo = np.nanmin(np.r_[allv, 0.5]) if np.isfinite(allv).any() else 0.4
            ax.set_ylim(max(0.0, min(0.45, lo - 0.05)), 1.0)
        else:
            p = np.nanmean(prev) if np.isfinite(prev).any() else np.nan
            if np.isfinite(p):
                ax.axhline(p, ls=":", lw=1.0, color="#888888", label="Chance (AUROC 0.5, AUPRC prevalence)", zorder=0)
            hi = np.nanmax(np.r_[allv, p if np.isfinite(p) else 0, 0.1]) if np.isfinite(allv).any() else 1
            ax.set_ylim(0.0, min(1.0, hi * 1.15 + 0.02))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("Decoder layer", fontsize=9)      # every text size explicit: nothing read from
        ax.tick_params(axis="y", labelsize=9)           # process-wide matplotlib state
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
    title = f"Layer-wise discrimination on failed {shift} episodes (K={K})"
    if b is not None:
        handles += [Line2D([], [], marker="o", ls="none", color="#555555", ms=6),
                    Line2D([], [], marker="o", ls="none", color="#555555", mfc="white", mew=1.3, ms=5.5)]
        labels += [f"{_proto(protocol).capitalize()} (filled)",
                   f"{_proto(boot_protocol).capitalize()}, {_level(b)} bootstrap interval (open)"]
        title += f", {_proto(protocol)} and {_proto(boot_protocol)}"
    entries = [(lab, str(h.get_marker())) for h, lab in zip(handles, labels)]
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 4 if b is None else 3),
               frameon=False, fontsize=7)
    fig.suptitle(title, fontsize=10)
    _save(fig, outputs)
    plt.close(fig)
    return entries


def _proto(protocol: str) -> str:
    """Display name of a protocol (``heldout`` → ``held-out``, ``matched_reset`` → ``matched-reset``)."""
    return "held-out" if protocol == "heldout" else protocol.replace("_", "-")


def _level(boot: pd.DataFrame) -> str:
    lv = boot["level"].dropna() if "level" in boot.columns else []
    return f"{100 * float(lv.iloc[0]):.0f}%" if len(lv) else "95%"


BAND_COLOR = "#d95f02"
THRESHOLD_COLOR = "#555555"
TAU_COLOR = "#b2182b"


@_styled(**{"font.size": 8})
def score_traces_figure(traces: pd.DataFrame, monitor: str, layer: int, alpha: float, K: int,
                        outputs: Sequence[str], shift_label: str = "", percentile: float = 95) -> list[tuple[str, str]]:
    """Small multiples of per-step scores (``traces``: the conformal stage's example table,
    :data:`earlywarn.analysis.conformal.TRACE_COLUMNS`) of ``monitor`` at ``layer``: failed
    episodes in the top row, successful ones below (first fold). Each panel: the score, the
    P``percentile`` threshold (dashed) and its warning onsets (triangles), the band at ``alpha``
    (dash-dot; a legend note when it is infinite) and its first crossing (star), τ (vertical line) and
    the label window [τ − K, τ) (shaded). The y-axis is the score's own range (the threshold
    included): a band above it runs along the top edge, with a legend note. Returns the
    legend's (label, marker) entries."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = traces[(traces["monitor"] == monitor) & (traces["layer"] == int(layer))]
    if len(tr):
        folds = set(tr["fold"])
        tr = tr[tr["fold"] == ("all" if "all" in folds else sorted(folds)[0])]
    tr = tr[(tr["alpha"] - float(alpha)).abs() < 1e-12]
    groups = {False: [], True: []}
    for eid, g in tr.groupby("episode_id", sort=True):
        groups[bool(g["success"].iloc[0])].append(g.sort_values("t"))
    ncol = max(1, len(groups[False]), len(groups[True]))
    rows = [ok for ok in (False, True) if groups[ok]] or [False]     # no empty row of blank panels
    missing = [("failed", "successful")[ok] for ok in (False, True) if not groups[ok]]
    fig, axes = plt.subplots(len(rows), ncol, figsize=(max(6.4, 2.6 * ncol), 1.0 + 2.2 * len(rows)), sharey=True,
                             squeeze=False, constrained_layout=True)
    cls = MONITORS.get(monitor)
    color = cls.color if cls is not None else "#1f77b4"
    name = cls.name if cls is not None else TRACE_SCORES.get(monitor, monitor)
    handles: dict = {}

    def keep(h, label):
        if label not in handles:
            handles[label] = h

    ys = np.r_[tr["score"].to_numpy(float), tr["p95"].to_numpy(float)] if len(tr) else np.zeros(0)
    ys = ys[np.isfinite(ys)]
    span = (float(ys.min()), float(ys.max())) if len(ys) else (0.0, 1.0)
    pad = 0.08 * (span[1] - span[0] or 1.0)
    ylim = (span[0] - pad, span[1] + 2 * pad)

    for r, success in enumerate(rows):
        for c in range(ncol):
            ax = axes[r, c]
            if c >= len(groups[success]):
                ax.axis("off")
                continue
            g = groups[success][c]
            t, s = g["t"].to_numpy(float), g["score"].to_numpy(float)
            tau = float(g["tau"].iloc[0])
            if not success and np.isfinite(tau):
                keep(ax.axvspan(tau - K, tau, color=TAU_COLOR, alpha=0.10, lw=0, zorder=0), f"Label window [τ−{K}, τ)")
                keep(ax.axvline(tau, color=TAU_COLOR, lw=1.2, zorder=1), "Failure step τ")
            keep(ax.plot(t, s, color=color, lw=1.1, zorder=3)[0], f"{name} score (L{layer})")
            theta = float(g["p95"].iloc[0])
            if np.isfinite(theta):
                keep(ax.axhline(theta, color=THRESHOLD_COLOR, ls="--", lw=1.0, zorder=2),
                     f"P{percentile:g} threshold")
            band = g["band"].to_numpy(float)
            if np.isfinite(band).any():
                keep(ax.plot(t, np.minimum(band, ylim[1]), color=BAND_COLOR, ls="-.", lw=1.2, zorder=2)[0],
                     f"Conformal band (α={alpha:g})")
                if np.nanmax(band) > ylim[1]:
                    from matplotlib.lines import Line2D

                    keep(Line2D([], [], color=BAND_COLOR, ls="-.", lw=1.2, alpha=0.5),
                         "Band above the scores' range where it runs along the top edge")
            elif np.isinf(band).any():                 # too few calibration episodes: a legend note
                from matplotlib.lines import Line2D

                keep(Line2D([], [], color=BAND_COLOR, ls="-.", lw=1.2),
                     f"Conformal band (α={alpha:g}) = +∞: too few calibration successes")
            on = g["p95_onset"].to_numpy(bool)
            if on.any():
                keep(ax.plot(t[on], s[on], "v", ms=5, color=THRESHOLD_COLOR, zorder=4)[0],
                     f"P{percentile:g} warning onset")
            fl = g["flag"].to_numpy(bool)
            if fl.any():
                keep(ax.plot(t[fl], s[fl], "*", ms=9, color=BAND_COLOR, mec="black", mew=0.4, zorder=5)[0],
                     "Band crossing (first)")
            eid = str(g["episode_id"].iloc[0])
            short = "/".join(eid.split("/")[-3:])
            ax.set_title(f"{'Failed' if not success else 'Successful'}: {short}", fontsize=8)
            ax.set_xlabel("Step t", fontsize=8)
            ax.tick_params(labelsize=8)
            if c == 0:
                ax.set_ylabel("Score", fontsize=8)
            ax.grid(axis="y", color="#eeeeee", lw=0.6, zorder=0)
            ax.set_axisbelow(True)
            ax.set_ylim(*ylim)
    labels = list(handles)
    if labels:
        fig.legend([handles[k] for k in labels], labels, loc="outside lower center", ncol=min(len(labels), 3),
                   frameon=False, fontsize=7)
    else:
        fig.text(0.5, 0.5, "no held-out episodes of this shift", ha="center", va="center", fontsize=9)
    note = f"; no {' or '.join(missing)} held-out episodes" if missing and labels else ""
    fig.suptitle(f"Per-step {name.lower()} scores of held-out {shift_label or 'evaluation'} episodes "
                 f"(layer {layer}, K={K}{note})", fontsize=9)
    _save(fig, outputs)
    plt.close(fig)

    def marker(h):
        return str(h.get_marker()) if hasattr(h, "get_marker") else "None"

    return [(k, marker(handles[k])) for k in labels]


#: the time-matched figure's panels: (title, which (monitor, layer) of its kinds it draws)
TIME_MATCHED_PANELS = (
    ("The policy's activations", lambda kind: kind in MONITORS and MONITORS[kind].source == "layer"),
    ("Observations, the policy's output", lambda kind: kind not in MONITORS or MONITORS[kind].role == "observation"),
    ("Clocks (no observation)", lambda kind: kind in MONITORS and MONITORS[kind].role == "clock"),
)
#: the clock drawn in every other panel as a grey reference (line and interval)
TIME_MATCHED_REFERENCE = "taskclock"


@_styled(**{"font.size": 8})
def time_matched_figure(boot: pd.DataFrame, kinds: Sequence[tuple[str, int]], shift: str,
                        outputs: Sequence[str]) -> list[tuple[str, list[str]]]:
    """ROC-AUC against the time quantile q (``tm0.10`` … ``tm1.00`` of the bootstrap table) of
    every (monitor, layer) in ``kinds``, in one panel per family (:data:`TIME_MATCHED_PANELS`:
    the activations, the observations and the policy's output, the clocks): a line per monitor,
    its interval shaded; the task × time prior as a grey dashed reference (its interval dotted)
    in the other panels; chance dotted; the early-detection point (q = 0.25) marked. A panel with
    nothing to draw is left out. Returns ``[(panel title, [legend labels])]``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from earlywarn.analysis.evaluate import QUANTILES

    src = boot[(boot["group"] == "episodes") & (boot["shift"] == shift)]
    qs = np.asarray(QUANTILES)

    def curve(kind, layer):
        r = src[(src["monitor"] == kind) & (src["layer"] == layer)].set_index("variant")
        get = lambda col: np.array([float(r.loc[f"tm{q:.2f}", col]) if f"tm{q:.2f}" in r.index else np.nan
                                    for q in qs])
        early = float(r.loc["early", "auroc"]) if "early" in r.index else np.nan
        return get("auroc"), get("auroc_lo"), get("auroc_hi"), early

    curves = {(k, l): curve(k, l) for k, l in kinds}
    drawn = [kl for kl in kinds if np.isfinite(curves[kl][0]).any()]
    panels = [(title, [(k, l) for k, l in drawn if pick(k)]) for title, pick in TIME_MATCHED_PANELS]
    panels = [(t, ks) for t, ks in panels if ks]
    if not panels:
        panels = [("", [])]
    ref = next(((k, l) for k, l in drawn if k == TIME_MATCHED_REFERENCE), None)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 3.5), sharey=True,
                             constrained_layout=True, squeeze=False)
    for ax, (title, ks) in zip(axes[0], panels):
        if ref is not None and ref not in ks:
            v, lo, hi, _ = curves[ref]
            ax.plot(qs, v, "--", lw=1.1, color="#8a8a8a", label=plain_name(ref[0])
                    + " (reference)")
            ax.plot(qs, lo, ":", lw=0.9, color="#8a8a8a")
            ax.plot(qs, hi, ":", lw=0.9, color="#8a8a8a")
        for kind, layer in ks:
            cls = MONITORS.get(kind)
            color = cls.color if cls is not None else DISAGREEMENT_COLOR
            name = plain_name(kind)
            v, lo, hi, early = curves[(kind, layer)]
            ax.plot(qs, v, "-", marker=cls.marker if cls is not None else ".", ms=4, lw=1.3, color=color,
                    label=name + (f" (L{layer})" if layer >= 0 else ""))
            ok = np.isfinite(lo) & np.isfinite(hi)
            if ok.any():
                ax.fill_between(qs[ok], lo[ok], hi[ok], color=color, alpha=0.12, lw=0)
            if np.isfinite(early):
                ax.plot([0.25], [early], "o", ms=4, mfc="white", color=color)
        ax.axhline(0.5, ls=":", lw=1.0, color="#888888")
        ax.axvline(0.25, ls=":", lw=0.8, color="#bbbbbb")
        ax.annotate("early", (0.25, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -10),
                    textcoords="offset points", fontsize=7, color="#777777")
        ax.set_xlim(0.05, 1.02)
        ax.set_ylim(0.0, 1.0)
        ax.set_xlabel("time quantile q", fontsize=8)
        ax.grid(axis="y", color="#e6e6e6", lw=0.8)
        ax.set_title(title, fontsize=8.5)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6, loc="lower right", frameon=False)
        else:                           # no monitor has a defined time-matched ROC-AUC
            ax.text(0.5, 0.5, "no time-matched ROC-AUC defined\n(failed and successful episodes needed)",
                    transform=ax.transAxes, ha="center", va="center", fontsize=7, color="#777777")
    axes[0][0].set_ylabel("ROC-AUC, failed vs successful episodes", fontsize=8)
    fig.suptitle(f"Time-matched ROC-AUC, held-out {shift} episodes (scores up to round((T_min - 1) q); "
                 "chance dotted)", fontsize=9)
    _save(fig, outputs)
    drawn_labels = [(ax.get_title(), ax.get_legend_handles_labels()[1]) for ax in axes[0]]
    plt.close(fig)
    return drawn_labels


@_styled(**{"font.size": 8})
def strength_figure(strength: pd.DataFrame, columns: Sequence[str], shift: str, outputs: Sequence[str]) -> None:
    """Panels against the shift's strength: the success rate (with its interval); each score
    column's standardised score on successful episodes (with its interval; 0 = as on clean
    calibration successes); and, when some column has no clean reference (action disagreement is
    not recorded on clean calibration), a third panel with those columns' raw scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {c: g.sort_values("strength") for c, g in strength.groupby("column", sort=False)}
    referenced = {c: bool(by[c]["referenced"].all()) for c in columns}
    raw = [c for c in columns if not referenced[c]]
    fig, axes = plt.subplots(1, 3 if raw else 2, figsize=(11.4 if raw else 8.4, 3.3), constrained_layout=True,
                             gridspec_kw={"width_ratios": [1, 1.35, 0.8] if raw else [1, 1.35]})
    a, b = axes[0], axes[1]
    first = strength.drop_duplicates("strength").sort_values("strength")
    s = first["strength"].to_numpy(float)
    a.errorbar(s, first["success_rate"], yerr=[first["success_rate"] - first["success_lo"],
                                               first["success_hi"] - first["success_rate"]],
               marker="o", color="#333333", capsize=3, lw=1.3)
    a.set_ylim(0, 1)
    a.set_ylabel("success rate", fontsize=8)
    a.set_title("Success", fontsize=9)

    def line(ax, c, est):
        kind, _, layer = c.partition("_L")
        cls = MONITORS.get(kind)
        g = by[c]
        color = cls.color if cls is not None else DISAGREEMENT_COLOR
        ls = "--" if cls is not None and cls.role in ("clock", "observation") else "-"
        ax.plot(g["strength"], g[est[0]], ls, marker=cls.marker if cls is not None else ".", ms=4, color=color,
                label=plain_name(kind if cls is not None else c) + (f" (L{int(layer)})" if layer else ""))
        ok = np.isfinite(g[est[1]]) & np.isfinite(g[est[2]])
        ax.fill_between(g["strength"][ok], g[est[1]][ok], g[est[2]][ok], color=color, alpha=0.10, lw=0)

    for c in columns:
        if referenced[c] and np.isfinite(by[c]["z"]).any():
            line(b, c, ("z", "z_lo", "z_hi"))
    b.axhline(0, ls=":", lw=1.0, color="#888888")
    b.set_ylabel("score on successful episodes (z vs clean)", fontsize=8)
    b.set_title("Monitor scores where nothing failed", fontsize=9)
    if b.get_legend_handles_labels()[0]:       # none without a successful episode (no empty legend)
        b.legend(fontsize=6, ncol=2, frameon=False)
    for c in raw:
        line(axes[2], c, ("score_success", "score_lo", "score_hi"))
    if raw:
        axes[2].set_ylabel("raw score on successful episodes", fontsize=8)
        axes[2].set_title("Not recorded on clean calibration", fontsize=9)
        axes[2].legend(fontsize=6, frameon=False)
    for ax in axes:
        ax.set_xlabel(f"{shift} strength s", fontsize=8)
        ax.grid(axis="y", color="#e6e6e6", lw=0.8)
    _save(fig, outputs)
    plt.close(fig)


#: the monitors of the aligned-score figure: the policy's own (deepest layer), then the clocks
ALIGNED_CLOCKS = ("stepindex", "taskclock", "taskrate")


@_styled(**{"font.size": 8})
def aligned_figure(scores: pd.DataFrame, columns: Sequence[tuple[str, int, str]], shift: str,
                   outputs: Sequence[str], span: int = 100) -> list[str]:
    """The mean score against τ − t over the failed evaluate episodes of ``shift``, aligned at
    their failure (t − τ from −``span`` to 0), one panel per (monitor, layer, column) of
    ``columns``; beside it, dashed, the successful episodes' mean score at the same t (for each
    failed episode and offset, the successes' mean at its t; then averaged like the failed
    curve), so a curve that rises only with t rises in both. Shaded: ± one standard error over the
    failed episodes. Returns the panel titles drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ev = scores[(scores["partition"] == "evaluate") & (scores["shift"] == shift)]
    ok = ev[ev["success"].astype(bool)]
    fail = ev[~ev["success"].astype(bool) & pd.to_numeric(ev["tau"], errors="coerce").notna()]
    x = (fail["t"].to_numpy(float) - fail["tau"].to_numpy(float))
    fail = fail[(x >= -span) & (x <= 0)].assign(x=x[(x >= -span) & (x <= 0)].astype(int))
    drawn = [c for c in columns if c[2] in ev.columns and np.isfinite(ev[c[2]].to_numpy(float)).any()]
    n = max(len(drawn), 1)
    ncol = min(4, n)
    nrow = int(np.ceil(n / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(2.6 * ncol, 2.2 * nrow + 0.5), constrained_layout=True,
                             squeeze=False)
    titles = []
    for ax, (kind, layer, col) in zip(axes.ravel(), drawn):
        cls = MONITORS.get(kind)
        color = cls.color if cls is not None else DISAGREEMENT_COLOR
        per = fail.groupby(["x", "episode_id"])[col].mean().groupby("x")
        mean, se, cnt = per.mean(), per.sem(), per.count()
        keep = cnt >= 3
        xs = mean.index.to_numpy()[keep.to_numpy()]
        ax.plot(xs, mean[keep], "-", lw=1.4, color=color, label="failed, aligned at τ")
        band = se[keep].fillna(0).to_numpy()
        ax.fill_between(xs, mean[keep] - band, mean[keep] + band, color=color, alpha=0.15, lw=0)
        succ_at_t = ok.groupby("t")[col].mean()
        ref = fail.assign(ref=fail["t"].map(succ_at_t)).groupby(["x", "episode_id"])["ref"].mean().groupby("x").mean()
        ref = ref.reindex(mean.index)[keep]
        ax.plot(xs, ref, "--", lw=1.1, color="#777777", label="successes at the same t")
        ax.axvline(0, ls=":", lw=0.9, color="#999999")
        title = plain_name(kind) + (f" (L{layer})" if layer >= 0 else "")
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("t − τ (steps)", fontsize=7.5)
        ax.grid(axis="y", color="#eeeeee", lw=0.8)
        titles.append(title)
    for ax in axes.ravel()[len(drawn):]:
        ax.axis("off")
    if drawn:
        h, lab = axes.ravel()[0].get_legend_handles_labels()
        fig.legend(h, lab, loc="outside lower center", ncol=2, frameon=False, fontsize=7)
    else:
        axes[0][0].text(0.5, 0.5, "no failed episode with a failure time", ha="center", va="center",
                        transform=axes[0][0].transAxes, fontsize=8, color="#777777")
    fig.suptitle(f"Mean score before the failure, held-out failed {shift} episodes "
                 f"({fail['episode_id'].nunique()}) against the successes at the same step", fontsize=9)
    _save(fig, outputs)
    plt.close(fig)
    return titles


@_styled(**{"font.size": 8})
def paired_forest(paired: pd.DataFrame, shift: str, variants: Sequence[tuple[str, str]],
                  outputs: Sequence[str]) -> int:
    """A forest plot of the paired differences (``tab_paired``): one row per (monitor, layer,
    baseline), one panel per variant, the point and its interval, the 0 line; an interval above
    0 drawn dark (the monitor beats the baseline), the others grey. Returns the rows drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = paired[paired["shift"] == shift]
    keys = list(dict.fromkeys(zip(p["monitor"], p["layer"], p["baseline"])))
    fig, axes = plt.subplots(1, len(variants), figsize=(2.3 * len(variants) + 2.2, 0.22 * len(keys) + 1.2),
                             sharey=True, constrained_layout=True, squeeze=False)
    y = np.arange(len(keys))[::-1]
    for ax, (variant, title) in zip(axes[0], variants):
        q = p[p["variant"] == variant].set_index(["monitor", "layer", "baseline"])
        for yi, k in zip(y, keys):
            if k not in q.index:
                continue
            r = q.loc[k]
            d, lo, hi = (float(r[c]) for c in ("delta", "delta_lo", "delta_hi"))
            if not np.isfinite(d):
                continue
            above = np.isfinite(lo) and lo > 0
            color = "#b5172e" if above else "#8a8a8a"
            if np.isfinite(lo) and np.isfinite(hi):
                ax.plot([lo, hi], [yi, yi], "-", lw=1.4, color=color)
            ax.plot([d], [yi], "o", ms=3.5, color=color)
        ax.axvline(0, color="#333333", lw=0.9)
        ax.set_title(title.replace("$q{=}", "q=").replace("$", ""), fontsize=8)
        ax.set_xlabel("Δ = monitor − baseline", fontsize=7.5)
        ax.grid(axis="x", color="#eeeeee", lw=0.8)
    labels = [f"{plain_name(m)}{f' (L{l})' if l >= 0 else ''} − {plain_name(b)}" for m, l, b in keys]
    axes[0][0].set_yticks(y)
    axes[0][0].set_yticklabels(labels, fontsize=6.5)
    fig.suptitle(f"Paired differences on shared bootstrap draws, held out, {shift} (red: interval above 0)",
                 fontsize=9)
    _save(fig, outputs)
    plt.close(fig)
    return len(keys)
