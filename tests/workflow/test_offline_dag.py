"""The offline DAG with real Snakemake (from a frozen copy of the workflow, so that edits others
make to the checkout meanwhile do not count): synthetic shards placed where the rollout rule
writes them, newer than its inputs (checkpoint, rollout code) -> every paper target; a no-op rebuild schedules nothing; a new
horizon_k reruns label onward and no rollout job, so does a detector threshold or labels.tau
(events onward); a table-only setting reruns only its table."""
import json
import re
import time

import pytest

from offline_fixtures import _BUILT, built_study, snakemake

TARGETS = ["tab_success", "tab_detectors", "tab_layer_performance", "tab_transfer", "tab_clean_warning",
           "tab_direction_warnings", "tab_logistic_warnings", "tab_layer_performance_heldout", "tab_k_sweep",
           "tab_baselines", "tab_conformal", "tab_paired", "tab_time_matched", "tab_task_holdout",
           "tab_added_value"]
FIGURES = ["fig_layer_performance", "fig_score_traces", "fig_time_matched", "fig_aligned", "fig_paired"]


@pytest.fixture(scope="module")
def work():
    w = built_study()
    print(f"\nfull offline build: {_BUILT['build_s']:.1f} s")
    return w


def _jobs(res) -> dict:
    """{rule: count} from a dry run's "Job stats" table."""
    out = {}
    text = res.stdout + res.stderr
    if "Job stats" not in text:
        return out
    block = text.split("Job stats:", 1)[1]
    for line in block.splitlines()[3:]:
        m = re.match(r"^(\w+)\s+(\d+)$", line.strip())
        if not m:
            if line.strip().startswith("total") or not line.strip():
                break
            continue
        out[m.group(1)] = int(m.group(2))
    out.pop("total", None)
    return out


def _skip_if_rollout_code_edited(res) -> None:
    """The rollout rule takes the rollout code as input: a source edit made (by someone else)
    after the shards were written rightly schedules every rollout, which is not what these tests
    are about. Skip in that case only; any other reason for a rollout job fails the test."""
    text = res.stdout + res.stderr
    if "rule rollout:" not in text:
        return
    reasons = re.findall(r"rule rollout:.*?reason: ([^\n]*)", text, flags=re.S)
    code = all(r.startswith("Updated input files:") and all(f.strip().endswith(".py") for f in
               r.split(":", 1)[1].split(",")) for r in reasons)
    if reasons and code:
        pytest.skip("rollout source files were edited after the test wrote its shards")


def test_every_paper_target_with_provenance(work):
    out = work / "paper_outputs"
    assert "rule rollout" not in _BUILT["build"].stdout + _BUILT["build"].stderr
    for name in TARGETS:
        text = (out / f"{name}.tex").read_text()
        assert "\\toprule" in text and "\\bottomrule" in text and not re.search(r"\bnan\b", text, re.I), name
        prov = json.loads((out / f"{name}.tex.prov.json").read_text())
        assert {"git", "config", "config_hash", "inputs", "versions", "rule", "command", "shards"} <= set(prov)
        assert set(prov["git"]) == {"commit", "dirty"}
        assert prov["config"]["labels"]["horizon_k"] == 5
        assert prov["inputs"] and all(re.fullmatch(r"[0-9a-f]{64}", h) for h in prov["inputs"].values())
        assert prov["versions"]["scikit-learn"] and prov["versions"]["numpy"]
        assert any("rollouts" in s for s in prov["shards"])
    for fig in FIGURES:
        for ext in ("pdf", "png"):
            assert (out / f"{fig}.{ext}").stat().st_size > 1000
            assert (out / f"{fig}.{ext}.prov.json").is_file()
    # the synthetic study stores frames and the robot state: every baseline is defined (three intervals a row)
    base = (out / "tab_baselines.tex").read_text()
    for name in ("SAFE-style MLP & layer 2", "Outcome-only contrastive & layer 2", "Robot state + time",
                 "Input image (logistic)"):
        line = next(x for x in base.splitlines() if x.strip().startswith(name))
        assert line.count("[") == 4, line
    # the conformal outputs read the held-out protocol's conformal stage; the layer figure reads
    # the held-out bootstrap beside the matched-reset metrics
    conf = "results/conformal/minivla/K5/heldout.parquet"
    assert conf in json.loads((out / "tab_conformal.tex.prov.json").read_text())["inputs"]
    traces = json.loads((out / "fig_score_traces.png.prov.json").read_text())
    assert {conf, "results/conformal/minivla/K5/heldout_traces.parquet"} <= set(traces["inputs"])
    assert traces["config"]["conformal"]["alphas"] == [0.05, 0.1, 0.2]          # through the stage's sidecar
    assert traces["config_own"]["conformal"] == {"monitor": "logistic", "figure_alpha": 0.1}
    layer = json.loads((out / "fig_layer_performance.png.prov.json").read_text())["inputs"]
    assert {"results/metrics/minivla/K5/matched_reset.parquet", "results/bootstrap/minivla/K5/heldout.parquet"} <= set(layer)
    stage = json.loads((work / (conf + ".prov.json")).read_text())
    assert stage["rule"] == "conformal" and stage["config"]["conformal"]["fit_fraction"] == 0.5
    text = (out / "tab_conformal.tex").read_text()
    assert "P95 controller" in text and "Band $\\alpha=0.1$" in text and "calibration on the clean episodes of calib" in text
    # layers come from the traces (0, 1, 2), not the study's 8/10/16
    assert "Layer 0 & Layer 1 & Layer 2" in (out / "tab_layer_performance.tex").read_text()


