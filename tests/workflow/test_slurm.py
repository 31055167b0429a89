"""The study DAG on a real Slurm cluster: ``--profile workflow/profiles/slurm`` (executor plugin
``slurm``), on a single-node cluster this test brings up (``scripts/local_slurm.py``: Debian's
slurmctld, slurmd and munge, started and stopped by PID).

A tiny real study (real LIBERO-10 rollouts of the committed mini-VLA: 1 task, 2 init states in the
fitting collection, 12-step episodes) runs twice, side by side, from the same frozen workflow
copy: locally (``--cores 2``) and through Slurm. Checks: every non-local job went through the
scheduler (each SLURM job id the executor logged is a COMPLETED, exit 0:0 job in slurmctld's
records, run in the study's directory under the executor's one run name; one job per rollout
shard, the light rules grouped), the paper outputs are local (no job of their own), and every
paper table, the layer figure's PNG and the rollout data files equal the local run's bytes. A
second check sends an OpenVLA-backend rollout to the cluster (whose node declares one GPU slot,
GRES gpu, with no device behind it): the job Slurm records carries the GPU request
(``sbatch --gpus=1``). A third reads every rule's declared threads, mem_mb and runtime. Skips only
when the Debian packages cannot be installed (or the test does not run as root, which slurmd
needs).
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from offline_fixtures import frozen_repo

ROOT = Path(__file__).resolve().parents[2]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")

pytestmark = [pytest.mark.libero, pytest.mark.e2e]


def _local_slurm():
    spec = importlib.util.spec_from_file_location("local_slurm", ROOT / "scripts" / "local_slurm.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["local_slurm"] = mod
    spec.loader.exec_module(mod)
    return mod


def _checkpoint(tmp: Path) -> str:
    ckpt = ROOT / "resources" / "minivla" / "policy.pt"
    if not ckpt.exists():
        from earlywarn.policies.minivla.policy import MiniVLA

        ckpt = tmp / "untrained_policy.pt"
        MiniVLA.build_untrained(seed=0).save(ckpt)
    return str(ckpt)


def _tiny_config(ckpt: str) -> dict:
    """4 shards, 6 real episodes of 12 steps: main (2 init states, clean + occlusion), test
    (1, occlusion), calib (1, clean)."""
    return {
        "policy": {"backend": "minivla", "minivla": {"checkpoint": ckpt}},
        "env": {"tasks": [0], "camera_size": 64, "max_steps": 12, "num_steps_wait": 2},
        "collections": {
            "main": {"seed": 7, "resets": [0, 2], "shifts": ["clean", "occlusion"]},
            "test": {"seed": 8, "resets": [2, 3], "shifts": ["occlusion"]},
            "calib": {"seed": 9, "resets": [3, 4], "shifts": ["clean"]},
        },
        "disagreement": {"enabled": True, "samples": 2},
        "labels": {"horizon_k": 3, "band_factor": 2, "k_sweep": [3], "audit_file": None},   # not the study's verdicts
        "evaluate": {"transfer_shifts": []},
        "bootstrap": {"draws": 50},
    }


class _Run:
    """``snakemake --snakefile S --directory W ARGS --configfile W/tiny.yaml``, started now; once
    :meth:`done`, it has returncode, stdout (stderr included) and wall_s."""

    def __init__(self, snakefile: Path, work: Path, *args: str, env: dict):
        cmd = [str(SNAKEMAKE), "--snakefile", str(snakefile), "--directory", str(work), *args,
               "--configfile", str(work / "tiny.yaml")]
        self.t0, self.out = time.time(), work / "snakemake.out"
        with open(self.out, "w") as fh:
            self.proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=work)

    def done(self) -> bool:
        if self.proc.poll() is None:
            return False
        if not hasattr(self, "wall_s"):
            self.wall_s, self.returncode = time.time() - self.t0, self.proc.returncode
            self.stdout = self.out.read_text()
        return True

    def stop(self) -> None:
        """If still running (a failed test): SIGTERM, then wait (the cluster's teardown cancels
        any Slurm job left)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=120)
        self.done()


def _wait_all(runs, timeout: float = 900) -> None:
    t0 = time.time()
    try:
        while not all([r.done() for r in runs]):       # a list: every run's end time is taken
            assert time.time() - t0 < timeout, f"snakemake runs still going after {timeout:.0f} s"
            time.sleep(1)
    finally:
        for r in runs:
            r.stop()


