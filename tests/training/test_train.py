"""Mini-VLA training: determinism (same bytes twice), loss goes down, provenance, bad input."""
import hashlib
import json

import numpy as np
import pytest

from earlywarn.config import load_config
from earlywarn.policies.minivla.policy import MiniVLA
from earlywarn import stages
from earlywarn.training.train import train_policy

INSTR = ["put both the alphabet soup and the tomato sauce in the basket",
         "put the white mug on the left plate and put the yellow and white mug on the right plate"]


def _tiny_cfg(steps=4, dagger=None):
    return load_config(overrides={"train": {
        "steps": steps, "batch": 4, "warmup": 2, "threads": 1, "shift_px": 2,
        "dagger": dagger or {"rounds": 0},
        "model": {"image_size": 32, "enc_channels": [8, 16], "hidden": 32, "intermediate": 48,
                  "layers": 2, "heads": 2}}})


def _demo_file(path, task, n=12, seed=0):
    rng = np.random.default_rng(seed)
    acts = np.clip(rng.normal(0, 0.4, (n, 7)), -1, 1).astype(np.float32)
    acts[:, 6] = np.where(np.arange(n) % 2, 1.0, -1.0)
    # an image that encodes the action's first dim, so a model can learn something
    imgs = np.zeros((n, 32, 32, 3), np.uint8)
    imgs[..., 0] = ((acts[:, 0] + 1) * 127)[:, None, None].astype(np.uint8)
    # robot states whose finger joint follows the gripper label, as in real demos
    prop = np.c_[rng.normal(0, 0.1, (n, 3)) + [0, 0, 0.9], rng.normal(0, 0.3, (n, 6)),
                 np.outer(1 - acts[:, 6], [0.01, -0.01])]
    np.savez(path, images=imgs, actions=acts, executed=acts, proprio=prop.astype(np.float32),
             episode=np.zeros(n, np.int32),
             reset=np.zeros(1, np.int32), success=np.ones(1, bool), steps=np.array([n], np.int32),
             instruction=np.asarray(INSTR[task % 2]), task=np.asarray(task), seed=np.asarray(0))
    return str(path)


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    return [_demo_file(d / "task0.npz", 0, seed=0), _demo_file(d / "task4.npz", 4, seed=1)]


def test_same_seed_same_checkpoint_bytes(demo_files, tmp_path):
    cfg = _tiny_cfg()
    a = train_policy(cfg, demo_files, tmp_path / "a.pt", tmp_path / "a.prov.json", progress=False)
    # the rule's entry point: same bytes, summary in the rule's log
    stages.train_bc(stages.Named(demos=[str(f) for f in demo_files]),
                    stages.Named(ckpt=str(tmp_path / "b.pt"), prov=str(tmp_path / "b.prov.json")),
                    stages.Named(cfg=cfg), [tmp_path / "log" / "train.log"])
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    logged = (tmp_path / "log" / "train.log").read_text()
    b = json.loads(logged.split("train_bc: ", 1)[1].splitlines()[0])
    assert b["sha256"] == hashlib.sha256((tmp_path / "b.pt").read_bytes()).hexdigest()
    assert a["sha256"] == b["sha256"] and a["steps"] == 4
    cfg2 = _tiny_cfg()
    cfg2["train"]["seed"] = 1
    c = train_policy(cfg2, demo_files, tmp_path / "c.pt", None, progress=False)
    assert c["sha256"] != a["sha256"]
    prov = json.loads((tmp_path / "a.prov.json").read_text())
    assert prov["output_sha256"] == a["sha256"] and prov["seed"] == 0
    assert set(prov["inputs"]) == set(demo_files) and all(len(h) == 64 for h in prov["inputs"].values())
    assert prov["config"]["train"]["steps"] == 4 and prov["versions"]["torch"]


