"""Mini-VLA: hook path, 7-pass KV-cache decode vs. reference loop, save/load, actions."""
import numpy as np
import pytest
import torch

from earlywarn.policies.capture import ActivationCapture
from earlywarn.policies.minivla.policy import (PROPRIO_DIM, ActionNorm, MiniVLA, MiniVLAConfig, ProprioNorm,
                                      proprio_from_obs)
from earlywarn.policies.minivla.tokenizer import ProjectTokenizer

INSTR = "put both the alphabet soup and the tomato sauce in the basket"
SMALL = MiniVLAConfig(image_size=64, enc_channels=(16, 16, 32, 32), hidden=64, intermediate=128,
                      layers=3, heads=4)


@pytest.fixture(scope="module")
def pol():
    torch.set_num_threads(1)
    return MiniVLA.build_untrained(seed=3, cfg=SMALL, tokenizer=ProjectTokenizer([INSTR]))


def _img(seed=0, s=64):
    return np.random.default_rng(seed).integers(0, 256, size=(s, s, 3), dtype=np.uint8)


def test_hook_path_and_dims(pol):
    layers = pol.model.language_model.model.layers
    assert pol.decoder_layers() is layers and pol.n_layers == 3
    assert layers[0].mlp.down_proj.in_features == 128 == pol.mlp_dim


def test_kv_cache_decode_equals_reference_loop(pol):
    ids_prompt = pol.prompt_tensor(INSTR)
    for seed in range(3):
        img = torch.from_numpy(_img(seed))[None]
        a, la = pol.model.generate_actions(img, ids_prompt, return_logits=True)
        b, lb = pol.model.generate_actions_nocache(img, ids_prompt, return_logits=True)
        assert a.shape == (1, 7)
        assert torch.equal(a, b)
        assert torch.allclose(la, lb, atol=1e-4)
        V = pol.tokenizer.vocab_size
        assert ((a >= V - 256) & (a < V)).all()


def test_seven_passes_and_capture(pol):
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        cap.reset()
        pol.act(_img(1), INSTR)
        assert cap.passes == 7
        acts = cap.collect()
    assert acts.shape == (3, 128) and np.isfinite(acts).all()


def test_act_output_contract(pol):
    a = pol.act(_img(2), INSTR)
    assert a.shape == (7,) and a.dtype == np.float64
    assert np.all(np.abs(a[:6]) <= 1.0) and a[6] in (-1.0, 1.0)


def test_build_untrained_is_seeded():
    t = ProjectTokenizer([INSTR])
    a = MiniVLA.build_untrained(5, SMALL, t).model.state_dict()
    b = MiniVLA.build_untrained(5, SMALL, t).model.state_dict()
    c = MiniVLA.build_untrained(6, SMALL, t).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_prepare_rotates_and_resizes(pol):
    raw = _img(4, 64)
    out = pol.prepare(raw)
    assert np.array_equal(out, raw[::-1, ::-1])
    big = pol.prepare(_img(5, 128))
    assert big.shape == (64, 64, 3) and big.dtype == np.uint8


def test_save_load_round_trip(pol, tmp_path):
    pol.norm = ActionNorm([-0.5] * 6, [0.5] * 6)
    sha = pol.save(tmp_path / "p.pt")
    q = MiniVLA.load(tmp_path / "p.pt")
    assert q.sha256 == sha and q.describe()["sha256"] == sha
    img = _img(6)
    assert np.array_equal(q.act(img, INSTR), pol.act(img, INSTR))
    assert q.tokenizer == pol.tokenizer and q.norm == pol.norm
    # same weights → same bytes
    pol.save(tmp_path / "p2.pt")
    assert (tmp_path / "p.pt").read_bytes() == (tmp_path / "p2.pt").read_bytes()


