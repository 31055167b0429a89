"""The conformal outputs end to end on synthetic shards: the conformal stage (band beside the
percentile controller, example traces) and its two paper outputs through the paper stage
(tab_conformal, fig_score_traces, each with a sidecar), and the layer figure's held-out points."""
import json
import re

import numpy as np
import pandas as pd
import pytest

from earlywarn import stages
from earlywarn.analysis.bootstrap import bootstrap_table
from earlywarn.analysis.conformal import TRACE_COLUMNS
from earlywarn.analysis.evaluate import metrics_table, score_split
from earlywarn.analysis.fitting import fit_monitors
from earlywarn.config import load_config, subset
from earlywarn.paper import registry, tables
from earlywarn.paper.figures import layer_figure, score_traces_figure
from offline_fixtures import shard_set, tiny_config

SPEC = {"fit": "main", "calibrate": "calib", "evaluate": "test"}
PROTOCOLS = {"matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"}, "heldout": SPEC}


def _cfg(**over):
    return load_config(tiny_config(labels={"horizon_k": 5}, protocols=PROTOCOLS, **over))


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Fit on seed 7, calibrate on 40 clean seed-9 episodes, evaluate on seed 8 (K = 5)."""
    root = tmp_path_factory.mktemp("conf")
    fts, flab = shard_set(root / "fit", [("occlusion", 0, 7, range(0, 24)), ("clean", 0, 7, range(0, 24))],
                          layers=(0, 1))
    ets, elab = shard_set(root / "ev", [("occlusion", 0, 8, range(24, 48)), ("clean", 0, 8, range(24, 48)),
                                        ("clean", 0, 9, range(0, 40))], layers=(0, 1))
    eps = ets.episodes
    split = {"protocol": "heldout", "folds": [{
        "name": "all", "heldout_task": None, "fit": sorted(flab["episode_id"].unique()),
        "calibrate": sorted(eps.loc[eps["seed"] == 9, "episode_id"]),
        "evaluate": sorted(eps.loc[eps["seed"] == 8, "episode_id"])}]}
    cfg = _cfg()
    mons = fit_monitors(fts, flab, split, [0, 1], cfg, "heldout")
    sc = score_split(ets, elab, split, mons, [0, 1])
    path = root / "scores.parquet"
    sc.to_parquet(path)
    elab = elab.assign(collection=np.where(elab["seed"] == 9, "calib", np.where(elab["seed"] == 8, "test", "main")))
    elab.to_parquet(root / "labels.parquet")
    return {"root": root, "scores": path, "sc": sc, "cfg": cfg, "labels": root / "labels.parquet"}


def _conformal_stage(study, tmp_path):
    cfg = study["cfg"]
    out = stages.Named(conformal=str(tmp_path / "conformal.parquet"), traces=str(tmp_path / "traces.parquet"))
    keys = ["labels.horizon_k", "fit.shift", "warnings", "conformal"]
    stages.conformal(stages.Named(scores=str(study["scores"])), out,
                     stages.Named(cfg=subset(cfg, keys), protocol="heldout"), [str(tmp_path / "log")])
    return out


def test_conformal_stage_writes_both_tables_with_sidecars(study, tmp_path):
    out = _conformal_stage(study, tmp_path)
    tab, tr = pd.read_parquet(out.conformal), pd.read_parquet(out.traces)
    assert set(tab["method"]) == {"percentile", "conformal"}
    assert sorted(tab["alpha"].dropna().unique()) == [0.05, 0.1, 0.2]
    assert {"logistic", "direction", "disagreement"} <= set(tab["monitor"])
    assert set(tab["shift"]) == {"clean", "occlusion"}
    n = study["sc"].query("partition == 'calibrate' and success")["episode_id"].nunique()
    assert (tab["n_calibration"] == n).all() and (tab["n_fit"] + tab["n_cal"] == n).all()
    assert list(tr.columns) == TRACE_COLUMNS and set(tr["shift"]) == {"occlusion"}
    eps = tr.drop_duplicates("episode_id")
    assert eps["success"].sum() == 3 and (~eps["success"]).sum() == 3     # conformal.examples = 3 each
    for p in (out.conformal, out.traces):
        prov = json.loads(open(p + ".prov.json").read())
        assert prov["rule"] == "conformal" and prov["config"]["conformal"]["alphas"] == [0.05, 0.1, 0.2]


def _paper(name, inputs, tmp_path, cfg, exts=("tex",)):
    files = [str(tmp_path / f"{name}.{e}") for e in exts]
    params = stages.Named(name=name, cfg=subset(cfg, registry.config_keys(registry.outputs(cfg)[name])))
    for f in files:
        stages.paper(stages.Named(**inputs), stages.Named(out=f, prov=f + ".prov.json"), params,
                     [str(tmp_path / f"{name}.log")])
    return files


def test_tab_conformal_through_the_paper_stage(study, tmp_path):
    out = _conformal_stage(study, tmp_path)
    cfg = study["cfg"]
    (f,) = _paper("tab_conformal", {"conformal": [out.conformal], "labels": [str(study["labels"])]}, tmp_path, cfg)
    text = open(f).read()
    assert text.startswith("\\begin{table}[H]") and "\\bottomrule" in text and not re.search(r"\bnan\b", text)
    assert "\\label{tab:conformal}" in text
    assert "P95 controller" in text and "Band $\\alpha=0.1$" in text          # conformal.figure_alpha
    # every monitor and baseline, the deepest shown layer's activation monitors first
    for name in ("Logistic probe (L1) &", "Mean direction (L1) &", "Step index $t$ &", "Task $\\times$ time prior &",
                 "Robot motion (logistic) &", "Policy action (logistic) &"):
        assert name in text, name
    tab = pd.read_parquet(out.conformal)
    r = tab[(tab.monitor == "logistic") & (tab.layer == 1) & (tab["shift"] == "occlusion")
            & (tab.method == "conformal") & (tab.alpha == 0.1)].iloc[0]
    cells = f"{r.tpr:.2f} & {r.tnr:.2f} & {r.bal_acc:.2f}"
    assert cells in text
    assert f"({int(r.n_failed)} failed, {int(r.n_success)} successful" in text
    prov = json.loads(open(f + ".prov.json").read())
    assert prov["config"]["conformal"]["alphas"] == [0.05, 0.1, 0.2] and prov["row_shards"]["calibration rows"]


def test_tab_conformal_says_too_few_for_a_too_small_calibration_set():
    base = {"fold": "all", "monitor": "logistic", "layer": 3, "shift": "occlusion", "window": 15.0,
            "n_calibration": 4, "n_fit": 2, "n_cal": 2, "n_episodes": 10, "n_failed": 5, "n_success": 5,
            "early": 0.0, "det_time": np.nan, "lead_mean": np.nan, "percentile": np.nan, "threshold": np.nan}
    rows = [{**base, "method": "percentile", "alpha": np.nan, "percentile": 95.0, "threshold": 0.7, "c": np.nan,
             "tpr": 0.8, "tnr": 0.4, "bal_acc": 0.6, "det_time": 0.5},
            {**base, "method": "conformal", "alpha": 0.1, "c": np.inf, "tpr": 0.0, "tnr": 1.0, "bal_acc": 0.5}]
    text = tables.tab_conformal(pd.DataFrame(rows), 3, "occlusion", 5, SPEC, 0.1, {"occlusion": "Occlusion"})
    # the controller's TPR TNR bACC Det., then the band's c (too few: 2 < 9 for alpha 0.1) and its four
    assert "Logistic probe (L3) & 0.80 & 0.40 & 0.60 & 0.50 & too few (2$<$9) & 0.00 & 1.00 & 0.50 & -- &" in text
    assert "occlusion episodes (5 failed, 5 successful" in text and "$n=2$" in text and "infty" not in text
    from earlywarn.analysis.conformal import conformal_rank, min_calibration
    assert min_calibration(0.1) == 9 and min_calibration(0.05) == 19
    assert conformal_rank(9, 0.1) == 9 and conformal_rank(8, 0.1) == 9


def test_fig_score_traces_through_the_paper_stage(study, tmp_path):
    out = _conformal_stage(study, tmp_path)
    cfg = study["cfg"]
    files = _paper("fig_score_traces", {"traces": [out.traces], "conformal": [out.conformal],
                                        "labels": [str(study["labels"])]}, tmp_path, cfg, ("pdf", "png"))
    for f in files:
        assert open(f, "rb").read(4) in (b"%PDF", b"\x89PNG")
        prov = json.loads(open(f + ".prov.json").read())
        assert prov["rule"] == "paper_fig_score_traces" and prov["row_shards"]["all rows"]
    png = open(files[1], "rb").read()
    _paper("fig_score_traces", {"traces": [out.traces], "conformal": [out.conformal],
                                "labels": [str(study["labels"])]}, tmp_path, cfg, ("png",))
    assert open(files[1], "rb").read() == png                        # deterministic bytes
    bad = _cfg(conformal={"monitor": "direction"})               # traces without it: a one-line error
    tr = pd.read_parquet(out.traces)
    tr[tr.monitor != "direction"].to_parquet(tmp_path / "t2.parquet")
    with pytest.raises(Exception, match="conformal.monitor"):
        _paper("fig_score_traces", {"traces": [str(tmp_path / "t2.parquet")], "conformal": [out.conformal],
                                    "labels": [str(study["labels"])]}, tmp_path, bad, ("png",))


def test_score_traces_figure_marks_tau_window_threshold_band_and_onsets(study, tmp_path):
    out = _conformal_stage(study, tmp_path)
    tr = pd.read_parquet(out.traces)
    entries = dict(score_traces_figure(tr, "logistic", 1, 0.2, 5, [str(tmp_path / "f.png")], "occlusion"))
    for label in ("Logistic probe score (L1)", "P95 threshold", "Failure step τ", "Label window [τ−5, τ)"):
        assert label in entries, entries
    assert ("Conformal band (α=0.2)" in entries) == bool(np.isfinite(tr[tr.alpha == 0.2]["band"]).any())
    if tr[(tr.monitor == "logistic") & (tr.layer == 1)]["p95_onset"].any():
        assert entries["P95 warning onset"] == "v"
    if tr[(tr.monitor == "logistic") & (tr.layer == 1) & (tr.alpha == 0.2)]["flag"].any():
        assert entries["Band crossing (first)"] == "*"
    assert (tmp_path / "f.png").stat().st_size > 1000
    # with no successful episodes the figure has one row of panels, not an empty second one
    import matplotlib.image as mpimg

    failed_only = tr[~tr["success"].astype(bool)]
    assert len(failed_only) and len(failed_only) < len(tr)
    score_traces_figure(failed_only, "logistic", 1, 0.2, 5, [str(tmp_path / "g.png")], "occlusion")
    h2, h1 = mpimg.imread(tmp_path / "f.png").shape[0], mpimg.imread(tmp_path / "g.png").shape[0]
    assert h1 < 0.75 * h2, (h1, h2)


def test_layer_figure_draws_heldout_points_with_intervals(study, tmp_path):
    sc = study["sc"]
    m = metrics_table(sc, "matched_reset")
    boot, _ = bootstrap_table(sc, draws=50, protocol="heldout")
    plain = layer_figure(m, [0, 1], "occlusion", 5, [str(tmp_path / "a.png")])
    both = layer_figure(m, [0, 1], "occlusion", 5, [str(tmp_path / "b.png")], boot=boot)
    assert ("Logistic probe", "s") in both and ("Mean direction", "o") in both
    assert ("Held-out, 95% bootstrap interval (open)", "o") in both and not any("eld-out" in l for l, _ in plain)
    assert (tmp_path / "a.png").read_bytes() != (tmp_path / "b.png").read_bytes()
    layer_figure(m, [0, 1], "occlusion", 5, [str(tmp_path / "c.png")], boot=boot)
    assert (tmp_path / "c.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    # another figure drawn first in the same process leaves no style behind (the paper rule runs
    # its writers in one process, in an order that differs between local and Slurm runs)
    import matplotlib.pyplot as plt

    tr = pd.read_parquet(_conformal_stage(study, tmp_path).traces)
    before = dict(plt.rcParams)
    score_traces_figure(tr, "logistic", 1, 0.2, 5, [str(tmp_path / "s.png")], "occlusion")
    assert dict(plt.rcParams) == before
    layer_figure(m, [0, 1], "occlusion", 5, [str(tmp_path / "e.png")], boot=boot)
    assert (tmp_path / "e.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    # a percentile interval that does not contain its point estimate (small samples) is drawn,
    # not an error (a Slurm test's tiny study once had AUPRC above its interval's top)
    odd = boot.copy()
    for metric in ("auroc", "auprc"):
        odd[f"{metric}_hi"] = np.minimum(odd[f"{metric}_hi"], odd[metric] - 0.01)
        odd[f"{metric}_lo"] = np.minimum(odd[f"{metric}_lo"], odd[f"{metric}_hi"] - 0.01)
    assert ((odd["auprc"] > odd["auprc_hi"]) & odd["auprc"].notna()).any()
    layer_figure(m, [0, 1], "occlusion", 5, [str(tmp_path / "d.png")], boot=odd)
    assert (tmp_path / "d.png").stat().st_size > 1000


def test_layer_figure_output_reads_the_heldout_bootstrap_only_when_configured():
    out = registry.outputs()["fig_layer_performance"]
    assert out.inputs["bootstrap"] == registry.Input("bootstrap", "heldout", optional=True)
    cfg = _cfg()
    assert {"tab_conformal", "fig_score_traces"} <= set(registry.outputs(cfg))
    cfg2 = load_config(tiny_config(protocols={"matched_reset": {"fit": "main", "calibrate": "main",
                                                                 "evaluate": "main"}}))
    assert not {"tab_conformal", "fig_score_traces"} & set(registry.outputs(cfg2))


def test_figure_alpha_must_be_one_of_the_alphas():
    from earlywarn.config import ConfigError

    with pytest.raises(ConfigError, match="conformal.figure_alpha"):
        _cfg(conformal={"alphas": [0.05, 0.2], "figure_alpha": 0.1})
    assert _cfg(conformal={"alphas": [0.05, 0.2], "figure_alpha": 0.2})["conformal"]["smooth"] == 9
    with pytest.raises(ConfigError, match="conformal.monitor = 'logistic' is not fitted"):
        _cfg(fit={"monitors": ["direction"]})


def test_score_traces_figure_without_episodes_is_an_empty_figure(tmp_path):
    empty = pd.DataFrame({c: [] for c in TRACE_COLUMNS})
    assert score_traces_figure(empty, "logistic", 3, 0.1, 15, [str(tmp_path / "e.png")]) == []
    assert (tmp_path / "e.png").stat().st_size > 1000


def test_an_infinite_band_is_a_legend_note(study, tmp_path):
    out = _conformal_stage(study, tmp_path)
    tr = pd.read_parquet(out.traces).assign(band=np.inf, flag=False)
    entries = dict(score_traces_figure(tr, "logistic", 1, 0.1, 5, [str(tmp_path / "f.png")], "occlusion"))
    assert "Conformal band (α=0.1) = +∞: too few calibration successes" in entries
    assert "Conformal band (α=0.1)" not in entries and "Band crossing (first)" not in entries


def test_the_time_matched_figure_draws_one_panel_per_family_with_the_clock_as_reference(tmp_path):
    """Activations, observations (and the trace's disagreement) and clocks each get a panel; the
    task x time prior is the reference line of the panels it is not in; a monitor without a
    finite time-matched value is not drawn."""
    import numpy as np

    from earlywarn.analysis.evaluate import QUANTILES
    from earlywarn.paper.figures import time_matched_figure
    from earlywarn.paper.tables import time_matched_kinds

    rows = []
    for kind, layer, value in (("logistic", 2, 0.7), ("direction", 2, 0.6), ("obsimage", -1, 0.55),
                               ("taskclock", -1, 0.65), ("stepindex", -1, 0.5), ("disagreement", -1, 0.6),
                               ("velocity", -1, np.nan)):
        for v in [f"tm{q:.2f}" for q in QUANTILES] + ["early"]:
            rows.append(dict(monitor=kind, layer=layer, shift="occlusion", group="episodes", variant=v,
                             auroc=value, auroc_lo=value - 0.1, auroc_hi=value + 0.1))
    boot = pd.DataFrame(rows)
    panels = dict(time_matched_figure(boot, time_matched_kinds(boot, 2), "occlusion", [str(tmp_path / "t.png")]))
    assert (tmp_path / "t.png").stat().st_size > 1000
    ref = "Task x time prior (reference)"
    assert panels["The policy's activations"] == [ref, "Mean direction (L2)", "Logistic probe (L2)"]
    assert panels["Observations, the policy's output"] == [ref, "Input image (logistic)", "Action disagreement"]
    assert panels["Clocks (no observation)"] == ["Step index t", "Task x time prior"]


def test_the_time_matched_figure_without_a_defined_curve_says_so_without_a_warning(tmp_path):
    """No failed or no successful episode: every ROC-AUC is NaN; one panel says why, and no
    legend of nothing is asked for (its warning once crashed a Slurm run's paper job)."""
    import warnings

    import numpy as np

    from earlywarn.analysis.evaluate import QUANTILES
    from earlywarn.paper.figures import time_matched_figure
    from earlywarn.paper.tables import time_matched_kinds

    boot = pd.DataFrame([dict(monitor="logistic", layer=2, shift="occlusion", group="episodes", variant=v,
                              auroc=np.nan, auroc_lo=np.nan, auroc_hi=np.nan)
                         for v in [f"tm{q:.2f}" for q in QUANTILES] + ["early"]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        panels = time_matched_figure(boot, time_matched_kinds(boot, 2), "occlusion", [str(tmp_path / "t.png")])
    assert panels == [("", [])] and (tmp_path / "t.png").stat().st_size > 1000