def test_trained_checkpoint_loads_and_acts(demo_files, tmp_path):
    cfg = _tiny_cfg(steps=30)
    s = train_policy(cfg, demo_files, tmp_path / "p.pt", None, progress=False)
    assert s["loss_last_50"] < s["loss_first"]       # it learns on the training frames
    pol = MiniVLA.load(tmp_path / "p.pt")
    assert pol.image_size == 32 and pol.n_layers == 2
    z = np.load(demo_files[0])
    assert pol.uses_state     # train.model.proprio defaults to true
    all_prop = np.concatenate([np.load(f)["proprio"] for f in demo_files]).astype(np.float64)
    np.testing.assert_allclose(pol.proprio_norm.mean, all_prop.mean(0), atol=1e-6)   # fitted on the demos
    a = pol.act(np.zeros((32, 32, 3), np.uint8), INSTR[0], z["proprio"][0])
    assert a.shape == (7,) and a[6] in (-1.0, 1.0)
    # on trained weights too, the 7-pass KV-cache decode equals the reference loop
    import torch
    imgs = torch.from_numpy(z["images"][:6])
    prop = torch.from_numpy(pol.proprio_norm.normalize(z["proprio"][:6]))
    prompt = pol.prompt_tensor(INSTR[0]).expand(6, -1)
    fast, lf = pol.model.generate_actions(imgs, prompt, return_logits=True, proprio=prop)
    ref, lr = pol.model.generate_actions_nocache(imgs, prompt, return_logits=True, proprio=prop)
    assert torch.equal(fast, ref) and torch.allclose(lf, lr, atol=1e-4)
    # the action norm was fitted on the demo labels
    lo = np.load(demo_files[0])["actions"][:, :6]
    assert np.all(np.asarray(pol.norm.q01) >= -1.0) and np.all(np.asarray(pol.norm.q99) <= 1.0)
    assert np.asarray(pol.norm.q01).shape == (6,) and lo.shape[1] == 6


def test_only_success_dropping_everything_is_one_line_error(tmp_path):
    p = _demo_file(tmp_path / "t.npz", 0)
    z = dict(np.load(p))
    z["success"] = np.zeros(1, bool)
    np.savez(p, **z)
    cfg = _tiny_cfg()
    cfg["train"]["only_success"] = True
    with pytest.raises(ValueError, match="train.only_success"):
        train_policy(cfg, [p], tmp_path / "x.pt", None, progress=False)
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.libero
def test_dagger_round_adds_expert_labelled_policy_states(demo_files, tmp_path):
    """One DAgger round in a real LIBERO scene: the BC checkpoint drives, every visited state is
    written with the expert's label, then train_dagger continues that checkpoint on demos + those
    frames (and refuses a checkpoint trained on other demonstrations)."""
    import torch

    from earlywarn.training.train import Trainer, dagger_rollouts, train_dagger

    cfg = _tiny_cfg(steps=2, dagger={"rounds": 1, "placements": [1500, 1501], "max_steps": 3, "steps": 2,
                                     "seed": 21, "lr": 1e-3})
    cfg["env"]["tasks"] = [4]
    train_policy(cfg, demo_files, tmp_path / "bc.pt", None, progress=False)
    s = dagger_rollouts(cfg, tmp_path / "bc.pt", 4, 0, tmp_path / "dagger0_task4.npz", progress=False)
    assert s == {"round": 0, "task": 4, "episodes": 1, "skipped": 0, "successes": 0, "frames": 3}
    z = np.load(tmp_path / "dagger0_task4.npz")
    assert z["images"].shape == (3, 32, 32, 3) and z["images"].std() > 0      # rendered scenes
    assert z["actions"].shape == (3, 7) and z["proprio"].shape == (3, 11)
    assert z["reset"].tolist() == [1500] and z["episode"].tolist() == [1500] * 3
    assert str(z["checkpoint_sha256"]) == MiniVLA.load(tmp_path / "bc.pt").sha256
    assert str(z["instruction"]) == INSTR[1]                 # LIBERO-10 task 4's
    # the round's trainer starts from the BC weights, not from a fresh init
    t = Trainer(cfg, demo_files, progress=False, init_from=tmp_path / "bc.pt")
    bc = MiniVLA.load(tmp_path / "bc.pt").model.state_dict()
    assert all(torch.equal(v, bc[k]) for k, v in t.model.state_dict().items())
    d = train_dagger(cfg, tmp_path / "bc.pt", demo_files, [tmp_path / "dagger0_task4.npz"], 0,
                     tmp_path / "round1.pt", tmp_path / "round1.prov.json", progress=False)
    assert d["frames"] == 2 * 12 + 3 and d["dagger_frames"] == 3 and d["steps"] == 2 and d["round"] == 0
    assert d["sha256"] != MiniVLA.load(tmp_path / "bc.pt").sha256
    prov = json.loads((tmp_path / "round1.prov.json").read_text())
    assert str(tmp_path / "bc.pt") in prov["inputs"] and prov["rule"] == "train_dagger"
    with pytest.raises(ValueError, match="other demonstrations"):
        train_dagger(cfg, tmp_path / "bc.pt", demo_files[:1], [tmp_path / "dagger0_task4.npz"], 0,
                     tmp_path / "bad.pt", None, progress=False)
    assert not (tmp_path / "bad.pt").exists()


