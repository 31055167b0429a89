#!/usr/bin/env python3
"""``make study``: run Snakemake on the study, first clearing a lock that a killed run left.

    .venv/bin/python scripts/study.py [SNAKEMAKE ARGS...]     # e.g. --cores 2 --profile workflow/profiles/default

A Snakemake killed with SIGKILL (or by a power loss) leaves its lock in ``.snakemake/locks/``, and
the next run stops with a LockException until the user runs ``--unlock`` and then
``--rerun-incomplete``. This script does that itself, but only when the lock is stale: no
process of a study is alive on this machine in the working directory, i.e. no Snakemake (the main
one, or the job processes it spawns, which outlive a main process killed alone) and no rollout
job (``python -m earlywarn.collect.job``) has it as its current directory (Snakemake changes into
``--directory``). Then it prints one line saying so, runs ``snakemake --unlock ARGS`` and the study with
``--rerun-incomplete``: finished rollout episodes are kept (``results/rollouts/.partial/``), so
the study resumes at the next unfinished episode. When a live Snakemake does hold the lock it
prints one line naming its PID and exits with status 1, touching nothing. (Jobs a killed run had
sent to a cluster run on other machines, out of sight: ``scancel`` them before resuming.) Without a lock it just
runs ``snakemake ARGS``. Snakemake replaces this process (same PID), so its exit status is the
study's and a signal sent to the study reaches Snakemake itself.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import psutil

SNAKEMAKE = str(Path(sys.executable).with_name("snakemake"))


def workdir_of(args: list[str]) -> Path:
    """The working directory Snakemake will use: ``--directory``/``-d``, else the current one."""
    for i, a in enumerate(args):
        if a in ("--directory", "-d") and i + 1 < len(args):
            return Path(args[i + 1]).resolve()
        if a.startswith("--directory="):
            return Path(a.split("=", 1)[1]).resolve()
    return Path.cwd().resolve()


def lock_files(workdir: Path) -> list[Path]:
    d = workdir / ".snakemake" / "locks"
    return sorted(d.glob("*.lock")) if d.is_dir() else []


#: modules whose processes belong to a running study (``python -m MODULE``)
STUDY_MODULES = ("snakemake", "earlywarn.collect.job")


def is_study_process(cmdline: list[str]) -> bool:
    """The ``snakemake`` program, ``python -m snakemake`` (Snakemake's job processes) or a
    rollout job."""
    if any(Path(a).name == "snakemake" for a in cmdline[:2]):
        return True
    return any(cmdline[i] == "-m" and cmdline[i + 1] in STUDY_MODULES for i in range(len(cmdline) - 1))


def lock_holders(workdir: Path) -> list[int]:
    """PIDs of live study processes (:func:`is_study_process`, this machine) whose current
    directory is ``workdir``."""
    me = os.getpid()
    pids = []
    for p in psutil.process_iter(["pid", "cmdline", "cwd", "status"]):
        info = p.info
        if info["pid"] == me or info["status"] == psutil.STATUS_ZOMBIE or not info["cmdline"]:
            continue
        try:
            if info["cwd"] and Path(info["cwd"]).resolve() == workdir and is_study_process(info["cmdline"]):
                pids.append(info["pid"])
        except OSError:
            continue
    return pids


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    work = workdir_of(args)
    locks = lock_files(work)
    if locks:
        holders = lock_holders(work)
        if holders:
            print(f"study: {work} is locked and a study is still running there (PID "
                  f"{', '.join(map(str, holders))}); wait for it or stop it first", flush=True)
            return 1
        print(f"study: stale Snakemake lock in {work / '.snakemake' / 'locks'} (no live Snakemake holds it: "
              f"the last run was killed); unlocking and rerunning incomplete jobs", flush=True)
        res = subprocess.run([SNAKEMAKE, "--unlock", *args], capture_output=True, text=True)
        if res.returncode != 0:
            sys.stderr.write(res.stdout + res.stderr)
            print(f"study: `snakemake --unlock` failed (exit status {res.returncode})", flush=True)
            return res.returncode
        args.insert(0, "--rerun-incomplete")      # first: ARGS may end in targets
    sys.stdout.flush()
    os.execv(SNAKEMAKE, [SNAKEMAKE, *args])     # Snakemake takes this PID (signals reach it directly)


if __name__ == "__main__":
    sys.exit(main())
