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

import numpy as np
import pandas as pd

from earlywarn.analysis.evaluate import TRACE_SCORES
from earlywarn.analysis.monitors import MONITORS, supervision, sweep_kinds
from earlywarn.analysis.online import RESPONSES
from earlywarn.paper.latex import finite, first_fold, fmt, interval, main_fold, pct, rate, row, table, val

#: above this many layers, layer tables put layers in rows instead of columns
MAX_LAYER_COLUMNS = 6
DISAGREEMENT = "disagreement"


def shift_label(shifts: Mapping[str, str] | None, name: str) -> str:
    """Display label of shift ``name`` (its own name when ``shifts`` does not know it)."""
    return (shifts or {}).get(name, name)


def kinds_in(df: pd.DataFrame | None, sweep_only: bool = True) -> list[str]:
    """Registered monitor kinds with rows in ``df`` (a metrics/bootstrap/warnings table), in
    registry order; by default only those fitted at every layer (the layer tables' monitors;
    the baselines, fitted at one layer or on observations, have :func:`tab_baselines`)."""
    have = set(df["monitor"]) if df is not None and "monitor" in df.columns else set()
    kinds = [k for k in MONITORS if k in have]
    return sweep_kinds(kinds) if sweep_only else kinds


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
    """Caption sentence on the failure times: the detectors' own, or how many a person reviewed
    (``audit``: :func:`earlywarn.analysis.audit.audit_figures` plus ``file``)."""
    if not audit or not audit.get("file"):
        return " Failure times are the detectors' (no label audit file)."
    return (f" Label audit: {audit.get('reviewed_failed', 0)} failed and {audit.get('reviewed_success', 0)} "
            f"successful episodes reviewed ({audit.get('right', 0)} failure events right, {audit.get('wrong', 0)} "
            f"corrected, {audit.get('not_failure', 0)} not failures and left out).")


def scenes_label(col: Mapping | None) -> str:
    """``benchmark 0--19`` (init states) or ``fresh 2000--2019`` (placement seeds) of a collection."""
    if not col:
        return "--"
    lo, hi = (int(x) for x in col["resets"])
    return f"{col.get('placement', 'benchmark')} {lo}--{hi - 1}"


def _shift_order(present, shifts: Mapping[str, str] | None) -> list[str]:
    return [s for s in (shifts or {}) if s in present] + sorted(set(present) - set(shifts or {}))


def events_shards(events: pd.DataFrame, collection: str | None = None, shifts: Sequence[str] | None = None) -> list[str]:
    """Trace shards of an events table (optionally one collection and some shifts)."""
    e = events if collection is None else events[events["collection"] == collection]
    if shifts is not None:
        e = e[e["shift"].isin(list(shifts))]
    return sorted(set(e["shard_path"].astype(str)))


def tab_success(events: pd.DataFrame, collections: Sequence[str], sources: dict,
                shifts: Mapping[str, str] | None = None, audit: Mapping | None = None,
                specs: Mapping[str, Mapping] | None = None) -> str:
    """Successful episodes per (collection, shift) of the events tables (episodes an audit
    called ``not_failure`` left out); shifts in the order of ``shifts``, then any other recorded
    shift by name. ``audit`` (see :func:`audit_note`) says in the caption how many episodes a
    person reviewed; ``specs`` (the config's collections) gives each collection's scenes:
    benchmark init states, or fresh placements no demonstration used."""
    eps = events[~events["excluded"].astype(bool)] if "excluded" in events.columns else events
    body = ["Collection & Seed & Scenes & Condition & Successful episodes & Success rate \\\\", "\\midrule"]
    first = True
    for c in collections:
        e = eps[eps["collection"] == c]
        if not len(e):
            continue
        if not first:
            body.append("\\addlinespace")
        first = False
        seed = ",".join(str(s) for s in sorted(set(e["seed"])))
        for i, shift in enumerate(_shift_order(set(e["shift"]), shifts)):
            g = e[e["shift"] == shift]
            k, n = int(g["success"].sum()), len(g)
            scenes = scenes_label((specs or {}).get(c)) if i == 0 else ""
            body.append(f"{c if i == 0 else ''} & {seed if i == 0 else ''} & {scenes} & {shift_label(shifts, shift)} & "
                        f"{k}/{n} & {rate(k, n)} \\\\")
            sources[f"{c}/{shift}"] = events_shards(events, c, [shift])
    n_tasks = eps["task_id"].nunique()
    fresh = any((specs or {}).get(c, {}).get("placement") == "fresh" for c in collections)
    note = (" Scenes: LIBERO benchmark init states, or fresh placements drawn by LIBERO's sampler from those "
            "placement seeds (no demonstration used them).") if fresh else " Scenes: LIBERO benchmark init states."
    return table(f"Task success per collection and condition ({n_tasks} LIBERO-10 tasks; "
                 "each collection has its own seed and reset range)." + note + audit_note(audit), "tab:success",
                 "@{}llllcc@{}", body)


