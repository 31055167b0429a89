"""The closed loop in real LIBERO-10: the rollout rule through Snakemake on a tiny config, a
killed-and-resumed rollout giving the same data bytes, exceptions failing loudly, and the
online warning responses (noop keeps the gripper, hold_last, abort with its own marks)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from helpers_rollout import REPO, tiny_config, tiny_policy

from earlywarn.traces import shard as trace

SNAKEMAKE = Path(sys.executable).with_name("snakemake")
TARGET = "results/rollouts/minivla/clean/task0/seed7"
DATA = ["episodes.parquet", "steps.parquet"]
TINY = {
    "env": {"tasks": [0], "camera_size": 64, "max_steps": 20, "num_steps_wait": 2},
    "collections": {"main": {"seed": 7, "resets": [0, 2], "shifts": ["clean", "occlusion"],
                             "disagreement": ["clean"]}},     # the target shard takes the batched path
    "protocols": {"matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"}},
    "evaluate": {"transfer_shifts": []},
    "disagreement": {"enabled": True, "samples": 2},
}
GL = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
      "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl")}

pytestmark = pytest.mark.libero


def _snakemake(work: Path, *args, timeout=600):
    cmd = [str(SNAKEMAKE), "--snakefile", str(REPO / "Snakefile"), "--directory", str(work),
           "--configfile", str(work / "tiny.yaml"), "--cores", "1", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **GL})


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A --directory for Snakemake with tiny.yaml and a checkpoint built by the test."""
    w = tmp_path_factory.mktemp("rollout")
    ckpt = w / "ckpt" / "tiny_minivla.pt"
    tiny_policy(0, ckpt)
    cfg = {**TINY, "policy": {"backend": "minivla", "minivla": {"checkpoint": str(ckpt)}}}
    (w / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    return w


@pytest.fixture(scope="module")
def sm_shard(work):
    res = _snakemake(work, TARGET)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return work / TARGET, res


def test_snakemake_rollout_tiny_config(work, sm_shard):
    path, res = sm_shard
    sh = trace.read_shard(path, verify=True)
    eps, steps = sh.episodes, sh.steps
    assert list(eps["reset_id"]) == [0, 1] and (eps["seed"] == 7).all()
    assert list(eps["episode_id"]) == ["minivla/clean/t0/s7/r00", "minivla/clean/t0/s7/r01"]
    assert (eps["n_steps"] <= 20).all() and len(steps) == eps["n_steps"].sum()
    assert sh.layers == [0, 1, 2] and sh.site == "mlp.down_proj"        # every decoder layer
    assert sh.activations(0).shape == (len(steps), 96)
    # the shard records the world state and no failure times; the label stage's detectors give
    # every failed episode a failure time and kind (untrained policy: no success)
    assert "failure_t" not in eps and "event" not in steps
    world = sh.world()
    assert len(world) == len(steps) and list(world.columns[1:]) == trace.world_columns(sh.world_spec)
    assert [t["pred"] for t in sh.world_spec["terms"]] == [["in", "alphabet_soup_1", "basket_1_contain_region"],
                                                          ["in", "tomato_sauce_1", "basket_1_contain_region"]]
    assert (world["g0_dist"] > 0).all() and (world["g0_reach"] > 0).all() and not world["g0_sat"].any()
    from earlywarn.analysis.detectors import FAILURE_KINDS, DetectorParams, failure_times
    from earlywarn.traces.traceset import TraceSet
    ev = failure_times(TraceSet([path]), DetectorParams())
    failed = ev[~ev["success"]]
    assert failed["failure_kind"].isin(FAILURE_KINDS).all() and failed["failure_t"].notna().all()
    assert np.isfinite(steps["disagreement"]).all() and (steps["disagreement"] >= 0).all()
    m = sh.manifest
    assert m["config"]["env"]["max_steps"] == 20 and m["resets"] == [0, 1]
    assert m["config"]["env"]["render"] == {"multisample": 0, "frustum_cull": True, "mesh_cell": 0.004}
    assert m["config"]["env"]["observables"][0] == "agentview_image"
    assert m["config"]["disagreement"]["enabled"] is True         # resolved for this shard
    assert m["checkpoint_sha256"] and m["git"]["commit"] and m["versions"]["robosuite"]
    assert (work / "logs/rollout/minivla/clean/task0/seed7.log").read_text().count("reset ") == 2
    # the console gets one summary line per shard; the job's progress bar stays in its log
    assert f"rollout: {TARGET}: 2 episodes, " in res.stdout and " steps/s" in res.stdout
    assert "ep/s" not in res.stdout + res.stderr and "it/s" not in res.stdout + res.stderr
    assert (work / "logs/rollout/minivla/clean/task0/seed7.log.progress").is_file()
    assert not (work / "results/rollouts/.partial/minivla/clean/task0/seed7").exists()
    dry = _snakemake(work, "-n", TARGET)
    assert dry.returncode == 0 and "Nothing to be done" in dry.stdout + dry.stderr
    # an offline key does not reach the rollout job; an env key does (params changed)
    dry = _snakemake(work, "-n", TARGET, "--config", "labels={horizon_k: 7}")
    assert dry.returncode == 0 and "Nothing to be done" in dry.stdout + dry.stderr, dry.stdout
    dry = _snakemake(work, "-n", TARGET, "--config", "shift={strength: 0.2}")
    assert dry.returncode == 0 and "rule rollout" in dry.stdout + dry.stderr, dry.stdout
    assert "Nothing to be done" not in dry.stdout + dry.stderr
    # a render setting reruns it; so does dropping disagreement from this shard's collection
    dry = _snakemake(work, "-n", TARGET, "--config", "env={render: {mesh_cell: 0.0}}")
    assert dry.returncode == 0 and "rule rollout" in dry.stdout + dry.stderr, dry.stdout
    dry = _snakemake(work, "-n", TARGET, "--config",
                     "collections={main: {seed: 7, resets: [0, 2], shifts: [clean, occlusion], disagreement: []}}")
    assert dry.returncode == 0 and "rule rollout" in dry.stdout + dry.stderr, dry.stdout


def test_parse_time_errors_name_the_key(work, tmp_path):
    bad = yaml.safe_load((work / "tiny.yaml").read_text())
    bad["collections"]["extra"] = {"seed": 7, "resets": [45, 50], "shifts": ["clean"]}
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(bad))
    res = _snakemake(tmp_path, "-n", TARGET)
    assert res.returncode != 0
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("config: collections.") and ".seed = 7 is also the seed of collections." in line
    assert "collections.extra" in line and "collections.main" in line
    assert not (tmp_path / "results").exists()


