"""``tab_added_value``: the nested added-value test (:mod:`earlywarn.analysis.added`) as a table.

One row per X (each layer's activations, the robot state, the image features, the policy's
action, an imported source's step features): the clock's and clock + X's step AUROC, Δ with its
interval and minimum detectable difference, Δ in within-task time-matched ROC-AUC early and at
q = 1, and whether X adds (a Δ interval above 0; "left out" where cross-validation on the fitting
episodes kept X in no fold)."""
from __future__ import annotations

from typing import Mapping

import pandas as pd

from earlywarn.analysis.added import CLOCK
from earlywarn.analysis.bootstrap import RESAMPLE_WORDS
from earlywarn.paper.latex import finite, fmt, row, table

COLUMNS = (("failed", "step AUROC"), ("wearly", "within-task early"), ("wtm1.00", "within-task $q = 1$"))
NAMES = {"state": "Robot state", "image": "Input-image features", "action": "Policy action",
         "features": "Step features"}


def x_name(model: str) -> str:
    x = model.split("+", 1)[1]
    return f"Activations, layer {int(x[1:])}" if x.startswith("L") else NAMES.get(x, x)


def _delta(r) -> str:
    if r is None or not finite(r.get("delta")):
        return "--"
    txt = f"{float(r['delta']):+.3f} [{fmt(r['delta_lo'])}, {fmt(r['delta_hi'])}]"
    return f"\\textbf{{{txt}}}" if finite(r.get("delta_lo")) and float(r["delta_lo"]) > 0 else txt


def adds(paired: pd.DataFrame, model: str, shift: str) -> list[str]:
    """The metrics of :data:`COLUMNS` in which clock + X (``model``) adds: Δ's interval above 0."""
    out = []
    for variant, label in COLUMNS:
        r = row(paired, monitor=model, variant=variant, shift=shift)
        if r is not None and finite(r.get("delta_lo")) and float(r["delta_lo"]) > 0:
            out.append(label.replace("within-task ", "w-").replace("$q = 1$", "q=1"))
    return out


def _adds(a: list[str], d) -> str:
    if a:
        return ", ".join(a)
    left_out = d is not None and finite(d.get("x_kept")) and float(d["x_kept"]) == 0
    return "no (left out)" if left_out else "no"


def tab_added_value(tab: pd.DataFrame, paired: pd.DataFrame, shift: str, spec: Mapping[str, str], K: int,
                    level: float, draws: int, resample: str, degree: int, shift_label: str,
                    select_x: bool = True, label: str = "tab:added_value") -> str:
    """The table (module docstring) on the evaluate partition's ``shift`` episodes."""
    t = tab[(tab["group"] == "episodes") & (tab["shift"] == shift)]
    p = paired[paired["shift"] == shift]
    models = [m for m in dict.fromkeys(p["monitor"])]
    clock = row(t, monitor=CLOCK, variant="failed")
    body = ["& \\multicolumn{4}{c}{Step AUROC} & \\multicolumn{2}{c}{Within-task time-matched $\\Delta$} & \\\\",
            "\\cmidrule(lr){2-5} \\cmidrule(lr){6-7}",
            "Clock + X, X = & clock & clock + X & $\\Delta$ [interval] & MDD & early & $q = 1$ & Adds \\\\",
            "\\midrule"]
    for m in models:
        r = row(t, monitor=m, variant="failed")
        d = row(p, monitor=m, variant="failed")
        a = adds(p, m, shift)
        body.append(f"{x_name(m)} & {fmt(None if clock is None else clock['auroc'])} & "
                    f"{fmt(None if r is None else r['auroc'])} & {_delta(d)} & {fmt(None if d is None else d.get('mdd80'))} & "
                    f"{_delta(row(p, monitor=m, variant='wearly'))} & {_delta(row(p, monitor=m, variant='wtm1.00'))} & "
                    f"{_adds(a, d)} \\\\")
    if not models:
        body.append("\\multicolumn{8}{c}{no X recorded} \\\\")
    n_eps = int(t["n_episodes"].max()) if len(t) else 0
    wt = row(t, monitor=CLOCK, variant="wtm1.00")
    ntask = "" if wt is None or not finite(wt.get("n_tasks")) else (
        f" Within-task: per task with failed and successful episodes ({wt['n_tasks']:.0f} tasks; "
        f"{wt.get('n_tasks_excluded', 0):.0f} left out), then averaged.")
    cap = (f"Added value over a clock, held out: fit on {spec['fit']} ({shift_label} episodes, $K={K}$), evaluated on "
           f"{spec['evaluate']} ({n_eps} {shift_label} episodes; fit and evaluation disjoint). One learner for every row: "
           f"L2 logistic regression, C chosen by 5-fold grouped cross-validation over fitting episodes; the clock is the "
           f"task (one-hot) $\\times$ a degree-{degree} polynomial in $t$, clock + X adds X's columns"
           + (" where their cross-validated ROC-AUC on the fitting episodes is above the clock's, and is the clock "
              "otherwise (\\emph{left out}: $\\Delta = 0$)" if select_x else "") + ". $\\Delta$ = clock + X "
           f"$-$ clock on the same {draws} bootstrap draws ({RESAMPLE_WORDS.get(resample, resample)}): "
           f"{100 * level:.0f}\\,\\% bootstrap intervals; bold and \\emph{{adds}} only where the interval lies above 0. MDD: the "
           f"smallest $\\Delta$ detectable at 80\\,\\% power from $\\Delta$'s standard error: where no advantage is shown, "
           f"any is below about this." + ntask)
    return table(cap, label, "@{}lccccccl@{}", body, size="\\scriptsize", tabcolsep="3pt")