def _per_episode(events: pd.DataFrame, kind: str, recovered_only: bool = False) -> pd.Series:
    """Number of events of ``kind`` in each episode of ``events`` (from its JSON)."""
    import json

    return events["events"].map(lambda js: sum(ev["kind"] == kind and (ev.get("recovered") or not recovered_only)
                                               for ev in json.loads(js or "[]")))


def detector_rows(events: pd.DataFrame, params, tau: str) -> pd.DataFrame:
    """One row per group of ``events`` (the caller groups): episodes, failures, events per
    successful / failed episode by kind, the failure kinds, τ's distribution, the share of
    (non-timeout) failures whose τ is within 5 steps of the earliest step its detector can
    fire, and the audit's figures."""
    from earlywarn.analysis.audit import audit_figures
    from earlywarn.analysis.detectors import EVENT_KINDS, TIMEOUT, earliest_tau

    e = events[~events["excluded"].astype(bool)] if "excluded" in events.columns else events
    succ = e["success"].astype(bool)
    f = e[~succ]
    out = {"episodes": len(e), "successes": int(succ.sum()), "failed": len(f)}
    for kind in ("pause", "drop", "wrong_object"):
        n = _per_episode(e, kind)
        out[f"{kind}_per_success"] = float(n[succ].mean()) if succ.any() else float("nan")
        out[f"{kind}_per_failure"] = float(n[~succ].mean()) if (~succ).any() else float("nan")
    for kind in EVENT_KINDS + (TIMEOUT,):
        out[f"kind_{kind}"] = int((f["failure_kind"] == kind).sum())
    tau_ = pd.to_numeric(f["failure_t"], errors="coerce").dropna()
    out["tau_median"] = float(tau_.median()) if len(tau_) else float("nan")
    out["tau_q1"] = float(tau_.quantile(0.25)) if len(tau_) else float("nan")
    out["tau_q3"] = float(tau_.quantile(0.75)) if len(tau_) else float("nan")
    ev = f[f["failure_kind"] != TIMEOUT]
    early = [float(t) <= earliest_tau(k, tau, params) + 5 for k, t in zip(ev["failure_kind"], ev["failure_t"])
             if not pd.isna(t)]
    out["early_share"] = float(np.mean(early)) if early else float("nan")
    out.update(audit_figures(events))
    return out


def tab_detectors(events: pd.DataFrame, params, tau: str, sources: dict,
                  shifts: Mapping[str, str] | None = None, audit_file: str | None = None) -> str:
    """How the detectors behave, per task and condition (every collection together), with a
    row per task over all conditions and one over everything (:func:`detector_rows`)."""
    head = ("Task & Condition & Ep. & Fail. & Pauses S/F & Drops S/F & Wrong S/F & "
            "Drop/wrong/stall/timeout & $\\tau$ median [IQR] & Early & Reviewed F/S & Precision & $|\\Delta\\tau|$ \\\\")
    body = [head, "\\midrule"]

    def line(task, cond, r):
        def ps(k):
            return f"{fmt(r[k + '_per_success'], 2)}/{fmt(r[k + '_per_failure'], 2)}"
        kinds = "/".join(str(r[f"kind_{k}"]) for k in ("drop", "wrong_object", "goal_drift", "timeout"))
        taus = (f"{fmt(r['tau_median'], 0)} [{fmt(r['tau_q1'], 0)}, {fmt(r['tau_q3'], 0)}]"
                if finite(r["tau_median"]) else "--")
        early = pct(100 * r["early_share"], 0) if finite(r["early_share"]) else "--"
        rev = f"{r['reviewed_failed']}/{r['reviewed_success']}"
        prec = pct(100 * r["precision"], 0) if finite(r["precision"]) else "--"
        return (f"{task} & {cond} & {r['episodes']} & {r['failed']} & {ps('pause')} & {ps('drop')} & "
                f"{ps('wrong_object')} & {kinds} & {taus} & {early} & {rev} & {prec} & "
                f"{fmt(r['median_abs_timing_error'], 1)} \\\\")

    first = True
    for task in sorted(set(events["task_id"].astype(int))):
        te = events[events["task_id"].astype(int) == task]
        if not first:
            body.append("\\addlinespace")
        first = False
        for i, shift in enumerate(_shift_order(set(te["shift"]), shifts)):
            body.append(line(task if i == 0 else "", shift_label(shifts, shift),
                             detector_rows(te[te["shift"] == shift], params, tau)))
        body.append(line("", "\\emph{all}", detector_rows(te, params, tau)))
        sources[f"task {task}"] = events_shards(te)
    body += ["\\midrule", line("all", "all", detector_rows(events, params, tau))]
    w = int(params.window)
    cap = (f"Failure detectors per task and condition, every collection together (Ep.: episodes, Fail.: failed). "
           f"Pauses: {w} or more steps without progress that the episode recovered from; drops and wrong grasps "
           f"counted whether recovered or not; S/F: per successful / failed episode. Failure kinds of the failed "
           f"episodes (stall: no progress for the rest of the episode, at least {w} steps). $\\tau$ = the failure's "
           f"{'onset' if tau == 'onset' else 'confirmation'} (labels.tau). Early: share of the non-timeout failures "
           f"whose $\\tau$ lies within 5 steps of the earliest step its detector can fire. Reviewed: episodes a "
           f"person looked at; precision: share of the reviewed failed episodes whose failure event was right; "
           f"$|\\Delta\\tau|$: median distance (steps) between the detected onset and the one the reviewer saw.")
    if not audit_file:
        cap += " No audit file: nothing reviewed."
    return table(cap, "tab:detectors", "@{}llrrcccccrccr@{}", body, size="\\scriptsize")


