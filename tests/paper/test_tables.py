"""Paper tables: booktabs layout, layers from the data/config (not 8/10/16), "--" for undefined
values (never nan), intervals in the held-out table, the two-panel layer figure."""
import re

import numpy as np
import pandas as pd
import pytest

from earlywarn.paper import latex, tables
from earlywarn.paper.figures import layer_figure

SHIFTS = {"clean": "Clean", "occlusion": "Occlusion", "jitter": "Camera jitter", "color": "Color shift"}


def _metrics(layers, shifts=("occlusion", "jitter", "color"), fold="all"):
    rows = []
    for shift in shifts:
        for variant in ("failed", "with_successes"):
            for kind in ("direction", "logistic"):
                for l in layers:
                    undefined = shift == "color"
                    rows.append({"protocol": "matched_reset", "fold": fold, "monitor": kind, "layer": l,
                                 "shift": shift, "variant": variant, "n_episodes": 0 if undefined else 14,
                                 "n_failed": 0 if undefined else 14, "n_pos": 0, "n_neg": 0,
                                 "prevalence": np.nan if undefined else 0.1,
                                 "auroc": np.nan if undefined else 0.6 + 0.01 * l + (0.2 if kind == "logistic" else 0),
                                 "auprc": np.nan if undefined else 0.1 + 0.01 * l})
            rows.append({"protocol": "matched_reset", "fold": fold, "monitor": "disagreement", "layer": -1,
                         "shift": shift, "variant": variant, "n_episodes": 14, "n_failed": 14, "n_pos": 0, "n_neg": 0,
                         "prevalence": 0.1, "auroc": np.nan if shift == "color" else 0.496, "auprc": 0.05})
    return pd.DataFrame(rows)


def _booktabs(text):
    assert text.startswith("\\begin{table}[H]") and "\\toprule" in text and "\\bottomrule" in text
    assert not re.search(r"\bnan\b", text, re.I)


def test_fmt_prints_dash_for_undefined():
    assert latex.fmt(float("nan")) == "--" and latex.fmt(None) == "--" and latex.fmt(np.inf) == "--"
    assert latex.fmt(0.9716) == "0.972" and latex.pct(2.634) == "2.63\\%"
    assert latex.interval(0.9, np.nan, 0.95) == "0.900" and latex.interval(np.nan, 0, 1) == "--"
    assert latex.interval(0.9, 0.8, 0.95) == "0.900 [0.800, 0.950]"


def test_layer_table_uses_the_given_layers():
    t = tables.tab_layer_performance(_metrics([3, 7]), [3, 7], "occlusion", 15, "matched_reset")
    _booktabs(t)
    assert "Layer 3 & Layer 7" in t and "Layer 8" not in t and "Layer 16" not in t
    assert "Logistic probe & AUROC & 0.830 & 0.870" in t
    assert "0.496" in t and "$K=15$" in t


def test_many_layers_go_in_rows():
    layers = list(range(12))
    t = tables.tab_layer_performance(_metrics(layers), layers, "occlusion", 15, "matched_reset")
    _booktabs(t)
    assert all(f"L{l} &" in t for l in layers)


def test_undefined_colour_shift_prints_dashes():
    t = tables.tab_transfer(_metrics([16]), 16, "occlusion", ["jitter", "color"], 15, SHIFTS)
    _booktabs(t)
    assert "Color shift & -- & -- & -- & -- & -- \\\\" in t
    assert t.index("Occlusion fit") < t.index("Camera jitter") < t.index("Color shift")


def test_heldout_table_prints_intervals():
    m = _metrics([2, 5])
    b = m[m["variant"] == "failed"].copy()
    b["group"] = "episodes"
    b["auroc_lo"], b["auroc_hi"] = b["auroc"] - 0.05, b["auroc"] + 0.05
    b["auprc_lo"], b["auprc_hi"] = b["auprc"] - 0.02, np.nan
    t = tables.tab_layer_performance(None, [2, 5], "occlusion", 15, "heldout", boot=b,
                                     label="tab:layer_performance_heldout")
    _booktabs(t)
    assert "0.820 [0.770, 0.870]" in t          # logistic L2 AUROC with interval
    assert "tab:layer_performance_heldout" in t


