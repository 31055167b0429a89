"""Bad inputs never change a number silently: each is refused by the first stage that reads it,
with one line naming the shard, the file, the layer and the row or episode (checksums updated, so
only the content is wrong)."""
import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from earlywarn import stages
from earlywarn.traces.shard import TraceError, layer_file, sha256_file, write_shard
from earlywarn.traces.synthetic import WORLD_SPEC, make_shard
from earlywarn.traces.traceset import TraceSet


def _shard(root, shift="occlusion", seed=7, resets=range(6), layers=(0, 1)):
    e, s, a, w = make_shard("minivla", shift, 0, seed, list(resets), layers=layers, d=8, success_p=0.3)
    return write_shard(root / f"{shift}{seed}", e, s, a, {"policy": "minivla", "site": "mlp.down_proj",
                                                          "world": WORLD_SPEC}, w)


def _rehash(shard, rel):
    """Record ``rel``'s current sha256 in the shard's manifest (the change is not a checksum error)."""
    m = json.loads((shard / "manifest.json").read_text())
    m["files"][rel] = sha256_file(shard / rel)
    (shard / "manifest.json").write_text(json.dumps(m))


def _edit_table(shard, name, fn):
    t = pq.read_table(shard / name).to_pandas()
    t = fn(t)
    pq.write_table(pa.Table.from_pandas(t, preserve_index=False), shard / name)
    _rehash(shard, name)


def _one_line(err):
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("trace: ")
    return msg


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_nonfinite_activation_is_refused_naming_file_layer_row_and_episode(tmp_path, value):
    sh = _shard(tmp_path)
    a = np.load(sh / layer_file(1))
    a[17, 3] = value
    np.save(sh / layer_file(1), a)
    _rehash(sh, layer_file(1))
    ts = TraceSet([sh])
    ts.gather(0, np.arange(ts.n_rows))                      # other layers still read
    with pytest.raises(TraceError) as e:
        ts.gather(1, np.arange(ts.n_rows))
    msg = _one_line(e)
    st = ts.steps.iloc[17]
    assert f"{sh / layer_file(1)} row 17" in msg and "layer 1" in msg
    assert f"episode {st['episode_id']!r}, t = {int(st['t'])}" in msg and "NaN or inf" in msg


def test_nonfinite_row_fails_the_fit_stage_and_writes_nothing(tmp_path):
    """Through the stage adapter the fit rule runs: it raises, and no monitors file appears."""
    from earlywarn.analysis.detectors import DetectorParams, failure_times
    from earlywarn.analysis.labels import label_steps

    sh = _shard(tmp_path)
    a = np.load(sh / layer_file(0))
    a[5] = np.nan
    np.save(sh / layer_file(0), a)
    _rehash(sh, layer_file(0))
    ts = TraceSet([sh])
    st = ts.steps.copy()
    st["shard"] = str(sh)
    label_steps(failure_times(ts, DetectorParams()), st, 5).assign(collection="main").to_parquet(tmp_path / "lab.parquet")
    split = {"protocol": "matched_reset", "folds": [{"name": "all", "heldout_task": None,
                                                      "fit": sorted(ts.episodes["episode_id"]),
                                                      "calibrate": [], "evaluate": []}]}
    (tmp_path / "split.json").write_text(json.dumps(split))
    cfg = {"labels": {"horizon_k": 5, "negative_cap": 3.0, "seed": 0}, "capture": {"layers": "all"},
           "fit": {"logistic_c": 1.0, "max_iter": 100, "monitors": "all"}}
    out = tmp_path / "m.npz"
    with pytest.raises(TraceError, match=r"L00\.npy row 5 \(layer 0"):
        stages.fit(stages.Named(split=str(tmp_path / "split.json"), labels=str(tmp_path / "lab.parquet"),
                                shards=[str(sh)]), stages.Named(monitors=str(out)),
                   stages.Named(protocol="matched_reset", cfg=cfg), [str(tmp_path / "fit.log")])
    assert not out.exists() and not (tmp_path / "m.npz.prov.json").exists()
    assert "holds NaN or inf" in (tmp_path / "fit.log").read_text()


