"""Vector rollout (``rollout.envs: N``): N env worker processes, one batched policy.

With the stand-in environment (``earlywarn.collect.vector.StandInEnv``: LIBERO's interface, a
small step cost, images that depend on the executed actions) and the committed mini-VLA
checkpoint (proprio: states travel through the pipes too): two runs with N = 2 write
byte-identical shards that read back valid; N = 2 gives the serial path's actions, world states
and episode ends (activations equal to float rounding); each act batch holds one row of every
live worker, in worker order; a failing worker is a one-line RolloutError. One real-LIBERO
check: 2 workers on 2 tiny episodes give the serial path's actions.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers_rollout import REPO, tiny_config

from earlywarn.collect.job import run_shard, shard_config
from earlywarn.collect.rollout import RolloutError
from earlywarn.collect.vector import StandInEnv, VectorRollout, standin_factory
from earlywarn.traces import shard as trace

CKPT = REPO / "resources" / "minivla" / "policy.pt"
DATA = ["episodes.parquet", "steps.parquet", "world.parquet"]
RESETS = list(range(0, 5))        # 5 episodes on 2 workers: unequal loads
STEP_COLS = list(trace.ACTION_COLS) + list(trace.EXECUTED_COLS) + ["reward", "done", "disagreement"]


@pytest.fixture(scope="module")
def pol():
    import torch

    from earlywarn.policies.minivla.policy import MiniVLA

    torch.set_num_threads(1)
    return MiniVLA.load(CKPT)


def _cfg(envs, **over):
    return tiny_config(CKPT, resets=(0, 5), max_steps=12,
                       over={"rollout": {"envs": envs}, "collections": {"main": {"resets": [0, 5]}}, **over})


def _shard(tmp, pol, envs, name, **kw):
    cfg = _cfg(envs)
    out = run_shard(cfg, "occlusion", 0, 7, RESETS, tmp / name / "out", tmp / name / "partial", policy=pol,
                    progress=False, env_factory=standin_factory(step_cost=0.002, cost_mode="sleep", success_every=8),
                    **kw)
    return out, trace.read_shard(out, verify=True)


def _files(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(Path(path).rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory, pol):
    tmp = tmp_path_factory.mktemp("vector")
    return {"a": _shard(tmp, pol, 2, "a"), "b": _shard(tmp, pol, 2, "b"), "serial": _shard(tmp, pol, 1, "s")}


def test_two_runs_of_the_same_n_write_identical_valid_shards(runs):
    (pa, sa), (pb, _) = runs["a"], runs["b"]
    fa, fb = _files(pa), _files(pb)
    assert set(DATA) <= set(fa) and any(k.startswith("activations/") for k in fa)
    assert fa.keys() == fb.keys()
    assert all(fa[k] == fb[k] for k in fa), [k for k in fa if fa[k] != fb[k]]
    # a valid shard: every reset once, in order, steps and activations of the recorded length
    assert sa.episodes["reset_id"].tolist() == RESETS
    lengths = sa.episodes["n_steps"].tolist()
    assert len(set(lengths)) > 1 and sa.episodes["success"].any() and not sa.episodes["success"].all()
    assert len(sa.steps) == sum(lengths)
    acts = np.asarray(sa.activations(sa.manifest["layers"][0]))
    assert acts.shape[0] == sum(lengths) and np.isfinite(acts.astype(np.float32)).all()
    # the actions are not constant (the images, hence the closed loop, matter)
    assert len({tuple(r) for r in sa.steps[list(trace.ACTION_COLS)].to_numpy()}) > 5
    assert sa.manifest["envs"] == 2 and runs["serial"][1].manifest["envs"] == 1


def test_n_is_in_the_shard_config_and_fingerprint_only_when_not_1(runs):
    assert "rollout" not in shard_config(_cfg(1))
    assert shard_config(_cfg(2))["rollout"] == {"envs": 2}
    assert runs["a"][1].manifest["config"]["rollout"] == {"envs": 2}
    assert "rollout" not in runs["serial"][1].manifest["config"]
    assert runs["a"][1].manifest["fingerprint_hash"] != runs["serial"][1].manifest["fingerprint_hash"]


def test_two_envs_give_the_serial_paths_actions_world_states_and_episode_ends(runs):
    sa, ss = runs["a"][1], runs["serial"][1]
    cols = ["reset_id", "n_steps", "success"]
    assert sa.episodes[cols].equals(ss.episodes[cols])
    for c in STEP_COLS:
        assert sa.steps[c].equals(ss.steps[c]), c
    assert sa.world().equals(ss.world()) and sa.world_spec == ss.world_spec
    for layer in sa.manifest["layers"]:
        np.testing.assert_allclose(np.asarray(sa.activations(layer), np.float32),
                                   np.asarray(ss.activations(layer), np.float32), rtol=0, atol=2e-3)


def test_each_act_batch_holds_every_live_worker_in_order(pol):
    from earlywarn.collect.shifts import Shift
    from earlywarn.policies.capture import ActivationCapture

    cfg = _cfg(2)
    seen = []
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        vec = VectorRollout(cfg, pol, Shift("clean", 0.35, seed=7, task=0), cap, task=0, seed=7, resets=RESETS,
                            n_envs=2, env_factory=standin_factory(step_cost=0.0, success_every=8),
                            on_batch=lambda kind, ws, a, acts: seen.append((kind, tuple(ws), a.shape, acts.shape)))
        got = dict(vec)
    assert sorted(got) == RESETS and vec.task_info["instruction"] == StandInEnv(cfg, 0).task.instruction
    acts = [s for s in seen if s[0] == "act"]
    assert acts[0][1] == (0, 1)
    assert all(list(ws) == sorted(ws) for _, ws, _, _ in acts)
    sizes = [len(ws) for _, ws, _, _ in acts]
    assert sizes == sorted(sizes, reverse=True) and sizes[-1] == 1         # workers leave at the end only
    assert all(a[2] == (len(a[1]), 7) and a[3][0] == len(a[1]) for a in acts)
    dis = [s for s in seen if s[0] == "act_batch"]                          # 2 noisy samples per env
    assert dis and all(a[2] == (2 * len(a[1]), 7) for a in dis)
    assert vec.stats.env_steps == sum(r.row["n_steps"] for r in got.values()) == sum(sizes)


def test_tiny_openvla_two_envs_equal_the_serial_path(tmp_path):
    """The openvla backend's workers encode the model inputs (crop + processor, reloaded from
    the checkpoint in each worker); 2 workers give the serial path's actions."""
    import sys

    import torch

    sys.path.insert(0, str(REPO / "tests" / "policies"))
    from tiny_openvla.build import build_tiny_checkpoint

    from earlywarn.policies.openvla.policy import OpenVLA

    torch.set_num_threads(1)
    ckpt = build_tiny_checkpoint(tmp_path / "tiny_openvla", seed=1, layers=2, intermediate=64)
    ov = OpenVLA.load(ckpt, device="cpu", dtype="float32", decode="eager")
    shards = {}
    for envs in (2, 1):
        cfg = tiny_config(CKPT, resets=(0, 3), max_steps=5, over={
            "rollout": {"envs": envs}, "env": {"camera_size": 256}, "disagreement": {"enabled": False},
            "policy": {"backend": "openvla", "openvla": {"checkpoint_dir": str(ckpt), "device": "cpu",
                                                          "dtype": "float32"}}})
        p = run_shard(cfg, "jitter", 0, 7, [0, 1, 2], tmp_path / f"o{envs}", tmp_path / f"p{envs}", policy=ov,
                      progress=False, env_factory=standin_factory(step_cost=0.0, success_every=4))
        shards[envs] = trace.read_shard(p, verify=True)
    a, s = shards[2], shards[1]
    assert a.episodes["n_steps"].tolist() == s.episodes["n_steps"].tolist()
    for c in list(trace.ACTION_COLS) + list(trace.EXECUTED_COLS):
        assert a.steps[c].equals(s.steps[c]), c
    assert a.world().equals(s.world())
    assert len({tuple(r) for r in a.steps[list(trace.ACTION_COLS)].to_numpy()}) > 1
    for layer in a.manifest["layers"]:
        np.testing.assert_allclose(np.asarray(a.activations(layer), np.float32),
                                   np.asarray(s.activations(layer), np.float32), rtol=0, atol=2e-3)


