"""Small generated sources in every registered format (tests of the import path): what a user
or a released data set would hand the import rule, written the way those formats are written
(json lines, a pickle of numpy arrays, csv tables + .npy), never through the importer."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd

FEATURES = ("action_norm", "chunk_mse", "eef_z")


def episodes_plan(tasks=3, per_task=8, seed=0, max_len=30):
    """[(task, episode id, success, length)]: every task has failures and successes; failures
    run longer."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(tasks):
        for i in range(per_task):
            ok = i % 3 != 0
            n = int(rng.integers(8, max_len // 2)) if ok else int(rng.integers(max_len // 2, max_len))
            out.append((t, 10 * i + 1, ok, n))
    return out


def write_jsonl(root: Path, plan=None, seed=0) -> Path:
    """An ``actprobe_jsonl`` source: ``root/metrics_logs/task_<i>.jsonl`` + task_instructions.json."""
    plan = plan or episodes_plan(seed=seed)
    rng = np.random.default_rng(seed + 1)
    (root / "metrics_logs").mkdir(parents=True, exist_ok=True)
    by = {}
    for t, eid, ok, n in plan:
        steps = [{"t": s, **{f: float(rng.normal() + (0 if ok else 0.5)) for f in FEATURES},
                  "gripper_oscillation": int(rng.integers(0, 2))} for s in range(n)]
        by.setdefault(t, []).append({"episode_id": eid, "task_id": t, "task_description": f"do task {t}",
                                     "success": bool(ok), "length": n, "steps": steps})
    for t, eps in by.items():
        with open(root / "metrics_logs" / f"task_{t}.jsonl", "w") as fh:
            for e in eps:
                fh.write(json.dumps(e) + "\n")
    (root / "task_instructions.json").write_text(json.dumps({f"task_{t}": f"do task {t}" for t in by}))
    return root


def write_pkl(root: Path, plan=None, seed=0, d=12) -> Path:
    """An ``actprobe_pkl`` source: ``root/probe_data/<Task>.pkl`` (lists of episode dicts)."""
    plan = plan or episodes_plan(seed=seed)
    rng = np.random.default_rng(seed + 2)
    (root / "probe_data").mkdir(parents=True, exist_ok=True)
    by = {}
    for t, eid, ok, n in plan:
        by.setdefault(t, []).append({
            "episode_id": eid, "success": bool(ok), "length": n,
            "hidden_states": (rng.normal(size=(n, d)) + (0 if ok else 0.4)).astype(np.float32),
            "probe_features_3": rng.normal(size=(n, 3)).astype(np.float32),
            "probe_features_10": rng.normal(size=(n, 10)).astype(np.float32),
            "task_name": f"Task{chr(65 + t)}", "instruction": f"do task {t}",
            "task_emb": rng.normal(size=512).astype(np.float32), "seed": eid})
    for t, eps in by.items():
        with open(root / "probe_data" / f"Task{chr(65 + t)}.pkl", "wb") as fh:
            pickle.dump(eps, fh, protocol=4)
    return root


def write_native(root: Path, plan=None, seed=0, d=6, failure_times=True, fmt="csv") -> Path:
    """A ``native`` source: episodes / steps tables (+ ``hidden/h.npy``); failure times for the
    failed episodes when ``failure_times``."""
    plan = plan or episodes_plan(seed=seed)
    rng = np.random.default_rng(seed + 3)
    root.mkdir(parents=True, exist_ok=True)
    eps, steps, hid = [], [], []
    for t, eid, ok, n in plan:
        ft = None if ok or not failure_times else int(n - 3)
        eps.append({"episode_id": f"ep{t}_{eid}", "task": f"task-{t}", "success": ok, "failure_t": ft,
                    "failure_kind": None if ok else "drop", "instruction": f"do task {t}", "length": n})
        for s in range(n):
            late = (not ok) and ft is not None and s >= ft - 5
            steps.append({"episode_id": f"ep{t}_{eid}", "t": s, "speed": float(rng.normal() + 2 * late),
                          "grip": float(rng.normal())})
            hid.append(rng.normal(size=d) + (1.5 if late else 0.0))
    E, S = pd.DataFrame(eps), pd.DataFrame(steps)
    if fmt == "csv":
        E.to_csv(root / "episodes.csv", index=False)
        S.to_csv(root / "steps.csv", index=False)
    else:
        E.to_parquet(root / "episodes.parquet", index=False)
        S.to_parquet(root / "steps.parquet", index=False)
    (root / "hidden").mkdir(exist_ok=True)
    np.save(root / "hidden" / "h.npy", np.asarray(hid, dtype=np.float32))
    return root


WRITERS = {"actprobe_jsonl": write_jsonl, "actprobe_pkl": write_pkl, "native": write_native}


def external_config(path: Path, fmt: str, policy: str = "toy", draws: int = 50, heldout_tasks: int = 1,
                    name: str = "toy") -> dict:
    """A study of one imported collection ``c`` (seen and unseen protocols)."""
    return {
        "collections": {"c": {"source": {"format": fmt, "path": str(path), "policy": policy}}},
        "protocols": {"seen": {"fit": "c", "calibrate": "c", "evaluate": "c", "seeds": [0, 1]},
                      "unseen": {"fit": "c", "calibrate": "c", "evaluate": "c", "seeds": [0, 1],
                                 "heldout_tasks": heldout_tasks}},
        "fit": {"shift": "clean"}, "evaluate": {"transfer_shifts": []},
        "labels": {"k_sweep": [], "audit_file": None, "horizon_k": 5},
        "bootstrap": {"resample": "stratified", "draws": draws},
        "baselines": {"mlp": {"epochs": 30}, "contrast": {"epochs": 30}},
        "paper": {"protocol": "seen", "external": {"name": name, "title": "a toy policy", "published": None}},
    }
