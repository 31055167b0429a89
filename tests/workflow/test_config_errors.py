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
    # issue 13: the policy's training scenes may not be evaluation scenes
    "demos_on_benchmark_init_states": ({"demos": {"placement": "benchmark", "resets": [0, 50]}},
                                       "demos.resets", "use demos.placement: fresh"),
    "demo_placement_seed_is_a_collection_seed": ({"demos": {"placements": [0, 100]}},
                                                 "demos.placements", "disjoint from every collection seed"),
    "fresh_collection_on_demo_placements": (
        {"collections": {"fresh": {"seed": 10, "resets": [1040, 1060], "placement": "fresh", "shifts": ["clean"]}}},
        "demos.placements", "evaluated on scenes it was trained on"),
    "task_placements_hold_a_collection_seed": ({"demos": {"task_placements": {"4": [5, 60]}}},
                                              "demos.task_placements.4", "disjoint from every collection seed"),
    "fresh_collection_on_task_placements": (
        {"demos": {"task_placements": {"0": [1200, 1300]}},
         "collections": {"fresh": {"seed": 10, "resets": [1280, 1290], "placement": "fresh", "shifts": ["clean"]}}},
        "demos.task_placements.0", "evaluated on scenes it was trained on"),
    "task_placements_empty": ({"demos": {"task_placements": {"4": [1100, 1000]}}},
                              "demos.task_placements.4", "start >= stop"),
    "dagger_placement_seed_is_a_collection_seed": ({"train": {"dagger": {"rounds": 1, "placements": [5, 10]}}},
                                                   "train.dagger.placements", "disjoint from every collection seed"),
    "dip_start_range_reversed": ({"demos": {"dip": {"start": [30, 8]}}}, "demos.dip.start", "lo <= hi"),
    "benchmark_resets_past_50": ({"collections": {"test": {"seed": 8, "resets": [20, 60], "shifts": ["clean", "occlusion"]}}},
                                 "collections.test.resets", "stop <= 50"),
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
    assert "paper_outputs/tab_layer_performance_heldout.tex" in out and "results/audit/minivla/calib/index.html" in out


def test_a_fresh_collection_and_a_benchmark_collection_may_share_numbers(work):
    """Fresh placement seeds 0-9 are not benchmark init states 0-9: a held-out protocol over a
    benchmark and a fresh collection with the same numbers parses."""
    over = {"collections": {"test": {"seed": 8, "resets": [0, 10], "placement": "fresh", "shifts": ["clean", "occlusion"]}}}
    cfg = write_config(work, tiny_config(**over), "fresh_ok.yaml")
    res = snakemake(work, "-n", configfile=cfg, timeout=120)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]