#: columns of paper_outputs/episodes.csv
EPISODE_CSV_COLUMNS = ["collection", "shift", "task", "scene", "seed", "success", "failure_kind", "tau_onset",
                       "tau_confirm", "n_steps", "audit"]


def episodes_csv(events: pd.DataFrame, sources: dict) -> str:
    """One line per episode of the events tables (:data:`EPISODE_CSV_COLUMNS`): anyone can
    recount a table from it. ``audit`` is the reviewer's verdict (empty: not reviewed;
    ``not_failure``: left out of every table)."""
    e = events.rename(columns={"task_id": "task", "reset_id": "scene"})
    e = e.sort_values(["collection", "shift", "task", "scene"], kind="stable")
    out = e[EPISODE_CSV_COLUMNS].copy()
    out["success"] = out["success"].astype(bool).map({True: "true", False: "false"})
    for c in ("tau_onset", "tau_confirm"):
        out[c] = out[c].astype("Int64")
    sources["all rows"] = events_shards(events)
    return out.to_csv(index=False, na_rep="", lineterminator="\n")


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


def tab_clean_warning(warnings: pd.DataFrame, layers: Sequence[int], protocol: str,
                      online: pd.DataFrame | None = None) -> str:
    """Onsets per episode and % of steps under warning on the clean calibration episodes
    (replayed), and on clean no-op rollouts that ran the controller live (``online``: the
    online stage's rows with response noop and shift clean; a row per layer that ran)."""
    w = warnings[(warnings["partition"] == "calibrate") & (warnings["shift"] == "clean")]
    w = w[w["fold"] == first_fold(w)]
    kinds = kinds_in(w)
    live = None
    if online is not None and len(online) and "shift" in online.columns:
        live = online[(online["response"] == "noop") & (online["shift"] == "clean")]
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
    live_layers = sorted(set(live["layer"])) if live is not None and len(live) else []
    if live_layers:
        body.append("\\midrule")
        for i, l in enumerate(live_layers):
            cells = []
            for kind in kinds:
                r = row(live, monitor=kind, layer=int(l))
                cells += [fmt(val(r, "onsets_per_ep"), 2), pct(val(r, "pct_active"))]
            body.append(f"No-op L{l} & " + " & ".join(cells) + " \\\\")
    same = "the threshold uses these same rollouts, so the values are calibration checks" if protocol == "matched_reset" \
        else "the threshold uses these calibration rollouts"
    cap = ("Warnings replayed on clean calibration rollouts. ``Onsets/ep'' counts warning onsets per episode; "
           f"``Active'' gives the percentage of warned steps; {same}.")
    if live_layers:
        cap += (" No-op rows: clean rollouts that ran the controller live with the no-op response (zero arm "
                "motion, gripper unchanged) on scenes and seeds of their own; a dash: that monitor did not run live.")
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
    if online is not None and len(online) and "shift" in online.columns:
        online = online[online["shift"] == shift]         # the clean no-op rows are tab_clean_warning's
    for resp, name in ((r, n) for r, n in RESPONSES.items() if r != "none"):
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


