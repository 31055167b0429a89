#!/usr/bin/env python3
"""A real single-node Slurm cluster on this machine, for trying and testing the cluster path.

Debian's ``slurmctld slurmd slurm-client munge`` (``scripts/setup.sh`` installs them) run from
config files in one directory of their own: ``etc/slurm.conf`` with this node's real CPUs and
memory (from ``slurmd -C``), no accounting database, process tracking through ``/proc``
(``proctrack/linuxproc``, ``task/none``: no cgroups or systemd needed, as in a container), a fresh
munge key, free TCP ports on 127.0.0.1, and state, spool, logs and PID files under the same
directory. ``munged``, ``slurmctld`` and ``slurmd`` are started in the foreground as children of
this process and stopped by their PIDs (TERM, then KILL); jobs still queued are cancelled first.

Clients find the cluster through ``SLURM_CONF`` (:meth:`LocalSlurm.env`). Inside a job, though,
Snakemake's jobstep executor runs the rule through ``srun`` with every ``SLURM_*`` variable but
the job id removed, so ``srun`` reads ``/etc/slurm/slurm.conf``, as on a real cluster's nodes.
``slurmd`` therefore runs in a private mount namespace (``unshare --mount``, root only) in which
``/etc/slurm`` is this cluster's ``etc/``: its jobs see this config there, and the machine's own
``/etc/slurm`` is left untouched (a second cluster beside this one does not clash).

As a library (what ``tests/workflow/test_slurm.py`` does)::

    with LocalSlurm(tmpdir) as cluster:            # up, node idle; down on exit, even on error
        subprocess.run([...], env=cluster.env())   # SLURM_CONF points at this cluster

From the shell::

    .venv/bin/python scripts/local_slurm.py up /tmp/ew-slurm    # prints `export SLURM_CONF=...`
    .venv/bin/python scripts/local_slurm.py down /tmp/ew-slurm  # stops the PIDs recorded by up
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

#: Debian packages of the cluster, and the programs each one must provide
PACKAGES = {"slurmctld": "slurmctld", "slurmd": "slurmd", "slurm-client": "sbatch", "munge": "munged"}
PROGRAMS = ("munged", "slurmctld", "slurmd", "sbatch", "srun", "squeue", "scontrol", "scancel", "sinfo")


class SlurmError(RuntimeError):
    """The cluster could not be brought up (the message names the daemon and its log)."""


def missing_programs() -> list[str]:
    """The cluster's programs not found on PATH (nor in /usr/sbin)."""
    path = os.environ.get("PATH", "") + os.pathsep + "/usr/sbin" + os.pathsep + "/sbin"
    return [p for p in PROGRAMS if shutil.which(p, path=path) is None]


def install_packages() -> str | None:
    """``apt-get install`` the Debian packages if a program is missing. Returns None when all
    are there afterwards, else one line saying why they cannot be installed."""
    if not missing_programs():
        return None
    if shutil.which("apt-get") is None:
        return "no apt-get on this machine to install " + " ".join(PACKAGES)
    sudo = [] if os.geteuid() == 0 else ["sudo", "-n"]
    if sudo and shutil.which("sudo") is None:
        return "not root and no sudo: cannot apt-get install " + " ".join(PACKAGES)
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for cmd in (sudo + ["apt-get", "update", "-qq"],
                sudo + ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *PACKAGES]):
        res = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if res.returncode != 0:
            last = (res.stderr.strip().splitlines() or ["(no message)"])[-1]
            return f"`{' '.join(cmd)}` failed: {last}"
    missing = missing_programs()
    return f"still missing after apt-get install: {' '.join(missing)}" if missing else None


