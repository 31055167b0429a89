"""End to end: the real Snakemake DAG on a tiny config in real LIBERO.

rollout (real LIBERO-10 scene, the embedded mini-VLA acting in closed loop, every-layer capture,
the world state) → events (the detectors on it) → label → split → fit → evaluate → bootstrap → every paper table and the layer figure, each with
its provenance sidecar, then ``earlywarn audit`` on one table. One task, a handful of 24-step
episodes, so the whole DAG runs in a few minutes on a 2-core machine.

The policy is the committed checkpoint (``resources/minivla/policy.pt``) when it exists, else an
untrained mini-VLA the test builds (same architecture and hook site; it fails every episode,
which the offline half must report as undefined metrics, not crash on).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")

pytestmark = [pytest.mark.libero, pytest.mark.e2e]


def _tiny_config(tmp: Path) -> dict:
    ckpt = ROOT / "resources" / "minivla" / "policy.pt"
    if not ckpt.exists():
        from earlywarn.policies.minivla.policy import MiniVLA

        ckpt = tmp / "untrained_policy.pt"
        MiniVLA.build_untrained(seed=0).save(ckpt)
    return {
        "policy": {"backend": "minivla", "minivla": {"checkpoint": str(ckpt)}},
        "env": {"tasks": [0], "max_steps": 24, "num_steps_wait": 2},
        "collections": {
            "main": {"seed": 7, "resets": [0, 2], "shifts": ["clean", "occlusion"]},
            "test": {"seed": 8, "resets": [2, 4], "shifts": ["clean", "occlusion"]},
            "calib": {"seed": 9, "resets": [4, 5], "shifts": ["clean"]},
        },
        "disagreement": {"enabled": True, "samples": 2},
        "labels": {"horizon_k": 3, "band_factor": 2, "k_sweep": [3], "audit_file": None},   # not the study's verdicts
        "evaluate": {"transfer_shifts": []},
        "bootstrap": {"draws": 50},
        # online-response rollouts: heldout's logistic probe at the deepest layer runs live
        "responses": {"protocol": "heldout", "monitors": ["logistic"], "layers": ["deepest"],
                      "collections": {"noop": {"seed": 17, "resets": [2, 3], "shifts": ["occlusion", "clean"]},
                                      "abort": {"seed": 19, "resets": [2, 3], "shifts": ["occlusion"]}}},
    }


def _snakemake(workdir: Path, *args: str, timeout: int = 1500) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"))
    cmd = [str(SNAKEMAKE), "--snakefile", str(ROOT / "Snakefile"), "--directory", str(workdir),
           "--configfile", str(workdir / "tiny.yaml"), "--cores", "2", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    work = tmp_path_factory.mktemp("e2e")
    (work / "tiny.yaml").write_text(yaml.safe_dump(_tiny_config(work)))
    res = _snakemake(work)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-6000:]
    return work, res


def test_dag_builds_every_paper_output(built):
    work, _ = built
    out = work / "paper_outputs"
    names = ["tab_success", "tab_detectors", "tab_layer_performance", "tab_transfer", "tab_clean_warning",
             "tab_direction_warnings", "tab_logistic_warnings", "tab_layer_performance_heldout", "tab_baselines",
             "tab_paired", "tab_time_matched", "tab_added_value"]
    for name in names:
        tex = out / f"{name}.tex"
        assert tex.exists(), f"missing {tex}"
        body = tex.read_text()
        assert "\\toprule" in body and "\\bottomrule" in body, name
        assert "nan" not in body.lower(), f"{name} prints NaN instead of --"
        prov = json.loads((out / f"{name}.tex.prov.json").read_text())
        assert prov["inputs"], name
    for ext in ("pdf", "png"):
        for fig in ("fig_layer_performance", "fig_time_matched", "fig_aligned", "fig_paired"):
            assert (out / f"{fig}.{ext}").stat().st_size > 1000, fig


def test_label_audit_pages_show_every_episode_with_the_scene_and_the_policys_input(built):
    """The default target includes one audit page per collection: a sheet for every episode of the
    tiny real rollouts (failed first), from frames that hold the scene before the shift beside
    the policy's shifted input."""
    import numpy as np
    import pandas as pd

    from earlywarn.traces.shard import read_shard

    work, _ = built
    for col, seed, shifts in (("main", 7, ("clean", "occlusion")), ("calib", 9, ("clean",))):
        page = (work / "results" / "audit" / "minivla" / col / "index.html").read_text()
        events = pd.read_parquet(work / "results" / "events" / "minivla" / f"{col}.parquet")
        eids = []
        for shift in shifts:
            sh = read_shard(work / "results" / "rollouts" / "minivla" / shift / "task0" / f"seed{seed}")
            assert sh.has_frames and sh.frames([0])[0].shape == (128, 128, 3)
            scene, seen = sh.frames([5], scene=True)[0], sh.frames([5])[0]
            assert (shift == "clean") == np.array_equal(scene, seen)       # the occluder is only in the input
            eids += list(sh.episodes["episode_id"])
        assert sorted(eids) == sorted(events["episode_id"])
        n_f = int((~events["success"]).sum())
        assert f"{len(eids)} episodes, {n_f} failed" in page
        for eid in eids:
            jpg = work / "results" / "audit" / "minivla" / col / "sheets" / (eid.replace("/", "_") + ".jpg")
            assert jpg.stat().st_size > 5000 and jpg.name in page


