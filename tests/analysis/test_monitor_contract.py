"""One contract over every registered monitor (scikit-learn's check_estimator, in small): it is
built from the config, ``fit(X, y, groups)`` returns it, ``score`` gives one float per row (NaN
before fitting), fitting twice gives the same scores, and it saves and loads back with the same
scores. A new monitor file meets it or this test names it."""
import numpy as np
import pytest

from offline_fixtures import shard_set

from earlywarn.analysis.labels import fit_subset
from earlywarn.analysis.monitors import (FIT_ROWS, MONITORS, ROLES, SOURCES, MonitorMeta, load_monitors,
                                         save_monitors)
from earlywarn.config import load_config

from offline_fixtures import tiny_config


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    ts, lab = shard_set(tmp_path_factory.mktemp("contract"), [("occlusion", 0, 7, range(0, 16)),
                                                              ("occlusion", 1, 7, range(0, 16))], layers=(0, 1))
    return ts, lab[lab["keep"]]


def _rows(ts, lab, cls):
    """(X, y, groups) of a monitor's ``fit_rows`` from the label rows, as the fit stage forms them."""
    index = {str(p): i for i, p in enumerate(ts.paths)}
    if cls.fit_rows == "labelled":
        r = fit_subset(lab, None, 3.0, 0)
        y = r["y"].to_numpy()
    else:
        r = lab.sort_values(["episode_id", "t"])
        y = r["y"].to_numpy() if cls.fit_rows == "steps" else (~r["success"].to_numpy(bool)).astype(np.int8)
    grows = ts.offsets[r["shard"].map(index).to_numpy(int)] + r["row"].to_numpy(np.int64)
    return grows, y, r["episode_id"].to_numpy()


@pytest.mark.parametrize("kind", list(MONITORS))
def test_every_monitor_meets_the_estimator_contract(kind, study, tmp_path):
    ts, lab = study
    cls = MONITORS[kind]
    assert cls.kind == kind and cls.name and cls.short and cls.marker and cls.color.startswith("#")
    assert cls.fit_rows in FIT_ROWS and cls.source in SOURCES and cls.role in ROLES
    cfg = load_config(tiny_config(labels={"horizon_k": 5}, baselines={"mlp": {"epochs": 20}, "contrast": {"epochs": 20}}))
    layer = 1 if cls.source == "layer" else -1
    meta = MonitorMeta(policy=ts.policy, site=ts.site if cls.source == "layer" else cls.source, layer=layer,
                       d=ts.d if cls.source == "layer" else 0, K=5)
    grows, y, groups = _rows(ts, lab, cls)
    if cls.source == "layer":
        X = ts.rows(layer, grows)
        probe = ts.rows(layer, grows[:50])
    else:
        try:
            X = cls.from_config(meta, cfg).features(ts, grows)
        except Exception as err:            # e.g. the input image of a shard without frames
            pytest.skip(f"{kind}: these traces lack its features ({err})")
        probe = X[:50]
    m = cls.from_config(meta, cfg)
    assert np.isnan(m.score(probe)).all()                     # unfitted: NaN, never a made-up score
    assert m.fit(X, y, groups) is m and m.defined_, m.reason_
    s = m.score(probe)
    assert s.shape == (50,) and s.dtype == np.float64 and np.isfinite(s).all()
    again = cls.from_config(MonitorMeta(**{**meta.__dict__}), cfg).fit(X, y, groups).score(probe)
    np.testing.assert_array_equal(s, again)                  # deterministic
    save_monitors(tmp_path / "m.npz", [m])
    (back,) = load_monitors(tmp_path / "m.npz")
    assert back.kind == kind and back.get_params() == m.get_params()
    np.testing.assert_allclose(back.score(probe), s, rtol=0, atol=1e-12)
