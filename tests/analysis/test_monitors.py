"""Mean direction and logistic probe: planted signal found, null signal at chance, the probe
equals scikit-learn's standardise + logistic pipeline, metadata travels and is enforced."""
import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from earlywarn.analysis.labels import fit_subset
from earlywarn.analysis.monitors import (LogisticProbe, MeanDirection, MonitorError, MonitorMeta, find,
                                load_monitors, save_monitors)
from offline_fixtures import shard_set

SIGNAL = {0: 0.0, 1: 3.0}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("mon")
    fit = shard_set(root / "fit", [("occlusion", 0, 7, range(0, 30)), ("clean", 0, 7, range(0, 30))],
                    layers=(0, 1), signal=SIGNAL)
    ev = shard_set(root / "ev", [("occlusion", 0, 8, range(30, 60))], layers=(0, 1), signal=SIGNAL)
    return fit, ev


def _grows(ts, lab):
    idx = {str(p): i for i, p in enumerate(ts.paths)}
    return ts.offsets[lab["shard"].map(idx).to_numpy(int)] + lab["row"].to_numpy(np.int64)


def _meta(ts, layer, lab):
    return MonitorMeta(policy=ts.policy, site=ts.site, layer=layer, d=ts.d, K=5,
                       fit_episodes=sorted(lab["episode_id"].unique()))


def _fit_both(ts, lab, layer):
    fe = lab[lab["keep"]]
    md = MeanDirection(_meta(ts, layer, fe)).fit(ts.rows(layer, _grows(ts, fe)),
                                                 ~fe["success"].to_numpy(bool), fe["episode_id"].to_numpy())
    sub = fit_subset(fe, None, 3.0, 0)
    lp = LogisticProbe(_meta(ts, layer, fe)).fit(ts.gather(layer, _grows(ts, sub)), sub["y"].to_numpy())
    return md, lp, sub


def _auroc(m, ts, lab):
    r = lab[lab["keep"] & ~lab["success"]]
    return roc_auc_score(r["y"], m.score(ts.rows(m.meta.layer, _grows(ts, r))))


def test_planted_signal_high_null_at_chance(data):
    (fts, flab), (ets, elab) = data
    for layer, lo, hi in ((1, 0.85, 1.0), (0, 0.35, 0.65)):
        md, lp, _ = _fit_both(fts, flab, layer)
        assert md.defined_ and lp.defined_
        assert lo <= _auroc(md, ets, elab) <= hi, (layer, "direction")
        assert lo <= _auroc(lp, ets, elab) <= hi, (layer, "logistic")


def test_direction_is_unit_difference_of_episode_means(data):
    (ts, lab), _ = data
    fe = lab[lab["keep"]]
    md, _, _ = _fit_both(ts, lab, 1)
    X = ts.gather(1, _grows(ts, fe)).astype(np.float64)
    means = {e: X[(fe["episode_id"] == e).to_numpy()].mean(0) for e in fe["episode_id"].unique()}
    success = fe.drop_duplicates("episode_id").set_index("episode_id")["success"]
    diff = (np.mean([means[e] for e in means if not success[e]], 0)
            - np.mean([means[e] for e in means if success[e]], 0))
    np.testing.assert_allclose(md.direction_, diff / np.linalg.norm(diff), atol=1e-5)
    assert np.isclose(np.linalg.norm(md.direction_), 1.0)


def test_probe_matches_sklearn_pipeline(data):
    (ts, lab), _ = data
    _, lp, sub = _fit_both(ts, lab, 1)
    X = ts.gather(1, _grows(ts, sub))
    ref = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, class_weight="balanced", max_iter=1000))
    ref.fit(X, sub["y"].to_numpy())
    np.testing.assert_allclose(lp.score(X), ref.predict_proba(X)[:, 1], atol=2e-3)


def test_metadata_round_trip(tmp_path, data):
    (ts, lab), _ = data
    md, lp, _ = _fit_both(ts, lab, 1)
    save_monitors(tmp_path / "m.npz", [md, lp])
    back = load_monitors(tmp_path / "m.npz")
    m = find(back, "logistic", 1)
    assert (m.meta.policy, m.meta.site, m.meta.layer, m.meta.d, m.meta.K) == ("minivla", "mlp.down_proj", 1, 16, 5)
    assert m.meta.fit_episodes == lp.meta.fit_episodes and len(m.meta.fit_episodes) == 60
    X = ts.gather(1, np.arange(50))
    np.testing.assert_allclose(m.score(X), lp.score(X))
    np.testing.assert_allclose(find(back, "direction", 1).score(X), md.score(X))


def test_applying_to_another_layer_site_d_or_policy_raises(tmp_path, data):
    (ts, lab), _ = data
    md, lp, _ = _fit_both(ts, lab, 1)
    rows = np.arange(10)
    for m in (md, lp):
        with pytest.raises(MonitorError, match="layer"):
            m.score(ts.rows(0, rows))                                # another layer of the same trace
    other_site, _ = shard_set(tmp_path / "a", [("occlusion", 0, 7, range(2))], layers=(0, 1), site="mlp.up_proj")
    other_d, _ = shard_set(tmp_path / "b", [("occlusion", 0, 7, range(2))], layers=(0, 1), d=8)
    other_pol, _ = shard_set(tmp_path / "c", [("occlusion", 0, 7, range(2))], layers=(0, 1), policy="openvla")
    for bad in (other_site, other_d, other_pol):
        with pytest.raises(MonitorError, match="fitted on"):
            lp.score(bad.rows(1, rows))
    with pytest.raises(MonitorError):
        lp.score(np.zeros((3, 8), np.float32))


def test_undefined_monitor_scores_nan():
    lp = LogisticProbe(MonitorMeta(d=4)).fit(np.zeros((5, 4), np.float32), np.zeros(5))
    assert not lp.defined_ and "both classes" in lp.reason_
    assert np.isnan(lp.score(np.zeros((2, 4)))).all()