def test_noop_rebuild_schedules_nothing(work):
    res = snakemake(work, "-n", "paper_outputs/tab_layer_performance.tex", configfile=_BUILT["config"])
    assert res.returncode == 0, res.stderr[-2000:]
    _skip_if_rollout_code_edited(res)
    assert "Nothing to be done" in res.stdout + res.stderr
    t0 = time.time()
    res = snakemake(work, "paper_outputs/tab_layer_performance.tex", configfile=_BUILT["config"])
    wall = time.time() - t0
    assert res.returncode == 0 and "Nothing to be done" in res.stdout + res.stderr
    print(f"\nno-op snakemake paper_outputs/tab_layer_performance.tex: {wall:.2f} s wall")


@pytest.mark.parametrize("how", ["config", "configfile"])
def test_new_horizon_reruns_label_onward_but_no_rollout(work, how):
    if how == "config":
        res = snakemake(work, "-n", "--config", "labels={horizon_k: 20}", configfile=_BUILT["config"])
    else:
        k20 = work / "k20.yaml"
        k20.write_text("labels:\n  horizon_k: 20\n")
        res = snakemake(work, "-n", "--configfile", str(_BUILT["config"]), str(k20), configfile=None)
    assert res.returncode == 0, res.stderr[-3000:]
    _skip_if_rollout_code_edited(res)
    jobs = _jobs(res)
    print(f"\nhorizon_k=20 dry run ({how}): {jobs}")
    for rule in ("label", "split", "fit", "score", "metrics", "bootstrap", "warnings", "online", "conformal"):
        assert jobs.get(rule, 0) >= 1, (rule, jobs)
    assert jobs.get("paper") == len(TARGETS) + 2 * len(FIGURES) + 1, jobs      # every table, figure and episodes.csv
    for name in ("tab_layer_performance", "tab_layer_performance_heldout", "tab_transfer", "tab_success"):
        assert f"paper_outputs/{name}.tex" in res.stdout
    assert "rollout" not in jobs and "train_policy" not in jobs, jobs
    assert "results/labels/minivla/K20/main.parquet" in res.stdout


@pytest.mark.parametrize("setting", ["labels={tau: confirm}", "labels={detectors: {window: 30}}",
                                     "labels={detectors: {tol: 0.01, drop_fall: 0.08}}"])
def test_tau_or_a_detector_threshold_reruns_events_onward_but_no_rollout(work, setting):
    res = snakemake(work, "-n", "--config", setting, configfile=_BUILT["config"])
    assert res.returncode == 0, res.stderr[-3000:]
    _skip_if_rollout_code_edited(res)
    jobs = _jobs(res)
    print(f"\n{setting} dry run: {jobs}")
    assert "rollout" not in jobs and "rollout_live" not in jobs and "train_policy" not in jobs, jobs
    for rule in ("events", "label", "split", "fit", "score", "metrics", "bootstrap", "warnings", "conformal"):
        assert jobs.get(rule, 0) >= 1, (rule, jobs)
    assert jobs["events"] == 3 and "results/events/minivla/main.parquet" in res.stdout   # one per collection
    for name in ("tab_detectors.tex", "episodes.csv", "tab_success.tex", "tab_layer_performance.tex"):
        assert f"paper_outputs/{name}" in res.stdout


def test_episodes_csv_matches_tab_success(work):
    """paper_outputs/episodes.csv recounts tab_success for every collection and condition."""
    import pandas as pd

    ep = pd.read_csv(work / "paper_outputs" / "episodes.csv")
    assert list(ep.columns) == ["collection", "shift", "task", "scene", "seed", "success", "failure_kind",
                                "tau_onset", "tau_confirm", "n_steps", "audit"]
    tab = (work / "paper_outputs" / "tab_success.tex").read_text()
    ep = ep[ep["audit"] != "not_failure"]
    n_rows = 0
    for (col, shift), g in ep.groupby(["collection", "shift"]):
        label = {"clean": "Clean", "occlusion": "Occlusion", "jitter": "Camera jitter", "color": "Color shift"}[shift]
        assert re.search(rf"& {label} & {int(g['success'].sum())}/{len(g)} &", tab), (col, shift)
        n_rows += 1
    assert n_rows == tab.count("\\%") and n_rows == 9               # main 4 shifts, test 4, calib 1
    failed = ep[~ep["success"]]
    assert failed["tau_onset"].notna().all() and ep.loc[ep["success"], "tau_onset"].isna().all()
    assert (failed["tau_confirm"] >= failed["tau_onset"]).all()


def test_table_only_setting_reruns_only_that_table(work):
    res = snakemake(work, "-n", "--config", "evaluate={transfer_shifts: [jitter]}", configfile=_BUILT["config"])
    assert res.returncode == 0, res.stderr[-3000:]
    _skip_if_rollout_code_edited(res)
    jobs = _jobs(res)
    assert jobs == {"paper": 1, "all": 1}, jobs
    assert re.search(r"output: paper_outputs/tab_transfer\.tex\b", res.stdout), res.stdout[-2000:]


@pytest.mark.parametrize("setting, expected", [
    # the figure and the two tables that show the band at figure_alpha (tab_conformal, tab_task_holdout)
    ("conformal={figure_alpha: 0.2}", {"paper": 4, "all": 1}),
    # the stage of both protocols that read it (heldout, task_holdout), those tables and the figure
    ("conformal={alphas: [0.1, 0.2]}", {"conformal": 2, "paper": 4, "all": 1}),
])
def test_conformal_settings_rerun_what_they_reach(work, setting, expected):
    res = snakemake(work, "-n", "--config", setting, configfile=_BUILT["config"])
    assert res.returncode == 0, res.stderr[-3000:]
    _skip_if_rollout_code_edited(res)
    jobs = _jobs(res)
    assert jobs == expected, jobs
    assert "paper_outputs/fig_score_traces.png" in res.stdout
