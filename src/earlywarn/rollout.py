"""The closed loop: a frozen policy acts in a LIBERO-10 scene while a shift changes its image.

Per control step ``t`` (after ``num_steps_wait`` warm-up steps)::

    img    = shift(policy.prepare(obs["agentview_image"]), reset, t)   # only the policy's image
    state  = policy.state_from_obs(obs)           # robot proprio (mini-VLA) or None (OpenVLA); never shifted
    action = policy.act(img, instruction, state)  # capture hooks record every layer's down_proj input
    acts   = capture.collect()                    # (n_layers, d) float16
    disagreement = mean_dim var(policy.act_batch(noisy copies of img))  # never executed
    executed = response(action)                   # online warnings: none | noop | hold_last | abort
    obs, reward, done = env.step(executed)        # done = the task's success rule
    events = detector.update(t, world state)      # wrong_object | drop | goal_drift

An exception inside an episode fails the shard with a one-line :class:`RolloutError`; it is
never recorded as a timeout (flaw 12). The shard is written by :class:`earlywarn.writer.ShardWriter`
(resumable per episode). Entry point: :func:`run_shard` (the ``rollout`` rule calls it through
``python -m earlywarn.rollout``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pandas as pd

from . import trace
from .detectors import EventDetector, failure_time, read_state, target_predicates
from .shifts import STREAM_DISAGREEMENT, Shift, shift_rng

#: config sections that reach a shard
CONFIG_KEYS = ("env", "shift", "capture", "disagreement", "policy", "online_warnings")
#: package modules whose code determines a shard's bytes (fingerprint of partial episodes,
#: inputs of the rollout rule)
CODE_MODULES = ("rollout", "env", "shifts", "detectors", "writer", "capture", "trace",
                "tokenizer", "policies/__init__", "policies/base")
RESPONSES = ("none", "noop", "hold_last", "abort")

log = logging.getLogger("earlywarn.rollout")


class RolloutError(RuntimeError):
    """An episode raised: the shard fails (never a timeout)."""


# ---------------------------------------------------------------------------------------
# shard specs from the config (used by the rollout rule at parse time)
# ---------------------------------------------------------------------------------------
def code_modules(backend: str) -> tuple:
    """Package modules a shard of ``backend`` depends on (relative to ``src/earlywarn``)."""
    extra = ("fastdecode",) if backend == "openvla" else ()   # decode: fast
    return CODE_MODULES + (f"policies/{backend}",) + extra


def collection_seeds(cfg: dict) -> dict:
    """{seed: collection name}. A shard path names only the seed, so two collections with the
    same seed would be ambiguous: that is a :class:`~earlywarn.config.ConfigError` naming the key."""
    from .config import ConfigError
    out: dict = {}
    for name, col in cfg["collections"].items():
        s = int(col["seed"])
        if s in out:
            raise ConfigError(
                f"config: collections.{name}.seed = {s} is also the seed of collections.{out[s]} "
                f"(each collection needs its own seed: a shard path names only the seed)")
        out[s] = name
    return out


def shard_resets(cfg: dict, shift: str, task: int, seed: int) -> list:
    """Init-state indices of shard (shift, task, seed): its collection's ``[start, stop)``.

    Raises :class:`~earlywarn.config.ConfigError` (one line, naming the key) when no collection
    has that seed, or the collection does not record ``shift``, or ``task`` is not in env.tasks."""
    from .config import ConfigError
    seeds = collection_seeds(cfg)
    if int(seed) not in seeds:
        raise ConfigError(f"config: no collection has seed {seed} "
                          f"(allowed values: {', '.join(str(s) for s in sorted(seeds))})")
    name = seeds[int(seed)]
    col = cfg["collections"][name]
    if shift not in col["shifts"]:
        raise ConfigError(f"config: collections.{name}.shifts does not record {shift!r} "
                          f"(allowed values: {', '.join(col['shifts'])})")
    if int(task) not in cfg["env"]["tasks"]:
        raise ConfigError(f"config: env.tasks does not have task {task} "
                          f"(allowed values: {', '.join(str(t) for t in cfg['env']['tasks'])})")
    lo, hi = col["resets"]
    return list(range(int(lo), int(hi)))


def policy_inputs(cfg: dict, shard: Optional[tuple] = None) -> list:
    """Files the policy's weights come from (inputs of the rollout rule): the mini-VLA
    checkpoint, or the ``config.json`` of a local OpenVLA checkpoint directory (none if absent).
    ``shard`` = (shift, task, seed) is checked first with :func:`shard_resets`."""
    if shard is not None:
        shard_resets(cfg, shard[0], int(shard[1]), int(shard[2]))
    backend = cfg["policy"]["backend"]
    if backend == "minivla":
        # resolved like the backend does: as given (relative to the working directory), else
        # relative to the repository (the committed checkpoint, for --directory runs)
        from .config import REPO_ROOT
        p = Path(cfg["policy"]["minivla"]["checkpoint"])
        if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
            p = REPO_ROOT / p
        return [str(p)]
    cdir = cfg["policy"]["openvla"]["checkpoint_dir"]
    cj = Path(cdir) / "config.json" if cdir else None
    return [str(cj)] if cj is not None and cj.is_file() else []


def shard_spec(cfg: dict, shift: str, task: int, seed: int, out, partial_root) -> str:
    """The JSON ``--spec`` of ``python -m earlywarn.rollout`` for one shard; the partial
    (resume) directory is ``{partial_root}/{policy}/{shift}/task{task}/seed{seed}``."""
    spec = {"config": shard_config(cfg), "shift": shift, "task": int(task), "seed": int(seed),
            "resets": shard_resets(cfg, shift, int(task), int(seed)), "out": str(out),
            "partial": str(trace.shard_dir(partial_root, cfg["policy"]["backend"], shift, task, seed))}
    return json.dumps(spec, sort_keys=True)


def shard_config(cfg: dict) -> dict:
    """The config subset that determines a shard's content: :data:`CONFIG_KEYS`, plus the
    warning controller's keys when online warnings are on. It is what the rule passes to the
    job, so that changing an offline key (labels, fit, ...) does not rerun the rollouts."""
    from .config import subset
    keys = [k for k in CONFIG_KEYS if k in cfg]
    if (cfg.get("online_warnings") or {}).get("enabled"):
        keys += ["warnings.consecutive", "warnings.active_steps", "warnings.cooldown"]
    return subset(cfg, keys)


# ---------------------------------------------------------------------------------------
# action disagreement
# ---------------------------------------------------------------------------------------
def noisy_copies(img: np.ndarray, n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(S, S, 3) uint8 → (n, S, S, 3) uint8 copies with Gaussian pixel noise of std ``sigma``."""
    noise = rng.normal(0.0, float(sigma), size=(int(n),) + img.shape)
    return np.clip(np.rint(img[None].astype(np.float64) + noise), 0, 255).astype(np.uint8)