def test_action_norm_maps_the_1st_and_99th_percentiles_to_plus_minus_one():
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-0.3, 0.6, size=(500, 6)) * [1, 2, 3, 1, 0.5, 1],
                        rng.choice([-1.0, 1.0], size=(500, 1))], 1)
    n = ActionNorm.fit(a)
    lo, hi = np.quantile(a[:, :6], 0.01, axis=0), np.quantile(a[:, :6], 0.99, axis=0)   # independently
    np.testing.assert_allclose(n.q01, lo)
    np.testing.assert_allclose(n.q99, hi)
    x = n.normalize(a)
    expect = np.clip(2.0 * (a[:, :6] - lo) / (hi - lo) - 1.0, -1, 1)      # OpenVLA's bounds formula
    np.testing.assert_allclose(x[:, :6], expect)
    edges = np.stack([lo, (lo + hi) / 2, hi, hi + 1.0])                     # q01, midpoint, q99, beyond
    e = n.normalize(np.c_[edges, np.ones(4)])[:, :6]
    np.testing.assert_allclose(e, [[-1] * 6, [0] * 6, [1] * 6, [1] * 6], atol=1e-12)
    inside = (a[:, :6] >= lo) & (a[:, :6] <= hi)
    back = n.unnormalize(x)
    assert np.allclose(back[:, :6][inside], a[:, :6][inside])
    assert np.array_equal(back[:, 6], a[:, 6])
    assert n.unnormalize(np.array([[0, 0, 0, 0, 0, 0, -0.2]]))[0, 6] == -1.0   # gripper binarised


def test_make_policy_loads_checkpoint(pol, tmp_path):
    from earlywarn.policies import make_policy
    pol.save(tmp_path / "c.pt")
    p = make_policy({"policy": {"backend": "minivla", "minivla": {"checkpoint": str(tmp_path / "c.pt")}}})
    assert isinstance(p, MiniVLA) and p.policy_id == "minivla"
    with pytest.raises(FileNotFoundError, match="policy.minivla.checkpoint"):
        make_policy({"policy": {"backend": "minivla", "minivla": {"checkpoint": str(tmp_path / "no.pt")}}})


def test_a_task_the_checkpoint_was_not_trained_on_is_refused(pol, tmp_path):
    """The checkpoint's provenance record names the tasks it was trained on; a rollout of
    another task fails when the policy is built, with one line naming env.tasks."""
    import json

    from earlywarn.config import ConfigError
    from earlywarn.policies import make_policy
    pol.save(tmp_path / "c.pt")
    (tmp_path / "c.prov.json").write_text(json.dumps({"config": {"env": {"tasks": [0, 1, 2, 4, 6]}}}))
    cfg = {"policy": {"backend": "minivla", "minivla": {"checkpoint": str(tmp_path / "c.pt")}},
           "env": {"tasks": [4, 6]}}
    assert isinstance(make_policy(cfg), MiniVLA)
    cfg["env"]["tasks"] = [3, 4]
    with pytest.raises(ConfigError, match=r"env.tasks lists \[3\], but policy.minivla.checkpoint .*c.pt "
                                          r"was trained on tasks \[0, 1, 2, 4, 6\]"):
        make_policy(cfg)


def test_committed_default_checkpoint():
    """resources/minivla/policy.pt (the default study's policy): loads, matches its provenance,
    its 7-pass decode equals the reference loop, and it is not a constant policy."""
    import hashlib
    import json

    from earlywarn.config import REPO_ROOT, load_config
    from earlywarn.policies import make_policy

    cfg = load_config()
    ck = REPO_ROOT / cfg["policy"]["minivla"]["checkpoint"]
    prov = json.loads(ck.with_name("policy.prov.json").read_text())
    assert hashlib.sha256(ck.read_bytes()).hexdigest() == prov["output_sha256"]
    # trained by the rule on every default task, from fresh placements (issue 13): no demo scene
    # is a benchmark init state, and the demo seeds are no collection's
    assert prov["config"]["env"]["tasks"] == cfg["env"]["tasks"]
    assert prov["config"]["demos"]["placement"] == "fresh"
    assert prov["config"]["demos"]["placements"] == cfg["demos"]["placements"]
    assert prov["config"]["demos"].get("task_placements", {}) == cfg["demos"]["task_placements"]
    demo_files = sorted(prov["inputs"])
    assert {int(f.split("task")[-1].split("_")[0]) for f in demo_files} == set(cfg["env"]["tasks"])
    pol = make_policy(cfg)
    assert pol.sha256 == prov["output_sha256"] and pol.image_size == cfg["train"]["model"]["image_size"]
    assert pol.model.cfg.proprio == cfg["train"]["model"]["proprio"]
    assert pol.model.cfg.keypoints == cfg["train"]["model"]["keypoints"]
    # every training key as the default config has it now: a default flipped without retraining fails here
    # (a key added since, whose default null keeps the old behaviour, is not a change)
    def differ(now, then, key=""):
        if isinstance(now, dict) and isinstance(then, dict):
            return [d for k in sorted(set(now) | set(then))
                    if not (k not in then and now.get(k) is None)
                    for d in differ(now.get(k), then.get(k), f"{key}{k}.")]
        return [key.rstrip(".")] if now != then else []
    changed = differ(cfg["train"], prov["config"]["train"])
    assert not changed, f"train defaults differ from the committed checkpoint's: {changed} (retrain and commit it)"
    S = pol.image_size
    imgs = torch.from_numpy(np.stack([_img(s, S) for s in range(4)]))
    imgs[2] = 0
    imgs[3] = 255
    instr = "put the white mug on the left plate and put the yellow and white mug on the right plate"
    prompt = pol.prompt_tensor(instr).expand(4, -1)
    prop = torch.linspace(-1, 1, 4 * PROPRIO_DIM).view(4, PROPRIO_DIM) if pol.uses_state else None
    fast, lf = pol.model.generate_actions(imgs, prompt, return_logits=True, proprio=prop)
    ref, lr = pol.model.generate_actions_nocache(imgs, prompt, return_logits=True, proprio=prop)
    assert torch.equal(fast, ref) and torch.allclose(lf, lr, atol=1e-3)
    assert len({tuple(r) for r in fast.tolist()}) > 1