def test_warning_tables_and_clean_warning():
    layers = [4, 9]
    w = []
    for kind in ("direction", "logistic"):
        for l in layers:
            for part, shift in (("calibrate", "clean"), ("evaluate", "occlusion")):
                w.append({"fold": "all", "monitor": kind, "layer": l, "partition": part, "shift": shift,
                          "threshold": 0.5, "window": 45, "n_episodes": 10, "n_failed": 5,
                          "onsets_per_ep": 3.3 + l / 10, "pct_active": 2.5 + l / 10 + (kind == "logistic"),
                          "lead_mean": 12.0, "lead_median": 11.0, "detected": 0.6, "false_per_ep": 1.5})
    w = pd.DataFrame(w)
    c = tables.tab_clean_warning(w, layers, "matched_reset")
    _booktabs(c)
    assert "\\textbf{2.90\\%}" in c and c.count("\\textbf") == 1     # the lowest active fraction
    t = tables.tab_warnings("logistic", _metrics(layers), w, layers, "occlusion", 15, 3)
    _booktabs(t)
    assert "Replay (passive) & L4 & 0.840 & 0.140 & 12 & 60\\% & 3.70 & 1.50" in t
    assert "No-op & L4 & -- & --" in t and "Abort$^\\dagger$" in t
    assert "[\\tau-45,\\tau]" in t


def test_tab_success():
    ev = pd.DataFrame({"episode_id": [f"e{i}" for i in range(7)], "collection": ["main"] * 5 + ["calib"] * 2,
                       "shift": ["clean", "clean", "occlusion", "occlusion", "occlusion", "clean", "clean"],
                       "seed": [7, 7, 7, 7, 7, 9, 9], "task_id": 0,
                       "success": [True, False, False, False, False, True, True], "shard_path": "s",
                       "excluded": [False] * 4 + [True, False, False],
                       "audit": [None, "right", "wrong", None, "not_failure", "right", None],
                       "timing_error": pd.array([pd.NA, 0, 12, pd.NA, pd.NA, pd.NA, pd.NA], dtype="Int64")})
    src = {}
    specs = {"main": {"seed": 7, "resets": [0, 20]}, "calib": {"seed": 9, "resets": [2000, 2010], "placement": "fresh"}}
    from earlywarn.analysis.audit import audit_figures
    audit = {"file": "audit.csv", **audit_figures(ev)}
    assert audit["precision"] == 1 / 3 and audit["median_abs_timing_error"] == 6.0
    t = tables.tab_success(ev, ["main", "calib"], src, SHIFTS, audit=audit, specs=specs)
    _booktabs(t)
    # the episode a reviewer called not_failure is left out of the counts
    assert "main & 7 & benchmark 0--19 & Clean & 1/2 & 50\\%" in t and "&  &  & Occlusion & 0/2 & 0\\%" in t
    assert "calib & 9 & fresh 2000--2009 & Clean & 2/2 & 100\\%" in t
    assert "fresh placements drawn by LIBERO's sampler" in t
    assert ("Label audit: 3 failed and 1 successful episodes reviewed (1 failure events right, 1 corrected, "
            "1 not failures and left out)") in t
    assert src["main/clean"] == ["s"]


def test_layer_figure_two_panels(tmp_path):
    import matplotlib.image as mpimg

    outs = [str(tmp_path / "f.pdf"), str(tmp_path / "f.png")]
    layer_figure(_metrics([1, 2, 3]), [1, 2, 3], "occlusion", 15, outs)
    assert (tmp_path / "f.pdf").stat().st_size > 1000
    img = mpimg.imread(outs[1])
    assert img.shape[1] > img.shape[0] * 1.5                       # two panels side by side
    with open(outs[0], "rb") as fh:
        assert fh.read(4) == b"%PDF"


