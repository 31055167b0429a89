"""The strength sweep: per strength the success rate and each score on successful episodes,
standardised against clean successes; a score that follows the shift drifts, one that does not
stays at 0; the table and the figure through the paper stage."""
import json

import numpy as np
import pandas as pd

from earlywarn import stages
from earlywarn.analysis.strength import strength_table
from earlywarn.config import load_config, subset
from earlywarn.paper import registry

from offline_fixtures import tiny_config


def _episodes(rng, strength, n=40, p_success=0.5):
    succ = np.arange(n) < round(p_success * n)
    return pd.DataFrame({"episode_id": [f"s{strength}/e{i}" for i in range(n)], "shift": "occlusion",
                         "strength": strength, "task_id": 0, "seed": 30, "success": succ,
                         "logistic_L03": 0.2 + 0.05 * rng.standard_normal(n) + 0.5 * ~succ,   # failure, not the shift
                         "disagreement": 0.1 + 0.4 * strength + 0.02 * rng.standard_normal(n)})  # the shift


def test_a_score_that_follows_the_shift_drifts_one_of_failure_does_not(tmp_path):
    rng = np.random.default_rng(0)
    sweep = pd.concat([_episodes(rng, s, p_success=1.0 - s) for s in (0.15, 0.25, 0.35, 0.5)], ignore_index=True)
    ref = _episodes(rng, 0.0, p_success=1.0).assign(shift="clean", disagreement=lambda d: 0.1 + 0.02 * rng.standard_normal(len(d)))
    tab = strength_table(sweep, ref, draws=400, seed=0)
    rate = tab.drop_duplicates("strength").set_index("strength")["success_rate"]
    assert rate.is_monotonic_decreasing and (tab["n_episodes"] == 40).all()
    z = tab.pivot(index="strength", columns="column", values="z")
    assert z["disagreement"].is_monotonic_increasing and z["disagreement"].iloc[-1] > 5
    assert (z["logistic_L03"].abs() < 1.0).all()
    lo = tab.set_index(["strength", "column"])
    assert (lo["z_lo"] <= lo["z"]).all() and (lo["z"] <= lo["z_hi"]).all()
    text = _through_the_paper_stage(tab, tmp_path)
    assert "$s=0.15$ & $s=0.25$ & $s=0.35$ & $s=0.5$" in text and "Action disagreement &" in text
    assert "Logistic probe (L3) &" in text and "Success rate &" in text and "dagger" not in text


def _through_the_paper_stage(tab, tmp_path):
    """tab_strength and fig_strength from a strength table; the table's text."""
    p = tmp_path / "strength.parquet"
    tab.to_parquet(p)
    json.dump({"shards": ["results/rollouts/minivla/occlusion/task0/seed30"]}, open(str(p) + ".prov.json", "w"))
    cfg = load_config(tiny_config(collections={"main": {"seed": 7, "resets": [0, 10], "shifts": ["clean", "occlusion"]},
                                               "sweep": {"seed": 30, "resets": [20, 30], "shifts": ["occlusion"],
                                                         "strength": 0.5}},
                                  strength_sweep={"collections": ["sweep"], "protocol": "matched_reset"}))
    for name, exts in (("tab_strength", ("tex",)), ("fig_strength", ("png",))):
        out = registry.outputs(cfg)[name]
        params = stages.Named(name=name, cfg=subset(cfg, registry.config_keys(out)))
        f = tmp_path / f"{name}.{exts[0]}"
        stages.paper(stages.Named(strength=[str(p)]), stages.Named(out=str(f), prov=str(f) + ".prov.json"), params,
                     [str(tmp_path / f"{name}.log")])
        assert f.stat().st_size > 500
        assert json.loads((tmp_path / f"{name}.{exts[0]}.prov.json").read_text())["row_shards"]["all rows"]
    return (tmp_path / "tab_strength.tex").read_text()


def test_a_score_the_clean_reference_did_not_record_is_reported_raw(tmp_path):
    """Action disagreement is computed only on the shards its tables read, not on clean
    calibration: its z is undefined, the table gives its raw mean (marked) and the figure a third
    panel; the monitors' z is unaffected."""
    from PIL import Image

    rng = np.random.default_rng(1)
    sweep = pd.concat([_episodes(rng, s, p_success=1.0 - s) for s in (0.15, 0.25, 0.35, 0.5)], ignore_index=True)
    ref = _episodes(rng, 0.0, p_success=1.0).assign(shift="clean").drop(columns="disagreement")
    tab = strength_table(sweep, ref, draws=400, seed=0).set_index(["column", "strength"])
    dis, lg = tab.loc["disagreement"], tab.loc["logistic_L03"]
    assert dis["z"].isna().all() and not dis["referenced"].any() and lg["referenced"].all()
    assert (dis["score_success"].diff().dropna() > 0).all()
    assert lg["z"].notna().all() and (lg["z"].abs() < 1.0).all()
    text = _through_the_paper_stage(tab.reset_index(), tmp_path)
    row = next(r.strip() for r in text.splitlines() if r.strip().startswith("Action disagreement"))
    assert row.startswith("Action disagreement$^\\dagger$ &") and f"{dis.loc[0.5, 'score_success']:.4f}" in row
    assert "not recorded on the clean calibration" in text
    with Image.open(tmp_path / "fig_strength.png") as im:
        wide = im.size[0]
    (tmp_path / "two").mkdir()
    with_dis = ref.assign(disagreement=0.1 + 0.02 * rng.standard_normal(len(ref)))
    assert "dagger" not in _through_the_paper_stage(strength_table(sweep, with_dis, draws=50, seed=0), tmp_path / "two")
    with Image.open(tmp_path / "two" / "fig_strength.png") as im:
        assert wide > 1.25 * im.size[0]          # the third panel