def test_a_failing_worker_is_a_one_line_rollout_error(pol, tmp_path):
    with pytest.raises(RolloutError, match=r"rollout: env worker \d: ValueError: StandInEnv: cost_mode = 'bogus'"):
        run_shard(_cfg(2), "clean", 0, 7, RESETS, tmp_path / "out", tmp_path / "partial", policy=pol,
                  progress=False, env_factory=standin_factory(cost_mode="bogus"))
    assert not (tmp_path / "out").exists()


@pytest.mark.libero
def test_real_libero_two_envs_equal_the_serial_path(pol, tmp_path):
    """2 workers with real LIBERO scenes, 2 episodes of 6 steps, against the serial path."""
    out = {}
    for envs in (2, 1):
        cfg = tiny_config(CKPT, resets=(0, 2), max_steps=6, over={"rollout": {"envs": envs}})
        p = run_shard(cfg, "occlusion", 0, 7, [0, 1], tmp_path / f"o{envs}", tmp_path / f"p{envs}", policy=pol,
                      progress=False)
        out[envs] = trace.read_shard(p, verify=True)
    a, s = out[2], out[1]
    assert a.manifest["task"]["instruction"] == s.manifest["task"]["instruction"]
    assert json.dumps(a.manifest["task"], sort_keys=True) == json.dumps(s.manifest["task"], sort_keys=True)
    for c in STEP_COLS:
        assert a.steps[c].equals(s.steps[c]), c
    assert a.episodes["n_steps"].tolist() == s.episodes["n_steps"].tolist() == [6, 6]


def test_shards_of_different_n_are_not_mixed(runs):
    """A batched study is a different run from a serial one (bf16 batch numerics can change
    greedy tokens): the offline TraceSet refuses shards of different rollout.envs in one line
    naming both."""
    from earlywarn.traces.traceset import TraceSet, envs

    (pa, sa), (ps, ss) = runs["a"], runs["serial"]
    assert envs(sa.manifest) == 2 and envs(ss.manifest) == 1 and envs({}) == 1
    with pytest.raises(trace.TraceError) as err:
        TraceSet([ps, pa])
    msg = str(err.value)
    assert "\n" not in msg and str(pa) in msg and str(ps) in msg
    assert "rollout.envs = 2" in msg and "with 1" in msg
    assert TraceSet([pa]).n_rows == len(sa.steps)
