"""Source format ``actprobe_jsonl``: ActProbe's released per-step metrics logs (π0 in LIBERO-10).

Layout (the released repository's ``benchmarks/pi0_libero/data/``; ``source.path`` names that
folder): ``metrics_logs/task_<i>.jsonl``, one JSON object per line = one episode with
``episode_id``, ``task_id``, ``task_description``, ``success`` (bool), ``length`` (steps) and
``steps``: a list of one object per step with ``t`` (0..length − 1) and the named numeric
features (every step of a source names the same ones); and optionally
``task_instructions.json`` ({"task_<i>": instruction}). The task id is the file's ``<i>``. No
failure time is given: the episodes are outcome-only.
"""
from __future__ import annotations

import json

import re
from pathlib import Path
from typing import Iterator

import numpy as np

from earlywarn.sources.base import SourceEpisode, SourceError, need_dir, register_source

_TASK_FILE = re.compile(r"task_(\d+)\.jsonl")


def files(path: Path) -> list[Path]:
    logs = need_dir(Path(path) / "metrics_logs", "actprobe_jsonl: <path>/metrics_logs/task_<i>.jsonl")
    found = sorted((int(m.group(1)), p) for p in logs.iterdir() if (m := _TASK_FILE.fullmatch(p.name)))
    if not found:
        raise SourceError(f"source: {logs} holds no task_<i>.jsonl file (actprobe_jsonl)")
    extra = [Path(path) / "task_instructions.json"] if (Path(path) / "task_instructions.json").is_file() else []
    return [p for _, p in found] + extra


def _number(v, where: str) -> float:
    if isinstance(v, bool) or v is None:
        return float("nan") if v is None else float(v)
    if isinstance(v, (int, float)):
        return float(v)
    raise SourceError(f"source: {where} is {v!r}, not a number")


def read(path: Path) -> Iterator[SourceEpisode]:
    path = Path(path)
    fs = files(path)
    instr = {}
    if fs[-1].name == "task_instructions.json":
        try:
            instr = json.loads(fs[-1].read_text())
        except json.JSONDecodeError as err:
            raise SourceError(f"source: {fs[-1]} is not valid JSON ({err})") from None
        fs = fs[:-1]
    names: list[str] | None = None
    for f in fs:
        task = int(_TASK_FILE.fullmatch(f.name).group(1))
        with open(f) as fh:
            for lineno, line in enumerate(fh, 1):
                if not line.strip():
                    continue
                try:
                    ep = json.loads(line)
                except json.JSONDecodeError as err:
                    raise SourceError(f"source: {f} line {lineno}: truncated or invalid JSON ({err.msg} at column "
                                      f"{err.colno})") from None
                if not isinstance(ep, dict):
                    raise SourceError(f"source: {f} line {lineno}: an episode must be a JSON object")
                missing = [k for k in ("episode_id", "success", "length", "steps") if k not in ep]
                if missing:
                    raise SourceError(f"source: {f} line {lineno}: the episode has no {missing[0]!r}")
                eid = str(ep["episode_id"])
                where = f"{f}: episode {eid!r} (line {lineno})"
                if "task_id" in ep and int(ep["task_id"]) != task:
                    raise SourceError(f"source: {where} has task_id {ep['task_id']}, but its file is task {task}")
                if not isinstance(ep["success"], bool):
                    raise SourceError(f"source: {where}: success = {ep['success']!r} is not true or false")
                steps = ep["steps"]
                if not isinstance(steps, list) or not steps or not isinstance(steps[0], dict):
                    raise SourceError(f"source: {where} has no steps")
                if names is None:
                    names = [k for k in steps[0] if k != "t"]
                    if not names:
                        raise SourceError(f"source: {where}: its steps name no feature")
                cols = {n: np.empty(len(steps)) for n in names}
                for i, s in enumerate(steps):
                    if not isinstance(s, dict) or set(s) - {"t"} != set(names):
                        got = sorted(set(s) - {"t"}) if isinstance(s, dict) else s
                        raise SourceError(f"source: {where} step {i} has features {got}, the source's steps have "
                                          f"{sorted(names)}")
                    if "t" in s and s["t"] != i:
                        raise SourceError(f"source: {where} step {i} has t = {s['t']!r} (steps must be t = 0, 1, ...)")
                    for n in names:
                        cols[n][i] = _number(s[n], f"{where} step {i} feature {n!r}")
                yield SourceEpisode(file=f, task=f"task_{task}", task_id=task, source_id=eid,
                                    success=ep["success"], length=int(ep["length"]), features=cols,
                                    instruction=str(ep.get("task_description") or instr.get(f"task_{task}", "")))


register_source("actprobe_jsonl", files, read, "ActProbe's metrics_logs/task_<i>.jsonl (pi0 in LIBERO-10): "
                "per-step action-space features, outcome only")