def disagreement_score(actions: np.ndarray) -> float:
    """(n, 7) actions → mean over dimensions of the per-dimension variance (ddof 0)."""
    a = np.asarray(actions, dtype=np.float64)
    return float(a.var(axis=0).mean())


# ---------------------------------------------------------------------------------------
# online warnings (part 7): monitor + controller during the rollout
# ---------------------------------------------------------------------------------------
class OnlineWarnings:
    """Scores each step with a fitted monitor and drives the warning controller.

    Parameters
    ----------
    monitor : object with ``score(X (n, d)) -> (n,)`` (``earlywarn.monitors``).
    controller : object with ``reset()`` and ``step(score) -> (active, onset)``
        (``earlywarn.alarms.WarningController``).
    slot : row of the monitor's layer in the captured (n_layers, d) activations.
    response : none | noop | hold_last | abort.
    """

    def __init__(self, monitor, controller, slot: int, response: str, layer: int | None = None):
        if response not in RESPONSES:
            raise ValueError(f"online_warnings.response = {response!r} is not allowed "
                             f"(allowed values: {', '.join(RESPONSES)})")
        self.monitor, self.controller, self.slot = monitor, controller, int(slot)
        self.response, self.layer = response, layer

    @classmethod
    def from_config(cls, cfg: dict, layers: list) -> Optional["OnlineWarnings"]:
        from .config import ConfigError
        ow = cfg.get("online_warnings") or {}
        if not ow.get("enabled"):
            return None
        for key in ("monitors", "layer", "threshold"):
            if ow.get(key) is None:
                raise ConfigError(f"config: online_warnings.{key} is null but online_warnings.enabled "
                                  f"is true (set it: monitors = a monitors .npz, layer = a captured "
                                  f"layer, threshold = a number)")
        from .alarms import WarningController       # lazily: the offline half's modules
        from .monitors import find, load_monitors
        layer = int(ow["layer"])
        if layer not in layers:
            raise ConfigError(f"config: online_warnings.layer = {layer} is not captured "
                              f"(allowed values: {', '.join(map(str, layers))})")
        if not Path(ow["monitors"]).is_file():
            raise ConfigError(f"config: online_warnings.monitors = {ow['monitors']!r} is not a file")
        mon = find(load_monitors(ow["monitors"]), ow["kind"], layer)
        w = cfg.get("warnings", {})
        ctl = WarningController(float(ow["threshold"]), consecutive=w.get("consecutive", 2),
                                active_steps=w.get("active_steps", 3), cooldown=w.get("cooldown", 5))
        return cls(mon, ctl, layers.index(layer), ow["response"], layer)

    def reset(self) -> None:
        self.controller.reset()

    def step(self, acts: np.ndarray) -> tuple[bool, bool, float]:
        """(n_layers, d) activations → (active, onset, score)."""
        x = np.asarray(acts[self.slot], dtype=np.float32)[None]
        score = float(np.asarray(self.monitor.score(x)).reshape(-1)[0])
        active, onset = self.controller.step(score)
        return bool(active), bool(onset), score

    def describe(self) -> dict:
        return {"response": self.response, "layer": self.layer,
                "threshold": float(getattr(self.controller, "threshold", float("nan"))),
                "monitor": type(self.monitor).__name__, "kind": getattr(self.monitor, "kind", None),
                "descriptive": self.response == "abort"}


