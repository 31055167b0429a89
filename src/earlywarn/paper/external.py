"""The tables and figure of a study of imported collections (``docs/external.md``).

``tab_external_<name>``: per monitor and baseline, on the seen and the unseen protocol (the
field's, :mod:`earlywarn.analysis.splits`), ActProbe's early-detection ROC-AUC (the mean over
the seeds, with its bootstrap interval), its paired differences with the task's failure rate
and with the step index (same draws), and the balanced accuracy of its functional conformal
band (flag anywhere in the rollout); the step-level τ metrics where the source gives failure
times, else "no failure time"; the published numbers of the same benchmark below.
``fig_external_time_matched_<name>``: SAFE's time-matched ROC-AUC against q per monitor, seen and
unseen side by side, the clocks dashed and the task's failure rate drawn.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.bootstrap import RESAMPLE_WORDS
from earlywarn.analysis.evaluate import ACTPROBE, QUANTILES, TRACE_SCORES
from earlywarn.analysis.monitors import MONITORS
from earlywarn.paper.latex import finite, fmt, row, table, val
from earlywarn.paper.published import READS, SOURCE, published

PROTOCOLS = ("seen", "unseen")
ROLE_ORDER = ("activations", "learned", "observation", "clock", "diagnostic")


def monitor_rows(boot: Mapping[str, pd.DataFrame]) -> list[tuple[str, int]]:
    """(monitor, layer) with a defined early ROC-AUC under either protocol, by role then registry order."""
    have = set()
    for b in boot.values():
        m = b[(b["group"] == "episodes") & (b["variant"] == ACTPROBE)]
        have |= {(k, int(l)) for k, l, a in zip(m["monitor"], m["layer"], m["auroc"]) if finite(a)}
    rank = {k: i for i, k in enumerate(MONITORS)}
    out = [kl for kl in have if kl[0] in MONITORS]

    def key(kl):
        return (ROLE_ORDER.index(MONITORS[kl[0]].role), rank[kl[0]], kl[1])
    return sorted(out, key=key) + sorted(kl for kl in have if kl[0] in TRACE_SCORES)


def _name(kind: str, layer: int, one_site: bool = False) -> str:
    """A row's name; the layer (the hidden-state site) only when the source has several."""
    base = MONITORS[kind].name if kind in MONITORS else TRACE_SCORES.get(kind, kind)
    return base + (f" (L{layer})" if layer >= 0 and not one_site else "")


def _reads(kind: str) -> str:
    cls = MONITORS.get(kind)
    if cls is None:
        return "policy output"
    return cls.reads or "hidden state"


def _ci(r, nd: int = 2) -> str:
    if r is None or not finite(r.get("auroc")):
        return "--"
    return f"{fmt(r['auroc'], nd)} [{fmt(r.get('auroc_lo'), nd)}, {fmt(r.get('auroc_hi'), nd)}]"


def _delta(r, nd: int = 2) -> str:
    if r is None or not finite(r.get("delta")):
        return "--"
    txt = f"{float(r['delta']):+.{nd}f} [{float(r['delta_lo']):+.{nd}f}, {float(r['delta_hi']):+.{nd}f}]" \
        if finite(r.get("delta_lo")) else f"{float(r['delta']):+.{nd}f}"
    return f"\\textbf{{{txt}}}" if finite(r.get("delta_lo")) and float(r["delta_lo"]) > 0 else txt