def tab_baselines(boot: pd.DataFrame, layers: Sequence[int], shift: str, K: int, spec: Mapping[str, str],
                  level: float, draws: int, shifts: Mapping[str, str] | None = None,
                  running_max: Sequence[str] = ()) -> str:
    """Every monitor and baseline held out, on failed ``shift`` episodes: step-level AUROC and
    AUPRC (labelled steps of failed episodes, the main variant) and the episode-level ROC-AUC
    (failed vs successful episodes, each scored by its maximum step score up to τ), each with
    its episode-bootstrap interval from ``boot`` (the bootstrap table, ``group = "episodes"``).

    Rows: every registered layer monitor at each layer of ``layers`` (those of
    ``baselines.layers``), then the observation monitors, then the trace scores (action
    disagreement). ``Reads`` says what a row's monitor reads, ``Learns from`` its supervision;
    ``running_max`` names the monitors whose score column is a max-so-far (a caption note).
    """
    src = boot[boot["group"] == "episodes"] if "group" in boot.columns else boot
    present = kinds_in(src, sweep_only=False)

    def cells(kind, layer):
        out = []
        for variant, metric in (("failed", "auroc"), ("failed", "auprc"), ("episode", "auroc")):
            r = row(src, monitor=kind, layer=layer, shift=shift, variant=variant)
            out.append(interval(val(r, metric), val(r, f"{metric}_lo"), val(r, f"{metric}_hi")))
        return " & ".join(out)

    body = ["Monitor & Reads & Learns from & AUROC & AUPRC & Episode ROC-AUC \\\\", "\\midrule"]
    for j, l in enumerate(layers):
        if j:
            body.append("\\addlinespace")
        for kind in present:
            cls = MONITORS[kind]
            if cls.source == "layer":
                body.append(f"{cls.name} & layer {l} & {supervision(cls)} & {cells(kind, l)} \\\\")
    obs = [k for k in present if MONITORS[k].source != "layer"]
    dis = DISAGREEMENT in set(src["monitor"])
    if obs or dis:
        body.append("\\midrule")
    for kind in obs:
        cls = MONITORS[kind]
        body.append(f"{cls.name} & {cls.reads} & {supervision(cls)} & {cells(kind, -1)} \\\\")
    if dis:
        body.append(f"{TRACE_SCORES[DISAGREEMENT]} & policy samples & none & {cells(DISAGREEMENT, -1)} \\\\")
    first = row(src, shift=shift, variant="failed")
    ep = row(src, shift=shift, variant="episode")
    n_fail, n_eps = val(first, "n_episodes"), val(ep, "n_episodes")
    cap = (f"Every monitor and baseline held out on {shift_label(shifts, shift).lower()} episodes: fit on collection "
           f"{spec['fit']}, evaluation on {spec['evaluate']} (disjoint resets and seeds; $K={K}$). AUROC and "
           f"AUPRC rank the labelled steps of the {n_fail if n_fail is not None else '--'} failed episodes; the "
           f"episode-level ROC-AUC ranks all {n_eps if n_eps is not None else '--'} episodes (failed vs successful), "
           "each scored by its highest step score up to $\\tau$ (never after it). ``Learns from'': the $\\tau$ "
           "window (labelled steps), the episode outcome with steps up to $\\tau$, or the outcome only (every step, "
           "no $\\tau$).")
    if running_max:
        cap += (f" {', '.join(running_max)} {'is' if len(running_max) == 1 else 'are'} scored max-so-far, which "
                "can only rise within an episode and so favours late steps in step-level AUROC.")
    cap += (" Brackets: "
           f"{100 * level:.0f}\\% episode-bootstrap intervals ({draws} draws); a dash marks an undefined value.")
    return table(cap, "tab:baselines", "@{}lllccc@{}", body, size="\\scriptsize", tabcolsep="3pt")


def _c_cell(c) -> str:
    """The band's multiplier c_α: ``$\\infty$`` when too few calibration episodes, ``--`` if undefined."""
    try:
        if float(c) == float("inf"):
            return "$\\infty$"
    except (TypeError, ValueError):
        pass
    return fmt(c, 2)


