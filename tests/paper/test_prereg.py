"""tab_prereg (the pre-registered hypotheses' verdicts) and the persistent-occluder label of tab_success."""
import pandas as pd


def _paired(delta_logistic=0.08, p_logistic=0.01):
    base = {"shift": "occlusion", "n_episodes": 400, "delta_lo_alt": -0.1, "delta_hi_alt": 0.2}
    rows = []
    for layer in (2, 3):
        rows.append({**base, "monitor": "logistic", "layer": layer, "baseline": "taskclock", "variant": "failed",
                     "delta": delta_logistic if layer == 3 else -1.0, "delta_lo": 0.01, "delta_hi": 0.15,
                     "p_one_sided": p_logistic if layer == 3 else 1.0, "se": 0.02})
    rows.append({**base, "monitor": "taufree", "layer": 3, "baseline": "taskrate", "variant": "wearly",
                 "delta": 0.02, "delta_lo": -0.05, "delta_hi": 0.09, "p_one_sided": 0.3, "se": 0.04})
    return pd.DataFrame(rows)


def _added():
    base = {"shift": "occlusion", "variant": "failed", "n_episodes": 400, "se": 0.02}
    return pd.DataFrame([{**base, "monitor": "clock+L02", "delta": -0.5, "delta_lo": -0.6, "delta_hi": -0.4,
                          "p_one_sided": 1.0},
                         {**base, "monitor": "clock+L03", "delta": 0.06, "delta_lo": 0.02, "delta_hi": 0.1,
                          "p_one_sided": 0.004}])


def test_each_hypothesis_reads_its_row_and_gets_its_verdict():
    from earlywarn.paper.prereg import mdd_one_sided, rows

    hs = {h["id"]: h for h in rows({"prereg": (_paired(), _added()), "prereg_persistent": (_paired(0.03, 0.2), _added())},
                                   "occlusion")}
    assert list(hs) == ["H1", "H2", "H3", "H4a", "H4b", "H4c"]
    assert hs["H1"]["row"]["layer"] == 3 and hs["H1"]["row"]["delta"] == 0.08      # the deepest layer
    assert hs["H2"]["row"]["monitor"] == "clock+L03"
    assert hs["H3"]["row"]["variant"] == "wearly" and hs["H3"]["row"]["baseline"] == "taskrate"
    assert hs["H4a"]["row"]["delta"] == 0.03
    assert abs(mdd_one_sided(0.02) - (1.6448536 + 0.8416212) * 0.02) < 1e-6


def test_the_table_prints_verdicts_and_says_the_rest_is_exploratory():
    from earlywarn.paper.prereg import tab_prereg

    spec = {"fit": "main", "calibrate": "calib", "evaluate": "preocc"}
    tex = tab_prereg({"prereg": (_paired(), _added()), "prereg_persistent": (_paired(0.03, 0.2), None)}, "occlusion",
                     {"prereg": spec, "prereg_persistent": {**spec, "evaluate": "prepersist"}}, 0.95, 2000,
                     "stratified", "occlusion")
    lines = [l for l in tex.splitlines() if l.strip()[:2] in ("H1", "H2", "H3", "H4")]
    assert len(lines) == 6
    assert "\\textbf{supported}" in lines[0] and "not supported" in lines[2]
    assert "not supported" in lines[3] and lines[4].rstrip().endswith("-- \\\\")      # no added-value table: --
    assert "exploratory" in tex and "tab:prereg" in tex and "nan" not in tex.split()


def test_tab_success_labels_the_persistent_occluder():
    from earlywarn.paper.tables import tab_success

    ev = pd.DataFrame([{"collection": c, "shift": "occlusion", "task_id": 0, "seed": s, "success": ok,
                        "shard_path": f"results/rollouts/minivla/occlusion/task0/seed{s}", "episode_id": f"{c}{i}"}
                       for c, s in (("preocc", 20), ("prepersist", 21)) for i, ok in enumerate((True, False))])
    specs = {"preocc": {"seed": 20, "resets": [3000, 3080], "placement": "fresh", "shifts": ["occlusion"]},
             "prepersist": {"seed": 21, "resets": [3100, 3140], "placement": "fresh", "shifts": ["occlusion"],
                                   "resample": "episode"}}
    tex = tab_success(ev, list(specs), {}, {"occlusion": "Occlusion"}, None, specs)
    step = next(l for l in tex.splitlines() if l.strip().startswith("preocc"))
    pers = next(l for l in tex.splitlines() if "persistent" in l and "3100" in l)
    assert "Occlusion &" in step and "persistent" not in step
    assert "Occlusion (persistent: one draw per episode)" in pers
    # a config whose shift.resample is episode labels every shifted collection without its own
    tex = tab_success(ev, ["preocc"], {}, {"occlusion": "Occlusion"}, None, specs, resample="episode")
    assert "Occlusion (persistent: one draw per episode)" in tex
