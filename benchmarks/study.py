"""A small real study end to end, its wall time against the floor of its rollouts (issues 16, 32).

    MUJOCO_GL=egl .venv/bin/python benchmarks/study.py [--configfile config/quick.yaml] [--cores 2]
        [--replay 2] [--out benchmarks/results/study.md]

1. Runs the real DAG (``snakemake --cores N --configfile ...`` from a fresh ``--directory``, the
   committed checkpoint linked in) and times it: the whole study, and each rollout job (its
   manifest's ``wall_s``).
2. Measures the floor in this process, after the study, on the same machine: for each task, a
   LIBERO env build, its first reset (robosuite's hard reset: the model generated, compiled and
   its meshes simplified, the render context made; then the warm-up steps), the later resets
   (the compiled model reused: ``LiberoEnv(reuse_model=True)``, what a rollout job does for its
   2nd, 3rd, ... episode), and the **bare** ``env.step`` with the study's render settings,
   replaying the executed actions of ``--replay`` of the study's own episodes per (task, shift)
   from their init states (the same physics and frames; no policy, capture, detectors or
   writer).
3. Prints wall / floor, where

       floor = ( Σ_shards (build + first reset)  +  Σ_later episodes reset  +  Σ_steps bare step ) / cores

   i.e. the time the rollouts' simulation alone would take spread perfectly over the cores (each
   shard is one job: one env, built once); the offline half, the policy and everything else are
   what the ratio charges above 1.

The floor is measured after the study so that both see the same machine; on a shared machine
other load inflates both (the script prints the load average before and after).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

ROOT = Path(__file__).resolve().parents[1]


def run_study(configfile: Path, cores: int, work: Path) -> tuple[float, subprocess.CompletedProcess]:
    (work / "resources").symlink_to(ROOT / "resources")
    snakemake = Path(sys.executable).with_name("snakemake")
    cmd = [str(snakemake), "--snakefile", str(ROOT / "Snakefile"), "--directory", str(work),
           "--configfile", str(configfile), "--cores", str(cores)]
    t0 = time.time()
    res = subprocess.run(cmd, capture_output=True, text=True)
    return time.time() - t0, res


def shards_of(work: Path) -> list[Path]:
    return sorted(p.parent for p in (work / "results" / "rollouts").rglob("manifest.json")
                  if ".partial" not in p.parts)


def measure_floor(cfg: dict, shards: list[Path], replay: int) -> dict:
    """Per task: env build (s), first reset (s: hard, model compiled), later resets (s: the
    compiled model reused; mean), bare step (s, mean over the replayed steps)."""
    import numpy as np

    from earlywarn.collect.env import LiberoEnv
    from earlywarn.traces import shard as trace

    by_task: dict[int, list] = {}
    for p in shards:
        sh = trace.read_shard(p, verify=False)
        by_task.setdefault(int(sh.episodes["task_id"].iloc[0]), []).append(sh)
    out = {}
    for task, shs in sorted(by_task.items()):
        t0 = time.perf_counter()
        env = LiberoEnv(cfg, task)
        build = time.perf_counter() - t0
        first, resets, steps = None, [], []
        try:
            for sh in shs:
                eps = sh.episodes.head(replay)
                for ep in eps.itertuples():
                    t0 = time.perf_counter()
                    env.reset(int(ep.reset_id), int(ep.seed))
                    dt = time.perf_counter() - t0
                    if first is None:
                        first = dt
                    else:
                        resets.append(dt)
                    st = sh.steps[sh.steps["episode_id"] == ep.episode_id].sort_values("t")
                    acts = st[trace.EXECUTED_COLS].to_numpy(np.float64)
                    t_prev = time.perf_counter()
                    for a in acts:
                        env.step(a)
                        now = time.perf_counter()
                        steps.append(now - t_prev)
                        t_prev = now
            hard, soft = env.hard_resets, env.soft_resets
        finally:
            env.close()
        out[task] = {"build_s": build, "first_reset_s": first,
                     "reset_s": float(np.mean(resets)) if resets else first, "step_s": float(np.mean(steps)),
                     "replayed_steps": len(steps), "hard_resets": hard, "soft_resets": soft}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configfile", default=str(ROOT / "config" / "quick.yaml"))
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--replay", type=int, default=2, help="episodes per (task, shift) replayed for the bare step cost")
    ap.add_argument("--workdir", default=None, help="study directory (default: a fresh temporary one)")
    ap.add_argument("--out", default=None, help="write the markdown report here")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    from earlywarn.config import load_config, study_config
    from earlywarn.traces import shard as trace

    configfile = Path(a.configfile).resolve()
    work = Path(a.workdir or tempfile.mkdtemp(prefix="ew_study_"))
    work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    wall, res = run_study(configfile, a.cores, work)
    if res.returncode != 0:
        sys.stderr.write(res.stdout[-3000:] + res.stderr[-3000:])
        print(f"study: snakemake failed (exit {res.returncode}); see {work}")
        return 1
    load1 = os.getloadavg()
    cfg = load_config(study_config(ROOT / "config.yaml", [configfile]))
    shards = shards_of(work)
    floor_parts = measure_floor(cfg, shards, a.replay)
    n_shards = n_eps = n_steps = 0
    build = reset = step = 0.0
    rollout_wall = 0.0
    per_task: dict = {}
    for p in shards:
        sh = trace.read_shard(p, verify=False)
        task = int(sh.episodes["task_id"].iloc[0])
        f = floor_parts[task]
        k, s = len(sh.episodes), int(sh.episodes["n_steps"].sum())
        n_shards, n_eps, n_steps = n_shards + 1, n_eps + k, n_steps + s
        build += f["build_s"] + f["first_reset_s"]
        reset += (k - 1) * f["reset_s"]
        step += s * f["step_s"]
        rollout_wall += float(sh.manifest.get("wall_s") or 0.0)
        t = per_task.setdefault(task, {"shards": 0, "episodes": 0, "steps": 0})
        t["shards"], t["episodes"], t["steps"] = t["shards"] + 1, t["episodes"] + k, t["steps"] + s
    floor = (build + reset + step) / a.cores
    ratio = wall / floor
    lines = [
        "# study — a small real study end to end against the floor of its rollouts (issues 16, 32)", "",
        f"Command: `MUJOCO_GL=egl .venv/bin/python benchmarks/study.py --configfile "
        f"{os.path.relpath(configfile, ROOT)} --cores {a.cores} --replay {a.replay}`", "",
        f"- started {started}; machine: {platform.node()}, {os.cpu_count()} CPUs; load average before "
        f"{load0[0]:.2f}, after the study {load1[0]:.2f}",
        f"- commit: {subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True, text=True).stdout.strip()}",
        f"- study: {n_shards} rollout shards, {n_eps} episodes, {n_steps} control steps, "
        f"tasks {sorted(per_task)}", "",
        "| | seconds |", "| --- | --- |",
        f"| **wall time of `snakemake --cores {a.cores}`** | **{wall:.0f}** |",
        f"| rollout jobs (Σ manifests' wall_s) | {rollout_wall:.0f} |",
        f"| floor: env builds + first (hard) reset (Σ shards) | {build:.0f} |",
        f"| floor: later resets, compiled model reused, incl. warm-up (Σ episodes) | {reset:.0f} |",
        f"| floor: bare step + render (Σ steps) | {step:.0f} |",
        f"| **floor = Σ / {a.cores} cores** | **{floor:.0f}** |", "",
        f"**wall / floor = {ratio:.2f}** (goal ≤ 1.5: {'met' if ratio <= 1.5 else 'NOT met'})", "",
        *([f"**episode reset on task 4 = {floor_parts[4]['reset_s']:.2f} s** (compiled model reused, warm-up "
           f"included; goal ≤ 1 s: {'met' if floor_parts[4]['reset_s'] <= 1.0 else 'NOT met'}); the job's first "
           f"reset compiles the model: {floor_parts[4]['first_reset_s']:.2f} s", ""] if 4 in floor_parts else []),
        "Per task (bare costs measured by replaying the study's executed actions; resets include the "
        "warm-up steps):", "",
        "| task | shards | episodes | steps | env build (s) | first reset, hard (s) | later resets, model reused (s) "
        "| bare step (ms) | replayed steps |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for task, t in sorted(per_task.items()):
        f = floor_parts[task]
        lines.append(f"| {task} | {t['shards']} | {t['episodes']} | {t['steps']} | {f['build_s']:.1f} | "
                     f"{f['first_reset_s']:.2f} | {f['reset_s']:.2f} (×{f['soft_resets']}) | {1000 * f['step_s']:.1f} | "
                     f"{f['replayed_steps']} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    print(json.dumps({"wall_s": round(wall, 1), "floor_s": round(floor, 1), "ratio": round(ratio, 3), "workdir": str(work)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
