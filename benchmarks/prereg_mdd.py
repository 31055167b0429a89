"""The minimum detectable differences of the pre-registration (paper_outputs/PREREGISTRATION.md),
from the committed reference-scale study's intervals.

Reads the committed held-out tables (``paper_outputs/tab_paired.tex``, ``tab_time_matched.tex``
and their ``.prov.json``: the bootstrap resampling the intervals were drawn with), takes each
hypothesis's interval there, and:

* SE ≈ (hi − lo) / (2 z₀.₉₇₅) (the committed interval is a 95 % percentile interval);
* at a planned sample of n held-out episodes, SE_n = SE · sqrt(n_committed / n) (n_committed: the
  committed held-out episodes the metric read, from the table's caption);
* MDD80 (one-sided α = 0.05) = (z₀.₉₅ + z₀.₈₀) · SE_n; the expected two-sided 95 % half-width
  z₀.₉₇₅ · SE_n.

H1: logistic probe (L3) − task × time prior, step AUROC (tab_paired).
H2: clock + activations − clock, step AUROC: the committed study has no added-value table (it
    predates the test), so H1's SE stands in for it (the same metric on the same episodes, a
    learner on the activations against a clock of task and time).
H3: the best activation monitor (highest held-out early time-matched ROC-AUC in tab_time_matched
    among the monitors reading a layer: it is fixed here, before any rollout) − the task's failure
    rate, within-task early ROC-AUC. Within a task the failure rate is a constant (0.5 in every
    draw), so SE(Δ) is the monitor's own SE; the committed table has the pooled early ROC-AUC's
    interval only, which stands in for the within-task one.
H4: H1-H3 on the persistent occluder's set (never measured: the per-step occluder's SEs stand in).

Usage: ``python benchmarks/prereg_mdd.py [--paper paper_outputs] [--step 400] [--persistent 200]``
"""
from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path
from statistics import NormalDist

Z = NormalDist()
Z975, Z95, Z80 = Z.inv_cdf(0.975), Z.inv_cdf(0.95), Z.inv_cdf(0.80)
CELL = re.compile(r"([+-]?\d+\.\d+) \[(-?\d+\.\d+), (-?\d+\.\d+)\]")


def _rows(tex: str) -> list[list[str]]:
    body = tex.split("\\midrule", 1)[1].split("\\bottomrule", 1)[0]
    out = []
    for line in body.splitlines():
        line = line.strip()
        if not line.endswith("\\\\") or line.startswith("\\"):
            continue
        out.append([c.strip() for c in re.split(r"(?<!\\)&", line[:-2])])
    return out


def _cell(text: str) -> tuple[float, float, float]:
    m = CELL.search(text)
    if not m:
        raise ValueError(f"prereg_mdd: no 'value [lo, hi]' in {text!r}")
    return float(m.group(1)), float(m.group(2)), float(m.group(3))


def paired_cell(tex: str, monitor: str, baseline: str, column: int) -> tuple[float, float, float]:
    """(Δ, lo, hi) of tab_paired's row (monitor, baseline), column ``column`` (0: step AUROC)."""
    current = None
    for cells in _rows(tex):
        if cells[0]:
            current = cells[0]
        if current and current.startswith(monitor) and cells[1] == baseline:
            return _cell(cells[2 + column])
    raise ValueError(f"prereg_mdd: tab_paired has no row {monitor} / {baseline}")


def best_activation_monitor(tex: str) -> tuple[str, tuple[float, float, float]]:
    """The monitor reading a layer with the highest early (q = 0.25) time-matched ROC-AUC."""
    rows = [(c[0], _cell(c[2])) for c in _rows(tex) if len(c) > 2 and c[1].startswith("layer")]
    return max(rows, key=lambda r: r[1][0])


def caption_count(tex: str, pattern: str) -> int:
    m = re.search(pattern, tex)
    if not m:
        raise ValueError(f"prereg_mdd: the caption has no {pattern!r}")
    return int(m.group(1))


def se_of(lo: float, hi: float) -> float:
    return (hi - lo) / (2 * Z975)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--paper", default="paper_outputs")
    ap.add_argument("--step", type=int, default=400, help="planned held-out episodes, per-step occluder (H1-H3)")
    ap.add_argument("--persistent", type=int, default=200, help="planned held-out episodes, persistent occluder (H4)")
    a = ap.parse_args(argv)
    paper = Path(a.paper)
    paired = (paper / "tab_paired.tex").read_text()
    tm = (paper / "tab_time_matched.tex").read_text()
    prov = {n: json.loads((paper / f"{n}.tex.prov.json").read_text()) for n in ("tab_paired", "tab_time_matched")}
    resample = {n: p["config_own"]["bootstrap"]["resample"] for n, p in prov.items()}
    commits = {n: p["git"]["commit"][:7] for n, p in prov.items()}
    n_eps = caption_count(paired, r"all (\d+) episodes")
    n_failed = caption_count(paired, r"the (\d+) failed episodes")

    h1 = paired_cell(paired, "Logistic probe", "Task $\\times$ time prior", 0)
    name, h3 = best_activation_monitor(tm)
    hyps = [("H1", "logistic probe (L3) − task × time prior, step AUROC", "tab_paired", h1),
            ("H2", "clock + activations − clock, step AUROC (H1's SE stands in)", "tab_paired", h1),
            ("H3", f"{name} (L3) − task failure rate, within-task early ROC-AUC (pooled early's SE stands in)",
             "tab_time_matched", h3)]
    print(f"Committed reference-scale study: tab_paired.tex (commit {commits['tab_paired']}, resample "
          f"{resample['tab_paired']}), tab_time_matched.tex (commit {commits['tab_time_matched']}, resample "
          f"{resample['tab_time_matched']}); {n_eps} held-out occlusion episodes ({n_failed} failed).")
    print(f"H3's monitor, fixed now: {name} (best committed held-out early time-matched ROC-AUC among the monitors "
          f"reading a layer: {h3[0]:.3f} [{h3[1]:.3f}, {h3[2]:.3f}]).")
    print(f"z0.975 = {Z975:.4f}, z0.95 = {Z95:.4f}, z0.80 = {Z80:.4f}; SE = (hi - lo) / (2 z0.975); "
          f"SE_n = SE sqrt({n_eps} / n); MDD80 = (z0.95 + z0.80) SE_n; half-width = z0.975 SE_n.")
    print()
    print("| hypothesis | test | committed interval read (value [95 % interval]) | committed SE | n | SE_n | MDD80 (one-sided) | "
          "expected 95 % half-width |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for sets, n in (("", a.step), ("H4", a.persistent)):
        for hid, what, _, (v, lo, hi) in hyps:
            se = se_of(lo, hi)
            se_n = se * math.sqrt(n_eps / n)
            label = hid if not sets else f"H4{'abc'[int(hid[1]) - 1]}"
            print(f"| {label} | {what}{' (persistent occluder)' if sets else ''} | {v:+.3f} [{lo:.3f}, {hi:.3f}] | "
                  f"{se:.4f} | {n} | {se_n:.4f} | **{(Z95 + Z80) * se_n:.3f}** | {Z975 * se_n:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