def test_online_response_rows(tmp_path):
    """Rollouts run with an online monitor (warning_active recorded) fill the No-op rows."""
    from earlywarn.analysis.labels import fit_subset, label_steps
    from earlywarn.analysis.monitors import LogisticProbe, MonitorMeta, save_monitors
    from earlywarn.analysis.online import online_table
    from earlywarn.traces.shard import write_shard
    from earlywarn.traces.synthetic import WORLD_SPEC, make_shard
    from earlywarn.traces.traceset import TraceSet

    e, s, a, w = make_shard("minivla", "occlusion", 0, 7, list(range(12)), layers=(1,), d=16, signal={1: 3.0},
                         success_p=0.3)
    lab = label_steps(e.assign(failure_t=e["planted_tau"]), s, 5, 3)     # the detectors find the planted tau
    sub = fit_subset(lab[lab["keep"]], None, 3.0, 0)
    lp = LogisticProbe(MonitorMeta(policy="minivla", site="mlp.down_proj", layer=1, d=16, K=5))
    lp.fit(a[1][sub["row"].to_numpy()].astype(np.float32), sub["y"].to_numpy())
    save_monitors(tmp_path / "m.npz", [lp])
    s["warning_active"] = False
    s.loc[s["t"] % 50 == 7, "warning_active"] = True          # one recorded onset per 50 steps
    man = {"policy": "minivla", "site": "mlp.down_proj", "world": WORLD_SPEC,
           "online_warnings": {"response": "noop", "layer": 1, "threshold": 0.5, "kind": "logistic"}}
    p = write_shard(tmp_path / "noop", e, s, a, man, w)
    onl = online_table(TraceSet, {"noop": [str(p)]}, str(tmp_path / "m.npz"), 5, 3, 3)
    assert len(onl) == 1 and (onl["response"].iloc[0], onl["monitor"].iloc[0], onl["layer"].iloc[0]) == ("noop", "logistic", 1)
    r = onl.iloc[0]
    assert r["auroc"] > 0.8 and r["onsets_per_ep"] > 0
    kept = lab[lab["keep"]]
    onsets = s.loc[kept.index][s.loc[kept.index, "warning_active"]]
    assert r["onsets_per_ep"] == pytest.approx(len(onsets) / len(e))
    t = tables.tab_warnings("logistic", _metrics([1]), pd.DataFrame(columns=["fold", "monitor", "layer", "partition",
                                                                              "shift"]), [1], "occlusion", 5, 3,
                            onl)
    _booktabs(t)
    assert re.search(r"No-op & L1 & 0\.\d{3} & 0\.\d{3} &", t)
    f = p / "activations" / "L01.npy"                         # its activations are checksum-verified
    f.write_bytes(f.read_bytes()[:-1] + bytes([f.read_bytes()[-1] ^ 1]))
    from earlywarn.traces.shard import TraceError
    with pytest.raises(TraceError, match="L01.npy does not match its manifest checksum"):
        online_table(TraceSet, {"noop": [str(p)]}, str(tmp_path / "m.npz"), 5, 3, 3)


def test_k_sweep_table():
    by_k = {5: _metrics([1, 2]), 15: _metrics([1, 2]), 30: _metrics([1, 2])}
    by_k[30].loc[by_k[30]["monitor"] == "logistic", "auroc"] = np.nan
    t = tables.tab_k_sweep(by_k, 2, "occlusion", "heldout", 15)
    _booktabs(t)
    rows = [l.strip() for l in t.splitlines() if re.match(r"\s*(\\textbf\{)?\d+", l)]
    assert [r.split(" &")[0] for r in rows] == ["5", "\\textbf{15}", "30"]
    assert "30 & 0.100 & 0.620 & 0.120 & -- &" in t


def test_success_rates_round_half_up():
    assert [latex.rate(k, 40) for k in (5, 7, 1, 0, 40)] == ["13\\%", "18\\%", "3\\%", "0\\%", "100\\%"]
    assert latex.rate(1, 8) == "13\\%" and latex.rate(1, 3) == "33\\%" and latex.rate(2, 3) == "67\\%"
    assert latex.rate(0, 0) == "--"


def _boot_rows(kind, layer, auroc, episode_auroc, variant_rows=("failed", "early", "tm1.00")):
    out = []
    for variant in variant_rows:
        a = auroc if variant == "failed" else (episode_auroc if variant == "tm1.00" else 0.5)
        out.append({"protocol": "heldout", "monitor": kind, "layer": layer, "shift": "occlusion", "variant": variant,
                    "group": "episodes", "group_value": "all", "n_episodes": 12 if variant == "failed" else 20,
                    "auroc": a, "auroc_lo": a - 0.05, "auroc_hi": min(a + 0.05, 1.0), "auprc": 0.3, "auprc_lo": 0.2,
                    "auprc_hi": 0.4, "prevalence": 0.1})
    return out


