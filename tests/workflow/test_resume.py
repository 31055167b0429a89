"""Interrupt and resume, as the README promises: ``scripts/study.py`` (what ``make study`` runs)
on one real LIBERO rollout shard (2 episodes of 12 steps), killed with SIGKILL once its first
episode is staged. Plain Snakemake then stops with its LockException; the study command instead
says in one line that the lock is stale, unlocks, reruns the incomplete job and finishes, keeping
the staged episode (the rollout log says 1 already finished, and only the second episode runs
again). While the study still runs, the same command refuses to touch the lock and names the PID.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from offline_fixtures import frozen_repo

ROOT = Path(__file__).resolve().parents[2]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
SHARD = "results/rollouts/minivla/clean/task0/seed7"

pytestmark = [pytest.mark.libero, pytest.mark.e2e]


def _config(tmp: Path) -> dict:
    ckpt = ROOT / "resources" / "minivla" / "policy.pt"
    if not ckpt.exists():
        from earlywarn.policies.minivla.policy import MiniVLA

        ckpt = tmp / "untrained_policy.pt"
        MiniVLA.build_untrained(seed=0).save(ckpt)
    return {"policy": {"backend": "minivla", "minivla": {"checkpoint": str(ckpt)}},
            "env": {"tasks": [0], "camera_size": 64, "max_steps": 12, "num_steps_wait": 2},
            "collections": {"main": {"seed": 7, "resets": [0, 2], "shifts": ["clean", "occlusion"]}},
            "protocols": {"matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"}},
            "evaluate": {"transfer_shifts": []},
            "disagreement": {"enabled": False}}


def _study_cmd(snakefile: Path, work: Path) -> list[str]:
    # make study's command line (scripts/study.py + the default profile), on one shard
    return [sys.executable, str(ROOT / "scripts" / "study.py"), "--snakefile", str(snakefile),
            "--directory", str(work), "--cores", "1", "--profile",
            str(snakefile.parent / "workflow" / "profiles" / "default"), SHARD,
            "--configfile", str(work / "tiny.yaml")]


def _env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
                PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"))


def _locks(work: Path) -> list:
    d = work / ".snakemake" / "locks"
    return sorted(d.iterdir()) if d.is_dir() else []


def _wait_for(cond, proc, timeout: float, what: str) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return
        assert proc.poll() is None, f"the study ended (status {proc.returncode}) before {what}"
        time.sleep(0.2)
    raise AssertionError(f"no {what} after {timeout:.0f} s")


def test_killed_study_resumes_with_the_study_command(tmp_path):
    snakefile = frozen_repo(tmp_path / "_workflow")
    work = tmp_path / "work"
    work.mkdir()
    (work / "tiny.yaml").write_text(yaml.safe_dump(_config(tmp_path)))
    cmd = _study_cmd(snakefile, work)
    partial = work / "results" / "rollouts" / ".partial" / "minivla" / "clean" / "task0" / "seed7"
    log = work / "logs" / "rollout" / "minivla" / "clean" / "task0" / "seed7.log"

    first = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, start_new_session=True)
    try:
        _wait_for(lambda: _locks(work), first, 120, "Snakemake lock")
        # a live study: the study command leaves it alone and names it
        busy = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=120)
        assert busy.returncode == 1, busy.stdout + busy.stderr
        assert "still running" in busy.stdout and str(first.pid) in busy.stdout, busy.stdout
        _wait_for(lambda: log.is_file() and "reset 0: success=" in log.read_text(), first, 400,
                  "finished first episode")
        os.killpg(first.pid, signal.SIGKILL)       # the study and every process it started
        first.wait(timeout=30)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
            first.wait()
    assert first.returncode == -signal.SIGKILL
    assert _locks(work), "SIGKILL left no lock"
    staged = sorted(p.name for p in partial.iterdir())
    assert staged, "no staged episode to resume from"
    assert not (work / SHARD / "manifest.json").exists(), "killed too late: the shard was finished"

    # what the user met before: plain Snakemake refuses with its LockException
    plain = subprocess.run([str(SNAKEMAKE), *cmd[2:]], env=_env(), capture_output=True, text=True, timeout=300)
    assert plain.returncode != 0 and "Directory cannot be locked" in plain.stdout + plain.stderr

    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-4000:]
    said = [line for line in res.stdout.splitlines() if line.startswith("study: ")]
    assert len(said) == 1 and "stale Snakemake lock" in said[0] and "rerunning incomplete" in said[0], said
    assert not _locks(work)
    assert (work / SHARD / "manifest.json").is_file()
    rerun = log.read_text()          # the rerun's own log (Snakemake clears the killed job's)
    assert "1 already finished" in rerun, rerun
    assert "reset 1: success=" in rerun and "reset 0: success=" not in rerun, rerun

    from earlywarn.traces.shard import read_shard

    assert list(read_shard(work / SHARD, verify=True).episodes["reset_id"]) == [0, 1]
    # and the next study command has nothing to do
    again = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "Nothing to be done" in again.stdout + again.stderr
    assert "study: " not in again.stdout
