"""Resumable shard writer: one file set per finished episode, then one atomic shard.

Layout while a shard is being collected (OUTSIDE the Snakemake output, which Snakemake
deletes when a job fails)::

    results/rollouts/.partial/{policy}/{shift}/task{t}/seed{s}/
        fingerprint.json              what the episodes were produced with
        r00/  episode.json  steps.parquet  world.parquet  acts.npy   one finished episode (dir renamed
        r01/  ...                                        into place when complete)

A rerun after a kill keeps the finished episodes whose fingerprint matches (config subset,
policy checkpoint sha256, rollout code digest) and resumes at the next episode. The final
shard is always assembled from these per-episode files, so a resumed run and an
uninterrupted run produce byte-identical data files (episodes.parquet, steps.parquet,
world.parquet, activations/*.npy, frames.parquet); only manifest.json differs (creation time).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from earlywarn.traces import shard as trace

EP_FILE, STEPS_FILE, ACTS_FILE, FP_FILE = "episode.json", "steps.parquet", "acts.npy", "fingerprint.json"
FRAMES_FILE, WORLD_FILE = "frames.parquet", "world.parquet"
#: step columns beyond the contract's optional ones that the online-warning runs add
EXTRA_STEP_FIELDS = {"warning_onset": pa.bool_(), "warning_score": pa.float32()}


def _episode_dirname(reset_id: int) -> str:
    return f"r{int(reset_id):02d}"


def _steps_table(steps: pd.DataFrame) -> pa.Table:
    fields = [f for f in trace.STEP_SCHEMA if f.name != "row"]
    for n, t in {**trace.OPTIONAL_STEP_FIELDS, **EXTRA_STEP_FIELDS}.items():
        if n in steps.columns:
            fields.append(pa.field(n, t))
    unknown = [c for c in steps.columns if c not in {f.name for f in fields} | {"row"}]
    if unknown:
        raise trace.TraceError(f"writer: steps have columns {unknown} that the writer does not know")
    sch = pa.schema(fields)
    missing = [f.name for f in sch if f.name not in steps.columns]
    if missing:
        raise trace.TraceError(f"writer: steps miss columns {missing}")
    arrays = [pa.array(steps[f.name].tolist() if f.type == pa.string() else steps[f.name].to_numpy(),
                       type=f.type, from_pandas=True) for f in sch]
    return pa.Table.from_arrays(arrays, schema=sch)


class ShardWriter:
    """Collects the episodes of one shard.

    Parameters
    ----------
    out_dir : final shard directory (declared Snakemake output).
    partial_dir : per-episode staging directory, outside ``out_dir``.
    fingerprint : JSON-able dict; partial episodes made under another fingerprint are discarded.
    layers : recorded decoder layers, in the order of the activation rows.
    log : callable(str) for one-line messages.
    """

    def __init__(self, out_dir, partial_dir, fingerprint: Mapping, layers, log=print):
        self.out_dir, self.partial_dir = Path(out_dir), Path(partial_dir)
        if self.partial_dir.resolve() == self.out_dir.resolve() or \
                self.out_dir.resolve() in self.partial_dir.resolve().parents:
            raise ValueError(f"writer: partial dir {partial_dir} must lie outside the output {out_dir}")
        self.fingerprint = json.loads(json.dumps(dict(fingerprint), sort_keys=True, default=str))
        self.layers = [int(x) for x in layers]
        self.log = log
        self._open()

    def _open(self) -> None:
        fp = self.partial_dir / FP_FILE
        if self.partial_dir.exists():
            old = None
            if fp.is_file():
                try:
                    old = json.loads(fp.read_text())
                except ValueError:
                    old = None
            if old != self.fingerprint:
                self.log(f"writer: discarding partial episodes in {self.partial_dir} (made with another "
                         f"config/policy/code)")
                shutil.rmtree(self.partial_dir)
        self.partial_dir.mkdir(parents=True, exist_ok=True)
        for stale in self.partial_dir.glob(".tmp-*"):      # an episode interrupted while saving
            shutil.rmtree(stale, ignore_errors=True)
        if not fp.is_file():
            tmp = fp.with_name(FP_FILE + ".tmp")
            tmp.write_text(json.dumps(self.fingerprint, sort_keys=True, indent=1))
            os.replace(tmp, fp)

    # -- episodes ----------------------------------------------------------------------
    def done(self) -> list[int]:
        """Reset ids of the finished episodes in the partial directory."""
        out = []
        for d in self.partial_dir.glob("r[0-9]*"):
            if d.is_dir() and (d / EP_FILE).is_file():
                out.append(int(d.name[1:]))
        return sorted(out)

    def episode_row(self, reset_id: int) -> dict:
        """The episodes.parquet fields of one finished episode (no step data read)."""
        return json.loads((self.partial_dir / _episode_dirname(reset_id) / EP_FILE).read_text())

    def load_episode(self, reset_id: int) -> tuple[dict, pd.DataFrame, np.ndarray, pd.DataFrame, list | None]:
        d = self.partial_dir / _episode_dirname(reset_id)
        row = json.loads((d / EP_FILE).read_text())
        steps = pq.read_table(d / STEPS_FILE).to_pandas()
        acts = np.load(d / ACTS_FILE)
        world = pq.read_table(d / WORLD_FILE).to_pandas()
        frames = None
        if (d / FRAMES_FILE).is_file():
            tab = pq.read_table(d / FRAMES_FILE)
            frames = list(zip(tab.column("jpeg").to_pylist(), tab.column("scene").to_pylist()))
        return row, steps, acts, world, frames

    def add_episode(self, reset_id: int, row: Mapping, steps: pd.DataFrame, acts: np.ndarray,
                    world: pd.DataFrame, frames: list | None = None) -> None:
        """Save one finished episode atomically.

        row : episodes.parquet fields of the episode.
        steps : its steps (columns of ``trace.STEP_SCHEMA`` without ``row``).
        acts : (n_steps, n_layers, d) float16 activations, layers in ``self.layers`` order.
        world : its world rows (``trace.world_columns`` of the task's spec), one per step.
        frames : optional, per step, (JPEG of the policy's input image, JPEG of the scene before
            the shift or None) (:func:`earlywarn.traces.shard.encode_frame`).
        """
        if frames is not None and len(frames) != len(steps):
            raise trace.TraceError(f"writer: {len(frames)} frames for {len(steps)} steps")
        if len(world) != len(steps):
            raise trace.TraceError(f"writer: {len(world)} world rows for {len(steps)} steps")
        acts = np.ascontiguousarray(acts, dtype=np.float16)
        if acts.ndim != 3 or acts.shape[0] != len(steps) or acts.shape[1] != len(self.layers):
            raise trace.TraceError(f"writer: activations of shape {acts.shape} do not match "
                                   f"{len(steps)} steps x {len(self.layers)} layers")
        with trace.atomic_dir(self.partial_dir / _episode_dirname(reset_id), ".tmp-") as tmp:
            (tmp / EP_FILE).write_text(json.dumps(dict(row), sort_keys=True, default=str))
            pq.write_table(_steps_table(steps), tmp / STEPS_FILE, compression="zstd")
            np.save(tmp / ACTS_FILE, acts)
            pq.write_table(pa.Table.from_pandas(world, preserve_index=False), tmp / WORLD_FILE, compression="zstd")
            if frames is not None:
                pairs = [f if isinstance(f, (tuple, list)) else (f, None) for f in frames]
                pq.write_table(pa.Table.from_arrays([pa.array([a for a, _ in pairs], pa.binary()),
                                                     pa.array([b for _, b in pairs], pa.binary())],
                                                    names=["jpeg", "scene"]), tmp / FRAMES_FILE, compression="zstd")

    # -- final shard -------------------------------------------------------------------
    def finalize(self, resets, manifest: Mapping, keep_partial: bool = False) -> Path:
        """Assemble the episodes of ``resets`` (in that order) into the final shard.

        Temporary siblings left by an earlier run killed while writing the shard
        (``.{name}.tmp-*``, see :func:`earlywarn.traces.shard.write_shard`) are removed first."""
        rows, steps_all, acts_all, world_all, frames_all, n = [], [], [], [], [], 0
        missing = [r for r in resets if r not in set(self.done())]
        if missing:
            raise trace.TraceError(f"writer: episodes {missing} are not finished, cannot write {self.out_dir}")
        if self.out_dir.parent.is_dir():
            for stale in self.out_dir.parent.glob(f".{self.out_dir.name}.tmp-*"):
                shutil.rmtree(stale, ignore_errors=True)
        for r in resets:
            row, steps, acts, world, frames = self.load_episode(r)
            steps.insert(2, "row", np.arange(n, n + len(steps), dtype=np.int64))
            n += len(steps)
            rows.append(row)
            steps_all.append(steps)
            acts_all.append(acts)
            world_all.append(world)
            frames_all.append(frames)
        if any(f is None for f in frames_all) and not all(f is None for f in frames_all):
            raise trace.TraceError(f"writer: some episodes of {self.out_dir} have frames and some do not")
        frames = [b for f in frames_all for b in f] if frames_all and frames_all[0] is not None else None
        episodes = pd.DataFrame(rows, columns=[f.name for f in trace.EPISODE_SCHEMA] +
                                [c for c in (rows[0] if rows else {}) if c not in trace.EPISODE_SCHEMA.names])
        steps = pd.concat(steps_all, ignore_index=True) if steps_all else pd.DataFrame(
            columns=trace.STEP_SCHEMA.names)
        d = acts_all[0].shape[2] if acts_all else 0
        stacked = np.concatenate(acts_all, axis=0) if acts_all else np.zeros((0, len(self.layers), d), np.float16)
        activations = {layer: stacked[:, i, :] for i, layer in enumerate(self.layers)}
        t0 = time.time()
        world = pd.concat(world_all, ignore_index=True) if world_all else pd.DataFrame()
        path = trace.write_shard(self.out_dir, episodes, steps, activations, manifest, world, frames=frames)
        self.log(f"writer: wrote {path} ({len(episodes)} episodes, {n} steps, {len(self.layers)} layers) "
                 f"in {time.time() - t0:.1f}s")
        if not keep_partial:
            shutil.rmtree(self.partial_dir, ignore_errors=True)
        return path