def test_act_batch_equals_single_calls(pol):
    """The batched disagreement decode gives each image the action its own call gives."""
    imgs = np.stack([_img(seed=s) for s in range(3)])
    batched = pol.act_batch(imgs, INSTR)
    single = np.stack([pol.act(im, INSTR) for im in imgs])
    assert batched.shape == (3, 7)
    np.testing.assert_allclose(batched, single, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="images must be"):
        pol.act_batch(imgs[0], "x")


# -- the proprio token ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def ppol():
    torch.set_num_threads(1)
    cfg = MiniVLAConfig(**{**SMALL.__dict__, "proprio": True})
    p = MiniVLA.build_untrained(seed=4, cfg=cfg, tokenizer=ProjectTokenizer([INSTR]))
    p.proprio_norm = ProprioNorm([0.0, 0.0, 0.9] + [0.0] * 6 + [0.02, -0.02], [0.1] * 3 + [0.5] * 6 + [0.01, 0.01])
    return p


def _obs(seed=0):
    r = np.random.default_rng(seed)
    return {"agentview_image": r.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "robot0_eef_pos": r.normal(0, 0.1, 3) + [0, 0, 0.9],
            "robot0_gripper_qpos": r.uniform(0, 0.04, 2) * [1, -1], "robot0_eef_quat": r.normal(0, 1, 4)}