def conformal_mean(conf: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """The band's balanced accuracy (flag anywhere, ``bal_acc_any``) per (monitor, layer) at
    ``alpha``, the mean over the folds (seeds); NaN when a fold's is undefined."""
    c = conf[(conf["method"] == "conformal") & ((conf["alpha"] - float(alpha)).abs() < 1e-12)]
    g = c.groupby(["monitor", "layer"], sort=False)["bal_acc_any"]
    return pd.DataFrame({"bal_acc": g.apply(lambda v: float(v.mean()) if np.isfinite(v).all() else np.nan)}).reset_index()


def tab_external(boot: Mapping[str, pd.DataFrame], paired: Mapping[str, pd.DataFrame],
                 conf: Mapping[str, pd.DataFrame], splits: Mapping[str, Mapping], events: pd.DataFrame,
                 title: str, alpha: float, failure_times: bool, benchmark: str | None = None,
                 tasks_note: str = "", label: str = "tab:external") -> str:
    """The external table (module docstring). ``boot``/``paired``/``conf``/``splits``: per protocol
    (seen, unseen) the bootstrap stage's table and paired differences, the conformal stage's table
    and the split; ``events``: the collection's episodes (counts); ``failure_times``: whether the
    source gave failure times (else the step-level column says so)."""
    protos = [p for p in PROTOCOLS if p in boot]
    kinds = monitor_rows(boot)
    one_site = len({layer for _, layer in kinds if layer >= 0}) <= 1
    cm = {p: conformal_mean(conf[p], alpha) for p in protos if p in conf}
    sub = ("Early ROC-AUC", "$\\Delta$ task rate", "$\\Delta$ step index", "bACC")
    heads = " & ".join(f"\\multicolumn{{{len(sub)}}}{{c}}{{{p.capitalize()} tasks}}" for p in protos)
    rules = " ".join(f"\\cmidrule(lr){{{3 + i * len(sub)}-{2 + (i + 1) * len(sub)}}}" for i in range(len(protos)))
    body = [f"& & {heads} & \\\\", rules,
            "Monitor & Reads & " + " & ".join(" & ".join(sub) for _ in protos) + " & Step AUROC ($\\tau$) \\\\",
            "\\midrule"]
    last = None
    for kind, layer in kinds:
        role = MONITORS[kind].role if kind in MONITORS else "trace"
        if last is not None and role != last:
            body.append("\\addlinespace")
        last = role
        cells = []
        for p in protos:
            b = boot[p][(boot[p]["group"] == "episodes")]
            r = row(b, monitor=kind, layer=layer, variant=ACTPROBE)
            pr = paired.get(p)
            d_rate = row(pr, monitor=kind, layer=layer, variant=ACTPROBE, baseline="taskrate") if pr is not None else None
            d_t = row(pr, monitor=kind, layer=layer, variant=ACTPROBE, baseline="stepindex") if pr is not None else None
            ba = row(cm[p], monitor=kind, layer=layer) if p in cm else None
            cells += [_ci(r), _delta(d_rate) if kind != "taskrate" else "", _delta(d_t) if kind != "stepindex" else "",
                      fmt(val(ba, "bal_acc"), 2)]
        if failure_times:
            step = row(boot[protos[0]][boot[protos[0]]["group"] == "episodes"], monitor=kind, layer=layer,
                       variant="failed")
            tail = _ci(step)
        else:
            tail = "no failure time"
        body.append(f"{_name(kind, layer, one_site)} & {_reads(kind)} & " + " & ".join(cells) + f" & {tail} \\\\")
    pub = published(benchmark)
    if pub:
        body.append("\\midrule")
        body.append(f"\\multicolumn{{{2 + len(sub) * len(protos) + 1}}}{{l}}{{\\emph{{Published ({SOURCE}; "
                    f"{tasks_note or 'their task set'}; their splits; no interval)}}}} \\\\")
        for method, (s, u) in pub.items():
            vals = {"seen": s, "unseen": u}
            cells = []
            for p in protos:
                cells += [fmt(vals[p], 3), "", "", ""]
            body.append(f"{method} & {READS.get(method, '--')} & " + " & ".join(cells) + " & \\\\")
    n_eps = int(events["episode_id"].nunique())
    n_fail = int((~events["success"].astype(bool)).sum())
    n_tasks = int(events["task_id"].nunique())
    b0 = boot[protos[0]]
    draws, level, resample = int(b0["draws"].iloc[0]), float(b0["level"].iloc[0]), str(b0["resample"].iloc[0])
    seeds = splits[protos[0]].get("seeds", [])
    held = ""
    if "unseen" in splits:
        held = " (" + "; ".join(f"seed {f['name'].removeprefix('seed')}: tasks "
                                         f"{', '.join(map(str, f.get('heldout_tasks', [])))}"
                                         for f in splits["unseen"]["folds"]) + ")"
    mdd = []
    for p in protos:
        pr = paired.get(p)
        if pr is not None and len(pr):
            m = pr[(pr["variant"] == ACTPROBE) & (pr["baseline"] == "taskrate") & (pr["se"] > 1e-9)]
            if len(m):
                mdd.append(f"{p} {m['mdd80'].min():.2f}--{m['mdd80'].max():.2f}")
    cap = (f"{title}: released rollouts ({n_eps} episodes, {n_fail} failed, {n_tasks} tasks) through this project's "
           f"evaluation, held out (every number on a split's evaluate episodes, never those it was fitted or calibrated "
           f"on). Seen: per seed, per task and outcome 70\\,\\% fit / 15\\,\\% calibrate / 15\\,\\% evaluate; "
           f"unseen: {splits.get('unseen', {}).get('heldout_tasks', '--')} tasks held out per seed{held}, evaluated whole, "
           f"the other tasks' episodes 70\\,\\% fit / 30\\,\\% calibrate. Every number is the mean over seeds "
           f"{', '.join(map(str, seeds))}. Early ROC-AUC: ActProbe's (each episode's maximum score over steps "
           f"$t < \\lceil 0.25\\,L\\rceil$, $L$ its task's longest evaluated episode, clamped to its own length), "
           f"failed against successful episodes. Brackets: {100 * level:.0f}\\,\\% bootstrap intervals of the seed mean "
           f"({draws} draws; {RESAMPLE_WORDS.get(resample, resample)}; one draw serves every seed and monitor). "
           f"$\\Delta$: the monitor minus the task's failure rate in the fit split (a constant per task) and minus "
           f"the step index, on the same draws; bold where the interval lies above 0"
           + (f"; minimum detectable $\\Delta$ against the task rate at 80\\,\\% power: {', '.join(mdd)}" if mdd else "")
           + f". bACC: balanced accuracy of the functional conformal band at $\\alpha = {alpha:g}$ (fitted on the "
           f"calibrate split's successes; a failed episode counts as detected when flagged anywhere in its rollout). "
           f"Step AUROC needs a failure time: "
           + ("the source gives them." if failure_times else "this source gives none, so none is computed.")
           + " The full-episode length is a diagnostic (what a protocol reading whole episodes leaks), not a monitor."
           + (f" Published rows: early-detection ROC-AUC on {tasks_note or 'their task set'}, their own splits, "
              f"not these episodes' partitions." if pub else ""))
    cols = "@{}ll" + "c" * (len(sub) * len(protos)) + "c@{}"
    return table(cap, label, cols, body, size="\\tiny", tabcolsep="2pt")


def time_matched_external(boot: Mapping[str, pd.DataFrame], title: str, outputs: Sequence[str]) -> list:
    """``fig_external_time_matched_<name>``: per protocol a panel of SAFE's time-matched ROC-AUC
    (the seed mean, ``tm0.10`` … ``tm1.00``) against q for every monitor with a defined curve;
    the clocks dashed grey, the task's failure rate thick dark grey with its interval shaded, the
    diagnostic dotted, chance dotted. Returns ``[(panel, [legend labels])]``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from earlywarn.paper.figures import _save, plain_name

    qs = np.asarray(QUANTILES)
    protos = [p for p in PROTOCOLS if p in boot]
    with plt.rc_context({"axes.spines.top": False, "axes.spines.right": False, "font.size": 8}):
        fig, axes = plt.subplots(1, len(protos), figsize=(3.6 * len(protos), 4.2), sharey=True,
                                 constrained_layout=True, squeeze=False)
        drawn = []
        rows = monitor_rows(boot)
        one_site = len({layer for _, layer in rows if layer >= 0}) <= 1
        for ax, p in zip(axes[0], protos):
            b = boot[p][boot[p]["group"] == "episodes"]
            for kind, layer in sorted(rows, key=lambda kl: kl[0] != "taskrate"):   # the task rate underneath
                r = b[(b["monitor"] == kind) & (b["layer"] == layer)].set_index("variant")
                v = np.array([float(r.loc[f"tm{q:.2f}", "auroc"]) if f"tm{q:.2f}" in r.index else np.nan for q in qs])
                if not np.isfinite(v).any():
                    continue
                cls = MONITORS.get(kind)
                role = cls.role if cls is not None else "trace"
                label = plain_name(kind) + (f" (L{layer})" if layer >= 0 and not one_site else "")
                if kind == "taskrate":
                    lo = np.array([float(r.loc[f"tm{q:.2f}", "auroc_lo"]) for q in qs])
                    hi = np.array([float(r.loc[f"tm{q:.2f}", "auroc_hi"]) for q in qs])
                    ax.fill_between(qs, lo, hi, color="#444444", alpha=0.12, lw=0)
                    ax.plot(qs, v, "-", lw=2.4, color="#444444", label=label)
                elif role == "clock":
                    ax.plot(qs, v, "--", lw=1.2, color=cls.color, marker=cls.marker, ms=4, label=label)
                elif role == "diagnostic":
                    ax.plot(qs, v, ":", lw=1.2, color=cls.color, label=label)
                else:
                    ax.plot(qs, v, "-", lw=1.3, color=cls.color if cls is not None else "#3d3d3d",
                            marker=cls.marker if cls is not None else ".", ms=4, label=label)
            ax.axhline(0.5, ls=":", lw=1.0, color="#888888")
            ax.set_xlim(0.05, 1.02)
            ax.set_ylim(0.2, 1.0)
            ax.set_xlabel("time quantile q (scores up to round((T_min - 1) q))", fontsize=7.5)
            ax.grid(axis="y", color="#e6e6e6", lw=0.8)
            ax.set_title(f"{p} tasks (mean over seeds)", fontsize=8.5)
            drawn.append((p, ax.get_legend_handles_labels()[1]))
        axes[0][0].set_ylabel("ROC-AUC, failed vs successful episodes", fontsize=8)
        handles, labels = axes[0][0].get_legend_handles_labels()
        if handles:             # one legend for both panels, below them: the curves stay visible
            fig.legend(handles, labels, loc="outside lower center", ncol=min(4, len(labels)), fontsize=6.5,
                       frameon=False)
        fig.suptitle(f"{title}: time-matched ROC-AUC (SAFE's t_q; task rate shaded: its interval)", fontsize=9)
        _save(fig, outputs)
        plt.close(fig)
    return drawn
