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
"""
from __future__ import annotations

import contextlib
import hashlib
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

#: 2: steps record the robot state (ROBOT_STATE_COLS) and shards may store frames.parquet;
#: 3: world.parquet (the detectors' world state) and no failure times in the shard
TRACE_VERSION = 3
ACTION_DIM = 7

#: episodes.parquet columns (in order) and their pyarrow types
EPISODE_SCHEMA = pa.schema([
    ("episode_id", pa.string()),
    ("policy", pa.string()),
    ("shift", pa.string()),
    ("strength", pa.float64()),
    ("task_id", pa.int32()),
    ("instruction", pa.string()),
    ("seed", pa.int64()),
    ("reset_id", pa.int32()),
    ("success", pa.bool_()),
    ("n_steps", pa.int32()),
])

ACTION_COLS = [f"action_{i}" for i in range(ACTION_DIM)]
EXECUTED_COLS = [f"executed_{i}" for i in range(ACTION_DIM)]

#: steps.parquet required columns; ``disagreement`` and ``warning_active`` are optional
STEP_SCHEMA = pa.schema(
    [("episode_id", pa.string()), ("t", pa.int32()), ("row", pa.int64())]
    + [(c, pa.float32()) for c in ACTION_COLS]
    + [(c, pa.float32()) for c in EXECUTED_COLS]
    + [("reward", pa.float32()), ("done", pa.bool_())]
)
#: the robot state the policy saw at each step (observation before its action): end-effector
#: position (m), orientation quaternion (x, y, z, w; robosuite's robot0_eef_quat) and the two
#: finger joints (m) -- what the observation-only baselines read
ROBOT_STATE_COLS = ["eef_x", "eef_y", "eef_z", "eef_qx", "eef_qy", "eef_qz", "eef_qw", "finger_0", "finger_1"]
OPTIONAL_STEP_FIELDS = {"disagreement": pa.float32(), "warning_active": pa.bool_(),
                        **{c: pa.float32() for c in ROBOT_STATE_COLS}}
#: frames.parquet: the policy's input image (after the shift) of each row, JPEG-encoded, and
#: ``scene``: the same image before the shift (null where the shift left it unchanged: clean)
FRAMES_FILE = "frames.parquet"
FRAME_SCHEMA = pa.schema([("row", pa.int64()), ("jpeg", pa.binary()), ("scene", pa.binary())])
FRAME_QUALITY = 90

#: world.parquet: the privileged world state after each step's action (v3), one row per step row
WORLD_FILE = "world.parquet"
#: its fixed columns: end effector (m), mean |finger joint| (m), the movable objects touched by
#: both finger pads (``grasp``) and by either (``touch``), comma-separated in object order
WORLD_BASE = ["eef_x", "eef_y", "eef_z", "finger", "grasp", "touch"]
#: per goal term i (the manifest's ``world.terms``): LIBERO's own predicate check, the
#: continuous distance left to satisfy it (m, or rad for a hinge) and the hand's distance to
#: what it must move (m)
TERM_FIELDS = ("sat", "dist", "reach")


def pos_columns(obj: str) -> list[str]:
    """world.parquet columns of a movable object's body position."""
    return [f"pos_{obj}_{a}" for a in "xyz"]


def term_column(i: int, field: str) -> str:
    """world.parquet column of goal term ``i``'s field (:data:`TERM_FIELDS`)."""
    return f"g{int(i)}_{field}"


def world_columns(spec: Mapping) -> list[str]:
    """Every world.parquet column (besides ``row``) that a world ``spec`` (``{"objects",
    "targets", "terms"}``, the manifest's ``world``) implies, in file order."""
    cols = list(WORLD_BASE)
    for o in spec.get("objects", []):
        cols += pos_columns(o)
    for term in spec.get("terms", []):
        cols += [term_column(term["i"], f) for f in TERM_FIELDS]
    return cols