def test_rollout_shards_are_real_closed_loop_traces(built):
    import numpy as np

    from earlywarn.traces.shard import read_shard

    work, _ = built
    shard_dir = work / "results" / "rollouts" / "minivla" / "occlusion" / "task0" / "seed7"
    sh = read_shard(shard_dir, verify=True)
    eps, steps = sh.episodes, sh.steps
    assert list(eps["reset_id"]) == [0, 1]
    assert (eps["n_steps"] > 0).all()
    assert len(steps) == int(eps["n_steps"].sum())
    # every decoder layer of the policy was captured in the same rollout
    assert len(sh.layers) >= 2
    a = sh.activations(sh.layers[0])
    assert a.dtype == np.float16 and a.shape[0] == len(steps)
    # the policy acted: actions vary over time (closed loop, not a constant)
    acts = steps[[f"action_{i}" for i in range(7)]].to_numpy()
    assert np.ptp(acts[:, :6], axis=0).max() > 0
    assert "disagreement" in steps.columns and np.isfinite(steps["disagreement"]).all()


def test_noop_rebuild_and_audit(built):
    work, _ = built
    res = _snakemake(work, "-n", "paper_outputs/tab_layer_performance.tex")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Nothing to be done" in res.stdout + res.stderr
    audit = subprocess.run(
        [str(Path(sys.executable).with_name("earlywarn")), "audit",
         str(work / "paper_outputs" / "tab_layer_performance.tex")],
        capture_output=True, text=True, cwd=work, timeout=300)
    assert audit.returncode == 0, audit.stdout + audit.stderr
    assert "seed7" in audit.stdout