def respond(response: str, action: np.ndarray, last_executed: np.ndarray) -> np.ndarray:
    """Executed action while a warning is active.

    noop: zero arm motion, gripper command unchanged (flaw 4: never -1, which would open it);
    hold_last: the previous executed action; none: the policy's action."""
    a = np.asarray(action, dtype=np.float64)
    if response == "noop":
        out = np.zeros(7)
        out[6] = last_executed[6]
        return out
    if response == "hold_last":
        return np.array(last_executed, dtype=np.float64)
    return a.copy()


# ---------------------------------------------------------------------------------------
# one episode
# ---------------------------------------------------------------------------------------
@dataclass
class EpisodeResult:
    row: dict                 # episodes.parquet fields
    steps: pd.DataFrame       # steps.parquet fields without ``row``
    acts: np.ndarray          # (n_steps, n_layers, d) float16


def run_episode(env, policy, shift: Shift, capture, *, reset_id: int, seed: int, max_steps: int,
                disagreement: dict | None = None, warnings: OnlineWarnings | None = None,
                shift_name: str | None = None, on_step: Callable | None = None) -> EpisodeResult:
    """Run one episode of ``env`` (a :class:`earlywarn.env.LiberoEnv`) from init state ``reset_id``.

    ``capture`` is an entered :class:`earlywarn.capture.ActivationCapture` on the policy.
    ``disagreement`` = ``{"enabled", "samples", "sigma"}``. ``on_step(t)`` is called after
    every control step (progress bar). Raises :class:`RolloutError` if anything inside fails.
    """
    task = env.task
    instruction = task.instruction
    L, d = len(capture.layers), capture.d
    acts = np.zeros((max_steps, L, d), dtype=np.float16)
    cols = {k: [] for k in ("t", "reward", "done", "event")}
    actions, executed_all, dis, warn_active, warn_onset, warn_score = [], [], [], [], [], []
    detector = EventDetector(task.targets, task.objects)
    preds = target_predicates(task.goal, task.targets)
    use_dis = bool(disagreement and disagreement.get("enabled"))
    t = -1
    try:
        policy.reset()
        obs = env.reset(reset_id, seed)
        if warnings is not None:
            warnings.reset()
        last_exec = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)   # the warm-up action
        success = aborted = False
        for t in range(max_steps):
            img = shift(policy.prepare(obs["agentview_image"]), reset_id, t)
            capture.reset()
            state = policy.state_from_obs(obs)
            action = np.asarray(policy.act(img, instruction, state), dtype=np.float64).reshape(7)
            capture.collect(out=acts[t])
            if use_dis:
                rng = shift_rng(shift.seed, shift.task, reset_id, t, STREAM_DISAGREEMENT)
                noisy = noisy_copies(img, disagreement["samples"], disagreement["sigma"], rng)
                dis.append(disagreement_score(policy.act_batch(noisy, instruction, state)))
            active = onset = False
            if warnings is not None:
                active, onset, score = warnings.step(acts[t])
                warn_active.append(active)
                warn_onset.append(onset)
                warn_score.append(score)
            if active and warnings.response == "abort":
                aborted = True
                executed = np.full(7, np.nan)        # nothing is executed at the abort step
                reward, done, event = 0.0, False, None   # detector events only (abort_t marks it)
            else:
                executed = respond(warnings.response, action, last_exec) if active else action
                obs, reward, done, _info = env.step(executed)
                last_exec = executed
                evs = detector.update(t, read_state(env, preds))
                event = ",".join(e["kind"] for e in evs) if evs else None
            cols["t"].append(t)
            cols["reward"].append(float(reward))
            cols["done"].append(bool(done))
            cols["event"].append(event)
            actions.append(action)
            executed_all.append(executed)
            if on_step:
                on_step(t)
            if aborted:
                break
            if done:
                success = True
                break
    except Exception as err:
        raise RolloutError(f"rollout: task {task.task_id} reset {reset_id} failed at step {t}: "
                           f"{type(err).__name__}: {err}") from err
    n = len(cols["t"])
    timed_out = (not success) and (not aborted) and n == max_steps
    detector.end(n - 1, success, timed_out)
    tau, kind = failure_time(detector.events, success, n, aborted=aborted)
    steps = pd.DataFrame({"episode_id": [None] * n, "t": np.asarray(cols["t"], np.int32)})
    A = np.asarray(actions, dtype=np.float32).reshape(n, 7)
    E = np.asarray(executed_all, dtype=np.float32).reshape(n, 7)
    for i, c in enumerate(trace.ACTION_COLS):
        steps[c] = A[:, i]
    for i, c in enumerate(trace.EXECUTED_COLS):
        steps[c] = E[:, i]
    steps["reward"] = np.asarray(cols["reward"], np.float32)
    steps["done"] = np.asarray(cols["done"], bool)
    steps["event"] = cols["event"]
    if use_dis:
        steps["disagreement"] = np.asarray(dis, np.float32)
    if warnings is not None:
        steps["warning_active"] = np.asarray(warn_active, bool)
        steps["warning_onset"] = np.asarray(warn_onset, bool)
        steps["warning_score"] = np.asarray(warn_score, np.float32)
    row = {"success": bool(success), "n_steps": int(n), "failure_t": tau, "failure_kind": kind,
           "events": json.dumps(detector.events, sort_keys=True), "reset_id": int(reset_id),
           "instruction": instruction, "task_id": int(task.task_id), "seed": int(seed),
           "shift": shift_name or shift.name, "strength": float(shift.strength)}
    if warnings is not None:
        row["aborted"] = bool(aborted)
        row["abort_t"] = int(n - 1) if aborted else None
    return EpisodeResult(row, steps, acts[:n].copy())