def world_schema(spec: Mapping) -> pa.Schema:
    fields = [pa.field("row", pa.int64())]
    for c in world_columns(spec):
        typ = pa.string() if c in ("grasp", "touch") else pa.bool_() if c.endswith("_sat") else pa.float32()
        fields.append(pa.field(c, typ))
    return pa.schema(fields)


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


class TraceError(ValueError):
    """A shard is missing, incomplete, or does not match its manifest."""


def shard_dir(root: str | Path, policy: str, shift: str, task: int, seed: int) -> Path:
    return Path(root) / str(policy) / str(shift) / f"task{int(task)}" / f"seed{int(seed)}"


def layer_file(layer: int) -> str:
    return f"activations/L{int(layer):02d}.npy"


def episode_id(policy: str, shift: str, task: int, seed: int, reset: int) -> str:
    """Study-wide unique episode id."""
    return f"{policy}/{shift}/t{int(task)}/s{int(seed)}/r{int(reset):02d}"


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            b = fh.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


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
    """A shard read back. ``activations(layer)`` is a memory map of shape (rows, d)."""

    path: Path
    manifest: dict
    episodes: pd.DataFrame
    steps: pd.DataFrame
    _cache: dict = field(default_factory=dict, repr=False)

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

    def frames(self, rows, scene: bool = False) -> list[np.ndarray]:
        """The policy's input images (S, S, 3) uint8 of shard rows ``rows`` (checksum-verified);
        ``scene=True``: the rendered scene before the shift (the input image itself where the
        shift left it unchanged)."""
        if not self.has_frames:
            raise TraceError(f"trace: {self.path} stores no frames (it was collected with capture.frames false)")
        if "_frames" not in self._cache:
            self.verify([FRAMES_FILE])
            tab = pq.read_table(self.path / FRAMES_FILE)
            self._cache["_frames"] = tab.column("jpeg").to_pylist()
            self._cache["_scene"] = tab.column("scene").to_pylist()
        data, before = self._cache["_frames"], self._cache["_scene"]
        return [decode_frame(before[int(r)] if scene and before[int(r)] is not None else data[int(r)]) for r in rows]

    @property
    def world_spec(self) -> dict:
        """The manifest's world spec: ``objects`` (movable, in order), ``targets`` (what the goal
        places) and ``terms`` (one per goal predicate: ``i``, ``pred``, ``kind``, ``object``,
        ``unit``, ...)."""
        return dict(self.manifest["world"])

    def world(self) -> pd.DataFrame:
        """world.parquet (checksum-verified): one row per step row, in row order."""
        if "_world" not in self._cache:
            self.verify([WORLD_FILE])
            w = pq.read_table(self.path / WORLD_FILE).to_pandas()
            missing = [c for c in ["row"] + world_columns(self.world_spec) if c not in w.columns]
            if missing:
                raise TraceError(f"trace: {self.path}/{WORLD_FILE} misses the world columns {missing} "
                                 f"that its manifest's world spec names")
            if len(w) != self.n_rows or not np.array_equal(w["row"].to_numpy(), np.arange(len(w))):
                raise TraceError(f"trace: {self.path}/{WORLD_FILE} has {len(w)} rows, the steps have {self.n_rows}")
            self._cache["_world"] = w
        return self._cache["_world"]

    def verify(self, files: Iterable[str] | None = None) -> None:
        """Check the sha256 of ``files`` (default: all) against the manifest."""
        recorded = self.manifest.get("files", {})
        for rel in (files if files is not None else recorded):
            if rel not in recorded:
                raise TraceError(f"trace: {self.path}: {rel} is not in the manifest")
            got = sha256_file(self.path / rel)
            if got != recorded[rel]:
                raise TraceError(f"trace: {self.path / rel} does not match its manifest checksum")


