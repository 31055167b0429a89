"""One rollout trace shard on disk (contract v3, see ``docs/trace_contract.md``).

One shard holds the rollouts of one (policy, shift, task, seed)::

    results/rollouts/{policy}/{shift}/task{task}/seed{seed}/
        episodes.parquet        one row per episode
        steps.parquet           one row per control step (after the warm-up steps)
        world.parquet           the world state after each step's action (what the detectors read)
        activations/L{layer:02d}.npy   float16 (rows, d), row order of steps.parquet
        frames.parquet          optional: the policy's input image of every row (JPEG), and the
                                scene before the shift where a shift changed it
        manifest.json           layers, site, d, dtype, policy, config subset + hash, the world
                                spec (goal terms, objects, targets), versions, git commit,
                                sha256 of every file, creation time

A shard records; it does not interpret. Failure events and τ are computed from ``world.parquet``
by the label stage's detectors (:mod:`earlywarn.analysis.detectors`), so a detector threshold or
τ's definition changes the labels and never a rollout.

The online half writes shards with :func:`write_shard`; the offline half reads them with
:func:`read_shard`. Data files are written deterministically: the same episodes give the
same bytes (only ``manifest.json`` carries a creation time).

The contract's one declaration (files, columns, types, ranges, nulls) and its checks live in
:mod:`earlywarn.traces.contract`; the schemas here are derived from it. An *imported* shard
(manifest ``trace_kind: imported``: released rollouts of another policy, no world state, no
frames) is read by the same :func:`read_shard`; :meth:`Shard.world` refuses it in one line.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from earlywarn.traces import contract
# the names the rest of the project imports from here (ACTION_COLS, ROBOT_STATE_COLS, TraceError, ...)
from earlywarn.traces.contract import (ACTION_COLS, ACTION_DIM, EXECUTED_COLS, FRAMES, IMPORTED,  # noqa: F401
                                       ROBOT_STATE_COLS, TERM_FIELDS, TRACE_VERSION, WORLD, WORLD_BASE, TraceError,
                                       Where, layer_file, open_layer, sha256_file, world_columns)

# The schemas below are derived from the one declaration of the contract (:mod:`.contract`).
#: episodes.parquet columns (in order) and their pyarrow types (a rollout shard's required ones)
EPISODE_SCHEMA = contract.schema(contract.EPISODES)
#: steps.parquet required columns of a rollout shard
STEP_SCHEMA = contract.schema(contract.STEPS)
#: its optional columns (the robot state, ``disagreement``, the online monitor's ``warning_*``)
OPTIONAL_STEP_FIELDS = {f.name: f.type for f in contract.schema(contract.STEPS, required=False)
                        if f.name not in STEP_SCHEMA.names}
#: frames.parquet: the policy's input image (after the shift) of each row, JPEG-encoded, and
#: ``scene``: the same image before the shift (null where the shift left it unchanged: clean)
FRAMES_FILE = FRAMES
FRAME_SCHEMA = contract.schema(FRAMES)
FRAME_QUALITY = 90

#: world.parquet: the privileged world state after each step's action (v3), one row per step row
WORLD_FILE = WORLD


def pos_columns(obj: str) -> list[str]:
    """world.parquet columns of a movable object's body position."""
    return [f"pos_{obj}_{a}" for a in "xyz"]


def term_column(i: int, field: str) -> str:
    """world.parquet column of goal term ``i``'s field (:data:`TERM_FIELDS`)."""
    return f"g{int(i)}_{field}"


def world_schema(spec: Mapping) -> pa.Schema:
    return contract.schema(WORLD, {"world": spec})


