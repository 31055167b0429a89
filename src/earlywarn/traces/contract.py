"""The trace contract, declared once: every file of a shard, its columns, their types, the values
they may hold and when they may be null, and the rules that tie the files together.

Two kinds of shard follow it (the manifest's ``trace_kind``):

- ``rollout`` (no ``trace_kind``): the rollout stage's shards (:func:`earlywarn.traces.shard.write_shard`):
  ``episodes``, ``steps``, ``world``, ``activations/L{layer:02d}.npy``, optional ``frames``;
- ``imported``: released rollouts of other policies, brought in by an importer: ``episodes`` (with
  the source's failure times), ``steps`` (``episode_id``, ``t``, ``row`` and one ``feat_<name>``
  per step feature), optional activations; no world state, no frames.

:data:`FILES` is the declaration; everything else is derived from it: the schemas the writer uses
(:mod:`earlywarn.traces.shard`), the checks below, and the column tables of
``docs/trace_contract.md`` (:func:`markdown`; ``python -m earlywarn.traces.contract --write
docs/trace_contract.md`` regenerates them, a test compares them).

The checks are vectorised (pyarrow/numpy over whole columns). Each problem is one line naming
the shard, the file, the column and the first bad row with its episode and step::

    trace: results/rollouts/minivla/occlusion/task0/seed7/world.parquet row 12 (episode 'minivla/occlusion/t0/s7/r00', t = 12) column eef_z is NaN (the contract: finite float32, m, in [-0.5, 3] (the workspace), never null)

:func:`check_shard` checks every file of a shard, content included (``earlywarn audit --shards``
and importers call it; :func:`shard_problems` lists every problem). The readers check what they
read, when they read it: :func:`earlywarn.traces.shard.read_shard` the manifest, ``episodes`` and
``steps``; ``Shard.world()`` and ``Shard.frames()`` their file (rows included); :func:`open_layer`
an activation file's shape and dtype, and :class:`earlywarn.traces.traceset.TraceSet` its values
for NaN/inf as it streams them.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

#: 2: steps record the robot state and shards may store frames.parquet; 3: world.parquet (the
#: detectors' world state) and no failure times in a rollout shard
TRACE_VERSION = 3
ROLLOUT, IMPORTED = "rollout", "imported"
KINDS = (ROLLOUT, IMPORTED)
BOTH = KINDS
ACTION_DIM = 7

EPISODES, STEPS, WORLD, FRAMES, MANIFEST = ("episodes.parquet", "steps.parquet", "world.parquet",
                                            "frames.parquet", "manifest.json")
ACTIVATIONS = "activations/L{layer:02d}.npy"

# -- physical bounds (generous: they catch garbage, a unit error or a corrupted float, not physics) -
#: LIBERO's world frame (m): the floor is z = 0; in the quick study's real shards (task 4) the end
#: effector stays within x -0.14..0.17, y -0.60..0.46, z 0.45..0.70 (benchmarks/results/trace_checks.md).
#: The end effector's box holds the Panda's reach (0.855 m from its base) with metres of margin.
WORKSPACE = {"x": (-3.0, 3.0), "y": (-3.0, 3.0), "z": (-0.5, 3.0)}
#: An object's body is wherever the simulation puts it, which is not always near the table: a
#: contact instability can throw one far (in the decisive study's first shards a task-0 butter was
#: launched 20 m up and landed 15 m away, minivla/occlusion/t0/s21/r3137 from t = 264, a real
#: trace that the workspace box above refused). The objects' box only rules out garbage.
OBJECT_BOX = {"x": (-100.0, 100.0), "y": (-100.0, 100.0), "z": (-100.0, 100.0)}
#: |finger joint| (m): each Panda finger slides 0 .. 0.04 m (robot0_gripper_qpos: + for the left
#: finger, - for the right), with margin for MuJoCo's soft joint limits
FINGER_LIMIT = 0.05
#: | |q| - 1 | of robosuite's end-effector quaternion (unit norm, stored as float32)
QUAT_TOL = 0.01
#: a goal term's distance left and the hand's reach (m, or rad for a hinge: at most 2π): at most
#: the objects' box's diagonal (an object thrown far away keeps a finite distance to its goal)
DIST_MAX = 350.0


class TraceError(ValueError):
    """A shard is missing, incomplete, or does not match its manifest or the trace contract."""


def layer_file(layer: int) -> str:
    return ACTIVATIONS.format(layer=int(layer))


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            b = fh.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# the declaration
# ---------------------------------------------------------------------------------------------
TYPES = {"string": pa.string(), "float32": pa.float32(), "float64": pa.float64(), "int32": pa.int32(),
         "int64": pa.int64(), "bool": pa.bool_(), "binary": pa.binary(), "null": pa.null()}
FLOATS = ("float32", "float64")
INTS = ("int32", "int64")


@dataclass(frozen=True)
class Column:
    """One column (or, with ``family``, one column per object / goal term / feature of the
    manifest: ``name`` holds ``{}`` where the object, term index or feature name goes).

    types : the arrow types it may have; the first is the one the writers write.
    null : when a null is allowed (``null_doc`` says it in words): ``""`` never, ``"always"``,
        ``"rule"`` (a rule of the file's :data:`RULES` says where: abort_t, planted_tau,
        failure_t, failure_kind), or a key of :data:`NULL_RULES` (the rows where a null or NaN
        is allowed: ``"abort"``, the abort step). An inf is never allowed.
    lo, hi : the allowed range (inclusive) of a number, ``why`` says where it comes from.
    values : a named rule on the values, checked by :func:`_values_problem`: ``nonempty``,
        ``policy`` (= the manifest's), ``shift`` / ``strength`` (``clean`` / 0.0 when imported),
        ``objects`` (comma-separated names of the world spec's objects), ``jpeg`` (JPEG markers).
    """

    name: str
    types: tuple
    doc: str
    kinds: tuple = (ROLLOUT,)
    required: bool = True
    family: str = ""
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    why: str = ""
    null: str = ""
    null_doc: str = ""
    unique: bool = False
    integral: bool = False
    values: str = ""

    @property
    def arrow(self) -> pa.DataType:
        return TYPES[self.types[0]]

    def describe(self) -> str:
        """What the contract says of it, for messages."""
        parts = [("finite " if self.types[0] in FLOATS else "") + " or ".join(self.types)]
        if self.unit:
            parts.append(self.unit)
        if self.lo is not None or self.hi is not None:
            parts.append(f"in [{_num(self.lo)}, {_num(self.hi, 'inf')}]" + (f" ({self.why})" if self.why else ""))
        parts.append("never null" if not self.null else "null " + (self.null_doc or self.null))
        return ", ".join(parts)


def _num(v, none: str = "-inf") -> str:
    return none if v is None else f"{v:g}"


@dataclass(frozen=True)
class File:
    name: str
    doc: str
    columns: tuple = ()
    kinds: tuple = BOTH
    present: str = "always"


@dataclass(frozen=True)
class Rule:
    """A check across columns or files (its ``doc`` is the contract's sentence)."""

    file: str
    name: str
    doc: str
    kinds: tuple = BOTH


def _pos(name: str, axis: str, what: str, family: str = "", required: bool = True) -> Column:
    """A position column: the end effector's in :data:`WORKSPACE`, an object's (``family``
    "objects") in :data:`OBJECT_BOX`."""
    box, why = (OBJECT_BOX, "the objects' box") if family == "objects" else (WORKSPACE, "the workspace")
    lo, hi = box[axis]
    return Column(name, ("float32",), f"{what} position {axis}", family=family, required=required, unit="m",
                  lo=lo, hi=hi, why=why)


_EID_DOC = "the study-wide episode id (`{policy}/{shift}/t{task}/s{seed}/r{reset:02d}` for a rollout)"

EPISODE_COLUMNS = (
    Column("episode_id", ("string",), _EID_DOC, BOTH, unique=True, values="nonempty"),
    Column("policy", ("string",), "the policy id (the manifest's `policy`)", BOTH, values="policy"),
    Column("shift", ("string",), "the visual shift (`clean` for an imported shard)", BOTH, values="shift"),
    Column("strength", ("float64",), "the shift's strength (0.0 for an imported shard)", BOTH, lo=0.0, hi=1.0,
           why="config shift.strength", values="strength"),
    Column("task_id", ("int32",), "the LIBERO-10 task", BOTH, lo=0),
    Column("instruction", ("string",), "the task's language instruction", BOTH),
    Column("seed", ("int64",), "the collection's seed", BOTH),
    Column("reset_id", ("int32",), "a benchmark init state or a placement seed (imported: the episode's index "
           "in its source task)", BOTH, lo=0),
    Column("success", ("bool",), "LIBERO's success rule (imported: the source's)", BOTH),
    Column("n_steps", ("int32",), "control steps recorded (rows of steps.parquet)", BOTH, lo=1),
    Column("failure_t", ("int32",), "the source's failure time (step)", (IMPORTED,), lo=0, null="rule",
           null_doc="for every success, and for a failure when the source gives no failure time "
                    "(all, when the manifest's failure_times is false)"),
    Column("failure_kind", ("string",), "the source's failure kind", (IMPORTED,), null="rule",
           null_doc="for every success; may be null for a failure"),
    Column("source_episode", ("string",), "the episode's id in the source", (IMPORTED,), values="nonempty"),
    Column("aborted", ("bool",), "runs with an online monitor: the `abort` response ended the episode",
           required=False),
    Column("abort_t", ("int64", "int32", "float64", "null"), "runs with an online monitor: the step the abort "
           "ended the episode at (= n_steps - 1)", required=False, lo=0, integral=True, null="rule",
           null_doc="exactly where aborted is false"),
    Column("planted_tau", ("int64", "int32"), "synthetic shards only: the planted failure onset", required=False,
           lo=0, null="rule", null_doc="exactly for the successes"),
)

ACTION_COLS = [f"action_{i}" for i in range(ACTION_DIM)]
EXECUTED_COLS = [f"executed_{i}" for i in range(ACTION_DIM)]
#: the robot state the policy saw at each step (observation before its action): end-effector
#: position (m), orientation quaternion (x, y, z, w; robosuite's robot0_eef_quat) and the two
#: finger joints (m) -- what the observation-only baselines read
ROBOT_STATE_COLS = ["eef_x", "eef_y", "eef_z", "eef_qx", "eef_qy", "eef_qz", "eef_qw", "finger_0", "finger_1"]
QUAT_COLS = ROBOT_STATE_COLS[3:7]

STEP_COLUMNS = (
    Column("episode_id", ("string",), "the episode (a row of episodes.parquet)", BOTH),
    Column("t", ("int32",), "the step, 0..n_steps-1 within the episode", BOTH, lo=0),
    Column("row", ("int64",), "0..n-1 in order: the row of the activation arrays", BOTH, lo=0),
    *(Column(c, ("float32",), f"the policy's action, dimension {i}") for i, c in enumerate(ACTION_COLS)),
    *(Column(c, ("float32",), f"what reached env.step, dimension {i} (the action, unless an online warning "
             f"response changed it)", null="abort", null_doc="only at the abort step (nothing executed)")
      for i, c in enumerate(EXECUTED_COLS)),
    Column("reward", ("float32",), "LIBERO's reward"),
    Column("done", ("bool",), "the success rule held after this step (true only at an episode's last step)"),
    Column("disagreement", ("float32",), "the action disagreement (variance over noisy input copies)",
           required=False, lo=0.0),
    Column("warning_active", ("bool",), "runs with an online monitor: a warning is active", required=False),
    *(_pos(f"eef_{a}", a, "the robot state: end-effector", required=False) for a in "xyz"),
    *(Column(c, ("float32",), f"end-effector quaternion {c[-1]} (robot0_eef_quat)", required=False, lo=-1.0,
             hi=1.0, why="unit quaternion") for c in QUAT_COLS),
    *(Column(f"finger_{i}", ("float32",), f"finger joint {i} (robot0_gripper_qpos)", required=False, unit="m",
             lo=-FINGER_LIMIT, hi=FINGER_LIMIT, why="the Panda's finger travel 0.04 m") for i in range(2)),
    Column("warning_onset", ("bool",), "runs with an online monitor: the step a warning started", required=False),
    Column("warning_score", ("float32",), "runs with an online monitor: the monitor's score", required=False),
    Column("feat_{}", ("float32",), "one per step feature the manifest's `features` names", (IMPORTED,),
           family="features"),
)

#: world.parquet's fixed columns: end effector (m), mean |finger joint| (m), the movable objects
#: touched by both finger pads (``grasp``) and by either (``touch``), comma-separated in object order
WORLD_BASE = ["eef_x", "eef_y", "eef_z", "finger", "grasp", "touch"]
#: per goal term i (the manifest's ``world.terms``): LIBERO's own predicate check, the continuous
#: distance left to satisfy it (m, or rad for a hinge) and the hand's distance to what it must move (m)
TERM_FIELDS = ("sat", "dist", "reach")

WORLD_COLUMNS = (
    Column("row", ("int64",), "the step row (0..n-1, as steps.parquet)", lo=0),
    *(_pos(f"eef_{a}", a, "end-effector") for a in "xyz"),
    Column("finger", ("float32",), "mean |finger joint|", unit="m", lo=0.0, hi=FINGER_LIMIT,
           why="the Panda's finger travel"),
    Column("grasp", ("string",), "movable objects both finger pads touch, comma-separated in object order",
           values="objects"),
    Column("touch", ("string",), "movable objects either pad touches, comma-separated", values="objects"),
    *(_pos(f"pos_{{}}_{a}", a, "the object's body", "objects") for a in "xyz"),
    Column("g{}_sat", ("bool",), "goal term i: LIBERO's own check of its predicate", family="terms"),
    Column("g{}_dist", ("float32",), "goal term i: the distance left to satisfy it (0 once satisfied)",
           family="terms", unit="m or rad", lo=0.0, hi=DIST_MAX, why="a distance"),
    Column("g{}_reach", ("float32",), "goal term i: the end effector to what must move", family="terms",
           unit="m", lo=0.0, hi=DIST_MAX, why="a distance"),
)

FRAME_COLUMNS = (
    Column("row", ("int64",), "the step row (0..n-1)", lo=0),
    Column("jpeg", ("binary",), "the policy's input image (after the shift), JPEG", values="jpeg"),
    Column("scene", ("binary",), "the same image before the shift, JPEG", null="always",
           null_doc="where the shift left the image unchanged (clean)", values="jpeg"),
)

FILES = {
    EPISODES: File(EPISODES, "one row per episode", EPISODE_COLUMNS),
    STEPS: File(STEPS, "one row per control step after the warm-up", STEP_COLUMNS),
    WORLD: File(WORLD, "the privileged world state after each step's action (the abort step: the state the "
                "episode stopped in), one row per step row (columns from the manifest's world spec)",
                WORLD_COLUMNS, (ROLLOUT,)),
    FRAMES: File(FRAMES, "the policy's input image of every row", FRAME_COLUMNS, (ROLLOUT,),
                 present="manifest frames: true"),
    ACTIVATIONS: File(ACTIVATIONS, "float16 (n_rows, d), finite, row order of steps.parquet, one file per "
                      "manifest layer, read with `np.load(..., mmap_mode=\"r\")`", (), BOTH,
                      present="one per manifest layer"),
}

RULES = (
    Rule(EPISODES, "count", "as many rows as the manifest's `n_episodes`"),
    Rule(EPISODES, "abort", "`abort_t` is null exactly where `aborted` is false, else n_steps - 1",
         (ROLLOUT,)),
    Rule(EPISODES, "planted", "`planted_tau` is null exactly for the successes, else < n_steps", (ROLLOUT,)),
    Rule(EPISODES, "failure", "`failure_t` and `failure_kind` are null for every success; `failure_t` < "
         "n_steps; every `failure_t` is null when the manifest's `failure_times` is false", (IMPORTED,)),
    Rule(STEPS, "rows", "`row` is 0..n_rows-1 in order (n_rows: the manifest's, the activations' rows)"),
    Rule(STEPS, "episodes", "the steps of each episode of episodes.parquet are contiguous, in its order, "
         "with t = 0..n_steps-1; no step of an unlisted episode"),
    Rule(STEPS, "done", "`done` is true only at an episode's last step", (ROLLOUT,)),
    Rule(STEPS, "quaternion", f"`eef_qx..eef_qw` has unit norm (within {QUAT_TOL})", (ROLLOUT,)),
    Rule(STEPS, "features", "a `feat_<name>` column for every name of the manifest's `features` and no "
         "other", (IMPORTED,)),
    Rule(WORLD, "rows", "one row per step row: `row` is 0..n_rows-1 in order", (ROLLOUT,)),
    Rule(WORLD, "spec", "every column the manifest's world spec names (`pos_<object>_x/y/z` per object, "
         "`g<i>_sat/dist/reach` per goal term)", (ROLLOUT,)),
    Rule(WORLD, "sat", "`g<i>_dist` is 0 where `g<i>_sat` holds", (ROLLOUT,)),
    Rule(FRAMES, "rows", "one row per step row: `row` is 0..n_rows-1 in order", (ROLLOUT,)),
    Rule(ACTIVATIONS, "shape", "shape (n_rows, d) of the manifest, dtype float16, every value finite"),
)

#: manifest.json keys the contract checks: (key, kinds, python type(s), doc)
MANIFEST_KEYS = (
    ("trace_version", BOTH, int, f"{TRACE_VERSION}"),
    ("trace_kind", (IMPORTED,), str, "`imported` (absent: a rollout shard)"),
    ("layers", BOTH, list, "recorded layers, distinct ints >= 0 ([] if none)"),
    ("d", BOTH, int, "activation width (0 if no layers)"),
    ("site", BOTH, str, "where the activations were read"),
    ("n_episodes", BOTH, int, "rows of episodes.parquet"),
    ("n_rows", BOTH, int, "rows of steps.parquet and of every activation file"),
    ("frames", BOTH, bool, "whether frames.parquet is stored (absent: false; false for an imported shard)"),
    ("files", BOTH, dict, "sha256 of every file of the shard"),
    ("world", (ROLLOUT,), dict, "the world spec: `objects`, `targets`, `terms` (one per goal predicate: `i`, ...)"),
    ("features", (IMPORTED,), list, "the step features' names (`feat_<name>` columns)"),
    ("failure_times", (IMPORTED,), bool, "whether the source gives failure times"),
    ("source", (IMPORTED,), dict, "the source: `format`, `path`, `files` ({name: sha256})"),
)


#: manifest keys that may be absent
OPTIONAL_MANIFEST_KEYS = {"frames"}


def kind_of(manifest: Mapping) -> str:
    return str(manifest.get("trace_kind") or ROLLOUT)


def columns(file: str, manifest: Mapping, kind: str | None = None) -> list[tuple[str, Column]]:
    """(column name, declaration) of every column the contract names for ``file`` of a shard with
    this manifest, in file order (families expanded: objects and goal terms from the manifest's
    ``world``, features from its ``features``)."""
    kind = kind or kind_of(manifest)
    spec = manifest.get("world") or {}
    out, fams = [], {}
    for c in FILES[file].columns:
        if kind not in c.kinds:
            continue
        if not c.family:
            out.append((c.name, c))
        else:
            fams.setdefault(c.family, []).append(c)
    for fam, cols in fams.items():
        if fam == "objects":
            keys = [str(o) for o in spec.get("objects", [])]
        elif fam == "terms":
            keys = [str(int(t["i"])) for t in spec.get("terms", [])]
        else:
            keys = [str(f) for f in manifest.get("features", [])]
        for k in keys:
            for c in cols:
                out.append((c.name.format(k), c))
    return out


def world_columns(spec: Mapping) -> list[str]:
    """Every world.parquet column (besides ``row``) that a world ``spec`` (``{"objects",
    "targets", "terms"}``, the manifest's ``world``) implies, in file order."""
    return [n for n, _ in columns(WORLD, {"world": spec}, ROLLOUT) if n != "row"]


def schema(file: str, manifest: Mapping | None = None, kind: str = ROLLOUT, required: bool = True) -> pa.Schema:
    """The arrow schema of ``file``'s columns (the required ones, or all with ``required=False``)."""
    return pa.schema([pa.field(n, c.arrow) for n, c in columns(file, manifest or {}, kind)
                      if c.required or not required])


# ---------------------------------------------------------------------------------------------
# messages
# ---------------------------------------------------------------------------------------------
class Where:
    """Names a row of a shard's file in a message: the episode and step of a step row (from the
    shard's steps), the episode of an episodes row."""

    def __init__(self, shard: str | Path, steps=None, episodes=None):
        self.shard = Path(shard)
        self.steps, self.episodes = steps, episodes

    def file(self, file: str) -> str:
        return f"trace: {self.shard}/{file}"

    @staticmethod
    def _get(table, col: str, r: int):
        try:
            if hasattr(table, "column_names"):
                if col not in table.column_names or r >= table.num_rows:
                    return None
                return table.column(col)[int(r)].as_py()
            if table is None or col not in table.columns or r >= len(table):
                return None
            return table[col].iloc[int(r)]
        except (IndexError, KeyError, ValueError, TypeError):
            return None

    def context(self, file: str, r: int) -> str:
        if file == EPISODES:
            e = self._get(self.episodes, "episode_id", r)
            return f"episode {e!r}" if e is not None else ""
        e, t = self._get(self.steps, "episode_id", r), self._get(self.steps, "t", r)
        if e is None:
            return ""
        return f"episode {e!r}" + (f", t = {int(t)}" if t is not None and t == t else "")

    def row(self, file: str, r: int) -> str:
        ctx = self.context(file, r)
        return f"{self.file(file)} row {int(r)}" + (f" ({ctx})" if ctx else "")


def activation_nonfinite(shard: Path, layer: int, row: int, col: int, episode, t) -> str:
    """The one line of a NaN/inf activation value (the first of its row at ``col``)."""
    ep = f", episode {episode!r}, t = {int(t)}" if episode is not None else ""
    return (f"trace: {Path(shard) / layer_file(layer)} row {int(row)} (layer {int(layer)}{ep}) holds NaN or inf "
            f"(column {int(col)}; the contract: every value finite)")


# ---------------------------------------------------------------------------------------------
# column checks
# ---------------------------------------------------------------------------------------------
def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


def _null_mask(arr: pa.ChunkedArray) -> np.ndarray | None:
    if arr.null_count == 0:
        return None
    return np.asarray(arr.is_null().to_numpy(zero_copy_only=False), bool)


_TYPE_NAMES = {str(v): k for k, v in TYPES.items()}


def _type_name(t: pa.DataType) -> str:
    s = str(t)
    return _TYPE_NAMES.get(s, s)


def _abort_rows(tables: Mapping) -> np.ndarray | None:
    """Step rows at the abort step of an aborted episode (where ``executed_*`` may be null)."""
    ep, st = tables.get("episodes"), tables.get("steps")
    if ep is None or st is None or "abort_t" not in ep.column_names or "aborted" not in ep.column_names:
        return None
    ab = np.asarray(ep.column("aborted").fill_null(False).to_numpy(zero_copy_only=False), bool)
    if not ab.any():
        return None
    ids = pc.index_in(st.column("episode_id"), value_set=ep.column("episode_id").combine_chunks())
    code = np.asarray(ids.fill_null(-1).to_numpy(zero_copy_only=False), np.int64)
    at = np.asarray(pc.cast(ep.column("abort_t"), pa.float64()).fill_null(-1).to_numpy(zero_copy_only=False))
    t = np.asarray(st.column("t").to_numpy(zero_copy_only=False), np.float64)
    ok = code >= 0
    out = np.zeros(len(t), bool)
    out[ok] = ab[code[ok]] & (t[ok] == at[code[ok]])
    return out


#: where a column with ``null = <rule>`` may be null at the column level (the rest: episode rules)
NULL_RULES: dict[str, Callable] = {"abort": _abort_rows}


def _distinct_ok(rule: str, distinct: list, manifest: Mapping, kind: str) -> bool:
    """Whether a column's distinct values all satisfy its value rule."""
    if rule == "nonempty":
        return "" not in distinct
    if rule == "policy":
        return manifest.get("policy") in (None, "") or all(x == str(manifest["policy"]) for x in distinct)
    if rule in ("shift", "strength"):
        return kind != IMPORTED or all(x == ("clean" if rule == "shift" else 0.0) for x in distinct)
    if rule == "objects":
        objects = {str(o) for o in (manifest.get("world") or {}).get("objects", [])} | {""}
        return all(part in objects for x in distinct for part in x.split(","))
    return False


def _values_problem(where: Where, file: str, name: str, col: Column, arr: pa.ChunkedArray, nulls,
                    manifest: Mapping, kind: str) -> str | None:
    """The first row breaking the column's value rule, or None."""
    v = col.values
    if v in ("shift", "strength") and kind != IMPORTED:
        return None
    if v in ("nonempty", "policy", "shift", "strength", "objects") and len(arr):
        # the few distinct values decide (in Python); only a bad one is looked for row by row
        if _distinct_ok(v, pc.unique(arr).drop_null().to_pylist(), manifest, kind):
            return None
    if v == "nonempty":
        bad = np.asarray(pc.equal(pc.utf8_length(arr), 0).fill_null(False).to_numpy(zero_copy_only=False), bool)
        r = _first(bad)
        if r is not None:
            return f"{where.row(file, r)} column {name} is empty (the contract: a non-empty string)"
    elif v == "policy" and manifest.get("policy") not in (None, ""):
        want = str(manifest["policy"])
        bad = np.asarray(pc.not_equal(arr, want).fill_null(False).to_numpy(zero_copy_only=False), bool)
        r = _first(bad)
        if r is not None:
            return (f"{where.row(file, r)} column {name} is {arr[r].as_py()!r}, the manifest's policy is {want!r}")
    elif v in ("shift", "strength") and kind == IMPORTED:
        want = "clean" if v == "shift" else 0.0
        bad = np.asarray(pc.not_equal(arr, pa.scalar(want, arr.type)).fill_null(False)
                         .to_numpy(zero_copy_only=False), bool)
        r = _first(bad)
        if r is not None:
            return f"{where.row(file, r)} column {name} is {arr[r].as_py()!r}, an imported shard's is {want!r}"
    elif v == "objects":
        objects = [str(o) for o in (manifest.get("world") or {}).get("objects", [])]
        parts = pc.split_pattern(arr.combine_chunks(), ",")
        flat = pc.list_flatten(parts)
        ok = pc.or_(pc.equal(flat, ""), pc.is_in(flat, value_set=pa.array(objects, pa.string())))
        bad = np.asarray(pc.invert(ok).fill_null(True).to_numpy(zero_copy_only=False), bool)
        i = _first(bad)
        if i is not None:
            r = int(pc.list_parent_indices(parts)[i].as_py())
            return (f"{where.row(file, r)} column {name} names {flat[i].as_py()!r}, not a movable object of the "
                    f"manifest's world spec ({', '.join(objects)})")
    elif v == "jpeg":
        a = arr.combine_chunks()
        if isinstance(a, pa.ChunkedArray) or len(a) == 0:
            return None
        off = np.frombuffer(a.buffers()[1], np.int32, len(a) + 1, a.offset * 4)
        data = np.frombuffer(a.buffers()[2], np.uint8) if a.buffers()[2] is not None else np.zeros(0, np.uint8)
        start, stop = off[:-1], off[1:]
        valid = np.ones(len(a), bool) if nulls is None else ~nulls
        size = stop - start
        bad = valid & (size < 4)
        ok = valid & ~bad
        s, e = start[ok], stop[ok]
        good = np.zeros(len(a), bool)
        good[ok] = (data[s] == 0xFF) & (data[s + 1] == 0xD8) & (data[e - 2] == 0xFF) & (data[e - 1] == 0xD9)
        r = _first(valid & ~good)
        if r is not None:
            return (f"{where.row(file, r)} column {name} is not a JPEG ({int(size[r])} bytes without the FFD8 "
                    f"start and FFD9 end markers)")
    return None


def column_problem(where: Where, file: str, name: str, col: Column, arr: pa.ChunkedArray, manifest: Mapping,
                   tables: Mapping, kind: str) -> str | None:
    """The first problem of one column (type, null, NaN/inf, range, uniqueness, values), or None."""
    tname = _type_name(arr.type)
    if tname not in col.types:
        return f"{where.file(file)} column {name} is {tname}, the contract says {' or '.join(col.types)}"
    if tname == "null":
        return None
    nulls = _null_mask(arr)

    def allowed(bad: np.ndarray, missing: np.ndarray | None) -> np.ndarray:
        """``bad`` less the rows where the contract allows the value to be missing (``missing``:
        null, or for a rule of :data:`NULL_RULES` also NaN; never inf)."""
        if not bad.any() or not col.null or missing is None:
            return bad
        if col.null in ("always", "rule"):
            return bad & ~missing
        ok = NULL_RULES[col.null](tables)
        return bad if ok is None else bad & ~(missing & ok)

    x = None
    if tname in FLOATS:
        x = np.asarray(arr.to_numpy(), np.float64 if tname == "float64" else np.float32)
        r = _first(allowed(~np.isfinite(x), nulls if col.null in ("always", "rule") else np.isnan(x)))
        if r is not None:
            what = ("null" if nulls is not None and nulls[r] else "NaN" if np.isnan(x[r])
                    else "inf" if x[r] > 0 else "-inf")
            return f"{where.row(file, r)} column {name} is {what} (the contract: {col.describe()})"
    elif nulls is not None:
        r = _first(allowed(nulls, nulls))
        if r is not None:
            return f"{where.row(file, r)} column {name} is null (the contract: {col.describe()})"
    if x is None and nulls is None and not col.integral and (col.lo is not None or col.hi is not None) and len(arr):
        mm = pc.min_max(arr).as_py()            # an integer column: its extremes decide
        if (col.lo is None or mm["min"] >= col.lo) and (col.hi is None or mm["max"] <= col.hi):
            return _unique_values(where, file, name, col, arr, nulls, manifest, kind)
    if col.lo is not None or col.hi is not None or col.integral:
        if x is None:
            x = np.asarray(pc.cast(arr, pa.float64()).to_numpy(), np.float64)
        with np.errstate(invalid="ignore"):
            out = np.zeros(len(x), bool)
            if col.lo is not None:
                out |= x < col.lo
            if col.hi is not None:
                out |= x > col.hi
        r = _first(out)
        if r is not None:
            return (f"{where.row(file, r)} column {name} is {x[r]:.6g}, outside the contract's "
                    f"[{_num(col.lo)}, {_num(col.hi, 'inf')}]"
                    + (f" {col.unit}" if col.unit else "") + (f" ({col.why})" if col.why else ""))
        if col.integral:
            with np.errstate(invalid="ignore"):
                r = _first(np.isfinite(x) & (x != np.round(x)))
            if r is not None:
                return f"{where.row(file, r)} column {name} is {x[r]:.6g}, not a whole number (the contract: a step)"
    return _unique_values(where, file, name, col, arr, nulls, manifest, kind)


def _unique_values(where: Where, file: str, name: str, col: Column, arr: pa.ChunkedArray, nulls, manifest: Mapping,
                   kind: str) -> str | None:
    """The uniqueness and value rules of a column whose type, nulls and range passed."""
    if col.unique and len(pc.unique(arr)) < len(arr):
        codes = np.asarray(pc.dictionary_encode(arr.combine_chunks()).indices.to_numpy(zero_copy_only=False))
        _, first_idx, inv = np.unique(codes, return_index=True, return_inverse=True)
        r = _first(np.arange(len(codes)) != first_idx[inv])
        q = int(first_idx[inv[r]])
        return (f"{where.row(file, r)} column {name} lists {arr[r].as_py()!r} twice (first at row {q}; the "
                f"contract: unique)")
    if col.values:
        return _values_problem(where, file, name, col, arr, nulls, manifest, kind)
    return None


def _clean_floats(table: pa.Table, decl: list) -> set:
    """The declared float columns of ``table`` that pass every column check, found in one numpy
    pass over them all (columns of their declared type, no null, inside their range, finite: a
    NaN makes a column's min and max NaN, an inf one of them inf; no value rule); the others go
    through :func:`column_problem` one by one."""
    cols = {n: table.column(n) for n, _ in decl}
    cand = [(n, c) for n, c in decl if c.types[0] in FLOATS and not (c.values or c.unique or c.integral)
            and cols[n].null_count == 0 and cols[n].type == TYPES[c.types[0]]]
    if not cand or not table.num_rows:
        return {n for n, _ in cand}
    x = np.empty((len(cand), table.num_rows), np.float64 if any(c.types[0] == "float64" for _, c in cand)
                 else np.float32)                # one column per (contiguous) row: fast reductions
    for j, (n, _) in enumerate(cand):
        a = cols[n]
        x[j] = a.chunk(0).to_numpy() if a.num_chunks == 1 else a.to_numpy()
    lo = np.array([-np.inf if c.lo is None else c.lo for _, c in cand])
    hi = np.array([np.inf if c.hi is None else c.hi for _, c in cand])
    mn, mx = x.min(axis=1), x.max(axis=1)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(mn) & np.isfinite(mx) & (mn >= lo) & (mx <= hi)
    return {n for (n, _), good in zip(cand, ok) if good}


def table_problems(where: Where, file: str, table: pa.Table, manifest: Mapping, tables: Mapping | None = None,
                   kind: str | None = None) -> Iterator[str]:
    """Every problem of one parquet file's table: missing columns, then each column in file order
    (undeclared float columns: NaN/inf refused, null allowed), then the file's rules."""
    kind = kind or kind_of(manifest)
    tables = dict(tables or {})
    decl = columns(file, manifest, kind)
    names = set(table.column_names)
    missing = [n for n, c in decl if c.required and n not in names]
    if missing:
        if file == WORLD:
            yield (f"{where.file(file)} misses the world columns {missing} that its manifest's world spec names")
        else:
            yield f"{where.file(file)} misses the columns {missing} (the trace contract's, {kind} shard)"
    known = {n for n, _ in decl}
    bad_cols = set(missing)
    clean = _clean_floats(table, [(n, c) for n, c in decl if n in names])
    for n, c in decl:
        if n in names and n not in clean:
            p = column_problem(where, file, n, c, table.column(n), manifest, tables, kind)
            if p:
                bad_cols.add(n)
                yield p
    for n in table.column_names:
        if n not in known and _type_name(table.column(n).type) in FLOATS:
            x = table.column(n).to_numpy()
            bad = ~np.isfinite(x)
            nm = _null_mask(table.column(n))
            if nm is not None:
                bad &= ~nm
            r = _first(bad)
            if r is not None:
                yield (f"{where.row(file, r)} column {n} is {'NaN' if np.isnan(x[r]) else 'inf'} (a column the "
                       f"contract does not declare: null allowed, NaN/inf not)")
    yield from _rules(where, file, table, manifest, tables, kind, bad_cols)


# ---------------------------------------------------------------------------------------------
# rules across columns and files
# ---------------------------------------------------------------------------------------------
def _np(table: pa.Table, col: str, dtype=None) -> np.ndarray:
    a = np.asarray(table.column(col).to_numpy(zero_copy_only=False))
    return a.astype(dtype) if dtype is not None else a


def _rows_problem(where: Where, file: str, row: np.ndarray, n: int, against: str) -> str | None:
    """``row`` must be 0..n-1 in order: the first position where it is not, with the count when
    that differs too (``against``: what has ``n`` rows)."""
    m = min(len(row), n)
    r = _first(row[:m] != np.arange(m))
    count = "" if len(row) == n else f"has {len(row)} rows, {against} {n}"
    if r is None and not count:
        return None
    if r is None:
        ctx = where.context(file, m) if len(row) < n and file != STEPS else ""
        return (f"{where.file(file)} {count}: rows {m}..{max(len(row), n) - 1} are "
                f"{'missing' if len(row) < n else 'extra'}" + (f" (row {m}: {ctx})" if ctx else ""))
    return (f"{where.row(file, r)} column row is {int(row[r])}" + (f"; the file {count}" if count else "")
            + f" (the contract: rows 0..{n - 1} in order)")


def _rules(where: Where, file: str, table: pa.Table, manifest: Mapping, tables: Mapping, kind: str,
           bad_cols: set) -> Iterator[str]:
    names = set(table.column_names)

    def usable(*cols):
        return all(c in names and c not in bad_cols for c in cols)

    n_rows = int(manifest.get("n_rows", -1))
    if file == EPISODES:
        want = manifest.get("n_episodes")
        if want is not None and table.num_rows != int(want):
            msg = f"{where.file(file)} has {table.num_rows} rows, the manifest's n_episodes is {int(want)}"
            st = tables.get("steps")
            if st is not None and usable("episode_id") and "episode_id" in st.column_names:
                inn = pc.is_in(st.column("episode_id"), value_set=table.column("episode_id").combine_chunks())
                r = _first(~np.asarray(inn.to_numpy(zero_copy_only=False), bool))
                if r is not None:
                    msg += (f": it lacks episode {st.column('episode_id')[r].as_py()!r} (steps.parquet row {r})")
            yield msg
        if kind == ROLLOUT and usable("aborted", "abort_t", "n_steps"):
            ab = _np(table, "aborted", bool)
            atv = np.asarray(pc.cast(table.column("abort_t"), pa.float64()).to_numpy(), np.float64)
            null = np.isnan(atv)
            ns = _np(table, "n_steps", np.float64)
            bad = (ab & null) | (~ab & ~null) | (ab & ~null & (atv != ns - 1))
            r = _first(bad)
            if r is not None:
                yield (f"{where.row(file, r)} column abort_t is {'null' if null[r] else int(atv[r])} with aborted "
                       f"{bool(ab[r])} and n_steps {int(ns[r])} (the contract: null exactly where aborted is false, "
                       f"else n_steps - 1)")
        if kind == ROLLOUT and usable("planted_tau", "success", "n_steps"):
            tau = pc.cast(table.column("planted_tau"), pa.float64())
            null = np.asarray(tau.is_null().to_numpy(zero_copy_only=False), bool)
            tv = np.asarray(tau.fill_null(-1).to_numpy(zero_copy_only=False), np.float64)
            s = _np(table, "success", bool)
            ns = _np(table, "n_steps", np.float64)
            bad = (s & ~null) | (~s & null) | (~null & (tv >= ns))
            r = _first(bad)
            if r is not None:
                yield (f"{where.row(file, r)} column planted_tau is {'null' if null[r] else int(tv[r])} with success "
                       f"{bool(s[r])} and n_steps {int(ns[r])} (the contract: null exactly for the successes, "
                       f"else < n_steps)")
        if kind == IMPORTED and usable("failure_t", "failure_kind", "success", "n_steps"):
            ft = pc.cast(table.column("failure_t"), pa.float64())
            null = np.asarray(ft.is_null().to_numpy(zero_copy_only=False), bool)
            fv = np.asarray(ft.fill_null(-1).to_numpy(zero_copy_only=False), np.float64)
            knull = np.asarray(table.column("failure_kind").is_null().to_numpy(zero_copy_only=False), bool)
            s = _np(table, "success", bool)
            ns = _np(table, "n_steps", np.float64)
            times = bool(manifest.get("failure_times", True))
            for col, bad, why in (
                    ("failure_t", s & ~null, "null for every success"),
                    ("failure_kind", s & ~knull, "null for every success"),
                    ("failure_t", ~null & (fv >= ns), "< n_steps"),
                    ("failure_t", ~null & (not times), "null everywhere: the manifest's failure_times is false")):
                r = _first(bad)
                if r is not None:
                    v = table.column(col)[r].as_py()
                    yield (f"{where.row(file, r)} column {col} is {v!r} with success {bool(s[r])} and n_steps "
                           f"{int(ns[r])} (the contract: {why})")
                    break
    elif file == STEPS:
        if usable("row"):
            p = _rows_problem(where, file, _np(table, "row", np.int64), n_rows if n_rows >= 0 else table.num_rows,
                              "the activations have")
            if p:
                yield p
        ep = tables.get("episodes")
        ordered = False
        if ep is not None and usable("episode_id", "t") and {"episode_id", "n_steps"} <= set(ep.column_names):
            order = list(_episode_order(where, table, ep))
            yield from order
            ordered = not order
        if kind == ROLLOUT and ordered and usable("done"):
            done = _np(table, "done", bool)
            if done.any():                   # the steps are in episode order: the last rows are known
                ns = _np(ep, "n_steps", np.int64)
                last = np.zeros(len(done), bool)
                last[np.cumsum(ns)[ns > 0] - 1] = True
                r = _first(done & ~last)
                if r is not None:
                    yield f"{where.row(file, r)} column done is true before the episode's last step"
        if kind == ROLLOUT and usable(*QUAT_COLS):
            q = [_np(table, c) for c in QUAT_COLS]
            norm = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            r = _first(np.abs(norm - 1.0) > QUAT_TOL)
            if r is not None:
                yield (f"{where.row(file, r)} columns {', '.join(QUAT_COLS)} have norm {norm[r]:.6g}, not 1 (the "
                       f"contract: a unit quaternion within {QUAT_TOL})")
        if kind == IMPORTED:
            want = {f"feat_{f}" for f in manifest.get("features", [])}
            extra = sorted(c for c in names if c.startswith("feat_") and c not in want)
            if extra:
                yield (f"{where.file(file)} has feature columns {extra} that the manifest's features "
                       f"{list(manifest.get('features', []))} do not name")
    elif file in (WORLD, FRAMES):
        if usable("row"):
            p = _rows_problem(where, file, _np(table, "row", np.int64), n_rows, "the steps have")
            if p:
                yield p
        if file == WORLD:
            for term in (manifest.get("world") or {}).get("terms", []):
                s, dcol = f"g{int(term['i'])}_sat", f"g{int(term['i'])}_dist"
                if usable(s, dcol):
                    bad = _np(table, s, bool) & (_np(table, dcol, np.float64) != 0)
                    r = _first(bad)
                    if r is not None:
                        yield (f"{where.row(file, r)} column {dcol} is {float(_np(table, dcol)[r]):.6g} where {s} "
                               f"holds (the contract: 0 once satisfied)")


def _episode_order(where: Where, steps: pa.Table, ep: pa.Table) -> Iterator[str]:
    """Each episode's steps contiguous, in episodes.parquet's order, t = 0..n_steps-1."""
    ns = np.maximum(_np(ep, "n_steps", np.int64), 0)
    if int(ns.sum()) == steps.num_rows:       # fast path: the expected ids and steps, compared at once
        want_code = np.repeat(np.arange(len(ns)), ns)
        ids = ep.column("episode_id").combine_chunks()
        same = pc.all(pc.equal(steps.column("episode_id"), ids.take(pa.array(want_code)))).as_py()
        if same and np.array_equal(_np(steps, "t", np.int64), np.arange(len(want_code))
                                   - np.repeat(np.cumsum(ns) - ns, ns)):
            return
    ids = pc.index_in(steps.column("episode_id"), value_set=ep.column("episode_id").combine_chunks())
    code = np.asarray(ids.fill_null(-1).to_numpy(zero_copy_only=False), np.int64)
    r = _first(code < 0)
    if r is not None:
        yield f"{where.row(STEPS, r)} column episode_id names an episode that episodes.parquet does not list"
        return
    ns = np.maximum(_np(ep, "n_steps", np.int64), 0)
    n = steps.num_rows
    want_code = np.repeat(np.arange(len(ns)), ns)
    want_t = np.arange(len(want_code)) - np.repeat(np.cumsum(ns) - ns, ns)
    t = _np(steps, "t", np.int64)
    m = min(n, len(want_code))
    r = _first((code[:m] != want_code[:m]) | (t[:m] != want_t[:m]))

    def episode(k) -> str:
        return (f"episode {ep.column('episode_id')[int(k)].as_py()!r} (episodes.parquet row {int(k)}) has "
                f"n_steps {int(ns[k])}")

    rule = "(the contract: each episode's n_steps rows, contiguous, in the order of episodes.parquet, t = 0..n_steps-1)"
    if r is not None:
        k = int(want_code[r])
        if code[r] == k:
            yield f"{where.row(STEPS, r)} column t is {int(t[r])}, expected {int(want_t[r])}: {episode(k)} {rule}"
        else:
            yield (f"{where.row(STEPS, r)} column episode_id is not the expected episode at t = {int(want_t[r])}: "
                   f"{episode(k)} {rule}")
    elif n < len(want_code):
        k = int(want_code[n])
        yield (f"{where.file(STEPS)} has {n} rows, the episodes' n_steps sum to {len(want_code)}: {episode(k)} but "
               f"its steps end at t = {int(want_t[n]) - 1} {rule}")
    elif n > len(want_code):
        k = int(code[m])
        yield (f"{where.row(STEPS, m)} is beyond the episodes' n_steps (they sum to {len(want_code)}; {episode(k)}) "
               f"{rule}")


# ---------------------------------------------------------------------------------------------
# manifest, activations, whole shards
# ---------------------------------------------------------------------------------------------
def read_manifest(path: str | Path) -> dict:
    """The shard's manifest.json, or a one-line :class:`TraceError`."""
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise TraceError(f"trace: {path} is not a complete shard (no manifest.json)")
    try:
        with open(mpath) as fh:
            m = json.load(fh)
    except (ValueError, OSError) as err:
        raise TraceError(f"trace: {mpath} cannot be read as JSON ({err})") from None
    if not isinstance(m, dict):
        raise TraceError(f"trace: {mpath} is not a JSON object")
    return m


def _refuse_old(path: Path, manifest: Mapping) -> str | None:
    v = manifest.get("trace_version")
    if v == TRACE_VERSION:
        return None
    if v == 2:
        return (f"trace: {path} is a trace_version 2 shard: it has no {WORLD} (the world columns "
                f"{', '.join(WORLD_BASE)}, pos_<object>_x/y/z, g<i>_sat/dist/reach that the label stage's "
                f"detectors read; failure times were fixed in the rollout then); this code reads "
                f"version {TRACE_VERSION}: rerun its rollout (remove the shard)")
    if v is None:
        return f"trace: {path}/{MANIFEST} has no trace_version (the contract: {TRACE_VERSION})"
    return (f"trace: {path} has trace_version {v}, this code reads {TRACE_VERSION}: rerun its rollout "
            f"(remove the shard)")


def manifest_problems(path: str | Path, m: Mapping) -> Iterator[str]:
    """The manifest's keys: version, kind, types, and what they imply of one another."""
    path = Path(path)
    old = _refuse_old(path, m)
    if old:
        yield old
        return
    kind = m.get("trace_kind", ROLLOUT)
    if kind not in KINDS:
        yield f"trace: {path}/{MANIFEST} has trace_kind {kind!r}, the contract knows {', '.join(KINDS)}"
        return
    where = f"trace: {path}/{MANIFEST}"
    for key, kinds, typ, doc in MANIFEST_KEYS:
        if kind not in kinds or (key == "trace_kind"):
            continue
        if key not in m:
            if key not in OPTIONAL_MANIFEST_KEYS:
                yield f"{where} has no {key!r} (the contract: {doc})"
            continue
        v = m[key]
        if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            yield f"{where} key {key!r} is {type(v).__name__} {v!r:.60}, the contract says {typ.__name__} ({doc})"
    layers = m.get("layers", [])
    if isinstance(layers, list):
        if not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in layers) or \
                len(set(layers)) != len(layers):
            yield f"{where} key 'layers' is {layers!r}, the contract says distinct ints >= 0"
        elif isinstance(m.get("d"), int) and (m["d"] > 0) != bool(layers):
            yield f"{where} records d = {m['d']} with layers {layers} (the contract: d > 0 exactly when there are layers)"
        elif layers and m.get("dtype", "float16") != "float16":
            yield f"{where} key 'dtype' is {m.get('dtype')!r}, the contract says 'float16'"
    if kind == IMPORTED:
        if m.get("frames"):
            yield f"{where} says frames: true, an imported shard stores no frames"
        feats = m.get("features")
        if isinstance(feats, list) and (not all(isinstance(f, str) and f for f in feats) or len(set(feats)) != len(feats)):
            yield f"{where} key 'features' is {feats!r}, the contract says distinct non-empty names"
        src = m.get("source")
        if isinstance(src, dict):
            miss = [k for k in ("format", "path", "files") if k not in src]
            if miss:
                yield f"{where} key 'source' lacks {miss} (the contract: format, path, files {{name: sha256}})"
    else:
        spec = m.get("world")
        if isinstance(spec, dict) and not ({"objects", "terms"} <= set(spec)):
            yield f"{where} has no world spec (objects, targets, terms)"
    for k in ("n_rows", "n_episodes"):
        if isinstance(m.get(k), int) and m[k] < 0:
            yield f"{where} key {k!r} is {m[k]}, the contract says >= 0"


def data_files(m: Mapping) -> list[str]:
    """The files a shard with this manifest holds besides manifest.json."""
    kind = kind_of(m)
    out = [EPISODES, STEPS]
    if kind == ROLLOUT:
        out.append(WORLD)
        if m.get("frames"):
            out.append(FRAMES)
    out += [layer_file(x) for x in m.get("layers", []) if isinstance(x, int)]
    return out


def checksum_problems(path: str | Path, m: Mapping, files: Iterable[str] | None = None) -> Iterator[str]:
    """The sha256 of ``files`` (default: all the manifest records) against the manifest."""
    path = Path(path)
    recorded = m.get("files", {})
    for rel in (files if files is not None else recorded):
        if rel not in recorded:
            yield f"trace: {path}: {rel} is not in the manifest"
        elif not (path / rel).is_file():
            yield f"trace: {path / rel} is missing (the manifest records it)"
        elif sha256_file(path / rel) != recorded[rel]:
            yield f"trace: {path / rel} does not match its manifest checksum"


def open_layer(path: Path, n_rows: int, d: int, mmap: bool = True) -> np.ndarray:
    """The activation file ``path`` (memory-mapped by default), refused with a one-line
    :class:`TraceError` naming it when it cannot be read as an array, or its shape is not the
    manifest's (n_rows, d) or its dtype not float16."""
    try:
        arr = np.load(path, mmap_mode="r" if mmap else None)
    except (ValueError, OSError, EOFError) as err:
        raise TraceError(f"trace: {path} cannot be read as an activation array ({err})") from None
    if arr.ndim != 2 or arr.shape != (int(n_rows), int(d)):
        raise TraceError(f"trace: {path} has shape {tuple(arr.shape)}, its manifest says ({n_rows}, {d})"
                         + (" (a row dropped or repeated: every row after it would be misaligned)"
                            if arr.ndim == 2 and arr.shape[1] == int(d) else ""))
    if arr.dtype != np.float16:
        raise TraceError(f"trace: {path} holds {arr.dtype}, the contract says float16")
    return arr


def layer_content_problem(path: Path, m: Mapping, layer: int, where: Where, chunk_bytes: int = 32 << 20) -> str | None:
    """NaN/inf anywhere in one activation file (read through a memory map in chunks of about
    ``chunk_bytes``): the first row's one line."""
    try:
        arr = open_layer(path / layer_file(layer), int(m.get("n_rows", 0)), int(m.get("d", 0)))
    except TraceError as err:
        return str(err)
    chunk = max(1, chunk_bytes // max(2 * arr.shape[1], 1))
    for a in range(0, arr.shape[0], chunk):
        block = np.asarray(arr[a:a + chunk])
        fin = np.isfinite(block)
        if not fin.all():
            bad = ~fin
            r = int(np.flatnonzero(bad.any(axis=1))[0])
            c = int(np.flatnonzero(bad[r])[0])
            e = where._get(where.steps, "episode_id", a + r)
            t = where._get(where.steps, "t", a + r)
            return activation_nonfinite(path, layer, a + r, c, e, t)
    return None


def read_table(path: Path, file: str, columns_: list | None = None) -> pa.Table:
    """A parquet file of the shard, or a one-line :class:`TraceError` naming it."""
    p = Path(path) / file
    if not p.is_file():
        raise TraceError(f"trace: {p} is missing")
    try:
        return pq.read_table(p, columns=columns_)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise TraceError(f"trace: {p} cannot be read as parquet ({str(err).splitlines()[0]})") from None


def header_problems(path: Path, m: Mapping, where: Where | None = None) -> Iterator[str]:
    """What can be checked of world, frames and activations without reading their content: the
    files exist, their rows are the manifest's n_rows (parquet footers, the npy headers), the
    activations' shape and dtype. Cheap: the readers run it on every load."""
    path = Path(path)
    kind = kind_of(m)
    n = int(m.get("n_rows", 0))
    files = [WORLD] + ([FRAMES] if m.get("frames") else []) if kind == ROLLOUT else []
    for f in files:
        p = path / f
        if not p.is_file():
            yield f"trace: {path} has no {f}" + (" (the manifest says frames: true)" if f == FRAMES else "")
            continue
        try:
            meta = pq.read_metadata(p)
        except (pa.ArrowException, OSError, ValueError) as err:
            yield f"trace: {p} cannot be read as parquet ({str(err).splitlines()[0]})"
            continue
        if meta.num_rows != n:
            msg = None
            if "row" in meta.schema.names:          # the first row out of place, from the row column alone
                with_row = pq.read_table(p, columns=["row"])
                if _type_name(with_row.column("row").type) in INTS and with_row.column("row").null_count == 0:
                    msg = _rows_problem(where or Where(path), f, _np(with_row, "row", np.int64), n, "the steps have")
            yield msg or f"trace: {p} has {meta.num_rows} rows, the steps have {n}"
    if kind == IMPORTED:
        for f in (WORLD, FRAMES):
            if (path / f).exists():
                yield f"trace: {path / f} exists: an imported shard has no {f}"
    for layer in m.get("layers", []):
        p = _npy_header_problem(path / layer_file(layer), n, int(m.get("d", 0)))
        if p:
            yield p


def _npy_header_problem(path: Path, n_rows: int, d: int) -> str | None:
    """What :func:`open_layer` would refuse, from the .npy header alone (no memory map): an
    unreadable or truncated file, another shape than (n_rows, d), another dtype than float16."""
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(fh)
            offset = fh.tell()
        size = path.stat().st_size
    except (ValueError, OSError, EOFError) as err:
        return f"trace: {path} cannot be read as an activation array ({err})"
    need = offset + int(np.prod(shape)) * dtype.itemsize
    if size < need:
        return (f"trace: {path} cannot be read as an activation array (it has {size} bytes, its header "
                f"{tuple(shape)} {dtype} needs {need})")
    if len(shape) != 2 or tuple(shape) != (int(n_rows), int(d)):
        return (f"trace: {path} has shape {tuple(shape)}, its manifest says ({n_rows}, {d})"
                + (" (a row dropped or repeated: every row after it would be misaligned)"
                   if len(shape) == 2 and shape[1] == int(d) else ""))
    if dtype != np.float16:
        return f"trace: {path} holds {dtype}, the contract says float16"
    return None


def raise_first(problems: Iterable[str]) -> None:
    for p in problems:
        raise TraceError(p)


def shard_problems(path: str | Path, content: bool = True, checksums: bool = True) -> Iterator[str]:
    """Every problem of a shard, one line each, in the order the readers would meet them: the
    manifest, the checksums, episodes, steps, world, frames, activations (``content=False``: the
    files' headers only for world, frames and activations)."""
    path = Path(path)
    try:
        m = read_manifest(path)
    except TraceError as err:
        yield str(err)
        return
    bad = list(manifest_problems(path, m))
    if bad:
        yield from bad
        return
    kind = kind_of(m)
    if checksums:
        yield from checksum_problems(path, m, data_files(m))
    tabs = {}
    for f, key in ((EPISODES, "episodes"), (STEPS, "steps")):
        try:
            tabs[key] = read_table(path, f)
        except TraceError as err:
            yield str(err)
    if len(tabs) < 2:
        return
    where = Where(path, tabs["steps"], tabs["episodes"])
    yield from table_problems(where, EPISODES, tabs["episodes"], m, tabs, kind)
    yield from table_problems(where, STEPS, tabs["steps"], m, tabs, kind)
    yield from header_problems(path, m, where)
    if not content:
        return
    if kind == ROLLOUT:
        for f in [WORLD] + ([FRAMES] if m.get("frames") else []):
            if (path / f).is_file():
                try:
                    tab = read_table(path, f)
                except TraceError as err:
                    yield str(err)
                    continue
                yield from table_problems(where, f, tab, m, tabs, kind)
    for layer in m.get("layers", []):
        p = layer_content_problem(path, m, layer, where)
        if p and "has shape" not in p and "cannot be read" not in p and "holds float" not in p:
            yield p


def check_shard(path: str | Path, content: bool = True) -> None:
    """Check every file of a shard (rollout or imported) against its manifest and the trace
    contract; raise :class:`TraceError` with the first problem's one line. ``content=False``
    skips the content of world, frames and activations (their headers are still checked)."""
    raise_first(shard_problems(path, content=content))


# ---------------------------------------------------------------------------------------------
# the contract as Markdown (docs/trace_contract.md's column tables)
# ---------------------------------------------------------------------------------------------
DOC_BEGIN = "<!-- contract:begin (generated by `python -m earlywarn.traces.contract --write docs/trace_contract.md`) -->"
DOC_END = "<!-- contract:end -->"


def _md_range(c: Column) -> str:
    if c.lo is None and c.hi is None:
        return ""
    return f"[{_num(c.lo)}, {_num(c.hi, 'inf')}]" + (f" ({c.why})" if c.why else "")


def markdown() -> str:
    """The declaration as Markdown: per file, its columns (type, unit, range, null, kinds), then
    the rules and the manifest's keys."""
    out = []
    for f in FILES.values():
        kinds = "both kinds" if set(f.kinds) == set(KINDS) else f"{', '.join(f.kinds)} shards"
        out.append(f"#### `{f.name}` ({kinds}; {f.present})\n\n{f.doc}.\n")
        if f.columns:
            out.append("| column | type | unit | range | null | kinds | required | meaning |")
            out.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
            for c in f.columns:
                name = c.name.replace("{}", {"objects": "<object>", "terms": "<i>", "features": "<name>"}.get(c.family, ""))
                null = "never" if not c.null else (c.null_doc or c.null)
                extra = []
                if c.unique:
                    extra.append("unique")
                if c.values:
                    extra.append({"objects": "names of the world spec's objects", "jpeg": "JPEG bytes",
                                  "nonempty": "non-empty", "policy": "= the manifest's policy",
                                  "shift": "`clean` when imported", "strength": "0.0 when imported"}[c.values])
                if c.integral:
                    extra.append("whole numbers")
                meaning = (c.doc + (f" ({'; '.join(extra)})" if extra else "")).replace("|", "\\|")
                out.append(f"| `{name}` | {' or '.join(c.types)} | {c.unit} | {_md_range(c)} | {null} | "
                           f"{', '.join(c.kinds)} | {'yes' if c.required else 'no'} | {meaning} |")
            out.append("")
        rules = [r for r in RULES if r.file == f.name]
        if rules:
            out.extend(f"- {r.doc}" + ("" if set(r.kinds) == set(KINDS) else f" ({', '.join(r.kinds)})")
                       for r in rules)
            out.append("")
    out.append("#### `manifest.json`\n")
    out.append("| key | kinds | type | meaning |")
    out.append("| --- | --- | --- | --- |")
    for key, kinds, typ, doc in MANIFEST_KEYS:
        out.append(f"| `{key}` | {', '.join(kinds)} | {typ.__name__}{' (optional)' if key in OPTIONAL_MANIFEST_KEYS else ''} "
                   f"| {doc} |")
    return "\n".join(out) + "\n"


def doc_block(text: str) -> str | None:
    """The generated block of a document (between :data:`DOC_BEGIN` and :data:`DOC_END`)."""
    if DOC_BEGIN not in text or DOC_END not in text:
        return None
    return text.split(DOC_BEGIN, 1)[1].split(DOC_END, 1)[0].strip("\n") + "\n"


def main(argv=None) -> int:
    """``python -m earlywarn.traces.contract [--write DOC] [--check SHARD ...]``"""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m earlywarn.traces.contract", description=main.__doc__)
    ap.add_argument("--write", default=None, help="regenerate the contract block of this Markdown file")
    ap.add_argument("--check", nargs="*", default=[], help="shards to check (every file, content included)")
    a = ap.parse_args(argv)
    if a.write:
        p = Path(a.write)
        text = p.read_text()
        if doc_block(text) is None:
            print(f"contract: {p} has no {DOC_BEGIN} ... {DOC_END} block", file=sys.stderr)
            return 1
        head, rest = text.split(DOC_BEGIN, 1)
        tail = rest.split(DOC_END, 1)[1]
        p.write_text(head + DOC_BEGIN + "\n" + markdown() + DOC_END + tail)
    rc = 0
    for s in a.check:
        probs = list(shard_problems(s))
        for line in probs:
            print(line)
        rc = rc or (1 if probs else 0)
    if not a.write and not a.check:
        print(markdown(), end="")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
