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
#: what every caption names (a test reads them all): the fit / evaluation split, and the interval
SPLIT_WORDS = ("In-sample", "Held out", "No monitor is fitted")
INTERVAL_WORDS = ("bootstrap intervals", "No intervals")


def split_note(protocol: str, spec: Mapping[str, str] | None) -> str:
    """The caption sentence naming where the monitors were fitted and evaluated: in-sample
    (matched resets: the same episodes) or held out (and how)."""
    if not spec:
        return f"Protocol {protocol.replace('_', '-')}."
    if protocol == "matched_reset" or spec.get("fit") == spec.get("evaluate") and protocol not in ("seen", "unseen"):
        return (f"In-sample: fitted and evaluated on the same episodes of collection {spec['evaluate']} (matched "
                "resets), not a held-out estimate.")
    if protocol == "task_holdout":
        return (f"Held out by task: each task's episodes of {spec['evaluate']} scored by monitors fitted on the "
                f"other tasks of {spec['fit']}.")
    if protocol in ("seen", "unseen"):
        return f"Held out: the {protocol}-task protocol's evaluate split of {spec['evaluate']}."
    cal = f", calibrated on the clean episodes of {spec['calibrate']}" if spec.get("calibrate") else ""
    return f"Held out: fitted on {spec['fit']}{cal}, evaluated on {spec['evaluate']} (disjoint seeds and scenes)."


def interval_note(level: float, draws: int, resample: str) -> str:
    """The caption sentence naming the interval: its level, draws and what a draw resamples."""
    from earlywarn.analysis.bootstrap import BESIDE, RESAMPLE_WORDS

    alt = BESIDE.get(resample)
    return (f"Brackets: {100 * level:.0f}\\,\\% bootstrap intervals ({draws} draws; "
            f"{RESAMPLE_WORDS.get(resample, resample)}" + (f"; the {alt}-resampled interval is in the data files"
                                                           if alt else "") + ").")


NO_INTERVALS = "No intervals: point estimates."


def shift_label(shifts: Mapping[str, str] | None, name: str) -> str:
    """Display label of shift ``name`` (its own name when ``shifts`` does not know it)."""
    return (shifts or {}).get(name, name)


#: what a condition's label adds when its shift is drawn once per episode (resample: episode)
PERSISTENT = " (persistent: one draw per episode)"


def condition_label(shifts: Mapping[str, str] | None, name: str, col: Mapping | None = None,
                    resample: str = "step") -> str:
    """:func:`shift_label` of a collection's shift, marked persistent when the collection's
    ``resample`` (else ``resample``, the config's shift.resample) is ``episode`` and the shift is
    not clean: a persistent occluder is another condition than the per-step one."""
    lab = shift_label(shifts, name)
    if name != "clean" and str((col or {}).get("resample", resample)) == "episode":
        lab += PERSISTENT
    return lab


def persistent_shifts(shifts: Mapping[str, str] | None, col: Mapping | None, resample: str = "step") -> dict:
    """``shifts`` with every shifted label of collection ``col`` marked as :func:`condition_label` does."""
    return {k: condition_label(shifts, k, col, resample) for k in (shifts or {})}


def kinds_in(df: pd.DataFrame | None, sweep_only: bool = True) -> list[str]:
    """Registered monitor kinds with rows in ``df`` (a metrics/bootstrap/warnings table), in
    registry order; by default only those fitted at every layer (the layer tables' monitors;
    the baselines, fitted at one layer or on observations, have :func:`tab_baselines`)."""
    have = set(df["monitor"]) if df is not None and "monitor" in df.columns else set()
    kinds = [k for k in MONITORS if k in have]
    return sweep_kinds(kinds) if sweep_only else kinds


def clock_kinds(df: pd.DataFrame | None) -> list[str]:
    """The clock baselines (role ``clock``: the step index, the task x time prior) with rows in
    ``df``, in registry order: the reference every ranking table sets its monitors beside."""
    return [k for k in kinds_in(df, sweep_only=False) if MONITORS[k].role == "clock"]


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
                specs: Mapping[str, Mapping] | None = None, resample: str = "step") -> str:
    """Successful episodes per (collection, shift) of the events tables (episodes an audit
    called ``not_failure`` left out); shifts in the order of ``shifts``, then any other recorded
    shift by name. ``audit`` (see :func:`audit_note`) says in the caption how many episodes a
    person reviewed; ``specs`` (the config's collections) gives each collection's scenes:
    benchmark init states, or fresh placements no demonstration used, and its shift redraw (a
    collection drawn once per episode, its own ``resample`` or ``resample`` = shift.resample,
    is labelled persistent: :func:`condition_label`)."""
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
            cond = condition_label(shifts, shift, (specs or {}).get(c), resample)
            body.append(f"{c if i == 0 else ''} & {seed if i == 0 else ''} & {scenes} & {cond} & "
                        f"{k}/{n} & {rate(k, n)} \\\\")
            sources[f"{c}/{shift}"] = events_shards(events, c, [shift])
    n_tasks = eps["task_id"].nunique()
    fresh = any((specs or {}).get(c, {}).get("placement") == "fresh" for c in collections)
    note = (" Scenes: LIBERO benchmark init states, or fresh placements drawn by LIBERO's sampler from those "
            "placement seeds (no demonstration used them).") if fresh else " Scenes: LIBERO benchmark init states."
    return table(f"Task success per collection and condition ({n_tasks} LIBERO-10 tasks; "
                 "each collection has its own seed and reset range)." + note + audit_note(audit)
                 + " No monitor is fitted here (counts of the rollouts themselves); no intervals.", "tab:success",
                 "@{}llllcc@{}", body)