def encode_frame(img: np.ndarray, quality: int = FRAME_QUALITY) -> bytes:
    """(S, S, 3) uint8 → JPEG bytes (Pillow; the same image gives the same bytes)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def decode_frame(data: bytes) -> np.ndarray:
    """JPEG bytes → (S, S, 3) uint8."""
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def shard_dir(root: str | Path, policy: str, shift: str, task: int, seed: int) -> Path:
    return Path(root) / str(policy) / str(shift) / f"task{int(task)}" / f"seed{int(seed)}"


def episode_id(policy: str, shift: str, task: int, seed: int, reset: int) -> str:
    """Study-wide unique episode id."""
    return f"{policy}/{shift}/t{int(task)}/s{int(seed)}/r{int(reset):02d}"


def _table(df: pd.DataFrame, schema: pa.Schema, optional: Mapping[str, pa.DataType] = {}) -> pa.Table:
    missing = [f.name for f in schema if f.name not in df.columns]
    if missing:
        raise TraceError(f"trace: missing columns {missing}")
    fields = list(schema)
    for name, typ in optional.items():
        if name in df.columns:
            fields.append(pa.field(name, typ))
    extra = [c for c in df.columns if c not in {f.name for f in fields}]
    for c in extra:  # extra columns are allowed (contract: may add, not drop)
        fields.append(pa.field(c, pa.array(df[c]).type))
    sch = pa.schema(fields)
    arrays = [pa.array(df[f.name].tolist() if f.type == pa.string() else df[f.name].to_numpy(),
                       type=f.type, from_pandas=True) for f in sch]
    return pa.Table.from_arrays(arrays, schema=sch)


def _write_parquet(table: pa.Table, path: Path) -> None:
    # no pandas metadata, fixed writer options: same table -> same bytes
    table = table.replace_schema_metadata(None)
    pq.write_table(table, path, compression="zstd", use_dictionary=True, write_statistics=True,
                   store_schema=True)


@contextlib.contextmanager
def atomic_dir(dst: Path, prefix: str):
    """A fresh temporary directory beside ``dst`` (named ``prefix`` + random) that replaces
    ``dst`` when the block completes, and is removed if the block raises."""
    dst = Path(dst)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=dst.parent))
    try:
        yield tmp
        if dst.exists():
            shutil.rmtree(dst)
        os.replace(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_shard(path: str | Path, episodes: pd.DataFrame, steps: pd.DataFrame,
                activations: Mapping[int, np.ndarray], manifest: Mapping, world: pd.DataFrame,
                frames: list | None = None) -> Path:
    """Write a complete shard atomically (temporary directory, then rename).

    Parameters
    ----------
    episodes : DataFrame, one row per episode, columns of :data:`EPISODE_SCHEMA`.
    steps : DataFrame, one row per step, columns of :data:`STEP_SCHEMA` (+ optional ones);
        ``row`` must be ``0..n_rows-1`` in order.
    activations : {layer: array of shape (n_rows, d)}, cast to float16.
    manifest : extra manifest fields (policy id, checkpoint sha256, site, config subset, ...);
        ``world`` (the spec: ``{"objects", "targets", "terms"}``) is required.
    world : one row per step row, the columns of :func:`world_columns` of the spec (``row``
        optional: it is the steps' row order).
    frames : optional, per row, JPEG bytes of the policy's input image
        (:func:`encode_frame`), or a pair (input, scene before the shift or None).
    """
    path = Path(path)
    n = len(steps)
    if frames is not None and len(frames) != n:
        raise TraceError(f"trace: {len(frames)} frames for {n} steps")
    if n and not np.array_equal(steps["row"].to_numpy(), np.arange(n)):
        raise TraceError("trace: steps.row must be 0..n-1 in order")
    spec = manifest.get("world")
    if not isinstance(spec, Mapping) or "terms" not in spec:
        raise TraceError("trace: the manifest has no world spec (objects, targets, terms)")
    wcols = world_columns(spec)
    if not len(world) and not n:
        world = pd.DataFrame({c: [] for c in wcols})
    if len(world) != n:
        raise TraceError(f"trace: world has {len(world)} rows, steps has {n}")
    missing = [c for c in wcols if c not in world.columns]
    if missing:
        raise TraceError(f"trace: world misses columns {missing}")
    dims = set()
    for layer, arr in activations.items():
        if arr.shape[0] != n:
            raise TraceError(f"trace: layer {layer} has {arr.shape[0]} rows, steps has {n}")
        dims.add(arr.shape[1])
    if len(dims) > 1:
        raise TraceError(f"trace: layers disagree on d: {sorted(dims)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(path, f".{path.name}.tmp-") as tmp:
        (tmp / "activations").mkdir()
        _write_parquet(_table(episodes, EPISODE_SCHEMA), tmp / "episodes.parquet")
        _write_parquet(_table(steps, STEP_SCHEMA, OPTIONAL_STEP_FIELDS), tmp / "steps.parquet")
        w = world[wcols].copy()
        w.insert(0, "row", np.arange(n, dtype=np.int64))
        _write_parquet(_table(w, world_schema(spec)), tmp / WORLD_FILE)
        for layer in sorted(activations):
            np.save(tmp / layer_file(layer), np.ascontiguousarray(activations[layer], dtype=np.float16))
        if frames is not None:
            pairs = [f if isinstance(f, (tuple, list)) else (f, None) for f in frames]
            _write_parquet(pa.Table.from_arrays(
                [pa.array(np.arange(n, dtype=np.int64)), pa.array([a for a, _ in pairs], pa.binary()),
                 pa.array([b for _, b in pairs], pa.binary())], schema=FRAME_SCHEMA), tmp / FRAMES_FILE)
        files = {}
        for f in sorted(tmp.rglob("*")):
            if f.is_file():
                files[f.relative_to(tmp).as_posix()] = sha256_file(f)
        man = dict(manifest)
        man.update({
            "trace_version": TRACE_VERSION,
            "layers": sorted(int(k) for k in activations),
            "d": int(dims.pop()) if dims else 0,
            "dtype": "float16",
            "n_episodes": int(len(episodes)),
            "n_rows": int(n),
            "frames": frames is not None,
            "files": files,
        })
        man.setdefault("created", pd.Timestamp.now(tz="UTC").isoformat())
        with open(tmp / "manifest.json", "w") as fh:
            json.dump(man, fh, indent=2, sort_keys=True, default=str)
    return path


@dataclass
class Shard:
    """A shard read back (a rollout or an imported one: :attr:`kind`). ``activations(layer)`` is a
    memory map of shape (rows, d)."""

    path: Path
    manifest: dict
    episodes: pd.DataFrame
    steps: pd.DataFrame
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def kind(self) -> str:
        """``rollout`` or ``imported`` (the manifest's ``trace_kind``)."""
        return contract.kind_of(self.manifest)

    @property
    def layers(self) -> list[int]:
        return list(self.manifest["layers"])

    @property
    def d(self) -> int:
        return int(self.manifest["d"])

    @property
    def site(self) -> str:
        return str(self.manifest.get("site", ""))

    @property
    def policy(self) -> str:
        return str(self.manifest.get("policy", ""))

    @property
    def n_rows(self) -> int:
        return int(self.manifest.get("n_rows", len(self.steps)))

    def activations(self, layer: int, mmap: bool = True) -> np.ndarray:
        """Layer ``layer``'s array (rows, d) float16, checked against the manifest's shape."""
        if int(layer) not in self.layers:
            raise TraceError(f"trace: {self.path} holds layers {self.layers}, not {layer}")
        return open_layer(self.path / layer_file(layer), self.n_rows, self.d, mmap)

    @property
    def has_frames(self) -> bool:
        return bool(self.manifest.get("frames")) and (self.path / FRAMES_FILE).is_file()

    def _where(self) -> Where:
        return Where(self.path, self.steps if len(self.steps) else None, self.episodes if len(self.episodes) else None)

    def frames(self, rows, scene: bool = False) -> list[np.ndarray]:
        """The policy's input images (S, S, 3) uint8 of shard rows ``rows`` (checksum-verified and
        checked against the contract when first read); ``scene=True``: the rendered scene before
        the shift (the input image itself where the shift left it unchanged)."""
        if not self.has_frames:
            raise TraceError(f"trace: {self.path} stores no frames (it was collected with capture.frames false)")
        if "_frames" not in self._cache:
            self.verify([FRAMES_FILE])
            tab = contract.read_table(self.path, FRAMES_FILE)
            contract.raise_first(contract.table_problems(self._where(), FRAMES_FILE, tab, self.manifest))
            self._cache["_frames"] = tab.column("jpeg").to_pylist()
            self._cache["_scene"] = tab.column("scene").to_pylist()
        data, before = self._cache["_frames"], self._cache["_scene"]
        return [decode_frame(before[int(r)] if scene and before[int(r)] is not None else data[int(r)]) for r in rows]

    def _refuse_imported(self) -> None:
        if self.kind == IMPORTED:
            raise TraceError(f"trace: {self.path} is an imported shard (trace_kind imported): it has no world state "
                             f"({WORLD_FILE}); its failure times come from its source (episodes.parquet failure_t)")

    @property
    def world_spec(self) -> dict:
        """The manifest's world spec: ``objects`` (movable, in order), ``targets`` (what the goal
        places) and ``terms`` (one per goal predicate: ``i``, ``pred``, ``kind``, ``object``,
        ``unit``, ...)."""
        self._refuse_imported()
        return dict(self.manifest["world"])

    def world(self) -> pd.DataFrame:
        """world.parquet (checksum-verified, every column checked against the contract): one row
        per step row, in row order. An imported shard has none (a one-line TraceError)."""
        self._refuse_imported()
        if "_world" not in self._cache:
            self.verify([WORLD_FILE])
            tab = contract.read_table(self.path, WORLD_FILE)
            contract.raise_first(contract.table_problems(self._where(), WORLD_FILE, tab, self.manifest))
            self._cache["_world"] = tab.to_pandas()
        return self._cache["_world"]

    def verify(self, files: Iterable[str] | None = None) -> None:
        """Check the sha256 of ``files`` (default: all) against the manifest."""
        contract.raise_first(contract.checksum_problems(self.path, self.manifest, files))


def read_shard(path: str | Path, verify: bool | Iterable[str] = True) -> Shard:
    """Read a shard (rollout or imported). ``verify=True`` checks every file's checksum; a list
    checks those files. The manifest, ``episodes.parquet`` and ``steps.parquet`` are always
    checked against the trace contract (:mod:`.contract`: every column's type, nulls, NaN/inf
    and range, each episode's steps, the rows); a problem is a one-line :class:`TraceError`. The
    other files are checked when they are read: :meth:`Shard.world`, :meth:`Shard.frames`, the
    activations' shape and dtype by :func:`open_layer` and their values as a
    :class:`~earlywarn.traces.traceset.TraceSet` streams them (:func:`contract.check_shard`:
    everything at once)."""
    path = Path(path)
    manifest = contract.read_manifest(path)
    contract.raise_first(contract.manifest_problems(path, manifest))
    shard = Shard(path, manifest, pd.DataFrame(), pd.DataFrame())
    if verify is True:
        shard.verify()
    elif verify:
        shard.verify(list(verify))
    tabs = {"episodes": contract.read_table(path, contract.EPISODES), "steps": contract.read_table(path, contract.STEPS)}
    where = Where(path, tabs["steps"], tabs["episodes"])
    for f, key in ((contract.EPISODES, "episodes"), (contract.STEPS, "steps")):
        contract.raise_first(contract.table_problems(where, f, tabs[key], manifest, tabs))
    shard.episodes = tabs["episodes"].to_pandas()
    shard.steps = tabs["steps"].to_pandas()
    return shard
