"""A bad config fails `snakemake` at parse time, before any job, with one line naming the key
and the allowed values, and leaves results/ untouched (real Snakemake, project Snakefile)."""
import re

import pytest

from offline_fixtures import snakemake, tiny_config, tree_state, write_config, write_shards

CASES = {
    "unknown_shift": ({"collections": {"main": {"seed": 7, "resets": [0, 10], "shifts": ["clean", "fog"]}}},
                      "collections.main.shifts", "clean, occlusion, jitter, color"),
    "horizon_k_zero": ({"labels": {"horizon_k": 0}}, "labels.horizon_k", ">= 1"),
    "horizon_k_negative": ({"labels": {"horizon_k": -5}}, "labels.horizon_k", ">= 1"),
    "layer_not_in_traces": ({"capture": {"layers": [0, 7]}}, "capture.layers", "0..2"),
    "paper_layer_not_in_traces": ({"paper": {"layers": [9]}}, "paper.layers", "0..2"),
    "missing_checkpoint": ({"policy": {"backend": "openvla", "openvla": {"checkpoint_dir": "/nonexistent/openvla-7b"}}},
                           "policy.openvla.checkpoint_dir", "existing directory"),
    "openvla_camera_size": ({"policy": {"backend": "openvla", "openvla": {"checkpoint_dir": "."}},
                             "env": {"camera_size": 128}}, "env.camera_size", "allowed values: 256"),
    "heldout_same_collection": ({"protocols": {"heldout": {"fit": "main", "calibrate": "calib", "evaluate": "main"}}},
                                "protocols.heldout", "disjoint seeds and resets"),
    "heldout_shared_seed": ({"collections": {"test": {"seed": 7, "resets": [20, 30], "shifts": ["clean", "occlusion"]}}},
                            "protocols.heldout", "disjoint seeds and resets"),
    "heldout_shared_resets": ({"collections": {"test": {"seed": 8, "resets": [5, 15], "shifts": ["clean", "occlusion"]}}},
                              "protocols.heldout", "disjoint seeds and resets"),
}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    w = tmp_path_factory.mktemp("cfgerr")
    write_shards(w, tiny_config())          # existing traces hold layers 0, 1, 2
    return w


def _config_lines(res):
    return [l for l in res.stderr.splitlines() + res.stdout.splitlines()
            if l.strip() and not l.startswith(("Config file ", "Using workflow specific profile"))]


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_config_fails_before_any_job(work, case):
    over, key, allowed = CASES[case]
    cfg = write_config(work, tiny_config(**over), f"{case}.yaml")
    before = tree_state(work / "results")
    res = snakemake(work, "-n", configfile=cfg, timeout=120)
    lines = _config_lines(res)
    assert res.returncode != 0
    assert len(lines) == 1, lines                                # one line, nothing else
    assert lines[0].startswith("config: ") and key in lines[0] and allowed in lines[0], lines[0]
    assert "Job stats" not in res.stdout + res.stderr            # no job was scheduled
    assert tree_state(work / "results") == before                # results/ untouched


def test_bad_value_through_command_line_config(work):
    """`--config labels='{horizon_k: 0}'` (nested values arrive as strings) is caught the same
    way, also without -n."""
    cfg = write_config(work, tiny_config(), "ok.yaml")
    before = tree_state(work / "results")
    res = snakemake(work, "--config", "labels={horizon_k: 0}", configfile=cfg, timeout=120)
    lines = _config_lines(res)
    assert res.returncode != 0 and len(lines) == 1, lines
    assert lines[0] == "config: labels.horizon_k = 0 is not allowed (must be >= 1)"
    assert tree_state(work / "results") == before


def test_a_small_configfile_replaces_the_collections(work):
    """config.yaml has main, test and calib; a --configfile naming one collection (and the one
    protocol it can serve) means that one: collections and protocols are replaced, not merged."""
    small = work / "small.yaml"
    small.write_text("collections:\n  main: {seed: 7, resets: [0, 2], shifts: [clean, occlusion]}\n"
                     "protocols:\n  matched_reset: {fit: main, calibrate: main, evaluate: main}\n"
                     "env: {tasks: [0]}\nevaluate: {transfer_shifts: []}\n")
    res = snakemake(work, "-n", "--forceall", configfile=small, timeout=120)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-2000:]
    assert "seed7" in out and "seed8" not in out and "seed9" not in out
    assert "tab_layer_performance_heldout" not in out and "paper_outputs/tab_success.tex" in out


def test_the_quick_config_is_a_small_valid_study(work):
    """config/quick.yaml (README's quick look) layers over config.yaml into one task and five
    small shards; every paper output and audit page is still a target."""
    from offline_fixtures import ROOT

    res = snakemake(work, "-n", "--forceall", configfile=ROOT / "config" / "quick.yaml", timeout=120)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-2000:]
    shards = sorted(set(re.findall(r"results/rollouts/minivla/(\w+)/task(\d+)/seed(\d+)", out)))
    assert shards == [("clean", "4", "7"), ("clean", "4", "8"), ("clean", "4", "9"), ("occlusion", "4", "7"),
                      ("occlusion", "4", "8")]
    assert "paper_outputs/tab_layer_performance_heldout.tex" in out and "results/audit/minivla/K15/calib/index.html" in out