def test_publish_refuses_a_checkpoint_that_is_not_its_provenance(demo_files, tmp_path):
    from earlywarn.training.train import publish_policy

    cfg = _tiny_cfg(steps=2)
    s = train_policy(cfg, demo_files, tmp_path / "bc.pt", tmp_path / "bc.prov.json", progress=False)
    assert publish_policy(tmp_path / "bc.pt", tmp_path / "bc.prov.json", tmp_path / "p.pt", tmp_path / "p.json") == s["sha256"]
    assert (tmp_path / "p.pt").read_bytes() == (tmp_path / "bc.pt").read_bytes()
    assert json.loads((tmp_path / "p.json").read_text())["stage_checkpoint"] == str(tmp_path / "bc.pt")
    (tmp_path / "bc.pt").write_bytes(b"x" + (tmp_path / "bc.pt").read_bytes())
    with pytest.raises(ValueError, match="does not match its provenance"):
        publish_policy(tmp_path / "bc.pt", tmp_path / "bc.prov.json", tmp_path / "q.pt", tmp_path / "q.json")
    assert not (tmp_path / "q.pt").exists()


def test_image_only_model_and_demos_without_proprio(tmp_path):
    """train.model.proprio: false trains an image-only model (OpenVLA's inputs) on demo files
    that predate the proprio array; a proprio model refuses them with a one-line error."""
    p = _demo_file(tmp_path / "task0.npz", 0)
    z = dict(np.load(p))
    del z["proprio"]
    np.savez(p, **z)
    cfg = _tiny_cfg(steps=3)
    cfg["train"]["model"]["proprio"] = False
    train_policy(cfg, [p], tmp_path / "img.pt", None, progress=False)
    pol = MiniVLA.load(tmp_path / "img.pt")
    assert not pol.uses_state and pol.act(np.zeros((32, 32, 3), np.uint8), INSTR[0]).shape == (7,)
    with pytest.raises(ValueError, match="no 'proprio' array"):
        train_policy(_tiny_cfg(steps=3), [p], tmp_path / "pp.pt", None, progress=False)
    assert not (tmp_path / "pp.pt").exists()