def test_the_default_config_has_the_reference_scale(work):
    """config.yaml (issue 32): the five default tasks; main 20 scenes per task in clean and
    occlusion, test 20 others per task in every shift (100 episodes per condition), calib 10;
    the strength sweep on held-out scenes; both monitors live; the pre-registered held-out sets
    (issue 44) on fresh placements no other collection, demonstration or DAgger round uses; it
    plans every shard (no job runs)."""
    from offline_fixtures import ROOT

    from earlywarn.config import load_config

    cfg = load_config()
    tasks = cfg["env"]["tasks"]
    assert tasks == [0, 1, 2, 4, 6]
    cols = cfg["collections"]
    per_condition = {n: len(tasks) * (c["resets"][1] - c["resets"][0]) for n, c in cols.items()}
    assert per_condition["main"] == per_condition["test"] == 100 and per_condition["calib"] == 50
    assert cols["main"]["shifts"] == ["clean", "occlusion"]
    assert cols["test"]["shifts"] == ["clean", "occlusion", "jitter", "color"]
    assert cols["fresh"]["placement"] == "fresh"
    sweep = cfg["strength_sweep"]["collections"]
    strengths = sorted(cols[n].get("strength", cfg["shift"]["strength"]) for n in sweep)
    assert strengths == [0.15, 0.25, 0.35, 0.5] and min(per_condition[n] for n in sweep) >= 25
    test_scenes = set(range(*cols["test"]["resets"]))          # held out: the test collection's scenes
    assert all(set(range(*cols[n]["resets"])) <= test_scenes for n in sweep)
    r = cfg["responses"]
    assert r["monitors"] == ["logistic", "direction"]
    n_live = {k: len(tasks) * (c["resets"][1] - c["resets"][0]) for k, c in r["collections"].items()}
    assert n_live["noop"] >= 50 and n_live["hold_last"] >= 25 and n_live["abort"] >= 25
    # the pre-registered held-out sets: fresh placements, 400 / 200 / 200 episodes over the five tasks
    pre = {n: c for n, c in cols.items() if c.get("preregistered")}
    assert set(pre) == {"preocc", "prepersist", "preclean"}
    assert all(c["placement"] == "fresh" for c in pre.values())
    assert per_condition["preocc"] >= 400 and cols["preocc"]["shifts"] == ["occlusion"]
    assert per_condition["prepersist"] >= 200 and cols["prepersist"]["resample"] == "episode"
    assert per_condition["preclean"] >= 200 and cols["preclean"]["shifts"] == ["clean"]
    assert all(cols[n].get("strength", cfg["shift"]["strength"]) == 0.35 for n in ("preocc", "prepersist"))
    used = [set(range(*c["resets"])) for n, c in cols.items() if c["placement"] == "fresh" and n not in pre]
    used += [set(range(*cfg["demos"]["placements"])), set(range(*cfg["train"]["dagger"]["placements"]))]
    used += [set(range(*r)) for r in cfg["demos"]["task_placements"].values()]
    scenes = [set(range(*c["resets"])) for c in pre.values()]
    assert all(not (a & b) for i, a in enumerate(scenes) for b in scenes[i + 1:] + used)
    for proto, evaluate in (("prereg", "preocc"), ("prereg_persistent", "prepersist")):
        assert cfg["protocols"][proto] == {"fit": "main", "calibrate": "calib", "evaluate": evaluate}
    res = snakemake(work, "-n", "--forceall", configfile=ROOT / "config.yaml", timeout=300)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-2000:]
    live = set(re.findall(r"results/rollouts/minivla/(\w+)/task(\d)/seed(\d+)_(noop|hold_last|abort)_(\w+)_Ldeepest", out))
    assert len(live) == 5 * 4 * 2                    # (noop x 2 shifts, hold_last, abort) x 5 tasks x 2 monitors
    passive = set(re.findall(r"output: results/rollouts/minivla/(\w+)/task(\d)/seed(\d+)\n", out))
    assert len(passive) == 70                        # 55 of the reference scale + 3 x 5 of the pre-registered sets
    assert len({p for p in passive if int(p[2]) in (20, 21, 22)}) == 15
    assert "paper_outputs/tab_prereg.tex" in out


def test_a_shard_whose_layers_differ_is_named(tmp_path):
    """capture.layers a list, and one shard records fewer layers than the others: the one-line
    error names that shard (it named the first shard before) beside the first one."""
    import json

    w = tmp_path / "w"
    paths = write_shards(w, tiny_config())
    odd = paths[3]
    m = json.loads((odd / "manifest.json").read_text())
    m["layers"] = [0, 1]
    (odd / "manifest.json").write_text(json.dumps(m))
    cfg = write_config(w, tiny_config(capture={"layers": [0, 1, 2]}), "layers.yaml")
    res = snakemake(w, "-n", configfile=cfg, timeout=120)
    lines = _config_lines(res)
    assert res.returncode != 0 and len(lines) == 1, lines
    assert "capture.layers = [0, 1, 2] has layer 2" in lines[0]
    rel = str(odd.relative_to(w))
    assert f"shard {rel} records layers [0, 1]" in lines[0] and f"unlike {paths[0].relative_to(w)}" in lines[0], lines[0]
