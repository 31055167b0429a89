"""The rollout job: which episodes a shard holds, and the process that collects them.

The ``rollout`` rule calls :func:`shard_spec` at parse time (a one-line ConfigError for a shard
the config does not define), then :func:`run_job`, which starts ``python -m
earlywarn.collect.job --spec JSON --log FILE``: one process per job, with its own torch threads
and GL context, so a crash of the renderer cannot take Snakemake down. :func:`main` there runs
:func:`earlywarn.collect.rollout.run_shard`.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Mapping

from earlywarn.collect.rollout import RolloutError, log, run_shard, shard_config
from earlywarn.traces.shard import shard_dir


def shard_resets(cfg: Mapping, shift: str, task: int, seed: int) -> list:
    """Init-state indices of shard (shift, task, seed): its collection's ``[start, stop)``.

    Raises :class:`~earlywarn.config.ConfigError` (one line, naming the key) when no collection
    has that seed, or the collection does not record ``shift``, or ``task`` is not in env.tasks.
    (Collections have distinct seeds: :func:`earlywarn.config.check_semantics`.)"""
    from earlywarn.config import ConfigError

    seeds = {int(c["seed"]): name for name, c in cfg["collections"].items()}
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


def shard_spec(cfg: Mapping, shift: str, task: int, seed: int, out, partial_root) -> str:
    """The JSON ``--spec`` of ``python -m earlywarn.collect.job`` for one shard; the partial
    (resume) directory is ``{partial_root}/{policy}/{shift}/task{task}/seed{seed}``."""
    spec = {"config": shard_config(cfg, shift, int(seed)), "shift": shift, "task": int(task), "seed": int(seed),
            "resets": shard_resets(cfg, shift, int(task), int(seed)), "out": str(out),
            "partial": str(shard_dir(partial_root, cfg["policy"]["backend"], shift, task, seed))}
    return json.dumps(spec, sort_keys=True)


def run_job(spec: str, log_path: str) -> None:
    """The ``rollout`` rule's call: run :func:`main` on ``spec`` (JSON from :func:`shard_spec`)
    in a child process of its own. Raises :class:`~earlywarn.collect.rollout.RolloutError`
    (one line) on failure."""
    import subprocess

    cmd = [sys.executable, "-m", "earlywarn.collect.job", "--spec", spec, "--log", str(log_path)]
    rc = subprocess.run(cmd).returncode
    if rc != 0:
        raise RolloutError(f"rollout: {json.loads(spec)['out']} failed (exit status {rc}; see {log_path})")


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


if __name__ == "__main__":
    sys.exit(main())
