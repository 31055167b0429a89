"""bootstrap.refit: intervals that resample the fitting episodes and refit the monitor in every
draw are at least as wide as those that keep the fitted monitor fixed, around the same AUROC."""
import numpy as np
import pandas as pd

from offline_fixtures import shard_set, tiny_config

from earlywarn.analysis.bootstrap import bootstrap_table, refit_bootstrap
from earlywarn.analysis.evaluate import score_split
from earlywarn.analysis.fitting import fit_monitors
from earlywarn.analysis.splits import make_split
from earlywarn.config import load_config
from earlywarn.traces.traceset import TraceSet


def test_refit_intervals_carry_the_fit_sets_variability(tmp_path):
    fts, flab = shard_set(tmp_path / "f", [("occlusion", 0, 7, range(0, 14)), ("occlusion", 1, 7, range(0, 14))],
                          layers=(0, 1), signal={0: 0.0, 1: 1.2})
    ets, elab = shard_set(tmp_path / "e", [("occlusion", 0, 8, range(20, 40)), ("occlusion", 1, 8, range(20, 40))],
                          layers=(0, 1), signal={0: 0.0, 1: 1.2})
    eps = {"main": flab.drop_duplicates("episode_id").assign(n_steps=50),
           "test": elab.drop_duplicates("episode_id").assign(n_steps=50)}
    split = make_split("heldout", {"fit": "main", "calibrate": "main", "evaluate": "test"}, eps, "occlusion")
    cfg = load_config(tiny_config(labels={"horizon_k": 5}, fit={"monitors": ["direction", "logistic"]}))
    ts = TraceSet(list(fts.paths) + list(ets.paths))
    lab = pd.concat([flab, elab], ignore_index=True)
    tab = refit_bootstrap(ts, lab, split, 1, cfg, ("logistic", "direction"), draws=60, seed=0)
    mons = fit_monitors(fts, flab, split, [1], cfg, "heldout")
    sc = score_split(ts, elab, {**split, "folds": [{**split["folds"][0], "calibrate": []}]}, mons, [1])
    boot, _ = bootstrap_table(sc, draws=60, seed=0)
    b = boot[(boot["group"] == "episodes") & (boot["variant"] == "failed") & (boot["layer"] == 1)].set_index("monitor")
    for r in tab.itertuples():
        assert r.valid == 60 and r.seconds_per_draw > 0
        assert abs(r.auroc - b.loc[r.monitor, "auroc"]) < 1e-9          # the fitted-on-everything monitor
        assert r.refit_lo <= r.auroc <= r.refit_hi
        assert (r.refit_hi - r.refit_lo) >= 0.9 * (b.loc[r.monitor, "auroc_hi"] - b.loc[r.monitor, "auroc_lo"])
    assert np.isfinite(tab["refit_lo"]).all()