def test_tab_baselines_lists_every_monitor_with_intervals_and_dashes():
    rows = []
    for kind in ("direction", "logistic", "safemlp", "taufree"):
        rows += _boot_rows(kind, 2, 0.7, 0.8) + _boot_rows(kind, 1, 0.6, 0.6)
    rows += _boot_rows("obsstate", -1, 0.65, np.nan) + _boot_rows("obsimage", -1, 0.9, 0.95)
    rows += _boot_rows("disagreement", -1, 0.5, 0.55)
    t = tables.tab_baselines(pd.DataFrame(rows), [2], "occlusion", 15, {"fit": "main", "evaluate": "test"}, 0.95,
                             2000, SHIFTS, running_max=["SAFE-style MLP"])
    _booktabs(t)
    body = [x.strip() for x in t.splitlines() if " & " in x and "Monitor & Reads" not in x]
    assert [b.split(" & ")[0] for b in body] == [
        "Mean direction", "Logistic probe", "SAFE-style MLP", "Outcome-only contrastive",
        "Robot state + time (logistic)", "Input image (logistic)", "Action disagreement"]
    assert all(" & layer 2 & " in b for b in body[:4]) and "layer 1" not in t      # only baselines.layers
    # step AUROC, AUPRC, early and time-matched (q = 1) ROC-AUC
    assert body[1].endswith("0.700 [0.650, 0.750] & 0.300 [0.200, 0.400] & 0.500 [0.450, 0.550] & "
                            "0.800 [0.750, 0.850] \\\\")
    assert body[4].endswith("& -- \\\\")                       # undefined time-matched AUROC
    assert "$\\tau$ window" in body[1] and "outcome only" in body[3] and "outcome (to $\\tau$)" in body[2]
    assert "12 failed episodes" in t and "all 20 episodes" in t and "SAFE-style MLP is scored max-so-far" in t


def _ev(kind, onset, pauses=0):
    import json
    evs = [{"kind": "pause", "t_onset": 10 * i, "t_confirm": 10 * i + 25, "recovered": True} for i in range(pauses)]
    if kind:
        evs.append({"kind": kind, "t_onset": onset, "t_confirm": onset + 25, "recovered": False})
    return json.dumps(evs)


def test_the_detector_table_counts_pauses_kinds_early_onsets_and_the_audit():
    from earlywarn.analysis.detectors import DetectorParams
    rows = [  # task 0: 2 successes (1 and 3 pauses), 4 failures: stall at 2 (early) and 90, drop at 40, timeout
        dict(success=True, failure_kind=None, failure_t=np.nan, events=_ev(None, 0, 1), audit="right", timing_error=pd.NA),
        dict(success=True, failure_kind=None, failure_t=np.nan, events=_ev(None, 0, 3), audit=None, timing_error=pd.NA),
        dict(success=False, failure_kind="goal_drift", failure_t=2, events=_ev("goal_drift", 2), audit="right", timing_error=0),
        dict(success=False, failure_kind="goal_drift", failure_t=90, events=_ev("goal_drift", 90, 2), audit="wrong", timing_error=-30),
        dict(success=False, failure_kind="drop", failure_t=40, events=_ev("drop", 40), audit="right", timing_error=4),
        dict(success=False, failure_kind="timeout", failure_t=60, events=_ev(None, 0, 1), audit="stale", timing_error=pd.NA),
    ]
    ev = pd.DataFrame(rows).assign(task_id=0, shift="occlusion", excluded=False, shard_path="s/occ")
    r = tables.detector_rows(ev, DetectorParams(), "onset")
    assert (r["episodes"], r["successes"], r["failed"]) == (6, 2, 4)
    assert r["pause_per_success"] == 2.0 and r["pause_per_failure"] == 0.75
    assert (r["kind_drop"], r["kind_goal_drift"], r["kind_timeout"], r["kind_wrong_object"]) == (1, 2, 1, 0)
    assert r["early_share"] == 0.25                        # the stall at 2 (a timeout counts by its onset)
    assert tables.detector_rows(ev, DetectorParams(), "confirm")["early_share"] == pytest.approx(1 / 3)
    assert (r["reviewed_failed"], r["reviewed_success"], r["stale"]) == (3, 1, 1)
    assert r["precision"] == pytest.approx(2 / 3) and r["median_abs_timing_error"] == 4
    tex = tables.tab_detectors(ev, DetectorParams(), "onset", {}, SHIFTS, audit_file="v.csv")
    row = next(l for l in tex.splitlines() if l.strip().startswith("all & all"))
    assert " & 25/0/50/25 & " in row and " & 25\\% & 3/1 & 67\\% & 4.0 \\\\" in row
    assert "1 verdict of the audit file was given on another detected onset" in tex
