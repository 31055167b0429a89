"""The fit stage's call: every registered monitor at every layer and fold, and the diagnostic that
says when a mean direction mostly measures the shift itself (cosine with the shift-vs-clean offset)."""
import numpy as np
import pytest

from earlywarn.analysis.fitting import fit_monitors, shift_offset_cosine
from earlywarn.analysis.labels import label_steps
from earlywarn.analysis.splits import make_split
from earlywarn.config import load_config
from earlywarn.traces.shard import shard_dir, write_shard
from earlywarn.traces.synthetic import WORLD_SPEC, make_shard
from earlywarn.analysis.detectors import DetectorParams, failure_times
from earlywarn.traces.traceset import TraceSet
from offline_fixtures import tiny_config


@pytest.fixture(scope="module")
def fitting(tmp_path_factory):
    """One collection: occlusion shards carry a constant offset (the shift's own footprint, the same
    in failed and successful episodes) on top of the failure signal; clean shards carry none."""
    root = tmp_path_factory.mktemp("fit")
    paths = []
    for shift, offset, p in (("occlusion", 4.0, 0.3), ("clean", 0.0, 0.6)):
        e, s, a, w = make_shard("minivla", shift, 0, 7, list(range(40)), layers=(0, 1), d=16,
                             signal={0: 0.0, 1: 3.0}, success_p=p, shift_offset=offset)
        paths.append(write_shard(shard_dir(root, "minivla", shift, 0, 7), e, s, a,
                                 {"policy": "minivla", "site": "mlp.down_proj", "world": WORLD_SPEC}, w))
    ts = TraceSet(paths)
    st = ts.steps.copy()
    st["shard"] = [str(ts.paths[i]) for i in st["shard"]]
    return ts, label_steps(failure_times(ts, DetectorParams()), st, 5)


def _fit(ts, lab, clean_successes):
    cfg = load_config(tiny_config(labels={"horizon_k": 5}, fit={"clean_successes": clean_successes}))
    split = make_split("matched_reset", {"fit": "main", "calibrate": "main", "evaluate": "main"},
                       {"main": lab.drop_duplicates("episode_id")}, "occlusion", clean_successes)
    return fit_monitors(ts, lab, split, [0, 1], cfg, "matched_reset")


def test_study_fitting_set_gives_a_direction_that_is_not_the_shift_offset(fitting):
    ts, lab = fitting
    mons = _fit(ts, lab, clean_successes=False)
    # the probes at every layer; the learned baselines at the deepest only; the observation
    # monitors, the clocks and the diagnostic once; the feature probe left out (rollout traces
    # record no named step features)
    assert [(m.kind, m.meta.layer) for m in mons] == [
        ("direction", 0), ("logistic", 0), ("direction", 1), ("logistic", 1), ("safemlp", 1), ("taufree", 1),
        ("obsstate", -1), ("obsimage", -1), ("stepindex", -1), ("taskclock", -1), ("taskrate", -1), ("velocity", -1),
        ("action", -1), ("eplength", -1)]
    d1 = [m for m in mons if m.kind == "direction" and m.meta.layer == 1][0]
    c = d1.meta.diagnostics["cosine_shift_offset"]
    assert abs(c) < 0.5, c                    # failed vs successful occluded: the offset cancels
    fit_eps = set(d1.meta.fit_episodes)
    assert all("/occlusion/" in e for e in fit_eps)


def test_adding_clean_successes_makes_the_direction_the_shift_offset(fitting):
    ts, lab = fitting
    mons = _fit(ts, lab, clean_successes=True)
    d1 = [m for m in mons if m.kind == "direction" and m.meta.layer == 1][0]
    assert d1.meta.diagnostics["cosine_shift_offset"] > 0.8
    assert any("/clean/" in e for e in d1.meta.fit_episodes)


def test_cosine_is_nan_without_clean_episodes(fitting):
    ts, lab = fitting
    occ = lab[(lab["shift"] == "occlusion") & lab["keep"]]
    d = _fit(ts, lab, False)[0]
    idx = {str(p): i for i, p in enumerate(ts.paths)}
    g = ts.offsets[occ["shard"].map(idx).to_numpy(int)] + occ["row"].to_numpy(np.int64)
    assert np.isnan(shift_offset_cosine(d, ts, occ, g, "occlusion"))