def _prog(name: str) -> str:
    for d in (None, "/usr/sbin", "/sbin"):
        p = shutil.which(name) if d is None else shutil.which(name, path=d)
        if p:
            return p
    raise SlurmError(f"slurm: program {name!r} not found (run scripts/setup.sh, which installs "
                     f"{' '.join(PACKAGES)})")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def node_hardware() -> dict:
    """{"CPUs", "RealMemory", ...} of this node as ``slurmd -C`` reports them."""
    out = subprocess.run([_prog("slurmd"), "-C"], capture_output=True, text=True, check=True).stdout
    first = out.splitlines()[0]
    hw = dict(re.findall(r"(\w+)=(\S+)", first))
    for key in ("CPUs", "RealMemory"):
        if key not in hw:
            raise SlurmError(f"slurm: `slurmd -C` printed no {key}: {first!r}")
    return hw


class LocalSlurm:
    """One single-node Slurm cluster whose every file lives under ``root``."""

    def __init__(self, root: str | Path, partition: str = "main", min_job_age: int = 300,
                 gpu_slot: bool = False):
        self.root = Path(root).resolve()
        self.partition = partition
        self.min_job_age = min_job_age
        self.gpu_slot = gpu_slot
        self.procs: dict[str, subprocess.Popen] = {}
        self.conf = self.root / "etc" / "slurm.conf"
        self.munge_socket = self.root / "munge" / "munge.socket.2"
        self.logs = self.root / "log"

    # ---- configuration ---------------------------------------------------------------------
    def write_config(self) -> Path:
        """Write etc/slurm.conf, etc/cgroup.conf (etc/gres.conf with ``gpu_slot``) and the munge
        key under ``root``; returns slurm.conf. ``gpu_slot`` declares one GPU on the node (GRES
        ``gpu`` whose device file is /dev/null: there is no GPU behind it), so that a job asking
        for a GPU is scheduled here and its request can be inspected."""
        for d in ("etc", "munge", "state", "spool", "log", "run"):
            (self.root / d).mkdir(parents=True, exist_ok=True)
        os.chmod(self.root, 0o700)
        os.chmod(self.root / "munge", 0o700)
        key = self.root / "munge" / "munge.key"
        if not key.exists():
            key.write_bytes(os.urandom(1024))
            os.chmod(key, 0o400)
        hw = node_hardware()
        host = socket.gethostname().split(".")[0]
        self.node = host
        (self.root / "spool" / f"slurmd-{host}").mkdir(exist_ok=True)
        r = self.root
        gres = "Gres=gpu:1 " if self.gpu_slot else ""
        topo = " ".join(f"{k}={hw[k]}" for k in ("CPUs", "Boards", "SocketsPerBoard", "CoresPerSocket",
                                                   "ThreadsPerCore") if k in hw)
        self.conf.write_text(f"""\
# single-node Slurm written by scripts/local_slurm.py (no accounting database, no cgroups)
ClusterName=earlywarn
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
SlurmUser={_user()}
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={self.munge_socket}
StateSaveLocation={r}/state
SlurmdSpoolDir={r}/spool/slurmd-%n
SlurmctldPidFile={r}/run/slurmctld.pid
SlurmdPidFile={r}/run/slurmd.pid
SlurmctldLogFile={r}/log/slurmctld.log
SlurmdLogFile={r}/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SwitchType=switch/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MinJobAge={self.min_job_age}
SlurmctldTimeout=30
SlurmdTimeout=60
InactiveLimit=0
KillWait=10
Waittime=0
PlugStackConfig={r}/etc/plugstack.conf
{"GresTypes=gpu" if self.gpu_slot else ""}
NodeName={host} NodeAddr=127.0.0.1 {topo} RealMemory={hw['RealMemory']} {gres}State=UNKNOWN
PartitionName={self.partition} Nodes={host} Default=YES MaxTime=INFINITE State=UP
""")
        etc = r / "etc"
        (etc / "plugstack.conf").write_text("")
        if self.gpu_slot:
            (etc / "gres.conf").write_text(f"NodeName={host} Name=gpu File=/dev/null\n")
        # slurmd 22.05 always loads a cgroup plugin; nothing is constrained through it here
        (etc / "cgroup.conf").write_text("CgroupPlugin=autodetect\nCgroupMountpoint=/sys/fs/cgroup\n"
                                         "ConstrainCores=no\nConstrainRAMSpace=no\nConstrainDevices=no\n")
        return self.conf

    def env(self, base: dict | None = None) -> dict:
        """``base`` (default: os.environ) with SLURM_CONF pointing at this cluster."""
        return dict(os.environ if base is None else base, SLURM_CONF=str(self.conf))

    # ---- daemons ---------------------------------------------------------------------------
    def _spawn(self, name: str, cmd: list[str]) -> None:
        out = open(self.logs / f"{name}.out", "ab")
        self.procs[name] = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=self.env(),
                                            stdin=subprocess.DEVNULL, start_new_session=True)
        out.close()

    def _check_alive(self, name: str) -> None:
        p = self.procs[name]
        if p.poll() is not None:
            tail = _tail(self.logs / f"{name}.log") or _tail(self.logs / f"{name}.out")
            raise SlurmError(f"slurm: {name} exited with status {p.returncode} ({tail or 'no log'})")

    def start(self, timeout: float = 60.0) -> "LocalSlurm":
        """Start munged, slurmctld and slurmd; return once the node takes jobs (state idle).
        Raises :class:`SlurmError` (after stopping what did start) otherwise."""
        self.write_config()
        try:
            self._spawn("munged", [_prog("munged"), "--foreground", "--force",
                                   f"--socket={self.munge_socket}",
                                   f"--key-file={self.root / 'munge' / 'munge.key'}",
                                   f"--pid-file={self.root / 'run' / 'munged.pid'}",
                                   f"--seed-file={self.root / 'munge' / 'munged.seed'}",
                                   f"--log-file={self.logs / 'munged.log'}"])
            self._wait(lambda: self.munge_socket.exists(), "munged", 20)
            self._spawn("slurmctld", [_prog("slurmctld"), "-D", "-i", "-f", str(self.conf)])
            self._wait(lambda: self._ok(["scontrol", "ping"], "UP"), "slurmctld", timeout)
            # /etc/slurm of slurmd's mount namespace = etc/ (jobs' srun reads it; see above)
            Path("/etc/slurm").mkdir(parents=True, exist_ok=True)
            inner = (f"mount --bind {shlex.quote(str(self.conf.parent))} /etc/slurm && exec "
                     + shlex.join([_prog("slurmd"), "-D", "-N", self.node, "-f", str(self.conf)]))
            self._spawn("slurmd", [_prog("unshare"), "--mount", "--propagation", "private",
                                   "sh", "-c", inner])
            self._wait(self._node_idle, "slurmd", timeout)
        except BaseException:
            self.stop()
            raise
        return self

    def _ok(self, cmd: list[str], needle: str) -> bool:
        res = subprocess.run([_prog(cmd[0]), *cmd[1:]], capture_output=True, text=True, env=self.env())
        return res.returncode == 0 and needle in res.stdout

    def _node_idle(self) -> bool:
        res = subprocess.run([_prog("sinfo"), "-h", "-N", "-o", "%T"], capture_output=True, text=True,
                             env=self.env())
        return res.returncode == 0 and res.stdout.strip().rstrip("*") == "idle"

    def _wait(self, ready, name: str, timeout: float) -> None:
        t0 = time.time()
        while time.time() - t0 < timeout:
            self._check_alive(name)
            if ready():
                return
            time.sleep(0.5)
        tail = _tail(self.logs / f"{name}.log") or _tail(self.logs / f"{name}.out")
        raise SlurmError(f"slurm: {name} not ready after {timeout:.0f} s ({tail or 'no log'})")

    def pids(self) -> dict[str, int]:
        return {n: p.pid for n, p in self.procs.items()}

    def stop(self, timeout: float = 30.0) -> None:
        """Cancel this cluster's jobs, then stop slurmd, slurmctld and munged by PID. Safe to
        call twice and after a failed start."""
        if "slurmctld" in self.procs and self.procs["slurmctld"].poll() is None:
            subprocess.run([_prog("scancel"), "--full", "--user", _user()], capture_output=True,
                           env=self.env())
            t0 = time.time()
            while time.time() - t0 < timeout and self.squeue(active_only=True):
                time.sleep(0.5)
        for name in ("slurmd", "slurmctld", "munged"):
            p = self.procs.get(name)
            if p is not None:
                _terminate(p.pid, lambda p=p: p.poll() is not None, timeout)
                p.wait()
        self.procs.clear()

    # ---- queries ---------------------------------------------------------------------------
    def squeue(self, active_only: bool = False) -> list[dict]:
        """Jobs slurmctld knows about, [{"id", "name", "state"}]: finished ones too (for MinJobAge
        seconds) unless ``active_only`` (pending, running, completing)."""
        res = subprocess.run([_prog("squeue"), "-h", *([] if active_only else ["--states=all"]),
                              "-o", "%i|%j|%T"], capture_output=True, text=True, env=self.env())
        rows = [line.split("|") for line in res.stdout.splitlines() if line.strip()]
        return [{"id": r[0], "name": r[1], "state": r[2]} for r in rows if len(r) == 3]

    def cancel(self, *job_ids: str) -> None:
        subprocess.run([_prog("scancel"), *map(str, job_ids)], capture_output=True, env=self.env(), check=True)

    def job(self, job_id: str) -> dict:
        """``scontrol show job ID`` as a dict (JobState, ExitCode, Command, WorkDir, ...)."""
        res = subprocess.run([_prog("scontrol"), "show", "job", "-o", str(job_id)],
                             capture_output=True, text=True, env=self.env())
        return dict(re.findall(r"(\w+)=(\S*)", res.stdout))

    def __enter__(self) -> "LocalSlurm":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _user() -> str:
    import pwd

    return pwd.getpwuid(os.geteuid()).pw_name