def open_layer(path: Path, n_rows: int, d: int, mmap: bool = True) -> np.ndarray:
    """The activation file ``path`` (memory-mapped by default), refused with a one-line
    :class:`TraceError` naming it when it cannot be read as an array or its shape is not the
    manifest's (n_rows, d)."""
    try:
        arr = np.load(path, mmap_mode="r" if mmap else None)
    except (ValueError, OSError, EOFError) as err:
        raise TraceError(f"trace: {path} cannot be read as an activation array ({err})") from None
    if arr.ndim != 2 or arr.shape != (int(n_rows), int(d)):
        raise TraceError(f"trace: {path} has shape {tuple(arr.shape)}, its manifest says ({n_rows}, {d})")
    return arr


def check_tables(path: Path, manifest: Mapping, episodes: pd.DataFrame, steps: pd.DataFrame) -> None:
    """Refuse (one-line :class:`TraceError` naming the shard and the episode or row) a step table
    whose rows are not ``0..n_rows-1`` of the activations, episodes whose steps are not
    ``t = 0..n_steps-1``, or a repeated episode id."""
    n = int(manifest.get("n_rows", len(steps)))
    if len(steps) != n or not np.array_equal(steps["row"].to_numpy(), np.arange(len(steps))):
        raise TraceError(f"trace: {path}/steps.parquet has {len(steps)} rows numbered "
                         f"{steps['row'].min() if len(steps) else '-'}..{steps['row'].max() if len(steps) else '-'}, "
                         f"the activations have {n} rows (0..{n - 1})")
    dup = episodes["episode_id"].duplicated()
    if dup.any():
        raise TraceError(f"trace: {path}/episodes.parquet lists episode {episodes['episode_id'][dup].iloc[0]!r} twice")
    counts = steps.groupby("episode_id", sort=False)["t"].agg(["size", "min", "max"])
    for e in episodes.itertuples():
        c = counts.loc[e.episode_id] if e.episode_id in counts.index else None
        if c is None or int(c["size"]) != int(e.n_steps) or int(c["min"]) != 0 or int(c["max"]) != int(e.n_steps) - 1:
            raise TraceError(f"trace: {path}: episode {e.episode_id!r} has n_steps = {e.n_steps} but its steps "
                             f"are not t = 0..{int(e.n_steps) - 1} in steps.parquet")


def _refuse_old(path: Path, manifest: Mapping) -> None:
    """A one-line :class:`TraceError` for a shard of another trace version, naming what it
    lacks (a version-2 shard has no world state, so the label stage cannot detect its failures)."""
    v = manifest.get("trace_version")
    if v == TRACE_VERSION:
        return
    if v == 2:
        raise TraceError(f"trace: {path} is a trace_version 2 shard: it has no {WORLD_FILE} (the world columns "
                         f"{', '.join(WORLD_BASE)}, pos_<object>_x/y/z, g<i>_sat/dist/reach that the label stage's "
                         f"detectors read; failure times were fixed in the rollout then); this code reads "
                         f"version {TRACE_VERSION}: rerun its rollout (remove the shard)")
    raise TraceError(f"trace: {path} has trace_version {v}, this code reads {TRACE_VERSION}: rerun its rollout "
                     f"(remove the shard)")


def read_shard(path: str | Path, verify: bool | Iterable[str] = True) -> Shard:
    """Read a shard. ``verify=True`` checks every file's checksum; a list checks those files.
    The tables are always checked for consistency (:func:`check_tables`)."""
    path = Path(path)
    mpath = path / "manifest.json"
    if not mpath.is_file():
        raise TraceError(f"trace: {path} is not a complete shard (no manifest.json)")
    with open(mpath) as fh:
        manifest = json.load(fh)
    _refuse_old(path, manifest)
    shard = Shard(path, manifest, pd.DataFrame(), pd.DataFrame())
    if verify is True:
        shard.verify()
    elif verify:
        shard.verify(list(verify))
    shard.episodes = pq.read_table(path / "episodes.parquet").to_pandas()
    shard.steps = pq.read_table(path / "steps.parquet").to_pandas()
    check_tables(path, manifest, shard.episodes, shard.steps)
    return shard