def _env(extra: dict | None = None) -> dict:
    return dict(os.environ, PYTHONHASHSEED="0", OMP_NUM_THREADS="1",
                MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
                PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"), **(extra or {}))


def _digests(root: Path, patterns) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for pat in patterns for p in sorted(root.glob(pat)) if p.is_file()}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    ls = _local_slurm()
    if os.geteuid() != 0:
        pytest.skip("slurmd must run as root to start jobs (and the packages need apt-get as root)")
    why = ls.install_packages()
    if why:
        pytest.skip(f"Slurm's Debian packages cannot be installed: {why}")
    # MinJobAge 1 h: slurmctld keeps every finished job's record for the whole test (no slurmdbd)
    c = ls.LocalSlurm(tmp_path_factory.mktemp("slurm") / "cluster", min_job_age=3600, gpu_slot=True)
    c.start()
    pids = c.pids()
    try:
        yield c
    finally:
        c.stop()
        left = [n for n, pid in pids.items() if ls._alive(pid)]
        assert not left, f"slurm daemons still running after stop: {left}"


@pytest.fixture(scope="module")
def frozen(tmp_path_factory):
    """(base directory, Snakefile of a frozen copy of the workflow in it)."""
    base = tmp_path_factory.mktemp("slurm_study")
    return base, frozen_repo(base / "_workflow")


def _profile(base: Path) -> str:
    return str(base / "_workflow" / "workflow" / "profiles" / "slurm")