def _tail(path: Path, n: int = 3) -> str:
    try:
        lines = [s for s in path.read_text(errors="replace").splitlines() if s.strip()]
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def _terminate(pid: int, gone, timeout: float) -> None:
    """TERM ``pid``, wait up to ``timeout`` s for ``gone()``, then KILL it."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return
        t0 = time.time()
        while time.time() - t0 < timeout:
            if gone():
                return
            time.sleep(0.2)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:   # a zombie is gone for our purposes
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z"
    except (OSError, IndexError):
        return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/local_slurm.py", description=__doc__.split("\n")[0])
    ap.add_argument("action", choices=["up", "down"])
    ap.add_argument("dir", help="directory holding this cluster's config, state, logs and PIDs")
    a = ap.parse_args(argv)
    pidfile = Path(a.dir) / "pids.json"
    if a.action == "up":
        why = install_packages()
        if why:
            sys.stderr.write(f"local_slurm: {why}\n")
            return 1
        cluster = LocalSlurm(a.dir)
        try:
            cluster.start()
        except SlurmError as err:
            sys.stderr.write(f"{err}\n")
            return 1
        pidfile.write_text(json.dumps({"conf": str(cluster.conf), **cluster.pids()}))
        print(f"export SLURM_CONF={cluster.conf}")
        sys.stderr.write(f"local_slurm: up ({', '.join(f'{n} {p}' for n, p in cluster.pids().items())}); "
                         f"stop with: scripts/local_slurm.py down {a.dir}\n")
        # the daemons run in sessions of their own: they outlive this process until `down`
        for p in cluster.procs.values():
            p.returncode = 0
        return 0
    if not pidfile.exists():
        sys.stderr.write(f"local_slurm: {pidfile} not found (nothing started there by `up`)\n")
        return 1
    rec = json.loads(pidfile.read_text())
    env = dict(os.environ, SLURM_CONF=rec["conf"])
    subprocess.run([_prog("scancel"), "--full", "--user", _user()], capture_output=True, env=env)
    for name in ("slurmd", "slurmctld", "munged"):
        if name in rec:
            _terminate(int(rec[name]), lambda pid=int(rec[name]): not _alive(pid), 30)
    pidfile.unlink()
    sys.stderr.write("local_slurm: down\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