def test_online_response_rollouts_fill_the_warning_rows(built):
    """The responses.* collections ran through the rollout rule with heldout's fitted logistic
    probe (deepest layer) and the threshold its warnings stage calibrated: their shards record
    the live warnings, the online stage summarises them, and the No-op / Abort rows of the
    logistic warning table and the No-op row of tab_clean_warning are built from them."""
    import pandas as pd

    from earlywarn.traces import shard as trace

    work, _ = built
    live = work / "results/rollouts/minivla/occlusion/task0/seed17_noop_logistic_Ldeepest"
    sh = trace.read_shard(live, verify=True)
    ow = sh.manifest["online_warnings"]
    assert ow["response"] == "noop" and ow["kind"] == "logistic" and ow["layer"] == max(sh.layers)
    w = pd.read_parquet(work / "results/warnings/minivla/K3/heldout.parquet")
    theta = w[(w["fold"] == "all") & (w["monitor"] == "logistic") & (w["layer"] == ow["layer"])
              & (w["partition"] == "calibrate")]["threshold"].iloc[0]
    assert ow["threshold"] == theta                        # the calibrated one, not a constant
    assert "warning_active" in sh.steps.columns
    on = pd.read_parquet(work / "results/online/minivla/K3/heldout.parquet")
    got = {(r.response, r.shift) for r in on.itertuples()}
    assert got == {("noop", "occlusion"), ("noop", "clean"), ("abort", "occlusion")}, got
    assert (on["threshold"] == theta).all() and (on["n_episodes"] == 1).all()
    tex = (work / "paper_outputs/tab_logistic_warnings.tex").read_text()
    lines = tex.splitlines()
    start = next(i for i, l in enumerate(lines) if l.strip().startswith("No-op &"))
    noop = next(l for l in lines[start:] if f"& L{ow['layer']} &" in l)
    assert noop.split("&")[6].strip() != "--", noop        # onsets/ep measured live
    assert lines[start].split("&")[6].strip() == "--"      # a layer that did not run live: a dash
    clean = (work / "paper_outputs/tab_clean_warning.tex").read_text()
    assert any(l.strip().startswith("No-op L") for l in clean.splitlines()), clean
    prov = json.loads((work / "paper_outputs/tab_logistic_warnings.tex.prov.json").read_text())
    assert any("seed17_noop_logistic_Ldeepest" in json.dumps(v) for v in prov.values())


def test_another_live_layer_reruns_the_live_rollouts_only(built):
    """Changing the layer that runs live plans new online-response rollouts and what reads
    them, and nothing upstream of the fit stage (no passive rollout, label, split or fit)."""
    work, _ = built
    cfg = yaml.safe_load((work / "tiny.yaml").read_text())
    cfg["responses"]["layers"] = [1]
    (work / "tiny_layer1.yaml").write_text(yaml.safe_dump(cfg))
    res = subprocess.run([str(SNAKEMAKE), "--snakefile", str(ROOT / "Snakefile"), "--directory", str(work),
                          "--configfile", str(work / "tiny_layer1.yaml"), "--cores", "2", "-n"],
                         capture_output=True, text=True, timeout=300)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-3000:]
    jobs = {l.split()[0] for l in out.split("Job stats:")[1].splitlines()[3:] if l.strip() and l.split()[0] != "total"}
    assert "rollout_live" in jobs and "online" in jobs, jobs
    assert not jobs & {"rollout", "label", "split", "fit", "score", "warnings"}, jobs


def test_every_rule_benchmarks_its_jobs_and_runtimes_reads_them(built):
    """Each job of the real DAG left logs/benchmark/<rule>/<job>.tsv; ``earlywarn runtimes``
    gives one row per stage that ran, and the rollout stage's steps are its shards' steps."""
    from earlywarn import runtimes
    from earlywarn.traces.shard import read_shard

    work, _ = built
    jobs = runtimes.read_benchmarks(work / "logs")
    ran = set(jobs["rule"])
    assert {"rollout", "rollout_live", "events", "label", "audit", "split", "fit", "score", "metrics", "bootstrap",
            "warnings", "conformal", "online", "paper"} <= ran, ran
    shards = sorted((work / "results" / "rollouts" / "minivla").glob("*/task0/seed*"))
    passive = [s for s in shards if "_" not in s.name]
    assert (jobs["rule"] == "rollout").sum() == len(passive)
    jobs["steps"] = runtimes.rollout_steps(jobs, work / "results")
    t = runtimes.stage_table(jobs).set_index("stage")
    assert t.loc["rollout", "steps"] == sum(len(read_shard(s).steps) for s in passive)
    assert 0 < t.loc["rollout", "wall_s"] <= t.loc["rollout", "job_s"]
    assert t.loc["total", "wall_s"] <= t.loc["total", "end"] - t.loc["total", "start"] + 1e-6
    assert (t.loc["paper", "jobs"]) == len(list((work / "paper_outputs").glob("*.prov.json")))