@pytest.fixture(scope="module")
def study(cluster, frozen):
    base, snakefile = frozen
    cfg = _tiny_config(_checkpoint(base))
    for name in ("local", "slurm"):
        work = base / name
        work.mkdir()
        (work / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    # both at once: the Slurm run spends much of its time waiting (job start-up, status polls).
    # The profile as committed; status checks start after 2 s instead of 20 (a tiny study).
    slurm = _Run(snakefile, base / "slurm", "--profile", _profile(base),
                 "--slurm-init-seconds-before-status-checks", "2", env=cluster.env(_env()))
    local = _Run(snakefile, base / "local", "--cores", "2", env=_env())
    _wait_all([local, slurm])
    runs = {"local": local, "slurm": slurm}
    for name, res in runs.items():
        assert res.returncode == 0, f"{name} run failed:\n" + res.stdout[-6000:]
    print(f"\ntiny study, run side by side: local (--cores 2) {local.wall_s:.0f} s, slurm {slurm.wall_s:.0f} s")
    return base, snakefile, runs


def _submitted(text: str) -> dict:
    """{SLURM job id: executor log path} from the executor's "submitted with SLURM jobid" lines."""
    return dict(re.findall(r"submitted with SLURM jobid (\d+) \(log: (\S+?)\)", text))


def test_jobs_went_through_slurm(study, cluster):
    base, _, runs = study
    work = base / "slurm"
    jobs = _submitted(runs["slurm"].stdout)
    rollout_logs = [log for log in jobs.values() if "/rule_rollout/" in log]
    assert len(rollout_logs) == 4, jobs             # one Slurm job per shard
    # the light rules are grouped: far fewer jobs than rules run (paper outputs stay local)
    text = runs["slurm"].stdout
    assert any("/group_prepare_" in log for log in jobs.values()), jobs
    assert "localrule paper:" in text and not any("rule_paper" in log for log in jobs.values())
    # the local paper jobs run in the Snakemake process one at a time: each log is its own job's
    # (two at once mixed their log lines and once wrote to another job's closed log file)
    for log in sorted((work / "logs" / "paper").rglob("*.log")):
        assert log.read_text().count(" done in ") == 1, (log, log.read_text()[-2000:])
    names = set()
    for jid, log in jobs.items():
        rec = cluster.job(jid)
        assert rec.get("JobState") == "COMPLETED" and rec.get("ExitCode") == "0:0", (jid, rec)
        assert Path(rec["WorkDir"]).resolve() == work.resolve(), rec
        names.add(rec["JobName"])
        assert Path(log).is_file() and "Finished jobid" in Path(log).read_text(), log
    assert len(names) == 1, names                   # all under the executor's one run name
    queue = {j["id"]: j for j in cluster.squeue()}
    assert set(jobs) <= set(queue), (jobs, queue)
    assert all(queue[j]["state"] == "COMPLETED" for j in jobs)


def test_tables_and_traces_equal_local_bytes(study):
    base, _, _ = study
    pats = ["paper_outputs/*.tex", "paper_outputs/*.png", "results/rollouts/minivla/*/task*/seed*/*.parquet",
            "results/rollouts/minivla/*/task*/seed*/activations/*.npy"]
    local, slurm = _digests(base / "local", pats), _digests(base / "slurm", pats)
    assert sum(k.endswith(".tex") for k in local) >= 8, sorted(local)
    assert sum(k.endswith(".npy") for k in local) >= 4, sorted(local)
    assert set(slurm) == set(local)
    differ = [k for k in local if local[k] != slurm[k]]
    assert not differ, differ


def test_openvla_rollout_asks_slurm_for_a_gpu(frozen, cluster):
    """An OpenVLA-backend shard's job reaches the scheduler with the backend's GPU request. The
    checkpoint directory is empty (no 7B weights here): once the job is in Slurm's records with
    its request, the test cancels it (scancel) and Snakemake reports the job as failed."""
    base, snakefile = frozen
    work = base / "openvla"
    (work / "ckpt").mkdir(parents=True)
    cfg = _tiny_config(_checkpoint(base))
    cfg["policy"] = {"backend": "openvla", "openvla": {"checkpoint_dir": str(work / "ckpt")}}
    cfg["env"]["camera_size"] = 256
    (work / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    before = {j["id"] for j in cluster.squeue()}
    run = _Run(snakefile, work, "results/rollouts/openvla/clean/task0/seed9", "--profile", _profile(base),
               "--slurm-init-seconds-before-status-checks", "2", "--set-resources", "rollout:mem_mb=1000",
               env=cluster.env(_env()))
    t0 = time.time()
    try:
        while not (jobs := _submitted(run.out.read_text())):
            assert not run.done() and time.time() - t0 < 300, "no job reached Slurm:\n" + run.out.read_text()[-3000:]
            time.sleep(1)
        rec = cluster.job(next(iter(jobs)))
        cluster.cancel(*jobs)        # no weights to run; Snakemake then ends at its next status check
        _wait_all([run], timeout=300)
    finally:
        run.stop()
    assert len(jobs) == 1 and set(jobs) == {j["id"] for j in cluster.squeue()} - before, jobs
    assert "gpu:1" in rec.get("TresPerJob", ""), rec          # sbatch --gpus=1
    assert rec.get("MinMemoryNode") == "1000M", rec
    assert run.returncode != 0 and "CANCELLED" in run.stdout, run.stdout[-3000:]


def test_every_job_rule_declares_threads_memory_and_runtime(tmp_path):
    """What a scheduler is asked for comes from the stage table (earlywarn.pipeline.STAGES): every
    rule is a row of it, declares ``threads``, ``mem_mb`` and ``runtime`` and carries its row's
    cluster group; the paper outputs are the one local rule; the Slurm profile lists no groups of
    its own (a renamed rule cannot fall out of a group list)."""
    from snakemake.api import SnakemakeApi
    from snakemake.settings.types import ConfigSettings, OutputSettings, ResourceSettings, StorageSettings

    from earlywarn.pipeline import STAGES

    with SnakemakeApi(OutputSettings()) as api:
        wf = api.workflow(resource_settings=ResourceSettings(), config_settings=ConfigSettings(),
                          storage_settings=StorageSettings(), snakefile=ROOT / "Snakefile", workdir=tmp_path)._workflow
        rules = {r.name: r for r in wf.rules if not r.norun}
        local = {n for n in rules if n in wf._localrules}       # `localrule: True` or `localrules:`
    assert set(rules) == set(STAGES), set(rules) ^ set(STAGES)
    for name, rule in rules.items():
        assert {"mem_mb", "runtime", "_cores"} <= set(rule.resources), (name, dict(rule.resources))
        assert rule._group == STAGES[name].group, (name, rule._group)   # (.group is None in a local run)
        assert rule.is_shell and not rule.is_run and "earlywarn.run" in rule.shellcmd, name
    assert local == {"paper"}, local
    assert {r._group for r in rules.values()} >= {"prepare", "protocol"}
    profile = yaml.safe_load((ROOT / "workflow" / "profiles" / "slurm" / "config.yaml").read_text())
    assert "groups" not in profile
