"""Offline half at OpenVLA's size: fit + evaluate one layer of 40,000 steps x 11008 (fp16,
memory-mapped), through the same stage functions the Snakemake rules call.

    .venv/bin/python benchmarks/offline.py [--rows 40000] [--d 11008] [--dir /tmp/earlywarn-bench]

1. (parent) writes one contract-format shard: 80 episodes of 500 steps, one layer
   ``activations/L16.npy`` = 40,000 x 11008 float16 = 881 MB, written in chunks through a
   memory map, with a planted pre-failure signal; reused if it is already there.
2. (child process, so its peak RSS is only the offline work) runs ``stages.label`` ->
   ``stages.split`` (matched_reset) -> ``stages.fit`` (mean direction streamed over every kept
   row + logistic probe on the capped float32 subset) -> ``stages.score`` (both monitors on
   every row, streamed) -> ``stages.metrics``, and prints the wall time of each stage and the
   process's peak RSS (``VmHWM``) beside the layer's bytes. Goal: peak RSS <= 2x layer bytes.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

LAYER = 16
EP_LEN = 500




def make_shard(root: Path, rows: int, d: int) -> Path:
    import pandas as pd

    from earlywarn.traces.shard import (ACTION_COLS, EPISODE_SCHEMA, EXECUTED_COLS, OPTIONAL_STEP_FIELDS, STEP_SCHEMA,
                                        TRACE_VERSION, WORLD_FILE, _table, _write_parquet, episode_id, layer_file,
                                        sha256_file, world_schema)
    from earlywarn.traces.synthetic import WORLD_SPEC, _world

    path = root / "rollouts" / "openvla" / "occlusion" / "task0" / "seed7"
    if (path / "manifest.json").is_file():
        return path
    (path / "activations").mkdir(parents=True, exist_ok=True)
    n_eps = rows // EP_LEN
    rng = np.random.default_rng(0)
    v = rng.standard_normal(d).astype(np.float32)
    v /= np.linalg.norm(v)
    eps, steps, worlds = [], [], []
    arr = np.lib.format.open_memmap(path / layer_file(LAYER), mode="w+", dtype=np.float16, shape=(rows, d))
    for e in range(n_eps):
        success = e % 5 < 2                      # 40% success
        tau = None if success else int(rng.integers(200, EP_LEN - 5))      # a drop there (synthetic world)
        eid = episode_id("openvla", "occlusion", 0, 7, e)
        eps.append({"episode_id": eid, "policy": "openvla", "shift": "occlusion", "strength": 0.35, "task_id": 0,
                    "instruction": "bench", "seed": 7, "reset_id": e, "success": success, "n_steps": EP_LEN})
        worlds.append(_world(EP_LEN, success, tau))
        t = np.arange(EP_LEN)
        st = pd.DataFrame({"episode_id": eid, "t": t.astype(np.int32), "row": np.arange(e * EP_LEN, (e + 1) * EP_LEN)})
        for c in ACTION_COLS + EXECUTED_COLS:
            st[c] = np.float32(0)
        st["reward"], st["done"] = np.float32(0), t == EP_LEN - 1
        st["disagreement"] = rng.random(EP_LEN).astype(np.float32)
        steps.append(st)
        ramp = (np.zeros(EP_LEN, np.float32) if success
                else (np.clip(1 - (tau - 1 - t) / 15.0, 0, 1) * (t < tau)).astype(np.float32))
        for a in range(0, EP_LEN, 100):
            x = rng.standard_normal((100, d), dtype=np.float32)
            x += 0.5 * ramp[a:a + 100, None] * v[None]
            arr[e * EP_LEN + a:e * EP_LEN + a + 100] = x
    arr.flush()
    del arr
    episodes = pd.DataFrame(eps)
    _write_parquet(_table(episodes, EPISODE_SCHEMA), path / "episodes.parquet")
    world = pd.concat(worlds, ignore_index=True)
    world.insert(0, "row", np.arange(rows, dtype=np.int64))
    _write_parquet(_table(world, world_schema(WORLD_SPEC)), path / WORLD_FILE)
    _write_parquet(_table(pd.concat(steps, ignore_index=True), STEP_SCHEMA, OPTIONAL_STEP_FIELDS),
                   path / "steps.parquet")
    files = {f.relative_to(path).as_posix(): sha256_file(f) for f in sorted(path.rglob("*")) if f.is_file()}
    man = {"trace_version": TRACE_VERSION, "layers": [LAYER], "d": d, "dtype": "float16", "policy": "openvla",
           "site": "mlp.down_proj", "n_episodes": n_eps, "n_rows": rows, "files": files, "synthetic": True,
           "world": WORLD_SPEC}
    (path / "manifest.json").write_text(json.dumps(man, indent=2, sort_keys=True))
    return path


def peak_rss() -> int:
    """This process's peak resident set size in bytes: ``VmHWM`` of /proc/self/status (reset by
    exec, unlike ``ru_maxrss``, which a child inherits from the parent that wrote the shard)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def measure(root: Path, shard: Path) -> dict:
    from earlywarn import stages
    from earlywarn.stages import Named

    rss0 = peak_rss()
    out = root / "out"
    out.mkdir(exist_ok=True)
    cfg = {"labels": {"horizon_k": 15, "band_factor": 3, "post_failure": "exclude", "negative_cap": 3.0, "seed": 0,
                      "tau": "onset", "detectors": {}},
           "fit": {"logistic_c": 1.0, "max_iter": 1000}, "capture": {"layers": "all"}}
    times, peaks = {}, {}

    def run(name, fn, inp, outp, params):
        t0 = time.perf_counter()
        fn(inp, outp, params, [str(out / f"{name}.log")])
        times[name] = time.perf_counter() - t0
        peaks[name] = peak_rss()

    ev, lab, spl, mon, sco, met = (str(out / n) for n in ("events.parquet", "labels.parquet", "split.json",
                                                           "monitors.npz", "scores.parquet", "metrics.parquet"))
    run("events", stages.events, Named(shards=[str(shard)]), Named(events=ev), Named(collection="main", cfg=cfg))
    run("label", stages.label, Named(shards=[str(shard)], events=ev), Named(labels=lab), Named(collection="main", cfg=cfg))
    run("split", stages.split, Named(labels=[lab]), Named(split=spl),
        Named(protocol="matched_reset", collections=["main"],
              cfg={"protocols": {"matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"}},
                   "fit": {"shift": "occlusion", "clean_successes": True}}))
    run("fit", stages.fit, Named(split=spl, labels=lab, shards=[str(shard)]), Named(monitors=mon),
        Named(protocol="matched_reset", cfg=cfg))
    run("score", stages.score, Named(monitors=mon, split=spl, labels=[lab], shards=[str(shard)]), Named(scores=sco),
        Named(protocol="matched_reset", cfg=cfg))
    run("metrics", stages.metrics, Named(scores=sco), Named(metrics=met), Named(protocol="matched_reset", cfg=cfg))
    import pandas as pd

    m = pd.read_parquet(met)
    m = m[(m["variant"] == "failed")].set_index("monitor")
    peak = peak_rss()
    return {"times": times, "peaks": peaks, "rss_after_imports": rss0, "peak_rss": peak,
            "auroc": {k: float(m.loc[k, "auroc"]) for k in ("direction", "logistic", "disagreement")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=40_000)
    ap.add_argument("--d", type=int, default=11008)
    ap.add_argument("--dir", default="/tmp/earlywarn-bench")
    ap.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    root = Path(a.dir)
    if a.measure:
        res = measure(root, root / "rollouts" / "openvla" / "occlusion" / "task0" / "seed7")
        print(json.dumps(res))
        return
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    shard = make_shard(root, a.rows, a.d)
    t_make = time.perf_counter() - t0
    layer_bytes = (shard / "activations" / f"L{LAYER:02d}.npy").stat().st_size
    child = subprocess.run([sys.executable, __file__, "--measure", "--dir", str(root)], capture_output=True, text=True)
    if child.returncode != 0:
        sys.exit(child.stderr)
    res = json.loads(child.stdout.strip().splitlines()[-1])
    t = res["times"]
    gb = 1024 ** 3
    print(f"layer: {a.rows} x {a.d} float16 = {layer_bytes / gb:.3f} GiB memory-mapped "
          f"(shard written/reused in {t_make:.1f} s)")
    for k, v in t.items():
        print(f"  {k:8s} {v:7.2f} s   peak RSS so far {res['peaks'][k] / 1024 ** 3:.3f} GiB")
    print(f"fit + evaluate wall: {sum(t.values()):.2f} s (fit {t['fit']:.2f} s, score {t['score']:.2f} s)")
    print(f"peak RSS: {res['peak_rss'] / gb:.3f} GiB = {res['peak_rss'] / layer_bytes:.2f}x layer bytes "
          f"(after imports: {res['rss_after_imports'] / gb:.3f} GiB; goal <= 2.00x)")
    print(f"AUROC (failed episodes, planted signal): direction {res['auroc']['direction']:.3f}, "
          f"logistic {res['auroc']['logistic']:.3f}, disagreement (random) {res['auroc']['disagreement']:.3f}")


if __name__ == "__main__":
    main()
