"""Scores and metrics: scikit-learn AUROC/AUPRC, undefined -> NaN, the two variants, transfer
without refitting, action disagreement read from the trace."""
import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score

from earlywarn.analysis.evaluate import binary_metrics, metrics_table, score_split
from earlywarn.analysis.labels import fit_subset
from earlywarn.analysis.monitors import LogisticProbe, MeanDirection, MonitorMeta
from offline_fixtures import shard_set

SIGNAL = {0: 0.0, 1: 3.0}


def test_binary_metrics_equal_sklearn():
    rng = np.random.default_rng(0)
    y = rng.random(300) < 0.2
    s = rng.standard_normal(300) + y
    m = binary_metrics(y, s)
    assert m["auroc"] == pytest.approx(roc_auc_score(y, s))
    assert m["auprc"] == pytest.approx(average_precision_score(y, s))
    assert m["prevalence"] == pytest.approx(y.mean())


@pytest.mark.parametrize("y,s", [(np.zeros(5), np.arange(5.0)), (np.ones(5), np.arange(5.0)),
                                 (np.array([0, 1, 0]), np.array([0.1, np.nan, 0.3])), (np.array([]), np.array([]))])
def test_undefined_metrics_are_nan(y, s):
    m = binary_metrics(y, s)
    assert np.isnan(m["auroc"]) and np.isnan(m["auprc"])


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    root = tmp_path_factory.mktemp("ev")
    fts, flab = shard_set(root / "fit", [("occlusion", 0, 7, range(0, 30)), ("clean", 0, 7, range(0, 30))],
                          layers=(0, 1), signal=SIGNAL)
    ets, elab = shard_set(root / "ev", [("occlusion", 0, 8, range(30, 60)), ("jitter", 0, 8, range(30, 60)),
                                        ("color", 0, 8, range(30, 40)), ("clean", 0, 9, range(40, 60))],
                          layers=(0, 1), signal=SIGNAL)
    idx = {str(p): i for i, p in enumerate(fts.paths)}
    fe = flab[flab["keep"]]
    sub = fit_subset(fe, None, 3.0, 0)
    g = lambda lab: fts.offsets[lab["shard"].map(idx).to_numpy(int)] + lab["row"].to_numpy(np.int64)
    mons = []
    for layer in (0, 1):
        meta = lambda: MonitorMeta(policy="minivla", site="mlp.down_proj", layer=layer, d=16, K=5)
        mons.append(MeanDirection(meta()).fit(fts.rows(layer, g(fe)), ~fe["success"].to_numpy(bool),
                                              fe["episode_id"].to_numpy()))
        mons.append(LogisticProbe(meta()).fit(fts.gather(layer, g(sub)), sub["y"].to_numpy()))
    eps = ets.episodes
    split = {"protocol": "heldout", "folds": [{
        "name": "all", "heldout_task": None,
        "calibrate": sorted(eps.loc[eps["seed"] == 9, "episode_id"]),
        "evaluate": sorted(eps.loc[eps["seed"] == 8, "episode_id"])}]}
    sc = score_split(ets, elab, split, mons, [0, 1])
    return ets, elab, sc, metrics_table(sc, "heldout")


def _row(m, **w):
    for k, v in w.items():
        m = m[m[k] == v]
    assert len(m) == 1
    return m.iloc[0]


def test_score_table_flags_post_failure_and_covers_partitions(scored):
    ets, elab, sc, _ = scored
    # every step is scored (the time-matched metrics read them); those from τ on are flagged
    assert ((sc["role"] == "post") == ~sc["keep"]).all() and (~sc["keep"]).any()
    assert sc.groupby("episode_id")["t"].count().equals(elab.groupby("episode_id")["t"].count().loc[
        sorted(set(sc["episode_id"]))].rename("t"))
    assert set(sc["partition"]) == {"calibrate", "evaluate"}
    assert set(sc.loc[sc["partition"] == "calibrate", "shift"]) == {"clean"}
    assert {"direction_L00", "logistic_L00", "direction_L01", "logistic_L01", "disagreement"} <= set(sc.columns)
    # disagreement comes from the trace, row by row
    st = ets.steps.set_index(["episode_id", "t"])["disagreement"]
    got = sc.set_index(["episode_id", "t"])["disagreement"]
    np.testing.assert_allclose(got.to_numpy(), st.loc[got.index].to_numpy())


def test_planted_high_null_chance_heldout(scored):
    *_, m = scored
    for kind in ("direction", "logistic"):
        assert _row(m, monitor=kind, layer=1, shift="occlusion", variant="failed")["auroc"] > 0.85
        assert 0.35 < _row(m, monitor=kind, layer=0, shift="occlusion", variant="failed")["auroc"] < 0.65


def test_metrics_match_sklearn_on_the_evaluated_rows(scored):
    _, _, sc, m = scored
    r = sc[(sc["partition"] == "evaluate") & (sc["shift"] == "occlusion") & ~sc["success"] & sc["keep"]]
    row = _row(m, monitor="logistic", layer=1, shift="occlusion", variant="failed")
    assert row["auroc"] == pytest.approx(roc_auc_score(r["y"], r["logistic_L01"]))
    assert row["auprc"] == pytest.approx(average_precision_score(r["y"], r["logistic_L01"]))
    assert row["prevalence"] == pytest.approx(r["y"].mean())
    r2 = sc[(sc["partition"] == "evaluate") & (sc["shift"] == "occlusion") & sc["keep"]]
    row2 = _row(m, monitor="logistic", layer=1, shift="occlusion", variant="with_successes")
    assert row2["auroc"] == pytest.approx(roc_auc_score(r2["y"], r2["logistic_L01"]))
    assert row2["n_episodes"] > row["n_episodes"] == row["n_failed"]