def test_shard_resets_mapping():
    from earlywarn.config import ConfigError
    from earlywarn.collect.job import shard_resets
    cfg = tiny_config(over={"collections": {"calib": {"seed": 9, "resets": [40, 50], "shifts": ["clean"]}}})
    assert shard_resets(cfg, "occlusion", 0, 7) == [0, 1]
    assert shard_resets(cfg, "clean", 0, 9) == list(range(40, 50))
    with pytest.raises(ConfigError, match=r"no collection has seed 3 \(allowed values: 7, 9\)"):
        shard_resets(cfg, "clean", 0, 3)
    with pytest.raises(ConfigError, match=r"collections.calib.shifts does not record 'jitter'"):
        shard_resets(cfg, "jitter", 0, 9)
    with pytest.raises(ConfigError, match=r"env.tasks does not have task 4"):
        shard_resets(cfg, "clean", 4, 7)
    from earlywarn.policies import backend
    weights = backend("minivla").weights
    assert weights(tiny_config("/abs/ckpt.pt")) == ["/abs/ckpt.pt"]
    assert weights(tiny_config("nowhere/ckpt.pt")) == ["nowhere/ckpt.pt"]   # Snakemake reports it
    assert weights(tiny_config("pyproject.toml", tasks=(0,))) in (
        ["pyproject.toml"], [str(REPO / "pyproject.toml")])                 # cwd, else repo


