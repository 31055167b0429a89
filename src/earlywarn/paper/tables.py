"""The paper tables (booktabs LaTeX), laid out like the reference study's.

Each function takes the intermediate tables it needs and returns the LaTeX text; the monitors
a table shows are those the metrics hold, in the order of the monitor registry
(:data:`earlywarn.analysis.monitors.MONITORS`), under their registered names. ``shifts`` maps a
shift name to its display label (the rollout stage's shift registry hands it in); a shift it
does not know prints under its own name. :mod:`earlywarn.paper.registry` says which table is
built from which inputs.

Warning tables (``tab_{kind}_warnings``): the *Baseline* rows are the passive evaluation (as
Table layer_performance); the *Replay* rows are the offline (passive) replay of the warning
controller on the same rollouts; the *No-op*, *Abort* and *Hold last* rows come from rollouts run
with an online monitor and that response (the ``online`` stage); without them they print ``--``.
Abort rows are descriptive only: aborting ends the rollout, so its ranking metrics and lead time
are not comparable (flaw 5).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import pandas as pd

from earlywarn.analysis.evaluate import TRACE_SCORES
from earlywarn.analysis.monitors import MONITORS
from earlywarn.paper.latex import finite, first_fold, fmt, interval, main_fold, pct, rate, row, table, val

RESPONSES = (("noop", "No-op"), ("abort", "Abort"), ("hold_last", "Hold last"))
#: above this many layers, layer tables put layers in rows instead of columns
MAX_LAYER_COLUMNS = 6
DISAGREEMENT = "disagreement"


def shift_label(shifts: Mapping[str, str] | None, name: str) -> str:
    """Display label of shift ``name`` (its own name when ``shifts`` does not know it)."""
    return (shifts or {}).get(name, name)


def kinds_in(df: pd.DataFrame | None) -> list[str]:
    """Registered monitor kinds with rows in ``df`` (a metrics/bootstrap/warnings table), in
    registry order."""
    have = set(df["monitor"]) if df is not None and "monitor" in df.columns else set()
    return [k for k in MONITORS if k in have]


def group_header(titles: Sequence[str], first: int, sub: Sequence[str], lead: str = "& ",
                 trail: str = "", open_last: bool = True) -> list[str]:
    """Two header lines: one ``\\multicolumn`` per title over ``len(sub)`` columns starting at
    column ``first``, and their ``\\cmidrule``s (the last one open on the right if ``open_last``)."""
    w = len(sub)
    heads = " & ".join(f"\\multicolumn{{{w}}}{{c}}{{{t}}}" for t in titles)
    rules = ""
    for i in range(len(titles)):
        a = first + w * i
        trim = "l" if open_last and i == len(titles) - 1 else "lr"
        rules += f"\\cmidrule({trim}){{{a}-{a + w - 1}}}"
    return [f"{lead}{heads}{trail} \\\\", rules]


def shards_of(labels: pd.DataFrame, collection: str, shifts: Sequence[str] | None = None) -> list[str]:
    """Trace shards of ``collection`` (optionally only ``shifts``) that the label table names."""
    m = labels[labels["collection"] == collection]
    if shifts is not None:
        m = m[m["shift"].isin(list(shifts))]
    return sorted(set(m["shard"].astype(str)))


def audit_note(audit: Mapping | None) -> str:
    """Caption sentence on the failure times: the detectors' own, or how many a person audited
    (``audit``: {"file", "failed", "ok", "wrong", "exclude"})."""
    if not audit or not audit.get("file"):
        return " Failure times are the detectors' (no label audit file)."
    looked = audit.get("ok", 0) + audit.get("wrong", 0) + audit.get("exclude", 0)
    return (f" Label audit: {looked} of {audit.get('failed', 0) + audit.get('exclude', 0)} failed episodes "
            f"looked at ({audit.get('ok', 0)} confirmed, {audit.get('wrong', 0)} corrected, "
            f"{audit.get('exclude', 0)} excluded).")


def tab_success(labels: pd.DataFrame, collections: Sequence[str], sources: dict,
                shifts: Mapping[str, str] | None = None, audit: Mapping | None = None) -> str:
    """Successful episodes per (collection, shift); shifts in the order of ``shifts``, then any
    other recorded shift by name. ``audit`` (see :func:`audit_note`) says in the caption how
    many failure times a person checked."""
    eps = labels.drop_duplicates("episode_id")
    body = ["Collection & Seed & Condition & Successful episodes & Success rate \\\\", "\\midrule"]
    first = True
    for c in collections:
        e = eps[eps["collection"] == c]
        if not len(e):
            continue
        if not first:
            body.append("\\addlinespace")
        first = False
        seed = ",".join(str(s) for s in sorted(set(e["seed"])))
        present = set(e["shift"])
        order = [s for s in (shifts or {}) if s in present] + sorted(present - set(shifts or {}))
        for i, shift in enumerate(order):
            g = e[e["shift"] == shift]
            k, n = int(g["success"].sum()), len(g)
            body.append(f"{c if i == 0 else ''} & {seed if i == 0 else ''} & {shift_label(shifts, shift)} & "
                        f"{k}/{n} & {rate(k, n)} \\\\")
            sources[f"{c}/{shift}"] = shards_of(labels, c, [shift])
    n_tasks = eps["task_id"].nunique()
    return table(f"Task success per collection and condition ({n_tasks} LIBERO-10 tasks; "
                 "each collection has its own seed and reset range)." + audit_note(audit), "tab:success",
                 "@{}lllcc@{}", body)


def offset_note(cosines: Mapping[int, float] | None, layers: Sequence[int], shift: str,
                shifts: Mapping[str, str] | None = None) -> str:
    """Caption sentence: each layer's cosine of the mean direction with the (fit shift − clean)
    offset of episode means (empty when none is known)."""
    if not cosines or not any(finite(cosines.get(l)) for l in layers):
        return ""
    vals = ", ".join(f"L{l} {fmt(cosines.get(l), 2)}" for l in layers)
    return (f" Cosine of the mean direction with the offset between {shift_label(shifts, shift).lower()} and clean "
            f"episode means: {vals} (near 1: the direction mostly separates the shift from clean).")


def tab_layer_performance(metrics: pd.DataFrame | None, layers: Sequence[int], shift: str, K: int,
                          protocol: str, caption: str | None = None, boot: pd.DataFrame | None = None,
                          label: str = "tab:layer_performance",
                          shifts: Mapping[str, str] | None = None, cosines: Mapping[int, float] | None = None) -> str:
    """AUROC/AUPRC per monitor and layer on failed episodes of ``shift`` (main variant).
    With ``boot`` (bootstrap table) each entry carries its 95% interval; ``cosines`` ({layer:
    cosine of the mean direction with the shift-vs-clean offset}) adds a caption sentence."""
    src = boot if boot is not None else metrics
    where = {"shift": shift, "variant": "failed"}
    if boot is not None:
        where["group"] = "episodes"
    elif "fold" in src.columns:
        where["fold"] = main_fold(src)
    kinds = kinds_in(src)

    def cell(kind, layer, metric):
        r = row(src, monitor=kind, layer=layer, **where)
        if boot is not None:
            return interval(val(r, metric), val(r, f"{metric}_lo"), val(r, f"{metric}_hi"))
        return fmt(val(r, metric))

    def prevalence(layer):
        return fmt(val(row(src, monitor=kinds[0], layer=layer, **where), "prevalence")) if kinds else "--"

    dis = row(src, monitor=DISAGREEMENT, layer=-1, **where)

    def dcell(metric):
        if boot is not None:
            return interval(val(dis, metric), val(dis, f"{metric}_lo"), val(dis, f"{metric}_hi"))
        return fmt(val(dis, metric))

    prev_row = row(src, monitor=kinds[0], layer=layers[0], **where) if layers and kinds else None
    n_fail = val(prev_row, "n_episodes")
    if caption is None:
        caption = (f"Ranking over steps from failed {shift_label(shifts, shift).lower()} episodes "
                   f"(protocol {protocol.replace('_', '-')}; one horizon $K={K}$ for fitting and evaluation; "
                   f"{n_fail if n_fail is not None else '--'} failed episodes). Prevalence is AUPRC's chance level.")
    caption += offset_note(cosines, layers, shift, shifts)
    if len(layers) <= MAX_LAYER_COLUMNS:
        body = ["Monitor & Metric & " + " & ".join(f"Layer {l}" for l in layers) + " \\\\", "\\midrule"]
        for j, kind in enumerate(kinds):
            if j:
                body.append("\\addlinespace")
            for i, metric in enumerate(("auroc", "auprc")):
                name = MONITORS[kind].name if i == 0 else ""
                body.append(f"{name} & {metric.upper()} & " + " & ".join(cell(kind, l, metric) for l in layers) + " \\\\")
        body.append("\\addlinespace")
        body.append("Prevalence & (chance) & " + " & ".join(prevalence(l) for l in layers) + " \\\\")
        body.append("\\midrule")
        for metric in ("auroc", "auprc"):
            body.append(f"{TRACE_SCORES[DISAGREEMENT] if metric == 'auroc' else ''} & {metric.upper()} & "
                        f"\\multicolumn{{{len(layers)}}}{{c}}{{{dcell(metric)}}} \\\\")
        colspec = "@{}ll" + "c" * len(layers) + "@{}"
    else:
        body = group_header([MONITORS[k].short for k in kinds], 2, ("AUROC", "AUPRC"), trail=" &",
                            open_last=False)
        body += ["Layer & " + " & ".join("AUROC & AUPRC" for _ in kinds) + " & Prev. \\\\", "\\midrule"]
        for l in layers:
            cells = " & ".join(f"{cell(k, l, 'auroc')} & {cell(k, l, 'auprc')}" for k in kinds)
            body.append(f"L{l} & {cells} & {prevalence(l)} \\\\")
        body.append("\\midrule")
        half = " & ".join(f"\\multicolumn{{{len(kinds)}}}{{c}}{{{dcell(m)}}}" for m in ("auroc", "auprc"))
        body.append(f"Action disagr. & {half} & \\\\")
        colspec = "@{}l" + "c" * (2 * len(kinds) + 1) + "@{}"
    return table(caption, label, colspec, body, size="\\small" if boot is None else "\\scriptsize",
                 tabcolsep="3pt" if boot is not None else None)


def tab_transfer(metrics: pd.DataFrame, layer: int, fit_shift: str, others: Sequence[str], K: int,
                 shifts: Mapping[str, str] | None = None) -> str:
    """Fit-shift and transfer-shift AUROC/AUPRC of the ``layer`` monitors, failed episodes
    (main) and with successful episodes added (second variant)."""
    fold = main_fold(metrics)
    kinds = kinds_in(metrics)
    ncol = 2 + 2 * len(kinds)
    body = group_header([MONITORS[k].short for k in kinds], 3, ("AUROC", "AUPRC"), lead="& & ")
    body.append("Shift & Prev. & " + " & ".join("AUROC & AUPRC" for _ in kinds) + " \\\\")
    for variant, title in (("failed", "Failed episodes"), ("with_successes", "Failed and successful episodes")):
        body += ["\\midrule", f"\\multicolumn{{{ncol}}}{{@{{}}l}}{{\\emph{{{title}}}}} \\\\"]
        for s in [fit_shift] + [x for x in others if x != fit_shift]:
            name = f"{shift_label(shifts, s)} fit" if s == fit_shift else shift_label(shifts, s)
            rs = [row(metrics, fold=fold, monitor=k, layer=layer, shift=s, variant=variant) for k in kinds]
            prev = fmt(val(rs[-1], "prevalence")) if rs else "--"
            cells = " & ".join(f"{fmt(val(r, 'auroc'))} & {fmt(val(r, 'auprc'))}" for r in rs)
            body.append(f"{name} & {prev} & {cells} \\\\")
    cap = (f"Transfer of the layer-{layer} monitors fitted on {shift_label(shifts, fit_shift).lower()} "
           f"to other shifts without refitting ($K={K}$). A dash marks an undefined metric "
           "(no failed episode, or only one class).")
    return table(cap, "tab:transfer", "@{}l" + "c" * (ncol - 1) + "@{}", body, size="\\footnotesize",
                 tabcolsep="2.6pt")


def tab_clean_warning(warnings: pd.DataFrame, layers: Sequence[int], protocol: str) -> str:
    """Onsets per episode and % of steps under warning on the clean calibration episodes."""
    w = warnings[(warnings["partition"] == "calibrate") & (warnings["shift"] == "clean")]
    w = w[w["fold"] == first_fold(w)]
    kinds = kinds_in(w)
    act = {(r.monitor, r.layer): r.pct_active for r in w.itertuples()}
    finite_act = [v for k, v in act.items() if k[0] in kinds and k[1] in layers and finite(v)]
    best = min(finite_act) if finite_act else None
    body = group_header([MONITORS[k].short for k in kinds], 2, ("Onsets/ep", "Active"))
    body += ["Layer & " + " & ".join("Onsets/ep & Active" for _ in kinds) + " \\\\", "\\midrule"]
    for l in layers:
        cells = []
        for kind in kinds:
            r = row(w, monitor=kind, layer=l)
            a = pct(val(r, "pct_active"))
            if best is not None and finite(val(r, "pct_active")) and float(val(r, "pct_active")) == best:
                a = f"\\textbf{{{a}}}"
            cells += [fmt(val(r, "onsets_per_ep"), 2), a]
        body.append(f"L{l} & " + " & ".join(cells) + " \\\\")
    same = "the threshold uses these same rollouts, so the values are calibration checks" if protocol == "matched_reset" \
        else "the threshold uses these calibration rollouts"
    cap = ("Warnings replayed on clean calibration rollouts. ``Onsets/ep'' counts warning onsets per episode; "
           f"``Active'' gives the percentage of warned steps; {same}.")
    return table(cap, "tab:clean_warning", "@{}l" + "c" * (2 * len(kinds)) + "@{}", body, size="\\footnotesize",
                 tabcolsep="2.7pt")


def tab_warnings(kind: str, metrics: pd.DataFrame, warnings: pd.DataFrame, layers: Sequence[int],
                 shift: str, K: int, window_factor: float, online: pd.DataFrame | None = None,
                 shifts: Mapping[str, str] | None = None) -> str:
    """Response-policy grid of one monitor kind.

    ``online``: the ``online`` stage's table (rows per response, monitor, layer); responses or
    layers without a row print ``--``.
    """
    mf = main_fold(metrics)
    wf = first_fold(warnings)
    body = ["Policy & Layer & AUROC & AUPRC & Lead time & Detected & Onsets/ep & False/ep \\\\"]

    def line(policy, l, auroc, auprc, lead, det, ons, false):
        return (f"{policy} & L{l} & {fmt(auroc)} & {fmt(auprc)} & {fmt(lead, 0)} & "
                f"{pct(None if det is None else (100 * det if finite(det) else None), 0)}"
                f" & {fmt(ons, 2)} & {fmt(false, 2)} \\\\")

    body.append("\\midrule")
    for i, l in enumerate(layers):
        r = row(metrics, fold=mf, monitor=kind, layer=l, shift=shift, variant="failed")
        body.append(line("Baseline" if i == 0 else "", l, val(r, "auroc"), val(r, "auprc"), None, None, None, None))
    body.append("\\midrule")
    for i, l in enumerate(layers):
        r = row(metrics, fold=mf, monitor=kind, layer=l, shift=shift, variant="failed")
        w = row(warnings, fold=wf, monitor=kind, layer=l, partition="evaluate", shift=shift)
        body.append(line("Replay (passive)" if i == 0 else "", l, val(r, "auroc"), val(r, "auprc"),
                         val(w, "lead_mean"), val(w, "detected"), val(w, "onsets_per_ep"), val(w, "false_per_ep")))
    for resp, name in RESPONSES:
        body.append("\\midrule")
        for i, l in enumerate(layers):
            o = row(online, response=resp, monitor=kind, layer=int(l)) if online is not None and len(online) else None
            label = (name + ("$^\\dagger$" if resp == "abort" else "")) if i == 0 else ""
            body.append(line(label, l, val(o, "auroc"), val(o, "auprc"), val(o, "lead_mean"),
                             val(o, "detected"), val(o, "onsets_per_ep"), val(o, "false_per_ep")))
    W = window_factor * K
    cap = (f"{MONITORS[kind].title} warnings under {shift_label(shifts, shift).lower()} ($K={K}$). Baseline: passive "
           f"ranking on failed episodes. Replay: the controller replayed offline on the same rollouts. Lead time: mean "
           f"$\\tau-t$ of the first onset inside $[\\tau-{W:g},\\tau]$ over detected failed episodes (``Detected''); "
           f"onsets outside that window are false alarms (``False/ep''). No-op/Abort/Hold-last rows need online "
           f"rollouts; a dash marks a missing value. $^\\dagger$Abort metrics are descriptive only.")
    return table(cap, f"tab:{kind}_warnings", "@{}llcccccc@{}", body, size="\\scriptsize", tabcolsep="3.2pt")


def tab_k_sweep(metrics_by_k: Mapping[int, pd.DataFrame], layer: int, shift: str, protocol: str,
                main_k: int, shifts: Mapping[str, str] | None = None) -> str:
    """Sensitivity to the horizon: one row per K (fit and evaluation both at that K), the
    ``layer`` monitors and action disagreement on failed ``shift`` episodes."""
    kinds = kinds_in(next(iter(metrics_by_k.values()))) if metrics_by_k else []
    titles = [MONITORS[k].short for k in kinds] + ["Action disagr."]
    body = group_header(titles, 3, ("AUROC", "AUPRC"), lead="& & ")
    body += ["$K$ & Prev. & " + " & ".join("AUROC & AUPRC" for _ in titles) + " \\\\", "\\midrule"]
    for k in sorted(metrics_by_k):
        m = metrics_by_k[k]
        w = dict(fold=main_fold(m), shift=shift, variant="failed")
        rs = [row(m, monitor=kind, layer=layer, **w) for kind in kinds] + [row(m, monitor=DISAGREEMENT, layer=-1, **w)]
        name = f"\\textbf{{{k}}}" if k == main_k else str(k)
        prev = fmt(val(rs[-2], "prevalence")) if kinds else "--"
        cells = " & ".join(f"{fmt(val(r, 'auroc'))} & {fmt(val(r, 'auprc'))}" for r in rs)
        body.append(f"{name} & {prev} & {cells} \\\\")
    cap = (f"Sensitivity to the horizon $K$ (protocol {protocol.replace('_', '-')}; layer {layer}; failed "
           f"{shift_label(shifts, shift).lower()} episodes). Each row labels, fits and evaluates with the same $K$; "
           f"bold: the study's fixed $K={main_k}$. Prevalence is AUPRC's chance level.")
    return table(cap, "tab:k_sweep", "@{}l" + "c" * (1 + 2 * len(titles)) + "@{}", body, size="\\footnotesize",
                 tabcolsep="2.6pt")
