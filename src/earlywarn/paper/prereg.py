"""``tab_prereg``: the pre-registered hypotheses (``paper_outputs/PREREGISTRATION.md``) and their verdicts.

One row per hypothesis, each read from the tables the bootstrap and added-value stages already
write for the pre-registration's protocols (:data:`PROTOCOLS`):

* H1: logistic probe (deepest layer) − task × time prior, step AUROC (the paired table, variant
  ``failed``), protocol ``prereg`` (the per-step occluder's held-out set);
* H2: clock + activations (deepest layer) − clock, step AUROC (the added-value paired table);
* H3: the pre-specified activation monitor (:data:`H3_MONITOR`, fixed from the committed
  reference-scale study before any rollout of these sets) − the task's failure rate, within-task
  time-matched early ROC-AUC (variant ``wearly``);
* H4a–c: H1–H3 on protocol ``prereg_persistent`` (the occluder drawn once per episode).

Each row: Δ on the data, its interval at ``bootstrap.level`` over the draws of
``bootstrap.resample`` (task-stratified by default) and the other task level's beside it, the
one-sided p = P(Δ ≤ 0) over the draws, the one-sided minimum detectable difference at 80 % power
((z₀.₉₅ + z₀.₈) · SE) and the verdict: **supported** iff p < :data:`ALPHA` (the one-sided
interval's lower bound, the 5th percentile of the draws, is above 0), else not supported.
"""
from __future__ import annotations

from statistics import NormalDist
from typing import Mapping

import pandas as pd

from earlywarn.paper.latex import finite, fmt, table

#: the pre-registration's protocols: (protocol, hypotheses' prefix)
PROTOCOLS = (("prereg", "H"), ("prereg_persistent", "H4"))
#: one-sided level of every test
ALPHA = 0.05
POWER = 0.8
#: H3's monitor, fixed in PREREGISTRATION.md: the activation monitor with the best held-out early
#: time-matched ROC-AUC of the committed reference-scale study (benchmarks/prereg_mdd.py prints it)
H3_MONITOR = "taufree"
#: (id, monitor, baseline, variant, what) of H1-H3; baseline None = the added-value table
HYPOTHESES = (("1", "logistic", "taskclock", "failed", "logistic probe $-$ task $\\times$ time prior, step AUROC"),
              ("2", "added", None, "failed", "clock + activations $-$ clock, step AUROC"),
              ("3", H3_MONITOR, "taskrate", "wearly",
               "outcome-only contrastive $-$ task failure rate, within-task early ROC-AUC"))


def mdd_one_sided(se, alpha: float = ALPHA, power: float = POWER) -> float:
    """(z_{1-alpha} + z_power) · se: the true Δ a one-sided test at ``alpha`` finds with
    probability ``power`` (normal approximation)."""
    z = NormalDist()
    return float((z.inv_cdf(1 - alpha) + z.inv_cdf(power)) * float(se)) if finite(se) else float("nan")


def verdict(r) -> str:
    """``supported`` iff the one-sided p is below :data:`ALPHA`; ``--`` without a row."""
    if r is None or not finite(r.get("p_one_sided")):
        return "--"
    return "supported" if float(r["p_one_sided"]) < ALPHA else "not supported"


def _deepest(df: pd.DataFrame, monitor: str) -> int | None:
    m = df[(df["monitor"] == monitor) & (df["layer"] >= 0)] if len(df) else df
    return int(m["layer"].max()) if len(m) else None


def pick(paired: pd.DataFrame | None, added: pd.DataFrame | None, shift: str, monitor: str, baseline, variant: str):
    """The row of one hypothesis (a dict, or None when its table lacks it)."""
    if baseline is None:
        if added is None or not len(added):
            return None
        a = added[(added["shift"] == shift) & (added["variant"] == variant)]
        layers = {m: int(m.split("+L", 1)[1]) for m in set(a["monitor"]) if "+L" in m}
        if not layers:
            return None
        deepest = max(layers, key=layers.get)
        return {**a[a["monitor"] == deepest].iloc[0].to_dict(), "layer": layers[deepest]}
    if paired is None or not len(paired):
        return None
    p = paired[(paired["shift"] == shift) & (paired["variant"] == variant)]
    layer = _deepest(p, monitor)
    m = p[(p["monitor"] == monitor) & (p["layer"] == layer) & (p["baseline"] == baseline)]
    return m.iloc[0].to_dict() if len(m) else None