def test_kill_mid_episode_then_resume_gives_the_same_bytes(work, sm_shard, tmp_path):
    """Run the shard directly (python -m earlywarn.collect.job), SIGKILL it once the first episode
    is finished and the second is under way, rerun, and compare with the Snakemake run."""
    from earlywarn.config import deep_merge, load_config
    base = yaml.safe_load((REPO / "config.yaml").read_text())
    from earlywarn.collect.job import shard_config
    cfg = load_config(deep_merge(base, yaml.safe_load((work / "tiny.yaml").read_text())))
    out, partial = tmp_path / "shard", tmp_path / ".partial" / "shard"
    spec = json.dumps({"config": shard_config(cfg, "clean", 7), "shift": "clean", "task": 0, "seed": 7, "resets": [0, 1],
                       "out": str(out), "partial": str(partial)})
    cmd = [sys.executable, "-m", "earlywarn.collect.job", "--spec", spec, "--no-progress"]
    logf = tmp_path / "killed.log"
    env = {**os.environ, **GL}
    proc = subprocess.Popen(cmd + ["--log", str(logf)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.time() + 240
        while not (partial / "r00" / "episode.json").exists():
            assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
            assert time.time() < deadline, "first episode did not finish"
            time.sleep(0.05)
        # the second episode (a reset that reuses the compiled model, then max_steps steps: over a
        # second; the first one's time also holds the model's compilation) is under way: kill it
        time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (partial / "r01" / "episode.json").exists(), "killed after the second episode"
    assert not out.exists()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "1 already finished" in res.stderr
    ref = sm_shard[0]
    for f in DATA + [trace.layer_file(layer) for layer in (0, 1, 2)]:
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f
    trace.read_shard(out, verify=True)


# ---------------------------------------------------------------------------------------------
# in-process: exceptions and online warning responses (one rendered env for the module)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def env():
    from earlywarn.collect.env import LiberoEnv
    e = LiberoEnv(tiny_config(), 0)
    yield e
    e.close()


@pytest.fixture(scope="module")
def pol():
    return tiny_policy(0)


def _episode(env, pol, max_steps=6, **kw):
    from earlywarn.policies.capture import ActivationCapture
    from earlywarn.collect.rollout import run_episode
    from earlywarn.collect.shifts import Shift
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        return run_episode(env, pol, Shift("clean", 0.35, 7, 0), cap, reset_id=0, seed=7,
                           max_steps=max_steps, **kw)


def _detect(env, res):
    from earlywarn.analysis.detectors import DetectorParams, EpisodeWorld, detect_episode
    return detect_episode(EpisodeWorld(res.world, env.world_spec()), res.row["success"],
                          bool(res.row.get("aborted")), DetectorParams())


class Boom:
    def __init__(self, pol, at):
        self.pol, self.at, self.n = pol, at, 0
        self.image_size, self.policy_id = pol.image_size, "boom"

    def reset(self):
        self.n = 0

    def prepare(self, raw):
        return self.pol.prepare(raw)

    def state_from_obs(self, obs):
        return self.pol.state_from_obs(obs)

    def act(self, img, ins, state=None):
        self.n += 1
        if self.n > self.at:
            raise FloatingPointError("policy exploded")
        return self.pol.act(img, ins, state)

    def decoder_layers(self):
        return self.pol.decoder_layers()


def test_exception_in_an_episode_fails_loudly_not_timeout(env, pol):
    from earlywarn.collect.rollout import RolloutError
    with pytest.raises(RolloutError, match=r"task 0 reset 0 failed at step 3: FloatingPointError: "
                                           r"policy exploded"):
        _episode(env, Boom(pol, 3))
    for h in (len(layer.mlp.down_proj._forward_pre_hooks) for layer in pol.decoder_layers()):
        assert h == 0                                    # capture hooks removed on the error too


class Always:
    """Stub monitor: every step scores 1.0 (the real controller does the rest)."""

    def score(self, x):
        assert x.shape == (1, 96)
        return np.ones(1)


def _warn(response):
    from earlywarn.analysis.warnings import WarningController
    from earlywarn.analysis.online import OnlineWarnings
    return OnlineWarnings(Always(), WarningController(0.5, consecutive=2, active_steps=3, cooldown=5),
                          slot=1, response=response, layer=1)


class Closing:
    """The real (tiny) policy's actions with the gripper commanded closed (+1): a policy that
    holds something. No-op must keep it closed, never send LIBERO's -1, which opens it (flaw 4)."""

    def __init__(self, pol):
        self.pol, self.image_size, self.policy_id = pol, pol.image_size, "closing"

    def __getattr__(self, name):
        return getattr(self.pol, name)

    def act(self, img, ins, state=None):
        a = np.array(self.pol.act(img, ins, state), dtype=np.float64)
        a[6] = 1.0
        return a


def test_noop_keeps_a_closed_gripper_closed_and_stops_the_arm(env):
    pol = Closing(tiny_policy(0))
    widths = []
    res = _episode(env, pol, max_steps=7, warnings=_warn("noop"),
                   on_step=lambda t: widths.append(env.finger_width()))
    s = res.steps
    assert list(s["warning_active"]) == [False, True, True, True, False, False, False]
    act = s[[f"action_{i}" for i in range(7)]].to_numpy()
    exe = s[[f"executed_{i}" for i in range(7)]].to_numpy()
    assert exe[0, 6] == 1.0                              # the gripper was closed before the warning
    for t in (1, 2, 3):
        assert np.all(exe[t, :6] == 0)
        assert exe[t, 6] == 1.0                          # kept closed, never forced to -1
    assert widths[3] <= widths[0] + 1e-4                 # the fingers really stayed shut (real LIBERO)
    assert np.array_equal(exe[[0, 4, 5, 6]], act[[0, 4, 5, 6]])
    # ran to max_steps without success: to the detectors a timeout at the last step (7 steps are
    # too few for a stall); activations and a world row of every step
    assert res.row["n_steps"] == 7 and not res.row["success"] and not res.row["aborted"]
    f = _detect(env, res)
    assert f["failure"] == {"kind": "timeout", "t_onset": 6, "t_confirm": 6}
    assert res.acts.shape == (7, 3, 96) and res.acts.dtype == np.float16 and len(res.world) == 7
    assert s["warning_onset"].sum() == 1


def test_hold_last_repeats_the_previous_executed_action(env, pol):
    res = _episode(env, pol, max_steps=5, warnings=_warn("hold_last"))
    exe = res.steps[[f"executed_{i}" for i in range(7)]].to_numpy()
    assert np.array_equal(exe[1], exe[0]) and np.array_equal(exe[3], exe[0])


def test_abort_ends_the_episode_without_inventing_a_failure_time(env, pol):
    res = _episode(env, pol, max_steps=10, warnings=_warn("abort"))
    assert res.row["aborted"] and res.row["abort_t"] == 1 and res.row["n_steps"] == 2
    assert not res.row["success"] and len(res.world) == 2
    assert _detect(env, res)["failure"] is None           # censored: the abort is no failure time (flaw 5)
    assert np.isnan(res.steps[[f"executed_{i}" for i in range(7)]].to_numpy()[1]).all()


def test_online_warnings_config_errors():
    from earlywarn.analysis.online import OnlineWarnings
    from earlywarn.config import ConfigError
    cfg = tiny_config(over={"warnings": {"online": {"enabled": True, "response": "noop"}}})
    with pytest.raises(ConfigError, match=r"warnings.online.monitors is null"):
        OnlineWarnings.from_config(cfg, [0, 1, 2])
    assert OnlineWarnings.from_config(tiny_config(), [0, 1, 2]) is None
    with pytest.raises(ConfigError, match=r"warnings.online.response = 'stop' is not allowed"):
        tiny_config(over={"warnings": {"online": {"response": "stop"}}})