def _quat_xyzw_to_mat(q):
    """Independent reference: scipy-free rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(q) / np.linalg.norm(q)
    # the Hamilton product form R v = q v q*, applied to the basis vectors
    def rot(v):
        qv = np.r_[v, 0.0]
        def mul(a, b):
            ax, ay, az, aw = a
            bx, by, bz, bw = b
            return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                             aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])
        return mul(mul([x, y, z, w], qv), [-x, -y, -z, w])[:3]
    return np.stack([rot(e) for e in np.eye(3)], axis=1)


def test_proprio_from_obs_order_and_missing_key():
    o = _obs(1)
    x = proprio_from_obs(o)
    assert x.shape == (PROPRIO_DIM,) and x.dtype == np.float32
    R = _quat_xyzw_to_mat(o["robot0_eef_quat"])
    np.testing.assert_allclose(x, np.r_[o["robot0_eef_pos"], R[:, 0], R[:, 1], o["robot0_gripper_qpos"]], atol=1e-6)
    # q and -q are the same orientation: the same state
    np.testing.assert_array_equal(x, proprio_from_obs({**o, "robot0_eef_quat": -o["robot0_eef_quat"]}))
    with pytest.raises(KeyError, match="robot0_gripper_qpos"):
        proprio_from_obs({"robot0_eef_pos": np.zeros(3), "robot0_eef_quat": np.r_[0, 0, 0, 1.0]})


def test_proprio_token_is_one_more_prefix_position_and_changes_the_action(ppol, pol):
    img = torch.from_numpy(_img(0))[None]
    prompt = ppol.prompt_tensor(INSTR)
    x = torch.zeros((1, PROPRIO_DIM))
    assert ppol.model.prefix_embeddings(img, prompt, x).shape[1] == pol.model.prefix_embeddings(img, prompt).shape[1] + 1
    assert ppol.uses_state and not pol.uses_state and pol.state_from_obs(_obs()) is None
    # the state reaches the decoder: another state, same image → other logits
    la = ppol.model.generate_actions(img, prompt, return_logits=True, proprio=x)[1]
    lb = ppol.model.generate_actions(img, prompt, return_logits=True, proprio=x + 1)[1]
    assert (la - lb).abs().max() > 1e-3


def test_proprio_decode_equals_reference_loop_and_batch(ppol):
    prompt = ppol.prompt_tensor(INSTR)
    for s in range(3):
        img = torch.from_numpy(_img(s))[None]
        x = torch.from_numpy(ppol.proprio_norm.normalize(proprio_from_obs(_obs(s))))[None]
        a, la = ppol.model.generate_actions(img, prompt, return_logits=True, proprio=x)
        b, lb = ppol.model.generate_actions_nocache(img, prompt, return_logits=True, proprio=x)
        assert torch.equal(a, b) and torch.allclose(la, lb, atol=1e-4)
    st = ppol.state_from_obs(_obs(5))
    imgs = np.stack([_img(seed=s) for s in range(3)])
    np.testing.assert_allclose(ppol.act_batch(imgs, INSTR, st),
                               np.stack([ppol.act(im, INSTR, st) for im in imgs]), rtol=0, atol=1e-12)


def test_proprio_model_needs_state_and_image_model_refuses_it(ppol, pol):
    with pytest.raises(ValueError, match="needs state="):
        ppol.act(_img(0), INSTR)
    with pytest.raises(ValueError, match="no proprio token"):
        pol.model.prefix_embeddings(torch.from_numpy(_img(0))[None], pol.prompt_tensor(INSTR),
                                    torch.zeros((1, PROPRIO_DIM)))


def test_proprio_checkpoint_round_trip(ppol, tmp_path):
    ppol.save(tmp_path / "pp.pt")
    q = MiniVLA.load(tmp_path / "pp.pt")
    assert q.model.cfg.proprio and q.proprio_norm == ppol.proprio_norm and q.describe()["proprio"]
    st = proprio_from_obs(_obs(3))
    assert np.array_equal(q.act(_img(3), INSTR, st), ppol.act(_img(3), INSTR, st))


def test_proprio_norm_fit():
    sd = np.r_[[0.1, 0.2, 0.05], [0.3] * 6, [0.0, 0.01]]
    x = np.random.default_rng(0).normal(np.r_[[0.1, -0.2, 1.0], [0.0] * 6, [0.02, -0.02]], sd, (400, PROPRIO_DIM))
    n = ProprioNorm.fit(x)
    z = n.normalize(x)
    var = sd > 0
    assert z.dtype == np.float32
    np.testing.assert_allclose(z[:, var].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z[:, var].std(0), 1, atol=1e-4)
    assert n.std[9] == 1e-4 and np.isfinite(z).all()   # a constant dim: std floored, no division by zero


def test_forward_train_rows_equals_each_row_alone():
    """Mixed-instruction training batches: each left-padded, masked row gets the logits its own
    unpadded forward gives (and the padding really is there: the prompts differ in length)."""
    long_instr = "put the white mug on the left plate and put the yellow and white mug on the right plate"
    tok = ProjectTokenizer([INSTR, long_instr])
    cfg = MiniVLAConfig(image_size=64, enc_channels=(16, 16, 32, 32), hidden=64, intermediate=128,
                        layers=3, heads=4, proprio=True)
    p = MiniVLA.build_untrained(seed=5, cfg=cfg, tokenizer=tok)
    instrs = [INSTR, long_instr, INSTR, long_instr]
    prompts = [p.prompt_tensor(s) for s in instrs]
    assert len({q.shape[1] for q in prompts}) == 2
    imgs = torch.from_numpy(np.stack([_img(s) for s in range(4)]))
    V = tok.vocab_size
    acts = torch.randint(V - 256, V, (4, 7), generator=torch.Generator().manual_seed(0))
    prop = torch.linspace(-1, 1, 4 * PROPRIO_DIM).view(4, PROPRIO_DIM)
    with torch.no_grad():
        rows = p.model.forward_train_rows(imgs, prompts, acts, prop)
        for i in range(4):
            alone = p.model.forward_train(imgs[i:i + 1], prompts[i], acts[i:i + 1], prop[i:i + 1])
            torch.testing.assert_close(rows[i:i + 1], alone, atol=2e-5, rtol=0)
        # without the mask the padded rows would differ: the test can see a wrong mask
        from earlywarn.policies.batching import left_pad
        x, mask = left_pad(p.model.prefix_rows(imgs, prompts, prop))
        emb = p.model.language_model.get_input_embeddings()
        unmasked = p.model.language_model(inputs_embeds=torch.cat([x, emb(acts[:, :-1])], 1)).logits[:, x.shape[1] - 1:]
    short = 0 if prompts[0].shape[1] < prompts[1].shape[1] else 1
    assert not torch.allclose(unmasked[short], rows[short], atol=1e-3)


# -- the keypoint token ---------------------------------------------------------------------
def test_spatial_softmax_finds_the_peak_of_each_map():
    from earlywarn.policies.minivla.policy import SpatialSoftmax

    ss = SpatialSoftmax(2, 2)
    with torch.no_grad():
        ss.conv.weight.zero_()
        ss.conv.bias.zero_()
        ss.conv.weight[0, 0] = 1.0        # keypoint 0 reads channel 0, keypoint 1 channel 1
        ss.conv.weight[1, 1] = 1.0
        ss.log_temperature.fill_(-4.0)    # a sharp softmax: the expectation sits on the peak
    f = torch.zeros((1, 2, 16, 8))
    f[0, 0, 3, 6] = 5.0                   # row 3 of 16, column 6 of 8
    f[0, 1, 15, 0] = 5.0                  # bottom-left corner
    xy = ss(f)[0].detach().numpy()
    np.testing.assert_allclose(xy, [-1 + 6 * 2 / 7, -1 + 3 * 2 / 15, -1.0, 1.0], atol=1e-3)


def test_keypoint_token_is_one_more_prefix_position_and_reaches_the_decoder(pol, tmp_path):
    cfg = MiniVLAConfig(**{**SMALL.__dict__, "keypoints": 4, "keypoint_stage": 1})
    kp = MiniVLA.build_untrained(seed=5, cfg=cfg, tokenizer=ProjectTokenizer([INSTR]))
    img = torch.from_numpy(_img(0))[None]
    prompt = kp.prompt_tensor(INSTR)
    assert kp.model.prefix_embeddings(img, prompt).shape[1] == pol.model.prefix_embeddings(img, prompt).shape[1] + 1
    # the keypoints are read from stage 1's map (16 x 16 at 64 px), from the same pass
    x = img.permute(0, 3, 1, 2).float() / 255.0
    f, m = kp.model.vision_backbone.forward_with_map(x, 1)
    assert m.shape == (1, 16, 16, 16) and torch.equal(f, kp.model.vision_backbone(x))
    # the token reaches the decoder: other keypoint weights, same image → other logits
    la = kp.model.generate_actions(img, prompt, return_logits=True)[1]
    with torch.no_grad():
        kp.model.keypoint_head.log_temperature.fill_(-3.0)
        lb = kp.model.generate_actions(img, prompt, return_logits=True)[1]
        kp.model.keypoint_head.log_temperature.fill_(0.0)
    assert (la - lb).abs().max() > 1e-3
    # decode (KV cache) = reference loop; save/load keeps the token
    ids = kp.model.generate_actions(img, prompt)
    assert torch.equal(ids, kp.model.generate_actions_nocache(img, prompt))
    kp.save(tmp_path / "kp.pt")
    q = MiniVLA.load(tmp_path / "kp.pt")
    assert q.describe()["keypoints"] == 4 and np.array_equal(q.act(_img(1), INSTR), kp.act(_img(1), INSTR))
    with pytest.raises(ValueError, match="keypoint_stage 4"):
        MiniVLA.build_untrained(seed=5, cfg=MiniVLAConfig(**{**SMALL.__dict__, "keypoints": 4, "keypoint_stage": 4}),
                                tokenizer=ProjectTokenizer([INSTR]))