@pytest.mark.libero
def test_policy_stage_dag_demos_in_parts_then_train(tmp_path):
    """``snakemake results/policy/minivla/policy.pt`` on a tiny config in real LIBERO: the demos
    of task 4 are recorded from fresh placements as demos.shards = 2 files (placement seeds
    1000, 1002 | 1001), each with proprio and the scene it started from, which is no benchmark
    init state nor a neighbour of one; train_bc trains a proprio checkpoint from both, one DAgger
    round (rules dagger_rollouts, train_dagger) continues it, and train_policy publishes that."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import yaml

    root = Path(__file__).resolve().parents[2]
    cfg = {"env": {"tasks": [4], "num_steps_wait": 2},
           "demos": {"placements": [1000, 1003], "stride": 1, "shards": 2, "max_steps": 6},
           "train": {"steps": 3, "batch": 4, "warmup": 1, "threads": 1, "only_success": False,
                     "dagger": {"rounds": 1, "placements": [1500, 1501], "max_steps": 2, "steps": 2},
                     "model": {"image_size": 32, "enc_channels": [8, 16], "hidden": 32, "intermediate": 48,
                               "layers": 2, "heads": 2}}}
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"))
    cmd = [str(Path(sys.executable).with_name("snakemake")), "--snakefile", str(root / "Snakefile"),
           "--directory", str(tmp_path), "--configfile", str(tmp_path / "tiny.yaml"), "--cores", "2",
           "results/policy/minivla/policy.pt"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-4000:]
    d = tmp_path / "results" / "policy" / "minivla"
    parts = [np.load(d / "demos" / f"task4_part{k}.npz") for k in (0, 1)]
    assert [z["reset"].tolist() for z in parts] == [[1000, 1002], [1001]]
    from earlywarn.collect.env import load_task

    bench, _ = load_task("libero_10", 4)
    init = np.asarray(bench.get_task_init_states(4))
    nq = 44                                   # task 4: a state is 1 + nq (44) + nv (39) = 84 values
    q_init = init[:, 1:1 + nq]
    own = np.linalg.norm(q_init[:, None] - q_init[None], axis=-1)
    np.fill_diagonal(own, np.inf)
    for z in parts:
        assert str(z["placement"]) == "fresh" and z["skipped"].size == 0
        assert z["states"].shape == (len(z["reset"]), init.shape[1])
        dist = np.linalg.norm(z["states"][:, None, 1:1 + nq] - q_init[None], axis=-1).min(1)
        np.testing.assert_allclose(dist, z["distance"])          # what the file says it measured
        assert (dist > own.min()).all() and float(z["spacing"]) == pytest.approx(own.min())
    for z in parts:
        n = len(z["actions"])
        assert z["images"].shape == (n, 32, 32, 3) and z["proprio"].shape == (n, 11)
        np.testing.assert_allclose(np.linalg.norm(z["proprio"][:, 3:6], axis=1), 1, atol=1e-5)  # a rotation column
        assert n == int(z["steps"].sum()) and 0.5 < z["proprio"][0, 2] < 1.5   # eef height (m)
    pol = MiniVLA.load(d / "policy.pt")
    assert pol.uses_state and pol.image_size == 32
    prov = json.loads((d / "policy.prov.json").read_text())
    assert (d / "policy.pt").read_bytes() == (d / "stages" / "round1.pt").read_bytes()
    assert prov["output_sha256"] == pol.sha256 and prov["stage_checkpoint"].endswith("stages/round1.pt")
    assert {Path(p).name for p in prov["inputs"]} == {"task4_part0.npz", "task4_part1.npz", "dagger0_task4.npz", "bc.pt"}
    dg = np.load(d / "stages" / "dagger0_task4.npz")
    assert dg["reset"].tolist() == [1500] and len(dg["actions"]) == 2
    assert str(dg["checkpoint_sha256"]) == MiniVLA.load(d / "stages" / "bc.pt").sha256


def test_mixed_batches_cover_every_frame_and_mix_instructions():
    from earlywarn.training.train import _batches
    groups = {"a": np.arange(0, 40), "b": np.arange(40, 100)}
    rng = np.random.default_rng(0)
    mixed = _batches(groups, 8, rng, mixed=True)
    assert sorted(np.concatenate(mixed).tolist()) == list(range(100))
    assert any(len({int(i) < 40 for i in b}) == 2 for b in mixed)
    single = _batches(groups, 8, np.random.default_rng(0), mixed=False)
    assert sorted(np.concatenate(single).tolist()) == list(range(100))
    assert all(len({int(i) < 40 for i in b}) == 1 for b in single)


def test_per_instruction_batches_still_train(demo_files, tmp_path):
    """train.batches: per_instruction (the earlier checkpoints' rule) gives other bytes than mixed."""
    cfg = _tiny_cfg()
    cfg["train"]["batches"] = "per_instruction"
    a = train_policy(cfg, demo_files, tmp_path / "a.pt", None, progress=False)
    b = train_policy(_tiny_cfg(), demo_files, tmp_path / "b.pt", None, progress=False)
    assert a["sha256"] != b["sha256"] and np.isfinite(a["loss_last_50"])


def _dagger_file(path, demo, flip_gripper=False):
    """A DAgger-shaped file made from a demo file's frames (no simulator needed)."""
    z = np.load(demo)
    acts = z["actions"].copy()
    if flip_gripper:
        acts[:, 6] *= -1
    n = len(acts)
    np.savez(path, images=z["images"], actions=acts, proprio=z["proprio"], episode=np.full(n, 1500),
             instruction=z["instruction"], task=z["task"], round=np.asarray(0), reset=np.array([1500]),
             success=np.array([False]), skipped=np.zeros(0, np.int64), checkpoint_sha256=np.asarray(""))
    return str(path)


def test_dagger_gripper_labels_none_ignores_the_experts_gripper(demo_files, tmp_path):
    """train.dagger.gripper_labels: none — the DAgger frames' gripper labels carry no loss, so
    flipping them all gives the same weights; with 'expert' they change them. (The bytes differ
    anyway: the checkpoint records the sha256 of every input file.)"""
    import torch

    from earlywarn.training.train import train_dagger

    cfg = _tiny_cfg(steps=2, dagger={"rounds": 1, "steps": 3, "lr": 1e-3, "gripper_labels": "none"})
    train_policy(cfg, demo_files, tmp_path / "bc.pt", None, progress=False)
    a = _dagger_file(tmp_path / "a.npz", demo_files[1])
    b = _dagger_file(tmp_path / "b.npz", demo_files[1], flip_gripper=True)
    out = {}
    for mode in ("none", "expert"):
        cfg["train"]["dagger"]["gripper_labels"] = mode
        for name, f in (("a", a), ("b", b)):
            train_dagger(cfg, tmp_path / "bc.pt", demo_files, [f], 0, tmp_path / f"{mode}{name}.pt", None,
                         progress=False)
            out[mode, name] = MiniVLA.load(tmp_path / f"{mode}{name}.pt").model.state_dict()

    def same(x, y):
        return all(torch.equal(x[k], y[k]) for k in x)
    assert same(out["none", "a"], out["none", "b"])
    assert not same(out["expert", "a"], out["expert", "b"]) and not same(out["none", "a"], out["expert", "a"])


def test_first_frames_keeps_the_head_of_every_episode():
    from earlywarn.training.train import first_frames
    ep = np.array([7, 7, 7, 7, 3, 3, 9, 9, 9])
    assert first_frames(ep, 2).tolist() == [True, True, False, False, True, True, True, True, False]
    assert first_frames(ep, None).all() and first_frames(ep, 10).all()


def test_dagger_train_frames_trains_on_each_episodes_first_frames_only(demo_files, tmp_path):
    """train.dagger.train_frames: N — the same weights as a DAgger file cut to its first N frames
    by hand, and other weights than the whole file."""
    import torch

    from earlywarn.training.train import train_dagger

    cfg = _tiny_cfg(steps=2, dagger={"rounds": 1, "steps": 3, "lr": 1e-3, "train_frames": 4})
    train_policy(cfg, demo_files, tmp_path / "bc.pt", None, progress=False)
    whole = _dagger_file(tmp_path / "whole.npz", demo_files[1])
    z = dict(np.load(whole))
    assert len(z["actions"]) > 4
    for k in ("images", "actions", "proprio", "episode"):
        z[k] = z[k][:4]
    np.savez(tmp_path / "cut.npz", **z)
    sd = {}
    for name, f, n in (("cut_by_key", whole, 4), ("cut_by_hand", str(tmp_path / "cut.npz"), None),
                       ("all", whole, None)):
        cfg["train"]["dagger"]["train_frames"] = n
        s = train_dagger(cfg, tmp_path / "bc.pt", demo_files, [f], 0, tmp_path / f"{name}.pt", None, progress=False)
        assert s["dagger_frames"] == (len(np.load(whole)["actions"]) if name == "all" else 4)
        sd[name] = MiniVLA.load(tmp_path / f"{name}.pt").model.state_dict()

    def same(x, y):
        return all(torch.equal(x[k], y[k]) for k in x)
    assert same(sd["cut_by_key"], sd["cut_by_hand"]) and not same(sd["cut_by_key"], sd["all"])