def _per_episode(events: pd.DataFrame, kind: str, recovered_only: bool = False) -> pd.Series:
    """Number of events of ``kind`` in each episode of ``events`` (from its JSON)."""
    import json

    return events["events"].map(lambda js: sum(ev["kind"] == kind and (ev.get("recovered") or not recovered_only)
                                               for ev in json.loads(js or "[]")))


def detector_rows(events: pd.DataFrame, params, tau: str) -> pd.DataFrame:
    """One row per group of ``events`` (the caller groups): episodes, failures, events per
    successful / failed episode by kind, the failure kinds, τ's distribution, the share of
    failures whose τ is within 5 steps of the earliest step its detector can
    fire (a timeout's confirmation, always the last step, aside), and the audit's figures."""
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
    early = [float(t) <= earliest_tau(k, tau, params) + 5 for k, t in zip(f["failure_kind"], f["failure_t"])
             if not pd.isna(t) and earliest_tau(k, tau, params) is not None]
    out["early_share"] = float(np.mean(early)) if early else float("nan")
    out.update(audit_figures(events))
    return out


def tab_detectors(events: pd.DataFrame, params, tau: str, sources: dict,
                  shifts: Mapping[str, str] | None = None, audit_file: str | None = None) -> str:
    """How the detectors behave, per task and condition (every collection together), with a
    row per task over all conditions and one over everything (:func:`detector_rows`)."""
    head = ("Task & Condition & Ep. & Fail. & Pauses S/F & Drops S/F & Wrong S/F & "
            "Drop/wrong/stall/timeout (\\%) & $\\tau$ median [IQR] & Early & Reviewed F/S & Precision & $|\\Delta\\tau|$ \\\\")
    body = [head, "\\midrule"]

    def line(task, cond, r):
        def ps(k):
            return f"{fmt(r[k + '_per_success'], 2)}/{fmt(r[k + '_per_failure'], 2)}"
        kinds = ("/".join(f"{100 * r[f'kind_{k}'] / r['failed']:.0f}" for k in ("drop", "wrong_object", "goal_drift", "timeout"))
                 if r["failed"] else "--")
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
    overall = detector_rows(events, params, tau)
    body += ["\\midrule", line("all", "all", overall)]
    w = int(params.window)
    cap = (f"Failure detectors per task and condition, every collection together (Ep.: episodes, Fail.: failed). "
           f"Pauses: {w} or more steps without progress that the episode recovered from; drops and wrong grasps "
           f"counted whether recovered or not; S/F: per successful / failed episode. Failure kinds: share (\\%) of the "
           f"failed episodes whose failure is a drop, a wrong grasp, a stall (no progress for the rest of the "
           f"episode, at least {w} steps) or the timeout. $\\tau$ = the failure's "
           f"{'onset' if tau == 'onset' else 'confirmation'} (labels.tau). Early: share of the failures whose $\\tau$ "
           f"lies within 5 steps of the earliest step its detector can fire (a timeout counted by its onset; "
           f"with labels.tau = confirm, whose timeouts are confirmed at the last step, aside). Reviewed: episodes a "
           f"person looked at; precision: share of the reviewed failed episodes whose failure event was right; "
           f"$|\\Delta\\tau|$: median distance (steps) between the detected onset and the one the reviewer saw."
           " No monitor is fitted here (the label stage's detectors); no intervals.")
    if not audit_file:
        cap += " No audit file: nothing reviewed."
    else:
        stale = overall["stale"]
        if stale:
            cap += (f" {stale} verdict{'s' if stale != 1 else ''} of the audit file "
                    f"{'were' if stale != 1 else 'was'} given on another detected onset and "
                    f"{'are' if stale != 1 else 'is'} counted nowhere (stale: to review again).")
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
                          shifts: Mapping[str, str] | None = None, cosines: Mapping[int, float] | None = None,
                          spec: Mapping[str, str] | None = None) -> str:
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
    clocks = clock_kinds(src)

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
                   f"{n_fail if n_fail is not None else '--'} failed episodes). {split_note(protocol, spec)} "
                   f"Prevalence is AUPRC's chance level. {NO_INTERVALS}")
    if clocks:
        caption += (" The clocks (" + ", ".join(MONITORS[k].name for k in clocks) + ") read no observation: a "
                    "monitor that does not beat them ranks by when failures happen, not by what it sees.")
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
        for kind in clocks:
            for metric in ("auroc", "auprc"):
                body.append(f"{MONITORS[kind].name if metric == 'auroc' else ''} & {metric.upper()} & "
                            f"\\multicolumn{{{len(layers)}}}{{c}}{{{cell(kind, -1, metric)}}} \\\\")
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
        for kind in clocks:
            half = " & ".join(f"\\multicolumn{{{len(kinds)}}}{{c}}{{{cell(kind, -1, m)}}}" for m in ("auroc", "auprc"))
            body.append(f"{MONITORS[kind].short} & {half} & \\\\")
        colspec = "@{}l" + "c" * (2 * len(kinds) + 1) + "@{}"
    return table(caption, label, colspec, body, size="\\small" if boot is None else "\\scriptsize",
                 tabcolsep="3pt" if boot is not None else None)


