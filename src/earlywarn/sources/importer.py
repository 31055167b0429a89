"""The import stage's library call: one source → one imported shard (``docs/external.md``).

:func:`import_source` reads every episode of a source through its format's reader
(:data:`earlywarn.sources.SOURCES`), checks the whole source first and writes nothing unless it
all passes, then writes one shard of trace kind ``imported`` (``docs/trace_contract.md``)
atomically (a temporary directory renamed into place):

* ``episodes.parquet``: the rollout episode columns (``shift`` ``clean``, ``strength`` 0,
  ``reset_id`` = the episode's index within its task in the source, ``seed`` = the source's or
  0) plus ``failure_t``, ``failure_kind`` (null where the source gives none) and
  ``source_episode`` (the id in the source);
* ``steps.parquet``: ``episode_id``, ``t``, ``row`` and one float32 ``feat_<name>`` column per
  named step feature;
* ``activations/L{i:02d}.npy``: the hidden states of site ``i`` (sites in sorted order), float16;
* ``manifest.json``: trace version and kind, layers, site(s), ``d``, ``features``,
  ``failure_times``, and ``source``: format, path, sha256 of every file read.

What is checked, each failure one line naming the file and the episode: the declared length
equals the steps given; every feature and hidden value is finite (hidden states also within
float16's range, which they are stored in); every episode names the same features and sites;
one hidden-state width in the whole source; a success has no failure time and a failure's lies
in 0..length − 1; either every failed episode has a failure time or none has; episode ids are
unique within a task. The written shard is then checked against the trace contract
(:func:`earlywarn.traces.contract.check_shard`) before it is renamed into place.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd
import pyarrow as pa

from earlywarn.sources.base import SourceEpisode, SourceError, source_format
from earlywarn.traces.contract import check_shard
from earlywarn.traces.shard import TRACE_VERSION, atomic_dir, layer_file, sha256_file, _write_parquet

#: trace kind of an imported shard (a rollout shard's manifest has no ``trace_kind``)
TRACE_KIND = "imported"
FEATURE_PREFIX = "feat_"
FLOAT16_MAX = float(np.finfo(np.float16).max)

EPISODE_FIELDS = [("episode_id", pa.string()), ("policy", pa.string()), ("shift", pa.string()),
                  ("strength", pa.float64()), ("task_id", pa.int32()), ("instruction", pa.string()),
                  ("seed", pa.int64()), ("reset_id", pa.int32()), ("success", pa.bool_()), ("n_steps", pa.int32()),
                  ("failure_t", pa.int32()), ("failure_kind", pa.string()), ("source_episode", pa.string())]


def feature_column(name: str) -> str:
    """The steps.parquet column of step feature ``name``."""
    return f"{FEATURE_PREFIX}{name}"


def source_files(fmt: str, path: str | Path) -> list[Path]:
    """The files source ``(fmt, path)`` is read from (the import rule's inputs)."""
    return source_format(fmt).files(Path(path))


def _first_bad(a: np.ndarray) -> int:
    """Index of the first row of ``a`` (T,) or (T, d) that holds a non-finite value."""
    ok = np.isfinite(a) if a.ndim == 1 else np.isfinite(a).all(axis=1)
    return int(np.flatnonzero(~ok)[0])


def check_episode(ep: SourceEpisode, names: list[str], sites: list[str]) -> int:
    """One-line :class:`SourceError` for whatever of ``ep`` breaks the import rules (module
    docstring) against the source's feature ``names`` and hidden ``sites``; returns its step count."""
    where = ep.where()
    if sorted(ep.features) != sorted(names):
        raise SourceError(f"source: {where} has features {sorted(ep.features)}, the source's first episode has "
                          f"{sorted(names)}")
    if sorted(ep.hidden) != sorted(sites):
        raise SourceError(f"source: {where} has hidden-state sites {sorted(ep.hidden)}, the source's first episode "
                          f"has {sorted(sites)}")
    lens = {len(np.asarray(v)) for v in ep.features.values()} | {len(v) for v in ep.hidden.values()}
    if len(lens) > 1:
        raise SourceError(f"source: {where}: its features and hidden states have different step counts {sorted(lens)}")
    n = lens.pop() if lens else 0
    if n != int(ep.length):
        raise SourceError(f"source: {where} has length {ep.length} but {n} steps")
    if n < 1:
        raise SourceError(f"source: {where} has no steps")
    for name in names:
        v = np.asarray(ep.features[name], dtype=np.float64)
        if not np.isfinite(v).all():
            t = _first_bad(v)
            raise SourceError(f"source: {where} step {t}: feature {name!r} is {v[t]} (features must be finite)")
        if np.abs(v).max() > np.finfo(np.float32).max:
            raise SourceError(f"source: {where}: feature {name!r} exceeds float32's range")
    for site, h in ep.hidden.items():
        h = np.asarray(h)
        if h.ndim != 2:
            raise SourceError(f"source: {where}: hidden states of site {site!r} have shape {h.shape}, not (steps, d)")
        if not np.isfinite(h).all():
            raise SourceError(f"source: {where} step {_first_bad(h)}: a hidden state of site {site!r} is NaN or inf")
        if np.abs(h).max() > FLOAT16_MAX:
            raise SourceError(f"source: {where} step {int(np.argmax(np.abs(h).max(axis=1) > FLOAT16_MAX))}: a hidden "
                              f"state of site {site!r} exceeds float16's range (±{FLOAT16_MAX:g}), which traces store")
    if ep.success and ep.failure_t is not None:
        raise SourceError(f"source: {where} succeeded but has failure_t = {ep.failure_t}")
    if ep.failure_t is not None and not 0 <= int(ep.failure_t) < n:
        raise SourceError(f"source: {where}: failure_t = {ep.failure_t} is outside its steps 0..{n - 1}")
    return n


def read_source(fmt: str, path: str | Path) -> tuple[list[SourceEpisode], dict]:
    """Every episode of the source, checked (:func:`check_episode` and the source-wide rules),
    and ``{"features", "sites", "d", "failure_times"}``."""
    eps: list[SourceEpisode] = []
    names: list[str] | None = None
    sites: list[str] = []
    width: tuple[int, SourceEpisode] | None = None
    seen: dict = {}
    timed: SourceEpisode | None = None
    untimed: SourceEpisode | None = None
    for ep in source_format(fmt).read(Path(path)):
        if names is None:
            names, sites = list(ep.features), sorted(ep.hidden)
        check_episode(ep, names, sites)
        for site in sites:
            d = int(np.asarray(ep.hidden[site]).shape[1])
            if width is None:
                width = (d, ep)
            elif d != width[0]:
                raise SourceError(f"source: {ep.where()}: hidden states of site {site!r} are {d} wide, but "
                                  f"{width[1].where()} has {width[0]}: one source has one width")
        key = (ep.task, ep.source_id)
        if key in seen:
            raise SourceError(f"source: {ep.where()}: the id is used twice in that task (also in {seen[key]})")
        seen[key] = ep.file
        if not ep.success:
            if ep.failure_t is None:
                untimed = untimed or ep
            else:
                timed = timed or ep
            if timed is not None and untimed is not None:
                raise SourceError(f"source: {untimed.where()} has no failure_t, but {timed.where()} has one: give a "
                                  f"failure time for every failed episode or for none")
        eps.append(ep)
    if not eps:
        raise SourceError(f"source: {path} ({fmt}) holds no episode")
    return eps, {"features": names, "sites": sites, "d": width[0] if width else 0, "failure_times": timed is not None}


def import_source(fmt: str, path: str | Path, out: str | Path, policy: str, collection: str,
                  manifest_extra: Mapping | None = None) -> dict:
    """Read, check and write source ``(fmt, path)`` as the imported shard ``out`` of
    ``collection`` (episodes of ``policy``); returns a summary (episodes, failed, rows, tasks,
    features, sites, d). Nothing is written when any check fails."""
    path, out = Path(path), Path(out)
    files = source_files(fmt, path)
    eps, info = read_source(fmt, path)
    eps.sort(key=lambda e: (int(e.task_id) if e.task_id is not None else 0))
    index_in_task: dict = {}
    ep_rows, step_frames, hidden = [], [], {s: [] for s in info["sites"]}
    row = 0
    for ep in eps:
        k = index_in_task.setdefault(ep.task_id, 0)
        index_in_task[ep.task_id] = k + 1
        eid = f"{policy}/{collection}/t{int(ep.task_id)}/e{ep.source_id}"
        n = int(ep.length)
        ep_rows.append({"episode_id": eid, "policy": policy, "shift": "clean", "strength": 0.0,
                        "task_id": int(ep.task_id), "instruction": ep.instruction, "seed": int(ep.seed),
                        "reset_id": k, "success": bool(ep.success), "n_steps": n,
                        "failure_t": None if ep.failure_t is None else int(ep.failure_t),
                        "failure_kind": None if ep.success else (ep.failure_kind or ("unknown" if ep.failure_t is None
                                                                                      else "failure")),
                        "source_episode": str(ep.source_id)})
        st = {"episode_id": [eid] * n, "t": np.arange(n, dtype=np.int32), "row": np.arange(row, row + n)}
        for name in info["features"]:
            st[feature_column(name)] = np.asarray(ep.features[name], dtype=np.float32)
        step_frames.append(pd.DataFrame(st))
        for s in info["sites"]:
            hidden[s].append(np.asarray(ep.hidden[s], dtype=np.float16))
        row += n
    episodes = pa.Table.from_pylist(ep_rows, schema=pa.schema(EPISODE_FIELDS))
    steps_df = pd.concat(step_frames, ignore_index=True)
    fields = [pa.field("episode_id", pa.string()), pa.field("t", pa.int32()), pa.field("row", pa.int64())]
    fields += [pa.field(feature_column(n), pa.float32()) for n in info["features"]]
    steps = pa.Table.from_arrays([pa.array(steps_df[f.name].tolist() if f.type == pa.string()
                                           else steps_df[f.name].to_numpy(), type=f.type) for f in fields],
                                 schema=pa.schema(fields))
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(out, f".{out.name}.tmp-") as tmp:
        (tmp / "activations").mkdir()
        _write_parquet(episodes, tmp / "episodes.parquet")
        _write_parquet(steps, tmp / "steps.parquet")
        for i, s in enumerate(info["sites"]):
            np.save(tmp / layer_file(i), np.ascontiguousarray(np.concatenate(hidden[s]), dtype=np.float16))
        man = {
            "trace_version": TRACE_VERSION, "trace_kind": TRACE_KIND, "policy": policy, "collection": collection,
            "layers": list(range(len(info["sites"]))), "layer_sites": {str(i): s for i, s in enumerate(info["sites"])},
            "site": ",".join(info["sites"]), "d": int(info["d"]), "dtype": "float16",
            "n_episodes": len(ep_rows), "n_rows": int(row), "frames": False, "features": list(info["features"]),
            "failure_times": bool(info["failure_times"]),
            "source": {"format": fmt, "path": str(path), "files": {str(f): sha256_file(f) for f in files}},
            **dict(manifest_extra or {}),
        }
        man["files"] = {f.relative_to(tmp).as_posix(): sha256_file(f) for f in sorted(tmp.rglob("*")) if f.is_file()}
        with open(tmp / "manifest.json", "w") as fh:
            json.dump(man, fh, indent=2, sort_keys=True, default=str)
        check_shard(tmp)            # the trace contract, as every reader checks it, before it is renamed into place
    failed = sum(not e["success"] for e in ep_rows)
    return {"episodes": len(ep_rows), "failed": failed, "rows": int(row), "tasks": len(index_in_task),
            "features": len(info["features"]), "sites": info["sites"], "d": int(info["d"]),
            "failure_times": info["failure_times"]}