# ---------------------------------------------------------------------------------------
# one shard
# ---------------------------------------------------------------------------------------
def code_digest(modules=CODE_MODULES) -> str:
    """sha256 over the source of the modules that determine a shard's bytes."""
    base = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for m in modules:
        p = base / f"{m}.py"
        if p.is_file():
            h.update(m.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _setup_logging(log_path) -> None:
    if log_path:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(log_path) if log_path else logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(logging.INFO)
    log.propagate = False


def run_shard(cfg: dict, shift: str, task: int, seed: int, resets, out_dir, partial_dir,
              log_path=None, policy=None, progress: bool = True) -> Path:
    """Collect the episodes ``resets`` of one (policy, shift, task, seed) shard.

    Parameters
    ----------
    cfg : validated config (sections ``env``, ``shift``, ``capture``, ``disagreement``,
        ``policy``, optionally ``online_warnings`` / ``warnings``).
    shift : shift name; task : task id; seed : collection seed (env seed and shift RNG key).
    resets : init-state indices, e.g. ``range(0, 20)``.
    out_dir : final shard directory; partial_dir : staging directory outside it.
    policy : a built :class:`~earlywarn.policies.base.Policy` (default: ``make_policy(cfg)``).
    """
    import torch
    from tqdm import tqdm

    from . import provenance
    from .capture import ActivationCapture, resolve_layers
    from .config import config_hash, subset
    from .env import LiberoEnv
    from .policies import make_policy
    from .writer import ShardWriter

    if log_path or not log.handlers:
        _setup_logging(log_path)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)
    resets = [int(r) for r in resets]
    t_start = time.time()
    if policy is None:
        policy = make_policy(cfg)
    desc = policy.describe()
    layers = resolve_layers(cfg["capture"]["layers"], policy.n_layers)
    sub = shard_config(cfg)
    spec = {"shift": shift, "task": int(task), "seed": int(seed), "resets": resets}
    fingerprint = {"config": sub, "spec": {k: v for k, v in spec.items() if k != "resets"},
                   "policy_sha256": desc.get("sha256"), "layers": layers,
                   "code": code_digest(code_modules(cfg["policy"]["backend"]))}
    writer = ShardWriter(out_dir, partial_dir, fingerprint, layers, log=log.info)
    todo = [r for r in resets if r not in set(writer.done())]
    log.info(f"rollout: {policy.policy_id}/{shift}/task{task}/seed{seed}: {len(resets)} episodes, "
             f"{len(resets) - len(todo)} already finished, layers {layers[0]}..{layers[-1]}")
    sh = Shift(shift, cfg["shift"]["strength"], seed=seed, task=task, resample=cfg["shift"]["resample"])
    warnings = OnlineWarnings.from_config(cfg, layers)
    max_steps = int(cfg["env"]["max_steps"])
    successes = sum(bool(writer.episode_row(r)["success"]) for r in writer.done() if r in resets)
    bar = tqdm(total=len(resets), initial=len(resets) - len(todo), desc=f"{shift}/task{task}",
               unit="ep", file=sys.stderr, disable=not progress, mininterval=2.0)
    n_steps_run, t_loop = 0, time.time()

    def on_step(t):
        nonlocal n_steps_run
        n_steps_run += 1
        if n_steps_run % 20 == 0:
            bar.set_postfix(steps_s=f"{n_steps_run / max(time.time() - t_loop, 1e-9):.1f}",
                            succ=successes, refresh=False)

    eid_policy = policy.policy_id
    if todo:
        with LiberoEnv(cfg, task) as env, \
                ActivationCapture(policy.decoder_layers(), layers, cfg["capture"]["site"]) as cap:
            task_info = env.task.to_dict()
            for r in todo:
                t0 = time.time()
                res = run_episode(env, policy, sh, cap, reset_id=r, seed=seed, max_steps=max_steps,
                                  disagreement=cfg.get("disagreement"), warnings=warnings,
                                  shift_name=shift, on_step=on_step)
                eid = trace.episode_id(eid_policy, shift, task, seed, r)
                res.row.update({"episode_id": eid, "policy": eid_policy})
                res.steps["episode_id"] = eid
                writer.add_episode(r, res.row, res.steps, res.acts)
                successes += int(res.row["success"])
                bar.update(1)
                bar.set_postfix(steps_s=f"{n_steps_run / max(time.time() - t_loop, 1e-9):.1f}",
                                succ=successes)
                log.info(f"rollout: reset {r}: success={res.row['success']} n_steps={res.row['n_steps']} "
                         f"tau={res.row['failure_t']} kind={res.row['failure_kind']} ({time.time() - t0:.1f}s)")
    else:
        from .env import configure_rendering, load_task
        configure_rendering(cfg["env"]["render_backend"])
        _, t_ = load_task(cfg["env"]["suite"], task)
        task_info = {"task_id": int(task), "name": t_.name, "instruction": t_.language}
    bar.close()
    ckpt = desc.get("checkpoint")
    inputs = [ckpt] if ckpt and Path(ckpt).is_file() else []
    manifest = provenance.collect(config_subset=sub, inputs=inputs, rule="rollout", extra={
        "policy": eid_policy, "policy_info": desc, "checkpoint_sha256": desc.get("sha256"),
        "site": cfg["capture"]["site"], "shift": sh.describe(), "task": task_info, "seed": int(seed),
        "resets": resets, "fingerprint_hash": config_hash(fingerprint),
        "online_warnings": warnings.describe() if warnings else None,
        "descriptive": bool(warnings and warnings.response == "abort"),
        "wall_s": round(time.time() - t_start, 1)})
    path = writer.finalize(resets, manifest)
    log.info(f"rollout: done in {time.time() - t_start:.1f}s, {successes}/{len(resets)} successes")
    return path