def tab_transfer(metrics: pd.DataFrame, layer: int, fit_shift: str, others: Sequence[str], K: int,
                 shifts: Mapping[str, str] | None = None, evaluate: str | None = None, protocol: str = "",
                 spec: Mapping[str, str] | None = None) -> str:
    """Fit-shift and transfer-shift AUROC/AUPRC of the ``layer`` monitors, failed episodes
    (main) and with successful episodes added (second variant)."""
    fold = main_fold(metrics)
    kinds = [(k, layer) for k in kinds_in(metrics)] + [(k, -1) for k in clock_kinds(metrics)]
    ncol = 2 + 2 * len(kinds)
    body = group_header([MONITORS[k].short for k, _ in kinds], 3, ("AUROC", "AUPRC"), lead="& & ")
    body.append("Shift & Prev. & " + " & ".join("AUROC & AUPRC" for _ in kinds) + " \\\\")
    for variant, title in (("failed", "Failed episodes"), ("with_successes", "Failed and successful episodes")):
        body += ["\\midrule", f"\\multicolumn{{{ncol}}}{{@{{}}l}}{{\\emph{{{title}}}}} \\\\"]
        for s in [fit_shift] + [x for x in others if x != fit_shift]:
            name = f"{shift_label(shifts, s)} fit" if s == fit_shift else shift_label(shifts, s)
            rs = [row(metrics, fold=fold, monitor=k, layer=lk, shift=s, variant=variant) for k, lk in kinds]
            prev = fmt(val(rs[-1], "prevalence")) if rs else "--"
            cells = " & ".join(f"{fmt(val(r, 'auroc'))} & {fmt(val(r, 'auprc'))}" for r in rs)
            body.append(f"{name} & {prev} & {cells} \\\\")
    cap = (f"Transfer of the layer-{layer} monitors fitted on {shift_label(shifts, fit_shift).lower()} "
           f"to other shifts without refitting ($K={K}$){', evaluated on ' + evaluate if evaluate else ''}, beside "
           "the clocks fitted on the same episodes. " + (split_note(protocol, spec) + " " if spec else "")
           + "A dash marks an undefined metric (no failed episode, or only one class). " + NO_INTERVALS)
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
    where = ("In-sample: the monitors were fitted, and the threshold calibrated, on the same collection's episodes"
             if protocol == "matched_reset" else "Held out: the monitors were fitted on another collection")
    cap = ("Warnings replayed on clean calibration rollouts. ``Onsets/ep'' counts warning onsets per episode; "
           f"``Active'' gives the percentage of warned steps; {same}. {where} (protocol "
           f"{protocol.replace('_', '-')}). {NO_INTERVALS}")
    if live_layers:
        cap += (" No-op rows: clean rollouts that ran the controller live with the no-op response (zero arm "
                "motion, gripper unchanged) on scenes and seeds of their own; a dash: that monitor did not run live.")
    return table(cap, "tab:clean_warning", "@{}l" + "c" * (2 * len(kinds)) + "@{}", body, size="\\footnotesize",
                 tabcolsep="2.7pt")


