"""The rollout job: what determines a shard, which episodes it holds, and the process that
collects them.

The ``rollout`` rule reads :func:`shard_config` (the config subset a shard depends on) and
:func:`rollout_code` (the code it depends on) at parse time, calls :func:`shard_spec` (a one-line
ConfigError for a shard the config does not define), then :func:`run_job`, which starts
``python -m earlywarn.collect.job --spec JSON --log FILE``: one process per job, with its own
torch threads and GL context, so a crash of the renderer cannot take Snakemake down. :func:`main`
there runs :func:`run_shard`: the shard's episodes, one after another
(:func:`earlywarn.collect.rollout.run_episode`) or across ``rollout.envs`` environment workers
(:mod:`earlywarn.collect.vector`), into a resumable :class:`~earlywarn.traces.writer.ShardWriter`.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Mapping

from earlywarn.collect.rollout import RolloutError, online, run_episode, task_info
from earlywarn.collect.shifts import Shift
from earlywarn.traces import shard as trace
from earlywarn.traces.shard import shard_dir

#: config sections that reach a shard (plus the warning controller's keys when it runs online)
CONFIG_KEYS = ("env", "shift", "capture", "disagreement", "policy")
ONLINE_KEYS = ("warnings.online", "warnings.consecutive", "warnings.active_steps", "warnings.cooldown")
#: modules that never change a shard's data files (bookkeeping: validation, provenance records)
BOOKKEEPING = ("earlywarn.config", "earlywarn.provenance")

log = logging.getLogger("earlywarn.collect.job")


# ---------------------------------------------------------------------------------------
# what determines a shard: config subset and code
# ---------------------------------------------------------------------------------------
def disagreement_shifts(cfg: Mapping, collection: str) -> list[str]:
    """Shifts of ``collection`` whose shards compute action disagreement.

    ``collections.<name>.disagreement``: ``auto`` (default) = ``fit.shift`` when some protocol
    evaluates on the collection (the tables read disagreement only there: the layer table, the
    layer figure and the K sweep, all on failed ``fit.shift`` episodes of an evaluate
    partition), else none; or an explicit list, each a shift the collection records (a
    one-line :class:`~earlywarn.config.ConfigError` otherwise). Empty when
    ``disagreement.enabled`` is false."""
    from earlywarn.config import ConfigError

    col = cfg["collections"][collection]
    if not (cfg.get("disagreement") or {}).get("enabled", False):
        return []
    want = col.get("disagreement", "auto")
    if want == "auto":
        evaluated = any(spec["evaluate"] == collection for spec in (cfg.get("protocols") or {}).values())
        fit = (cfg.get("fit") or {}).get("shift")
        return [fit] if evaluated and fit in col["shifts"] else []
    bad = [s for s in want if s not in col["shifts"]]
    if bad:
        raise ConfigError(f"config: collections.{collection}.disagreement has {bad[0]!r}, which the "
                          f"collection does not record (allowed values: auto, or some of {', '.join(col['shifts'])})")
    return [s for s in col["shifts"] if s in want]


def shard_config(cfg: Mapping, shift: str | None = None, seed: int | None = None) -> dict:
    """The config subset that determines a shard's content: :data:`CONFIG_KEYS`, plus
    :data:`ONLINE_KEYS` when warnings run online, plus ``rollout.envs`` when it is not 1 (a
    batched decode may change float bits: :mod:`earlywarn.collect.vector`). It is what the rule
    passes to the job, so that changing an offline key (labels, ...) does not rerun the rollouts.

    With ``shift`` and ``seed`` (one shard), ``disagreement.enabled`` is resolved for that
    shard (:func:`disagreement_shifts` of the collection with that seed), so only the shards
    whose answer changes rerun when a collection's ``disagreement`` or ``fit.shift`` changes;
    a collection with ``placement: fresh`` sets ``env.placement: fresh`` (its resets are then
    placement seeds, :class:`~earlywarn.collect.env.LiberoEnv` reads the key); a collection with
    its own ``strength`` sets ``shift.strength``, one with its own ``resample`` sets
    ``shift.resample`` (so a persistent-occluder shard's fingerprint and manifest differ from a
    per-step one's)."""
    from earlywarn.collect.vector import n_envs
    from earlywarn.config import collection_resample, collection_strength, subset

    keys = [k for k in CONFIG_KEYS if k in cfg] + (list(ONLINE_KEYS) if online(cfg) else [])
    out = subset(cfg, keys + (["rollout.envs"] if n_envs(cfg) != 1 else []))
    if shift is not None and seed is not None and "collections" in cfg:
        names = [n for n, c in cfg["collections"].items() if int(c["seed"]) == int(seed)]
        if "disagreement" in out:
            out["disagreement"]["enabled"] = bool(names) and shift in disagreement_shifts(cfg, names[0])
        if names and cfg["collections"][names[0]].get("placement", "benchmark") == "fresh":
            out["env"]["placement"] = "fresh"   # read by LiberoEnv; absent = benchmark (older shards' bytes)
        if names and "strength" in cfg["collections"][names[0]] and "shift" in out:    # the strength sweep
            out["shift"]["strength"] = collection_strength(cfg, cfg["collections"][names[0]])
        if names and "shift" in out:        # a collection's own resample (default: shift.resample)
            out["shift"]["resample"] = collection_resample(cfg, cfg["collections"][names[0]])
    return out


def rollout_code(cfg: Mapping, pkg_dir=None) -> list[str]:
    """Package source files whose code determines a shard's bytes under ``cfg`` (the rollout
    rule's code inputs and the partial episodes' fingerprint): this module's imports and the
    policy backend's code, followed through every import; the offline half counts only when
    warnings run online."""
    from earlywarn.policies import backend
    from earlywarn.provenance import code_files

    skip = BOOKKEEPING + (() if online(cfg) else ("earlywarn.analysis",))
    return code_files(__name__, *backend(cfg["policy"]["backend"]).code, skip=skip, pkg_dir=pkg_dir)


# ---------------------------------------------------------------------------------------
# which episodes a shard holds, and the job process
# ---------------------------------------------------------------------------------------


def collection_of(cfg: Mapping, seed: int) -> tuple[str, Mapping] | None:
    """``(key, collection)`` whose seed is ``seed``: ``collections.<name>`` or, for an
    online-response collection, ``responses.collections.<response>``; None if none."""
    for name, c in cfg.get("collections", {}).items():
        if int(c["seed"]) == int(seed):
            return f"collections.{name}", c
    for name, c in (cfg.get("responses") or {}).get("collections", {}).items():
        if int(c["seed"]) == int(seed):
            return f"responses.collections.{name}", c
    return None


def live_config(cfg: Mapping, shift: str, seed: int, kind: str, layer, monitors: str, warnings: str,
                response: str | None = None) -> dict:
    """The shard config of an online-response shard: :func:`shard_config` plus
    ``warnings.online`` (enabled, the collection's response, monitor ``kind`` at ``layer`` from
    the fit stage's ``monitors`` file, the threshold the warnings stage wrote to ``warnings``)
    and the controller's settings. Changing the monitor, its layer, the threshold's file or the
    controller reruns these shards; nothing upstream of the fit stage changes."""
    key, col = collection_of(cfg, seed) or (None, None)
    if key is None or not key.startswith("responses."):
        from earlywarn.config import ConfigError
        raise ConfigError(f"config: no responses.collections entry has seed {seed}")
    if response is not None and key.rsplit(".", 1)[1] != response:
        from earlywarn.config import ConfigError
        raise ConfigError(f"config: seed {seed} is {key}'s, not responses.collections.{response}'s")
    out = shard_config(cfg, shift, seed)
    w = cfg["warnings"]
    out["warnings"] = {"consecutive": w["consecutive"], "active_steps": w["active_steps"], "cooldown": w["cooldown"],
                       "online": {"enabled": True, "response": key.rsplit(".", 1)[1], "kind": str(kind),
                                  "layer": layer if layer == "deepest" else int(layer), "monitors": str(monitors),
                                  "threshold": None, "threshold_file": str(warnings)}}
    return out


def shard_resets(cfg: Mapping, shift: str, task: int, seed: int) -> list:
    """Init-state indices of shard (shift, task, seed): its collection's ``[start, stop)``.

    Raises :class:`~earlywarn.config.ConfigError` (one line, naming the key) when no collection
    has that seed, or the collection does not record ``shift``, or ``task`` is not in env.tasks.
    (Collections have distinct seeds: :func:`earlywarn.config.check_semantics`.)"""
    from earlywarn.config import ConfigError

    found = collection_of(cfg, seed)
    if found is None:
        seeds = [int(c["seed"]) for c in cfg["collections"].values()] + [
            int(c["seed"]) for c in (cfg.get("responses") or {}).get("collections", {}).values()]
        raise ConfigError(f"config: no collection has seed {seed} "
                          f"(allowed values: {', '.join(str(s) for s in sorted(seeds))})")
    key, col = found
    if shift not in col["shifts"]:
        raise ConfigError(f"config: {key}.shifts does not record {shift!r} "
                          f"(allowed values: {', '.join(col['shifts'])})")
    if int(task) not in cfg["env"]["tasks"]:
        raise ConfigError(f"config: env.tasks does not have task {task} "
                          f"(allowed values: {', '.join(str(t) for t in cfg['env']['tasks'])})")
    lo, hi = col["resets"]
    return list(range(int(lo), int(hi)))


def shard_spec(cfg: Mapping, shift: str, task: int, seed: int, out, partial_root, live: Mapping | None = None) -> str:
    """The JSON ``--spec`` of ``python -m earlywarn.collect.job`` for one shard; the partial
    (resume) directory is ``{partial_root}/{policy}/{shift}/task{task}/seed{seed}`` (plus the
    output's own suffix for an online-response shard). ``live`` = ``{kind, layer, monitors,
    warnings}`` makes it an online-response shard (:func:`live_config`)."""
    conf = live_config(cfg, shift, int(seed), **live) if live else shard_config(cfg, shift, int(seed))
    partial = shard_dir(partial_root, cfg["policy"]["backend"], shift, task, seed)
    if live:
        partial = partial.with_name(Path(str(out)).name)
    spec = {"config": conf, "shift": shift, "task": int(task), "seed": int(seed),
            "resets": shard_resets(cfg, shift, int(task), int(seed)), "out": str(out), "partial": str(partial)}
    return json.dumps(spec, sort_keys=True)


def run_job(spec: str, log_path: str) -> None:
    """The ``rollout`` rule's call: run :func:`main` on ``spec`` (JSON from :func:`shard_spec`)
    in a child process of its own. Its progress bar and messages go to ``log_path`` only (several
    jobs run side by side); the console gets one summary line per finished shard. Raises
    :class:`~earlywarn.collect.rollout.RolloutError` (one line) on failure."""
    import subprocess

    out = json.loads(spec)["out"]
    cmd = [sys.executable, "-m", "earlywarn.collect.job", "--spec", spec, "--log", str(log_path)]
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(Path(str(log_path) + ".progress"), "w") as progress:
        rc = subprocess.run(cmd, stdout=progress, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise RolloutError(f"rollout: {out} failed (exit status {rc}; see {log_path})")
    print(shard_summary(out), flush=True)


def shard_summary(path) -> str:
    """One line about a finished shard: episodes, successes, steps, wall time and steps/s."""
    sh = trace.read_shard(path, verify=False)
    eps, wall = sh.episodes, float(sh.manifest.get("wall_s") or 0.0)
    steps = int(eps["n_steps"].sum())
    rate = f", {steps / wall:.1f} steps/s" if wall > 0 else ""
    return (f"rollout: {path}: {len(eps)} episodes, {int(eps['success'].sum())} successes, {steps} steps "
            f"in {wall:.0f} s{rate}")


def main(argv=None) -> int:
    """``python -m earlywarn.collect.job --spec JSON [--log FILE] [--no-progress]``. The spec is
    :func:`shard_spec`'s JSON; its ``config`` is a mapping or a YAML path. A config error or a
    failing episode prints one line and exits with status 1."""
    ap = argparse.ArgumentParser(prog="python -m earlywarn.collect.job", description=__doc__.split("\n")[0])
    ap.add_argument("--spec", required=True, help="JSON: {config, shift, task, seed, resets, out, partial}")
    ap.add_argument("--log", default=None)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    spec = json.loads(a.spec)
    from earlywarn.config import ConfigError, load_config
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


# ---------------------------------------------------------------------------------------
# one shard
# ---------------------------------------------------------------------------------------
def _setup_logging(log_path) -> None:
    if log_path:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(log_path) if log_path else logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(logging.INFO)
    log.propagate = False


class EpisodeSink:
    """Stamps a finished episode with its id and saves it in the shard's
    :class:`~earlywarn.traces.writer.ShardWriter` (its per-episode files): picklable, so a vector
    rollout's env worker writes its own episodes (:class:`earlywarn.collect.vector.VectorRollout`'s
    ``sink``) instead of sending their activations to the policy process; the serial path calls
    it in-process. Same files either way."""

    def __init__(self, writer, policy_id: str, shift: str, task: int, seed: int):
        self.writer, self.policy_id = writer, policy_id
        self.shift, self.task, self.seed = shift, int(task), int(seed)

    def __call__(self, reset_id: int, res) -> None:
        eid = trace.episode_id(self.policy_id, self.shift, self.task, self.seed, reset_id)
        res.row.update({"episode_id": eid, "policy": self.policy_id})
        res.steps["episode_id"] = eid
        self.writer.add_episode(reset_id, res.row, res.steps, res.acts, res.world, res.frames)


def run_shard(cfg: dict, shift: str, task: int, seed: int, resets, out_dir, partial_dir,
              log_path=None, policy=None, progress: bool = True, env_factory=None) -> Path:
    """Collect the episodes ``resets`` of one (policy, shift, task, seed) shard.

    Parameters
    ----------
    cfg : validated config (sections ``env``, ``shift``, ``capture``, ``disagreement``,
        ``policy``, ``warnings``).
    shift : shift name; task : task id; seed : collection seed (env seed and shift RNG key).
    resets : init-state indices, e.g. ``range(0, 20)``.
    out_dir : final shard directory; partial_dir : staging directory outside it.
    policy : a built :class:`~earlywarn.policies.base.Policy` (default: ``make_policy(cfg)``).
    env_factory : ``(cfg, task) -> env`` (default :class:`~earlywarn.collect.env.LiberoEnv`).

    ``rollout.envs`` = N > 1 collects the episodes with N environment worker processes around
    one batched policy (:class:`earlywarn.collect.vector.VectorRollout`); 1 is this process
    alone, one environment.
    """
    import torch
    from tqdm import tqdm

    from earlywarn import provenance
    from earlywarn.analysis.online import OnlineWarnings
    from earlywarn.collect.env import LiberoEnv
    from earlywarn.collect.vector import VectorRollout, n_envs
    from earlywarn.config import config_hash
    from earlywarn.policies import make_policy
    from earlywarn.policies.capture import ActivationCapture, resolve_layers
    from earlywarn.traces.writer import ShardWriter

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
                   "code": provenance.code_digest(rollout_code(cfg))}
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

    def on_step(t, k=1):      # k env steps done (k > 1: one batched step of several envs)
        nonlocal n_steps_run
        n_steps_run += k
        if n_steps_run % 20 < k:
            bar.set_postfix(steps_s=f"{n_steps_run / max(time.time() - t_loop, 1e-9):.1f}",
                            succ=successes, refresh=False)

    eid_policy = policy.policy_id
    envs = n_envs(cfg)
    sink = EpisodeSink(writer, eid_policy, shift, task, seed)

    def record(r, res, t0):       # the episode's files are written (by sink) before this
        nonlocal successes
        successes += int(res.row["success"])
        bar.update(1)
        bar.set_postfix(steps_s=f"{n_steps_run / max(time.time() - t_loop, 1e-9):.1f}", succ=successes)
        log.info(f"rollout: reset {r}: success={res.row['success']} n_steps={res.row['n_steps']} "
                 f"({time.time() - t0:.1f}s)")

    if todo and envs > 1:
        with ActivationCapture(policy.decoder_layers(), layers, cfg["capture"]["site"]) as cap:
            vec = VectorRollout(cfg, policy, sh, cap, task=task, seed=seed, resets=todo, n_envs=envs,
                                shift_name=shift, env_factory=env_factory,
                                on_step=lambda k: on_step(None, k), sink=sink)
            t0 = time.time()
            for r, res in vec:
                record(r, res, t0)
                t0 = time.time()
            info = vec.task_info
    elif todo:
        with (env_factory or LiberoEnv)(cfg, task) as env, \
                ActivationCapture(policy.decoder_layers(), layers, cfg["capture"]["site"]) as cap:
            info = task_info(env)
            for r in todo:
                t0 = time.time()
                res = run_episode(env, policy, sh, cap, reset_id=r, seed=seed, max_steps=max_steps,
                                  disagreement=cfg.get("disagreement"), warnings=warnings,
                                  frames=bool(cfg["capture"].get("frames")),
                                  shift_name=shift, on_step=on_step)
                sink(r, res)
                record(r, res, t0)
    else:                          # every episode was finished before: the env only for its world spec
        with (env_factory or LiberoEnv)(cfg, task) as env:
            info = task_info(env)
    bar.close()
    ckpt = desc.get("checkpoint")
    inputs = [ckpt] if ckpt and Path(ckpt).is_file() else []
    manifest = provenance.collect(config_subset=sub, inputs=inputs, rule="rollout", extra={
        "policy": eid_policy, "policy_info": desc, "checkpoint_sha256": desc.get("sha256"),
        "site": cfg["capture"]["site"], "shift": sh.describe(), "task": {k: v for k, v in info.items() if k != "world"},
        "world": info["world"],
        "seed": int(seed),
        "resets": resets, "fingerprint_hash": config_hash(fingerprint),
        "online_warnings": warnings.describe() if warnings else None,   # (kind, layer) of a live monitor
        "descriptive": bool(warnings and warnings.response == "abort"),
        "envs": envs,                 # environments decoded together per step (rollout.envs)
        "wall_s": round(time.time() - t_start, 1)})
    path = writer.finalize(resets, manifest)
    log.info(f"rollout: done in {time.time() - t_start:.1f}s, {successes}/{len(resets)} successes")
    return path


if __name__ == "__main__":
    sys.exit(main())