def run_job(spec: str, log_path: str) -> None:
    """The ``rollout`` rule's call: run :func:`main` on ``spec`` (JSON from :func:`shard_spec`)
    in a child process of its own — its own torch threads and GL context, and a crash of the
    renderer cannot take Snakemake down. Raises :class:`RolloutError` (one line) on failure."""
    import subprocess

    cmd = [sys.executable, "-m", "earlywarn.rollout", "--spec", spec, "--log", str(log_path)]
    rc = subprocess.run(cmd).returncode
    if rc != 0:
        raise RolloutError(f"rollout: {json.loads(spec)['out']} failed (exit status {rc}; see {log_path})")


def main(argv=None) -> int:
    """``python -m earlywarn.rollout --spec JSON [--log FILE] [--no-progress]`` (the rule's entry
    point). The spec is :func:`shard_spec`'s JSON; its ``config`` is a mapping or a YAML path.
    A config error or a failing episode prints one line and exits with status 1."""
    ap = argparse.ArgumentParser(prog="python -m earlywarn.rollout", description=__doc__.split("\n")[0])
    ap.add_argument("--spec", required=True, help="JSON: {config, shift, task, seed, resets, out, partial}")
    ap.add_argument("--log", default=None)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    spec = json.loads(a.spec)
    from .config import ConfigError, load_config
    try:
        cfg = load_config(spec["config"])      # validated again (defaults filled)
        run_shard(cfg, spec["shift"], int(spec["task"]), int(spec["seed"]), spec["resets"],
                  spec["out"], spec["partial"], log_path=a.log, progress=not a.no_progress)
    except (RolloutError, ConfigError) as err:
        if log.handlers:
            log.error(str(err))
        sys.stderr.write(f"{err}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