def tab_warnings(kind: str, metrics: pd.DataFrame, warnings: pd.DataFrame, layers: Sequence[int],
                 shift: str, K: int, window_factor: float, online: pd.DataFrame | None = None,
                 shifts: Mapping[str, str] | None = None, protocol: str = "matched_reset",
                 spec: Mapping[str, str] | None = None, live: str = "") -> str:
    """Response-policy grid of one monitor kind. ``protocol``/``spec``: where the Baseline and
    Replay rows' monitors were fitted and evaluated; ``live``: where the online rows ran.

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
           f"rollouts; a dash marks a missing value. $^\\dagger$Abort metrics are descriptive only. Baseline and "
           f"Replay rows: {split_note(protocol, spec)} Online rows: "
           + (live or "held out: live rollouts on scenes and seeds of their own") + f". {NO_INTERVALS}")
    return table(cap, f"tab:{kind}_warnings", "@{}llcccccc@{}", body, size="\\scriptsize", tabcolsep="3.2pt")


def tab_k_sweep(metrics_by_k: Mapping[int, pd.DataFrame], layer: int, shift: str, protocol: str,
                main_k: int, shifts: Mapping[str, str] | None = None, spec: Mapping[str, str] | None = None) -> str:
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
           f"bold: the study's fixed $K={main_k}$. Prevalence is AUPRC's chance level. "
           + (split_note(protocol, spec) + " " if spec else "") + NO_INTERVALS)
    return table(cap, "tab:k_sweep", "@{}l" + "c" * (1 + 2 * len(titles)) + "@{}", body, size="\\footnotesize",
                 tabcolsep="2.6pt")


def tab_baselines(boot: pd.DataFrame, layers: Sequence[int], shift: str, K: int, spec: Mapping[str, str],
                  level: float, draws: int, shifts: Mapping[str, str] | None = None,
                  running_max: Sequence[str] = (), resample: str = "stratified") -> str:
    """Every monitor and baseline held out, on ``shift`` episodes: step-level AUROC and AUPRC
    (labelled steps of failed episodes, the main variant) and the time-matched ROC-AUC at q = 0.25
    (early) and q = 1 (failed and successful episodes scored at the same step), each with its
    bootstrap interval from ``boot`` (the bootstrap table, ``group = "episodes"``).

    Rows: every registered layer monitor at each layer of ``layers`` (those of
    ``baselines.layers``), then the observation monitors, then the trace scores (action
    disagreement). ``Reads`` says what a row's monitor reads, ``Learns from`` its supervision;
    ``running_max`` names the monitors whose score column is a max-so-far (a caption note).
    """
    src = boot[boot["group"] == "episodes"] if "group" in boot.columns else boot
    present = kinds_in(src, sweep_only=False)

    def cells(kind, layer):
        out = []
        for variant, metric in (("failed", "auroc"), ("failed", "auprc"), ("early", "auroc"), ("tm1.00", "auroc")):
            r = row(src, monitor=kind, layer=layer, shift=shift, variant=variant)
            out.append(interval(val(r, metric), val(r, f"{metric}_lo"), val(r, f"{metric}_hi")))
        return " & ".join(out)

    body = ["Monitor & Reads & Learns from & AUROC & AUPRC & Early ROC-AUC & ROC-AUC $q{=}1$ \\\\", "\\midrule"]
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
    ep = row(src, shift=shift, variant="tm1.00")
    n_fail, n_eps = val(first, "n_episodes"), val(ep, "n_episodes")
    cap = (f"Every monitor and baseline held out on {shift_label(shifts, shift).lower()} episodes ($K={K}$). "
           f"{split_note('heldout', spec)} AUROC and "
           f"AUPRC rank the labelled steps of the {n_fail if n_fail is not None else '--'} failed episodes; the "
           f"time-matched ROC-AUC ranks all {n_eps if n_eps is not None else '--'} episodes (failed vs successful), "
           "each scored by its running maximum up to $t_q = \\mathrm{round}((T_{\\min}-1)\\,q)$ (early: $q = 0.25$; "
           "$T_{\\min}$: the task's shortest successful fitting episode), so that both outcomes are compared at the "
           "same step. ``Learns from'': the $\\tau$ window (labelled steps), the episode outcome with steps up to "
           "$\\tau$, the outcome only (every step, no $\\tau$), or the window's prior over task and time.")
    if running_max:
        cap += (f" {', '.join(running_max)} {'is' if len(running_max) == 1 else 'are'} scored max-so-far, which "
                "can only rise within an episode and so favours late steps in step-level AUROC.")
    cap += " " + interval_note(level, draws, resample) + " A dash marks an undefined value."
    return table(cap, "tab:baselines", "@{}lllcccc@{}", body, size="\\scriptsize", tabcolsep="2.5pt")


def _c_cell(c, n_cal=None, alpha=None) -> str:
    """The band's multiplier c_α; where it is +∞ (too few calibration episodes for that α) the
    cell says how many it has and needs; ``--`` if undefined."""
    try:
        if float(c) == float("inf"):
            from earlywarn.analysis.conformal import min_calibration
            need = min_calibration(float(alpha)) if alpha is not None else None
            return f"too few ({int(n_cal)}$<${need})" if n_cal is not None and need else "too few"
    except (TypeError, ValueError):
        pass
    return fmt(c, 2)


def tab_conformal(conformal: pd.DataFrame, layer: int, fit_shift: str, K: int, spec: Mapping[str, str],
                  alpha: float, shifts: Mapping[str, str] | None = None) -> str:
    """Every monitor and baseline with the functional conformal band at ``alpha`` beside the
    percentile controller, on held-out evaluation episodes of the fit shift (``conformal``: the
    conformal stage's table; first fold): TPR, TNR, balanced accuracy and detection time of
    each, the band's c_α (or why it has none), and the band's TNR on the clean evaluation
    episodes (the guarantee's check: ≥ 1 − α for exchangeable successes)."""
    conf = conformal[conformal["fold"] == first_fold(conformal)]
    mons = time_matched_kinds(conf.assign(group="episodes"), layer)
    pcts = conf.loc[conf["method"] == "percentile", "percentile"].dropna() if "percentile" in conf.columns else []
    p = float(pcts.iloc[0]) if len(pcts) else 95.0
    band = conf[(conf["method"] == "conformal") & ((conf["alpha"] - float(alpha)).abs() < 1e-12)]
    ctl = conf[conf["method"] == "percentile"]
    body = group_header([f"P{p:g} controller", f"Band $\\alpha={alpha:g}$"], 2, ("TPR", "TNR", "bACC", "Det."),
                        lead="& ", trail=" & &", open_last=False)
    body[0] = body[0].replace(" \\\\", " & \\multicolumn{1}{c}{Clean} \\\\")
    body.append("Monitor & " + " & ".join(("TPR", "TNR", "bACC", "Det.")) + " & $c_\\alpha$ & "
                + " & ".join(("TPR", "TNR", "bACC", "Det.")) + " & TNR \\\\")
    body.append("\\midrule")
    last_role = None
    for kind, l in mons:
        role = MONITORS[kind].role if kind in MONITORS else "trace"
        if last_role is not None and role != last_role:
            body.append("\\addlinespace")
        last_role = role
        c = row(ctl, monitor=kind, layer=l, shift=fit_shift)
        bd = row(band, monitor=kind, layer=l, shift=fit_shift)
        cl = row(band, monitor=kind, layer=l, shift="clean")

        def four(r):
            return " & ".join(fmt(val(r, k), 2) for k in ("tpr", "tnr", "bal_acc", "det_time"))
        name = _name(kind) + (f" (L{l})" if l >= 0 else "")
        body.append(f"{name} & {four(c)} & {_c_cell(val(bd, 'c'), val(bd, 'n_cal'), alpha)} & {four(bd)} & "
                    f"{fmt(val(cl, 'tnr'), 2)} \\\\")
    r0 = row(band, shift=fit_shift)
    n_calib, n_fit, n_cal = (int(val(r0, k) or 0) for k in ("n_calibration", "n_fit", "n_cal"))
    nf, ns = (int(val(r0, k) or 0) for k in ("n_failed", "n_success"))
    cap = (f"Functional conformal warning band ($\\alpha={alpha:g}$) beside the P{p:g} controller, every monitor and "
           f"baseline, held out on {shift_label(shifts, fit_shift).lower()} episodes ({nf} failed, {ns} successful; "
           f"fit on {spec['fit']}, calibration on the clean episodes of {spec['calibrate']}, evaluation on "
           f"{spec['evaluate']}; $K={K}$). Band $\\mu(t)+c_\\alpha\\sigma(t)$: $\\mu$, $\\sigma$ from {n_fit} of the "
           f"{n_calib} successful calibration episodes ($\\sigma(t)$ floored at a share of their scores' spread), "
           f"$c_\\alpha$ the $\\lceil (n+1)(1-\\alpha)\\rceil$-th smallest of the other $n={n_cal}$ episodes' largest "
           "standardised score (split functional conformal, as in SAFE and FAIL-Detect); ``too few'': $n$ cannot "
           "calibrate that $\\alpha$. The controller's threshold is the P" + f"{p:g}" + " of all clean calibration "
           "steps. TPR: failed episodes flagged at a step before the failure (band: first crossing; controller: "
           "first warning onset); TNR: successful episodes never flagged; bACC: their mean; Det.: mean $t_1/\\tau$ "
           "over detected episodes. Clean TNR: the band on the clean evaluation episodes, at least $1-\\alpha$ for "
           "successes exchangeable with the calibration ones. Hide-and-Seek reports bACC 0.852 (seen) and 0.834 "
           "(unseen tasks) for OpenVLA on LIBERO-10, another policy, counting a flag anywhere in the rollout and "
           "dividing the detection time by the rollout length (EVALUATION's counting; here, where only the steps "
           "before the failure are scored, it gives the same TPR: tpr\\_any, det\\_time\\_len in the data files). "
           "Held out: fit, calibration and evaluation collections are disjoint. " + NO_INTERVALS + " Every $\\alpha$ "
           "of conformal.alphas is in results/conformal/.")
    return table(cap, "tab:conformal", "@{}l" + "c" * 10 + "@{}", body, size="\\scriptsize", tabcolsep="2.2pt")


# ---------------------------------------------------------------------------------------------
# a clock cannot win: paired differences, time-matched metrics, unseen tasks
# ---------------------------------------------------------------------------------------------
#: the variants the clock-controlled tables show: the step-level AUROC and the time-matched ones
PAIRED_VARIANTS = (("failed", "Step AUROC"), ("early", "Early ROC-AUC"), ("tm0.50", "ROC-AUC $q{=}0.5$"),
                   ("tm1.00", "ROC-AUC $q{=}1$"), ("wtm1.00", "Within-task $q{=}1$"))


def _name(kind: str) -> str:
    return MONITORS[kind].name if kind in MONITORS else TRACE_SCORES.get(kind, kind)


def delta_cell(r) -> str:
    """``Δ [lo, hi] (p; MDD)`` of a paired-difference row, ``--`` when undefined; bold when the
    interval excludes 0 on the monitor's side. MDD: the minimum detectable difference at 80 %
    power from Δ's standard error (``mdd80``)."""
    if r is None or not finite(r.get("delta")):
        return "--"
    txt = f"{float(r['delta']):+.3f} [{fmt(r['delta_lo'])}, {fmt(r['delta_hi'])}]"
    p = r.get("p_one_sided")
    mdd = f"; {fmt(r.get('mdd80'), 2)}" if finite(r.get("mdd80")) else ""
    txt += f" ({'$<$0.001' if finite(p) and float(p) < 0.001 else fmt(p, 3)}{mdd})"
    return f"\\textbf{{{txt}}}" if finite(r.get("delta_lo")) and float(r["delta_lo"]) > 0 else txt


def tab_paired(paired: pd.DataFrame, shift: str, K: int, spec: Mapping[str, str], level: float, draws: int,
               resample: str, shifts: Mapping[str, str] | None = None, label: str = "tab:paired") -> str:
    """Paired differences (headline monitor − baseline) on the same bootstrap draws, held out on
    ``shift``: one row per (monitor, baseline), one column per variant of
    :data:`PAIRED_VARIANTS`; bold where the interval lies above 0 (the only case a table may call
    a "beats")."""
    p = paired[paired["shift"] == shift]
    pairs = list(dict.fromkeys(zip(p["monitor"], p["layer"], p["baseline"])))
    head = "Monitor & Baseline & " + " & ".join(t for _, t in PAIRED_VARIANTS) + " \\\\"
    body = [head, "\\midrule"]
    last = None
    for kind, layer, base in pairs:
        if last is not None and kind != last:
            body.append("\\addlinespace")
        cells = []
        for variant, _ in PAIRED_VARIANTS:
            r = p[(p["monitor"] == kind) & (p["layer"] == layer) & (p["baseline"] == base) & (p["variant"] == variant)]
            cells.append(delta_cell(r.iloc[0].to_dict() if len(r) else None))
        label = f"{_name(kind)} (L{layer})" if kind != last else ""
        body.append(f"{label} & {_name(base)} & " + " & ".join(cells) + " \\\\")
        last = kind
    n = p.loc[p["variant"] == "failed", "n_episodes"]
    nep = p.loc[p["variant"] == "tm1.00", "n_episodes"]
    cap = (f"Does a monitor beat a baseline? Paired differences $\\Delta$ = monitor $-$ baseline of each metric, "
           f"held out on {shift_label(shifts, shift).lower()} episodes ($K={K}$). {split_note('heldout', spec)} "
           f"{interval_note(level, draws, resample)} Each cell: $\\Delta$ [interval] over draws shared by both, "
           f"(the one-sided $p$ = P($\\Delta \\le 0$) over the draws; the minimum detectable difference at 80\\,\\% "
           f"power from $\\Delta$'s standard error: where no advantage is shown, any is below about this). Step AUROC: "
           f"the labelled steps of the "
           f"{int(n.iloc[0]) if len(n) else '--'} failed episodes; early and time-matched ROC-AUC: all "
           f"{int(nep.iloc[0]) if len(nep) else '--'} episodes, each scored by its running maximum up to "
           "$t_q = \\mathrm{round}((T_{\\min} - 1)\\,q)$, $T_{\\min}$ its task's shortest successful fitting episode "
           "(early: $q = 0.25$); within-task: the same per task, averaged. Bold: the interval lies above 0, the "
           "monitor beats the baseline; otherwise the data do not show it.")
    return table(cap, label, "@{}ll" + "c" * len(PAIRED_VARIANTS) + "@{}", body, size="\\scriptsize",
                 tabcolsep="2.5pt")


def time_matched_kinds(boot: pd.DataFrame, layer: int) -> list[tuple[str, int]]:
    """(monitor, layer) of the time-matched tables and figure: every monitor of the policy's
    internals at ``layer``, then every other monitor (observations, clocks), then the trace
    scores."""
    src = boot[boot["group"] == "episodes"] if "group" in boot.columns else boot
    have = set(zip(src["monitor"], src["layer"]))
    inner = [(k, layer) for k in MONITORS if MONITORS[k].source == "layer" and (k, layer) in have]
    other = [(k, -1) for k in MONITORS if MONITORS[k].source != "layer" and (k, -1) in have]
    return inner + other + [(k, -1) for k in TRACE_SCORES if (k, -1) in have]


def tab_time_matched(boot: pd.DataFrame, layer: int, shift: str, spec: Mapping[str, str], level: float,
                     draws: int, shifts: Mapping[str, str] | None = None, resample: str = "stratified",
                     label: str = "tab:time_matched") -> str:
    """Time-matched, episode-level ROC-AUC of every monitor held out on ``shift``, with intervals:
    early detection (q = 0.25), q = 0.5 and q = 1 pooled over the tasks, and early and q = 1
    within each task, averaged (``fig_time_matched`` draws every q)."""
    src = boot[boot["group"] == "episodes"]
    cols = (("early", "Early ($q{=}0.25$)"), ("tm0.50", "$q{=}0.5$"), ("tm1.00", "$q{=}1$"),
            ("wearly", "Early"), ("wtm1.00", "$q{=}1$"))
    body = ["& & \\multicolumn{3}{c}{Pooled over tasks} & \\multicolumn{2}{c}{Within each task} \\\\",
            "\\cmidrule(lr){3-5} \\cmidrule(lr){6-7}",
            "Monitor & Reads & " + " & ".join(t for _, t in cols) + " \\\\", "\\midrule"]
    last_role = None
    for kind, l in time_matched_kinds(boot, layer):
        role = MONITORS[kind].role if kind in MONITORS else "trace"
        if last_role is not None and role != last_role:
            body.append("\\addlinespace")
        last_role = role
        cells = []
        for variant, _ in cols:
            r = row(src, monitor=kind, layer=l, shift=shift, variant=variant)
            cells.append(interval(val(r, "auroc"), val(r, "auroc_lo"), val(r, "auroc_hi")))
        reads = f"layer {l}" if l >= 0 else (MONITORS[kind].reads if kind in MONITORS else "policy samples")
        body.append(f"{_name(kind)} & {reads} & " + " & ".join(cells) + " \\\\")
    r = row(src, shift=shift, variant="tm1.00")
    n, nf = val(r, "n_episodes"), val(r, "n_pos")
    w = row(src, shift=shift, variant="wtm1.00")
    nt, nx = val(w, "n_tasks"), val(w, "n_tasks_excluded")
    within = (f" Within each task: the ROC-AUC per task with failed and successful episodes "
              f"({fmt(nt, 0)} tasks; {fmt(nx, 0)} without both left out), averaged: a score that knows only the task "
              "(its failure rate) is at 0.5 there." if finite(nt) else "")
    cap = (f"Time-matched ROC-AUC held out on {shift_label(shifts, shift).lower()} episodes. {split_note('heldout', spec)} "
           f"All {n if n is not None else '--'} episodes, failed "
           f"({nf if nf is not None else '--'}) and successful, each scored by the running maximum of its score up to "
           "$t_q = \\mathrm{round}((T_{\\min} - 1)\\,q)$, $T_{\\min}$ its task's shortest successful episode in the "
           "fitting collection (SAFE's time quantiles; early: $q = 0.25$). Failed and successful episodes of a task are "
           "compared at the same step; elapsed time alone is not at 0.5 when pooled over tasks, because $T_{\\min}$, "
           "and so $t_q$, differs by task (the step index's row)." + within + " " + interval_note(level, draws, resample))
    return table(cap, label, "@{}ll" + "c" * len(cols) + "@{}", body, size="\\scriptsize",
                 tabcolsep="3pt")


def tab_task_holdout(metrics: pd.DataFrame, conformal: pd.DataFrame | None, layer: int, shift: str,
                     spec: Mapping[str, str], alpha: float, shifts: Mapping[str, str] | None = None) -> str:
    """Unseen tasks: one row per held-out task (fold ``task{j}``: fit and calibrate on the other
    tasks, evaluate on task j's episodes) and their mean; per monitor the step AUROC, the early
    ROC-AUC and the balanced accuracy of its conformal band at ``alpha`` (when the conformal
    table is given)."""
    folds = [f for f in dict.fromkeys(metrics["fold"]) if str(f).startswith("task")]
    kinds = [(k, layer) for k in MONITORS if MONITORS[k].source == "layer" and MONITORS[k].role in ("activations", "learned")
             and ((metrics["monitor"] == k) & (metrics["layer"] == layer)).any()]
    kinds += [(k, -1) for k in MONITORS if MONITORS[k].role in ("observation", "clock")
              and ((metrics["monitor"] == k) & (metrics["layer"] == -1)).any() and k in ("obsimage", "taskclock")]
    sub = ("AUROC", "Early", "bACC") if conformal is not None and len(conformal) else ("AUROC", "Early")
    body = group_header([MONITORS[k].short for k, _ in kinds], 3, sub, lead="& & ")
    body.append("Held-out task & Ep. (F) & " + " & ".join(" & ".join(sub) for _ in kinds) + " \\\\")
    body.append("\\midrule")
    means = {c: [] for c in range(len(kinds) * len(sub))}

    def cells(fold):
        out = []
        for k, lk in kinds:
            r = row(metrics, fold=fold, monitor=k, layer=lk, shift=shift, variant="failed")
            e = row(metrics, fold=fold, monitor=k, layer=lk, shift=shift, variant="early")
            vals = [val(r, "auroc"), val(e, "auroc")]
            if len(sub) == 3:
                c = conformal[(conformal["fold"] == fold) & (conformal["monitor"] == k) & (conformal["layer"] == lk)
                              & (conformal["shift"] == shift) & (conformal["method"] == "conformal")
                              & np.isclose(conformal["alpha"].astype(float), alpha)]
                vals.append(float(c["bal_acc"].iloc[0]) if len(c) else None)
            out += vals
        return out

    for fold in folds:
        vs = cells(fold)
        for i, v in enumerate(vs):
            if finite(v):
                means[i].append(float(v))
        e = row(metrics, fold=fold, shift=shift, variant="tm1.00")
        r = row(metrics, fold=fold, shift=shift, variant="failed")
        n = f"{val(e, 'n_episodes') if e is not None else '--'} ({val(r, 'n_episodes') if r is not None else '--'})"
        body.append(f"{str(fold).replace('task', 'task ')} & {n} & " + " & ".join(fmt(v) for v in vs) + " \\\\")
    body.append("\\midrule")
    body.append("Mean & & " + " & ".join(fmt(np.mean(v)) if v else "--" for v in means.values()) + " \\\\")
    cap = (f"Unseen tasks: leave one task out ({shift_label(shifts, shift).lower()} episodes). For each held-out task "
           f"the monitors are fitted on the other tasks' episodes of {spec['fit']}, calibrated on the other tasks' "
           f"clean episodes of {spec['calibrate']}, and evaluated on the held-out task's episodes of "
           f"{spec['evaluate']} (as SAFE's unseen-task split). AUROC: labelled steps of failed episodes; Early: "
           "the early-detection ROC-AUC over failed and successful episodes ($q = 0.25$ of $T_{\\min}$)"
           + (f"; bACC: balanced accuracy of the functional conformal band at $\\alpha = {alpha:g}$" if len(sub) == 3 else "")
           + ". Ep. (F): episodes (failed). The task x time prior here is the pooled prior of the other tasks, and the "
           "task's failure rate the other tasks' pooled rate (a constant: chance). Held out by task. " + NO_INTERVALS)
    return table(cap, "tab:task_holdout", "@{}ll" + "c" * (len(kinds) * len(sub)) + "@{}", body,
                 size="\\scriptsize", tabcolsep="2pt")


def tab_refit(refit: pd.DataFrame, boot: pd.DataFrame, shift: str, spec: Mapping[str, str], level: float,
              shifts: Mapping[str, str] | None = None) -> str:
    """The held-out headline monitors' AUROC with two intervals: the evaluation episodes
    resampled (the fitted monitor fixed, as every other table) and the fitting episodes
    resampled too, the monitor refitted in each draw (``refit``: the refit stage's table)."""
    src = boot[boot["group"] == "episodes"]
    body = ["Monitor & AUROC & Evaluation resampled & Fit and evaluation resampled & Draws & s/draw \\\\", "\\midrule"]
    for r in refit.itertuples():
        b = row(src, monitor=r.monitor, layer=r.layer, shift=shift, variant="failed")
        ev = f"[{fmt(val(b, 'auroc_lo'))}, {fmt(val(b, 'auroc_hi'))}]"
        body.append(f"{_name(r.monitor)} (L{r.layer}) & {fmt(r.auroc)} & {ev} & [{fmt(r.refit_lo)}, {fmt(r.refit_hi)}] & "
                    f"{r.valid}/{r.draws} & {fmt(r.seconds_per_draw, 2)} \\\\")
    cap = (f"Fit-set variability, held out on {shift_label(shifts, shift).lower()} episodes. {split_note('heldout', spec)} "
           f"The step AUROC of the failed episodes with its {100 * level:.0f}\\% bootstrap intervals when only the "
           "evaluation episodes are resampled (the monitor fixed; the bootstrap stage's resampling) and when every draw "
           "also resamples the fitting episodes (as bootstrap.resample says) and refits the monitor on them.")
    return table(cap, "tab:refit", "@{}lccccc@{}", body, size="\\scriptsize")


def column_monitor(col: str) -> tuple[str, int]:
    """(monitor kind, layer) of a score column name (``logistic_L03`` → ("logistic", 3); an
    observation monitor's or a trace score's column is its kind, layer -1)."""
    kind, _, layer = col.partition("_L")
    return (kind, int(layer)) if layer.isdigit() else (col, -1)


def strength_columns(strength: pd.DataFrame) -> list[str]:
    """The sweep's score columns in table order: the monitors of the policy's internals, then the
    observation and clock baselines, then the trace scores."""
    cols = list(dict.fromkeys(strength["column"]))
    rank = {k: i for i, k in enumerate(MONITORS)}
    order = {"activations": 0, "learned": 1, "observation": 2, "clock": 3, "diagnostic": 4}

    def key(c):
        k, _ = column_monitor(c)
        if k in MONITORS:
            return (order[MONITORS[k].role], rank[k])
        return (5, 0)
    return sorted(cols, key=key)


def tab_strength(strength: pd.DataFrame, shift: str, protocol: str, level: float,
                 shifts: Mapping[str, str] | None = None) -> str:
    """Success rate per strength and every monitor's standardised score on the successful
    episodes (z against the clean successful calibration episodes), with intervals."""
    levels = sorted(set(strength["strength"]))
    body = ["Monitor & " + " & ".join(f"$s={s:g}$" for s in levels) + " \\\\", "\\midrule"]
    first = strength.drop_duplicates("strength").set_index("strength")
    body.append("Success rate & " + " & ".join(
        f"{fmt(first.loc[s, 'success_rate'], 2)} [{fmt(first.loc[s, 'success_lo'], 2)}, {fmt(first.loc[s, 'success_hi'], 2)}]"
        for s in levels) + " \\\\")
    body.append("Episodes (successes) & " + " & ".join(
        f"{int(first.loc[s, 'n_episodes'])} ({int(first.loc[s, 'n_success'])})" for s in levels) + " \\\\")
    body.append("\\midrule")
    raw_rows = False
    for c in strength_columns(strength):
        k, l = column_monitor(c)
        g = strength[strength["column"] == c].set_index("strength")
        name = _name(k) + (f" (L{l})" if l >= 0 else "")
        raw = not g["referenced"].all()          # not recorded on the clean reference: the raw mean
        raw_rows |= raw
        est = ("score_success", "score_lo", "score_hi") if raw else ("z", "z_lo", "z_hi")
        mark = "$^\\dagger$" if raw else ""
        body.append(f"{name}{mark} & " + " & ".join(interval(*(g.loc[s, e] for e in est), 4 if raw else 2)
                                                     if s in g.index else "--" for s in levels) + " \\\\")
    n_ref = int(strength["n_reference"].iloc[0]) if len(strength) else 0
    cap = (f"Does a monitor track failure, or the shift? {shift_label(shifts, shift)} at several strengths $s$ on "
           f"held-out scenes, scored by the {protocol.replace('_', '-')} monitors without refitting: the success rate, "
           "and each monitor's mean score on the \\emph{successful} episodes, standardised against the "
           f"{n_ref} clean successful calibration episodes ($z$ = (mean $-$ their mean) / their standard deviation). "
           "A monitor of failure should not drift with $s$ on episodes that succeed. "
           + ("$^\\dagger$: not recorded on the clean calibration episodes, so its raw mean score on the "
              "successful episodes is given instead of $z$. " if raw_rows else "")
           + f"Held out: scenes no monitor was fitted on. Brackets: {100 * level:.0f}\\% bootstrap intervals over "
           f"episodes.")
    return table(cap, "tab:strength", "@{}l" + "c" * len(levels) + "@{}", body, size="\\scriptsize", tabcolsep="3pt")
