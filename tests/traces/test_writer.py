"""Resumable shard writer on synthetic episodes (no LIBERO): per-episode staging outside the
output, fingerprint checks, deterministic bytes, the contract's layout and checksums."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from earlywarn.traces import shard as trace
from earlywarn.traces.synthetic import WORLD_SPEC, _world
from earlywarn.traces.writer import ShardWriter

LAYERS = [0, 1, 2]
D = 8


def _episode(reset, n, success, with_dis=True):
    rng = np.random.default_rng(reset)
    steps = pd.DataFrame({"episode_id": f"p/clean/t0/s7/r{reset:02d}", "t": np.arange(n, dtype=np.int32)})
    a = rng.uniform(-1, 1, (n, 7)).astype(np.float32)
    for i in range(7):
        steps[f"action_{i}"] = a[:, i]
        steps[f"executed_{i}"] = a[:, i]
    steps["reward"] = np.zeros(n, np.float32)
    steps["done"] = np.arange(n) == n - 1 if success else np.zeros(n, bool)
    if with_dis:
        steps["disagreement"] = rng.random(n).astype(np.float32)
    row = {"episode_id": f"p/clean/t0/s7/r{reset:02d}", "policy": "p", "shift": "clean",
           "strength": 0.35, "task_id": 0, "instruction": "do it", "seed": 7, "reset_id": reset,
           "success": success, "n_steps": n}
    acts = rng.standard_normal((n, len(LAYERS), D)).astype(np.float16)
    return row, steps, acts, _world(n, success, None)


def _writer(tmp_path, fp=None, name="out"):
    return ShardWriter(tmp_path / name / "clean" / "task0" / "seed7", tmp_path / ".partial" / name,
                       fp or {"config": {"a": 1}}, LAYERS, log=lambda m: None)


DATA = ["episodes.parquet", "steps.parquet", trace.WORLD_FILE] + [trace.layer_file(layer) for layer in LAYERS]
MAN = {"policy": "p", "site": "mlp.down_proj", "world": WORLD_SPEC}


def test_shard_layout_and_contract(tmp_path):
    w = _writer(tmp_path)
    eps = {r: _episode(r, n, s) for r, n, s in [(0, 5, False), (1, 3, True), (2, 4, False)]}
    for r, e in eps.items():
        w.add_episode(r, *e)
    assert w.done() == [0, 1, 2]
    path = w.finalize([0, 1, 2], MAN)
    assert not (tmp_path / ".partial" / "out").exists()          # staging removed
    sh = trace.read_shard(path, verify=True)
    assert list(sh.episodes["reset_id"]) == [0, 1, 2]
    assert "failure_t" not in sh.episodes and "event" not in sh.steps   # the shard records, the label stage interprets
    assert list(sh.steps["row"]) == list(range(12))
    world = sh.world()
    assert list(world["row"]) == list(range(12)) and list(world.columns[1:]) == trace.world_columns(WORLD_SPEC)
    want = pd.concat([eps[r][3] for r in (0, 1, 2)], ignore_index=True)
    assert np.array_equal(world["g0_dist"].to_numpy(), want["g0_dist"].to_numpy())
    assert world["g0_sat"].tolist() == want["g0_sat"].tolist()
    assert sh.steps.dtypes["t"] == np.int32 and "disagreement" in sh.steps
    assert sh.manifest["layers"] == LAYERS and sh.manifest["d"] == D and sh.manifest["n_rows"] == 12
    for i, layer in enumerate(LAYERS):
        a = sh.activations(layer)
        assert a.dtype == np.float16 and a.shape == (12, D)
        want = np.concatenate([eps[r][2][:, i] for r in (0, 1, 2)])
        assert np.array_equal(np.asarray(a), want)
    assert set(sh.manifest["files"]) == set(DATA)


def test_resume_keeps_finished_episodes_and_bytes_match(tmp_path):
    eps = {r: _episode(r, 4 + r, r == 1) for r in range(3)}
    w = _writer(tmp_path, name="a")
    for r in (0, 1, 2):
        w.add_episode(r, *eps[r])
    a = w.finalize([0, 1, 2], MAN)
    # interrupted: episode 0 done, a stale half-written episode dir left behind
    w = _writer(tmp_path, name="b")
    w.add_episode(0, *eps[0])
    (w.partial_dir / ".tmp-crash").mkdir()
    (w.partial_dir / ".tmp-crash" / "steps.parquet").write_bytes(b"garbage")
    stale_shard = w.out_dir.parent / f".{w.out_dir.name}.tmp-killed"
    stale_shard.mkdir(parents=True)                              # killed inside write_shard
    w2 = _writer(tmp_path, name="b")                            # the rerun
    assert w2.done() == [0] and not (w2.partial_dir / ".tmp-crash").exists()
    assert w2.episode_row(0)["n_steps"] == 4
    for r in (2, 1):                                             # any order of arrival
        w2.add_episode(r, *eps[r])
    b = w2.finalize([0, 1, 2], MAN)
    assert not stale_shard.exists()
    for f in DATA:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_other_fingerprint_discards_partials(tmp_path):
    w = _writer(tmp_path, fp={"config": {"a": 1}})
    w.add_episode(0, *_episode(0, 3, False))
    assert _writer(tmp_path, fp={"config": {"a": 1}}).done() == [0]
    assert _writer(tmp_path, fp={"config": {"a": 2}}).done() == []


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="must lie outside"):
        ShardWriter(tmp_path / "out", tmp_path / "out" / ".partial", {}, LAYERS)
    w = _writer(tmp_path)
    row, steps, acts, world = _episode(0, 3, False)
    with pytest.raises(trace.TraceError, match="do not match"):
        w.add_episode(0, row, steps, acts[:2], world)
    with pytest.raises(trace.TraceError, match="does not know"):
        w.add_episode(0, row, steps.assign(surprise=1.0), acts, world)
    with pytest.raises(trace.TraceError, match="2 world rows for 3 steps"):
        w.add_episode(0, row, steps, acts, world.iloc[:2])
    with pytest.raises(trace.TraceError, match=r"episodes \[0\] are not finished"):
        w.finalize([0], MAN)
    w.add_episode(0, row, steps, acts, world.drop(columns=["g0_reach"]))
    with pytest.raises(trace.TraceError, match=r"world misses columns \['g0_reach'\]"):
        w.finalize([0], MAN)
    with pytest.raises(trace.TraceError, match="no world spec"):
        w.finalize([0], {"policy": "p"})
    assert not (tmp_path / "out").exists()


def test_warning_columns_are_kept(tmp_path):
    w = _writer(tmp_path)
    row, steps, acts, world = _episode(0, 3, False)
    steps["warning_active"] = [False, True, True]
    steps["warning_onset"] = [False, True, False]
    steps["warning_score"] = np.array([0.1, 0.9, 0.8], np.float32)
    w.add_episode(0, {**row, "aborted": False, "abort_t": None}, steps, acts, world)
    sh = trace.read_shard(w.finalize([0], MAN))
    assert list(sh.steps["warning_onset"]) == [False, True, False]
    assert sh.steps["warning_score"].dtype == np.float32
    assert "aborted" in sh.episodes