def test_transfer_without_refit_and_undefined_colour(scored):
    *_, m = scored
    # jitter is scored by the occlusion-fitted monitors (there is only one monitor per layer)
    assert _row(m, monitor="logistic", layer=1, shift="jitter", variant="failed")["auroc"] > 0.8
    col = _row(m, monitor="logistic", layer=1, shift="color", variant="failed")
    assert col["n_failed"] == 0 and np.isnan(col["auroc"]) and np.isnan(col["auprc"])
    col2 = _row(m, monitor="logistic", layer=1, shift="color", variant="with_successes")
    assert col2["n_episodes"] == 10 and np.isnan(col2["auroc"])   # successes only: one class


def test_score_stage_refuses_monitors_of_another_k(tmp_path):
    """One K everywhere: the score rule refuses monitors fitted at another horizon."""
    from earlywarn import stages
    from earlywarn.analysis.monitors import save_monitors
    from earlywarn.stages import Named

    ts, lab = shard_set(tmp_path / "s", [("occlusion", 0, 7, range(4))], layers=(1,))
    lp = LogisticProbe(MonitorMeta(policy="minivla", site="mlp.down_proj", layer=1, d=16, K=5))
    lp.fit(np.random.default_rng(0).standard_normal((8, 16)).astype(np.float32), np.r_[np.zeros(4), np.ones(4)])
    save_monitors(tmp_path / "m.npz", [lp])
    lab.to_parquet(tmp_path / "lab.parquet")
    (tmp_path / "split.json").write_text('{"protocol": "x", "folds": []}')
    inp = Named(monitors=str(tmp_path / "m.npz"), split=str(tmp_path / "split.json"),
                labels=[str(tmp_path / "lab.parquet")], shards=[str(p) for p in ts.paths])
    with pytest.raises(ValueError, match="K=5"):
        stages.score(inp, Named(scores=str(tmp_path / "s.parquet")),
                     Named(protocol="x", cfg={"labels": {"horizon_k": 10}}), [str(tmp_path / "log")])
    assert not (tmp_path / "s.parquet").exists()


def _corrupt_layer(shard, layer):
    """Flip one byte of a shard's activation file (past the .npy header): the data changes,
    the file still loads."""
    from earlywarn.traces.shard import layer_file

    f = shard / layer_file(layer)
    b = bytearray(f.read_bytes())
    b[-3] ^= 0xFF
    f.write_bytes(bytes(b))


@pytest.mark.parametrize("stage", ["fit", "score"])
def test_fit_and_score_refuse_an_activation_file_that_changed(tmp_path, stage):
    """The offline stages check the activation files they read against the shard manifest."""
    from earlywarn import stages
    from earlywarn.analysis.monitors import save_monitors
    from earlywarn.stages import Named
    from earlywarn.traces.shard import TraceError

    ts, lab = shard_set(tmp_path / "s", [("occlusion", 0, 7, range(4))], layers=(1, 2))
    _corrupt_layer(ts.paths[0], 2)
    lp = LogisticProbe(MonitorMeta(policy="minivla", site="mlp.down_proj", layer=2, d=16, K=10))
    lp.fit(np.random.default_rng(0).standard_normal((8, 16)).astype(np.float32), np.r_[np.zeros(4), np.ones(4)])
    save_monitors(tmp_path / "m.npz", [lp])
    lab.to_parquet(tmp_path / "lab.parquet")
    (tmp_path / "split.json").write_text('{"protocol": "x", "folds": []}')
    shards = [str(p) for p in ts.paths]
    cfg = {"labels": {"horizon_k": 10, "negative_cap": 3.0, "seed": 0}, "capture": {"layers": "all"},
           "fit": {"logistic_c": 1.0, "max_iter": 100}}
    out = tmp_path / "out.bin"
    with pytest.raises(TraceError, match=r"L02\.npy does not match its manifest checksum"):
        if stage == "fit":
            stages.fit(Named(split=str(tmp_path / "split.json"), labels=str(tmp_path / "lab.parquet"),
                             shards=shards), Named(monitors=str(out)), Named(protocol="x", cfg=cfg),
                       [str(tmp_path / "log")])
        else:
            stages.score(Named(monitors=str(tmp_path / "m.npz"), split=str(tmp_path / "split.json"),
                               labels=[str(tmp_path / "lab.parquet")], shards=shards),
                         Named(scores=str(out)), Named(protocol="x", cfg=cfg), [str(tmp_path / "log")])
    assert not out.exists()


def test_task_holdout_folds_are_pooled():
    rng = np.random.default_rng(3)
    rows = []
    for fold, task in (("task0", 0), ("task1", 1)):
        for e in range(6):
            for t in range(20):
                y = int(e < 4 and t >= 15)
                rows.append({"fold": fold, "partition": "evaluate", "episode_id": f"t{task}e{e}", "shift": "occlusion",
                             "task_id": task, "seed": 8, "success": e >= 4, "t": t, "y": y, "keep": True,
                             "role": "pos" if y else "neg", "t_min": 20, "logistic_L01": rng.standard_normal() + y + task,
                             "disagreement": np.nan})
    sc = pd.DataFrame(rows)
    m = metrics_table(sc, "task_holdout")
    assert set(m["fold"]) == {"task0", "task1", "pooled"}
    r = sc[~sc["success"]]
    row = m[(m["fold"] == "pooled") & (m["monitor"] == "logistic") & (m["variant"] == "failed")].iloc[0]
    assert row["auroc"] == pytest.approx(roc_auc_score(r["y"], r["logistic_L01"]))
    assert row["n_episodes"] == 8