def rows(frames: Mapping[str, tuple], shift: str) -> list[dict]:
    """One dict per hypothesis: {id, protocol, what, row}; ``frames`` {protocol: (paired, added)}."""
    out = []
    for proto, prefix in PROTOCOLS:
        if proto not in frames:
            continue
        paired, added = frames[proto]
        for hid, monitor, baseline, variant, what in HYPOTHESES:
            hname = f"H{hid}" if prefix == "H" else f"H4{'abc'[int(hid) - 1]}"
            out.append({"id": hname, "protocol": proto, "what": what,
                        "row": pick(paired, added, shift, monitor, baseline, variant)})
    return out


def _interval(r, lo: str, hi: str) -> str:
    if r is None or not finite(r.get(lo)):
        return "--"
    return f"[{fmt(r[lo])}, {fmt(r[hi])}]"


def tab_prereg(frames: Mapping[str, tuple], shift: str, specs: Mapping[str, Mapping], level: float, draws: int,
               resample: str, shift_label: str) -> str:
    """The hypotheses' table (module docstring); ``specs`` {protocol: its fit/calibrate/evaluate}."""
    body = ["Hypothesis & Test & $n$ & $\\Delta$ & Interval & Clustered & $p$ & MDD & Verdict \\\\", "\\midrule"]
    last = None
    for h in rows(frames, shift):
        if last is not None and h["protocol"] != last:
            body.append("\\addlinespace")
        last = h["protocol"]
        r = h["row"]
        n = "--" if r is None or not finite(r.get("n_episodes")) else f"{int(r['n_episodes'])}"
        delta = "--" if r is None or not finite(r.get("delta")) else f"{float(r['delta']):+.3f}"
        p = r.get("p_one_sided") if r is not None else None
        ptxt = "--" if not finite(p) else ("$<$0.001" if float(p) < 0.001 else fmt(p, 3))
        mdd = fmt(mdd_one_sided(r.get("se")), 3) if r is not None and finite(r.get("se")) else "--"
        v = verdict(r)
        v = "\\textbf{" + v + "}" if v == "supported" else v
        body.append(f"{h['id']} & {h['what']} & {n} & {delta} & {_interval(r, 'delta_lo', 'delta_hi')} & "
                    f"{_interval(r, 'delta_lo_alt', 'delta_hi_alt')} & {ptxt} & {mdd} & {v} \\\\")
    sets = "; ".join(f"{proto.replace('_', '-')}: fit on {s['fit']}, calibration on {s['calibrate']}, evaluation on "
                     f"{s['evaluate']}" for proto, s in specs.items())
    words = {"stratified": "task-stratified: the tasks fixed, their episodes resampled",
             "tasks": "clustered: the tasks resampled, then their episodes",
             "episodes": "the episodes resampled"}
    other = {"stratified": "tasks", "tasks": "stratified"}.get(resample)
    cap = (f"The pre-registered hypotheses (paper\\_outputs/PREREGISTRATION.md), held out on fresh placements "
           f"({shift_label}; H4: the occluder drawn once per episode). {sets}. $\\Delta$ on the data; interval: "
           f"{level:.0%} percentile interval over {draws} bootstrap draws ({words.get(resample, resample)})"
           + (f"; clustered: the same over the {words[other].split(':')[0]} draws" if other else "")
           + f". $p$ = P($\\Delta \\le 0$) over the draws, one-sided; a hypothesis is supported iff $p < {ALPHA}$ "
           f"(the one-sided {1 - ALPHA:.0%} interval's lower bound lies above 0), each at its own level. MDD: the "
           f"one-sided minimum detectable difference at {POWER:.0%} power, $(z_{{0.95}} + z_{{0.8}})\\,$SE. "
           f"$n$: the episodes the metric reads. Every other number of the study is exploratory.")
    return table(cap.replace("%", "\\,\\%"), "tab:prereg", "@{}llrrcccrl@{}", body, size="\\scriptsize",
                 tabcolsep="2.5pt")