def tab_conformal(conformal: pd.DataFrame, layer: int, fit_shift: str, K: int, spec: Mapping[str, str],
                  shifts: Mapping[str, str] | None = None) -> str:
    """The functional conformal band (one row per α) beside the percentile controller, per
    monitor of ``layer`` (and action disagreement when defined), on held-out evaluation episodes
    of the fit shift and of clean (``conformal``: the conformal stage's table; first fold)."""
    conf = conformal[conformal["fold"] == first_fold(conformal)]
    kinds = kinds_in(conf)
    mons = [(k, layer, MONITORS[k].name) for k in kinds]
    dis = conf[(conf["monitor"] == DISAGREEMENT) & (conf["layer"] == -1)]
    if len(dis) and dis["tpr"].notna().any():
        mons.append((DISAGREEMENT, -1, TRACE_SCORES[DISAGREEMENT]))
    alphas = sorted(set(conf.loc[conf["method"] == "conformal", "alpha"].dropna()))
    pcts = conf.loc[conf["method"] == "percentile", "percentile"].dropna()
    p = float(pcts.iloc[0]) if len(pcts) else 95.0
    present = list(dict.fromkeys(s for s in (fit_shift, "clean") if s in set(conf["shift"])))
    ncol = 8
    body = ["Monitor & Rule & $c_\\alpha$ & TPR & TNR & Bal.\\ acc. & Det.\\ time & Early \\\\"]
    for shift in present:
        r0 = row(conf, shift=shift)
        body += ["\\midrule", f"\\multicolumn{{{ncol}}}{{@{{}}l}}{{\\emph{{{shift_label(shifts, shift)}: "
                              f"{int(val(r0, 'n_failed') or 0)} failed, {int(val(r0, 'n_success') or 0)} successful "
                              f"episodes}}}} \\\\"]
        for j, (kind, l, name) in enumerate(mons):
            if j:
                body.append("\\addlinespace")
            rules = [("percentile", None, f"P{p:g} controller")] + [("conformal", a, f"Band $\\alpha={a:g}$")
                                                                     for a in alphas]
            for i, (method, a, label) in enumerate(rules):
                where = dict(monitor=kind, layer=l, shift=shift, method=method)
                sub = conf
                if a is not None:
                    sub = conf[(conf["alpha"] - a).abs() < 1e-12]
                r = row(sub, **where)
                cval = "--" if method == "percentile" else _c_cell(val(r, "c"))
                body.append(f"{name if i == 0 else ''} & {label} & {cval} & {fmt(val(r, 'tpr'), 2)} & "
                            f"{fmt(val(r, 'tnr'), 2)} & {fmt(val(r, 'bal_acc'), 2)} & "
                            f"{fmt(val(r, 'det_time'), 2)} & {fmt(val(r, 'early'), 2)} \\\\")
    r0 = row(conf, method="conformal")
    n_calib, n_fit, n_cal = (int(val(r0, k) or 0) for k in ("n_calibration", "n_fit", "n_cal"))
    W = val(r0, "window")
    W = f"{float(W):g}" if finite(W) else "--"
    cap = (f"Functional conformal warning band beside the P{p:g} controller (layer {layer}, $K={K}$; fit on "
           f"collection {spec['fit']}, calibration on the clean episodes of {spec['calibrate']}, evaluation on "
           f"{spec['evaluate']}: disjoint episodes, resets and seeds). Band $\\mu(t)+c_\\alpha\\sigma(t)$: $\\mu$, "
           f"$\\sigma$ from {n_fit} of the {n_calib} successful calibration episodes, $c_\\alpha$ the "
           f"$\\lceil (n+1)(1-\\alpha)\\rceil$-th smallest of the other $n={n_cal}$ episodes' largest standardised "
           f"score (split functional conformal, as in SAFE and FAIL-Detect); $\\infty$: $n$ is too small for that "
           f"$\\alpha$, the band never fires. The controller's threshold is the P{p:g} of all clean calibration "
           f"steps. TPR: failed episodes flagged at a step $t\\le\\tau$ (the band: first crossing; the controller: "
           f"first warning onset); TNR: successful episodes never flagged; Bal.\\ acc.: their mean; Det.\\ time: "
           f"mean $t_1/\\tau$ over detected episodes; Early: failed episodes first flagged before $\\tau-{W}$ "
           f"(false alarms in the warning tables). A new success exchangeable with the calibration ones is "
           f"flagged with probability at most $\\alpha$; the clean rows check this.")
    return table(cap, "tab:conformal", "@{}llcccccc@{}", body, size="\\scriptsize", tabcolsep="3pt")