EVENTS_CFG = {"labels": {"tau": "onset", "detectors": {}, "audit_file": None}}


def _events_stage(sh, tmp_path):
    stages.events(stages.Named(shards=[str(sh)]), stages.Named(events=str(tmp_path / "e.parquet")),
                  stages.Named(collection="main", cfg=EVENTS_CFG), [str(tmp_path / "events.log")])


def test_a_world_file_without_a_goal_term_is_refused_by_the_events_stage(tmp_path):
    sh = _shard(tmp_path)
    _edit_table(sh, "world.parquet", lambda t: t.drop(columns=["g0_dist", "pos_bowl_1_z"]))
    with pytest.raises(TraceError) as e:
        _events_stage(sh, tmp_path)
    msg = _one_line(e)
    assert f"{sh}/world.parquet misses the world columns ['pos_bowl_1_z', 'g0_dist']" in msg
    assert not (tmp_path / "e.parquet").exists()


def test_a_version_2_shard_is_refused_naming_the_shard_and_what_it_lacks(tmp_path):
    sh = _shard(tmp_path)
    (sh / "world.parquet").unlink()
    m = json.loads((sh / "manifest.json").read_text())
    m["trace_version"] = 2
    del m["files"]["world.parquet"], m["world"]
    (sh / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(TraceError) as e:
        _events_stage(sh, tmp_path)
    msg = _one_line(e)
    assert f"trace: {sh} is a trace_version 2 shard: it has no world.parquet" in msg
    for col in ("eef_x", "grasp", "pos_<object>_x/y/z", "g<i>_sat/dist/reach"):
        assert col in msg
    assert msg.endswith("rerun its rollout (remove the shard)") and not (tmp_path / "e.parquet").exists()


def test_truncated_activation_file_names_the_file(tmp_path):
    sh = _shard(tmp_path)
    f = sh / layer_file(1)
    f.write_bytes(f.read_bytes()[:-40])
    _rehash(sh, layer_file(1))
    with pytest.raises(TraceError) as e:
        TraceSet([sh]).gather(1, np.arange(3))
    assert f"{f} cannot be read as an activation array" in _one_line(e)


def test_activation_shape_must_match_the_manifest(tmp_path):
    sh = _shard(tmp_path)
    a = np.load(sh / layer_file(0))
    np.save(sh / layer_file(0), a[:-2])                      # two rows short, still a valid .npy
    _rehash(sh, layer_file(0))
    ts = TraceSet([sh])
    with pytest.raises(TraceError) as e:
        ts.gather(0, np.arange(3))
    assert f"{sh / layer_file(0)} has shape ({len(a) - 2}, 8), its manifest says ({len(a)}, 8)" in _one_line(e)


def test_step_table_must_match_the_activations(tmp_path):
    sh = _shard(tmp_path)
    _edit_table(sh, "steps.parquet", lambda t: t.iloc[:-1])  # one row fewer than the activations
    with pytest.raises(TraceError) as e:
        TraceSet([sh])
    msg = _one_line(e)
    assert f"{sh}/steps.parquet has" in msg and "the activations have" in msg


def test_duplicate_episode_ids_across_shards_name_both(tmp_path):
    a = _shard(tmp_path / "a")
    b = _shard(tmp_path / "b")                               # the same (policy, shift, task, seed, reset)
    with pytest.raises(TraceError) as e:
        TraceSet([a, b])
    msg = _one_line(e)
    assert "appears in more than one shard" in msg and str(a) in msg and str(b) in msg


def test_a_shard_missing_a_layer_is_named(tmp_path):
    full = _shard(tmp_path, seed=7, layers=(0, 1))
    short = _shard(tmp_path, seed=8, layers=(0,))
    with pytest.raises(TraceError) as e:
        TraceSet([full, short])
    assert f"{short} records layers [0], but {full} records [0, 1]" in _one_line(e)


def test_a_healthy_shard_passes_every_check(tmp_path):
    ts = TraceSet([_shard(tmp_path, seed=7), _shard(tmp_path, shift="clean", seed=7)])
    assert np.isfinite(ts.gather(1, np.arange(ts.n_rows))).all()
    assert pd.Index(ts.episodes["episode_id"]).is_unique
