"""Helpers of the offline-half tests: a tiny study config, synthetic contract-format shards
(:mod:`earlywarn.traces.synthetic`) laid out where the rollout rule writes them, and a Snakemake runner.
"""
from __future__ import annotations

import copy
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
LAYERS = (0, 1, 2)          # layer 0 null, layers 1 and 2 carry a planted signal
D = 16

TINY = {
    "policy": {"backend": "minivla", "minivla": {"checkpoint": "resources/minivla/policy.pt"}},
    "env": {"tasks": [0, 1]},
    "collections": {
        "main": {"seed": 7, "resets": [0, 10], "shifts": ["clean", "occlusion", "jitter", "color"]},
        "test": {"seed": 8, "resets": [20, 30], "shifts": ["clean", "occlusion", "jitter", "color"]},
        "calib": {"seed": 9, "resets": [40, 46], "shifts": ["clean"]},
    },
    # audit_file: none of config.yaml's verdicts (the default study's episodes, not these)
    "labels": {"horizon_k": 5, "k_sweep": [5], "audit_file": None},
    "bootstrap": {"draws": 100},
}


def tiny_config(**over) -> dict:
    """The tiny study config (a plain dict, before validation) with nested overrides."""
    from earlywarn.config import deep_merge

    return deep_merge(copy.deepcopy(TINY), over)


def validated(cfg: dict) -> dict:
    from earlywarn.config import load_config
    from earlywarn.registries import names

    return load_config(cfg, names=names())        # as the workflow validates (registry names checked)


def write_shards(workdir: Path, cfg: dict, layers=LAYERS, d: int = D, **kw) -> list[Path]:
    """Synthetic shards for every (collection, shift, task) of ``cfg`` under
    ``workdir/results/rollouts/{policy}/{shift}/task{t}/seed{s}``, written after (so newer than)
    the policy checkpoint, which is created as a placeholder file if missing."""
    from earlywarn.traces.synthetic import write_study

    ckpt = workdir / cfg["policy"]["minivla"]["checkpoint"]
    if not ckpt.exists():
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        ckpt.write_bytes(b"placeholder checkpoint for offline tests\n")
    old = time.time() - 3600
    os.utime(ckpt, (old, old))
    return write_study(workdir / "results" / "rollouts", validated(copy.deepcopy(cfg)), layers=layers, d=d, **kw)


def write_config(workdir: Path, cfg: dict, name: str = "tiny.yaml") -> Path:
    p = workdir / name
    p.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return p


def frozen_repo(dest: Path) -> Path:
    """Copy the workflow (Snakefile, config.yaml, workflow/, src/earlywarn/) to ``dest`` and
    return the copied Snakefile. Rules declare package files under the Snakefile's directory as
    inputs, so a DAG run from the copy does not see edits others make to the checkout meanwhile
    (the code that runs is still the installed package)."""
    import shutil

    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(ROOT / "Snakefile", dest / "Snakefile")
    shutil.copy2(ROOT / "config.yaml", dest / "config.yaml")
    shutil.copytree(ROOT / "workflow", dest / "workflow", dirs_exist_ok=True)
    shutil.copytree(ROOT / "src" / "earlywarn", dest / "src" / "earlywarn", dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("__pycache__"))
    return dest / "Snakefile"


def snakemake(workdir: Path, *args: str, configfile: Path | None = None, timeout: int = 600,
              cores: int = 1, snakefile: Path | None = None) -> subprocess.CompletedProcess:
    """Run the project's Snakefile (or ``snakefile``) with ``--directory workdir`` (results
    land there)."""
    if snakefile is None and _BUILT.get("work") == workdir:
        snakefile = _BUILT["snakefile"]           # the built study's frozen workflow copy
    cmd = [str(SNAKEMAKE), "--snakefile", str(snakefile or ROOT / "Snakefile"), "--directory", str(workdir),
           "--cores", str(cores)]
    cmd += list(args)
    if configfile is not None:          # last: --configfile takes several values
        cmd += ["--configfile", str(configfile)]
    env = dict(os.environ, PYTHONHASHSEED="0")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def tree_state(path: Path) -> dict:
    """{relative path: (size, mtime_ns)} of every file under ``path`` (empty if absent)."""
    if not path.exists():
        return {}
    return {str(p.relative_to(path)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(path.rglob("*")) if p.is_file()}


def shard_set(root: Path, specs, layers=LAYERS, d: int = D, signal=None, policy: str = "minivla",
              site: str = "mlp.down_proj", **kw):
    """Write synthetic shards ``specs`` = [(shift, task, seed, resets), ...] under ``root`` and
    return ``(TraceSet, label table)`` with K = 5 (labels' ``shard`` = shard path; τ from the
    detectors, which find the planted one)."""
    from earlywarn.analysis.detectors import DetectorParams, failure_times
    from earlywarn.analysis.labels import label_steps
    from earlywarn.traces.synthetic import WORLD_SPEC, make_shard
    from earlywarn.traces.shard import shard_dir, write_shard
    from earlywarn.traces.traceset import TraceSet

    paths = []
    for shift, task, seed, resets in specs:
        e, s, a, w = make_shard(policy, shift, task, seed, list(resets), layers=layers, d=d, signal=signal, **kw)
        paths.append(write_shard(shard_dir(root, policy, shift, task, seed), e, s, a,
                                 {"policy": policy, "site": site, "synthetic": True,
                                  "created": "1970-01-01T00:00:00+00:00", "world": WORLD_SPEC}, w))
    ts = TraceSet(paths)
    st = ts.steps.copy()
    st["shard"] = [str(ts.paths[i]) for i in st["shard"]]
    lab = label_steps(failure_times(ts, DetectorParams()), st, 5, 3)
    return ts, lab


DAG_CONFIG = {"env": {"tasks": [0]}}
_BUILT: dict = {}


def built_study() -> Path:
    """A work directory where every paper target was built by real Snakemake (from a frozen copy
    of the workflow, :func:`frozen_repo`) from synthetic shards placed where the rollout rule
    writes them. Built once per test process; later :func:`snakemake` calls on this directory
    use the same copy."""
    import atexit
    import shutil
    import tempfile

    if "work" in _BUILT:
        return _BUILT["work"]
    work = Path(tempfile.mkdtemp(prefix="earlywarn-dag-"))
    atexit.register(shutil.rmtree, work, True)
    snakefile = frozen_repo(work / "_workflow")       # before the shards: they are newer
    cfg = tiny_config(**DAG_CONFIG)
    write_shards(work, cfg)
    conf = write_config(work, cfg)
    t0 = time.time()
    res = snakemake(work, configfile=conf, cores=2, timeout=900, snakefile=snakefile)
    _BUILT.update(work=work, config=conf, build=res, build_s=time.time() - t0, snakefile=snakefile)
    if res.returncode != 0:
        raise RuntimeError("snakemake build failed:\n" + res.stdout[-3000:] + res.stderr[-5000:])
    return work


