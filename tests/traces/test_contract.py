"""The trace contract (:mod:`earlywarn.traces.contract`): every column of every file of a shard is
corrupted in turn (NaN, inf, null, a wrong dtype, a value out of range, a row dropped, a row
duplicated; the manifest's checksum updated so only the content is wrong), and each corruption
must stop both the full check (``check_shard``, what ``earlywarn audit --shards`` runs) and the
readers the stages use with the same one line naming the shard, the file, the column and the
first bad row with its episode. Healthy shards of both kinds pass; the doc's tables are the
declaration's."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from earlywarn.traces import contract
from earlywarn.traces.contract import EPISODES, FRAMES, STEPS, WORLD, TraceError, layer_file, sha256_file
from earlywarn.traces.shard import read_shard, write_shard
from earlywarn.traces.synthetic import WORLD_SPEC, make_shard, synthetic_frames, write_imported
from earlywarn.traces.traceset import TraceSet

ROOT = Path(__file__).resolve().parents[2]
LAYERS, D = (0, 1), 4


def _rollout(root: Path) -> Path:
    """A small rollout shard with every optional column: the robot state, disagreement, an online
    monitor's warning columns, one aborted episode (nothing executed at its abort step), frames
    with a scene before the shift on some rows."""
    e, s, a, w = make_shard("minivla", "occlusion", 0, 7, [0, 1, 2, 3, 4], layers=LAYERS, d=D,
                            steps_range=(12, 15), success_p=0.5)
    assert e["success"].any() and not e["success"].all()
    rng = np.random.default_rng(0)
    s["warning_active"] = rng.random(len(s)) < 0.3
    s["warning_onset"] = s["warning_active"] & (rng.random(len(s)) < 0.5)
    s["warning_score"] = rng.random(len(s)).astype(np.float32)
    last = len(e) - 1
    e["aborted"] = [False] * last + [True]
    e["abort_t"] = [None] * last + [int(e["n_steps"].iloc[last]) - 1]
    abort_row = len(s) - 1
    for i in range(7):
        s.loc[abort_row, f"executed_{i}"] = np.nan
    s.loc[abort_row, "done"] = False
    jp = synthetic_frames(s)
    frames = [(j, j if i % 3 == 0 else None) for i, j in enumerate(jp)]
    return write_shard(root / "occlusion7", e, s, a, {"policy": "minivla", "site": "mlp.down_proj",
                                                      "world": WORLD_SPEC}, w, frames=frames)


def _rehash(shard: Path, rel: str) -> None:
    m = json.loads((shard / "manifest.json").read_text())
    m["files"][rel] = sha256_file(shard / rel)
    (shard / "manifest.json").write_text(json.dumps(m))


def _set(arr: pa.ChunkedArray, r: int, value, typ=None) -> pa.Array:
    vals = arr.to_pylist()
    vals[r] = value
    return pa.array(vals, type=typ or arr.type)


def _replace(tab: pa.Table, name: str, arr) -> pa.Table:
    i = tab.column_names.index(name)
    return tab.set_column(i, pa.field(name, arr.type), arr)


def _rows(tab: pa.Table, idx) -> pa.Table:
    return tab.take(pa.array(np.asarray(idx, np.int64)))


@dataclass
class Case:
    file: str
    column: str | None
    what: str
    edit: object            # pa.Table -> pa.Table (parquet) or ndarray -> ndarray (activations)
    row: int | None         # the first bad row the line must name
    needs: tuple = ()       # further substrings the line must hold


def _wrong_type(arr: pa.ChunkedArray) -> pa.Array:
    """The column as another type: numbers and booleans as strings, strings as binary, bytes as
    large_binary."""
    t = arr.type
    if pa.types.is_string(t):
        return pc.cast(arr, pa.binary()).combine_chunks()
    if pa.types.is_binary(t):
        return pc.cast(arr, pa.large_binary()).combine_chunks()
    return pc.cast(arr, pa.string()).combine_chunks()


WIDER = {"float": pa.float64(), "double": pa.float32(), "int32": pa.int64(), "int64": pa.int32(), "bool": pa.int8()}


def _value_row(file: str, steps: pa.Table, eps: pa.Table) -> int:
    """The row a file's columns are corrupted at: episode 1 (episodes.parquet), or its step t = 3
    (a step row: not the first row, not an abort step)."""
    if file == EPISODES:
        return 1
    ids = eps.column("episode_id").to_pylist()
    return int(np.flatnonzero(np.asarray(steps.column("episode_id").to_pylist()) == ids[1])[3])


def _rule_edit(file, name, kind, put, arr, r, ids, success, n_steps):
    """A value inside the column's type and range that breaks the rule the contract ties it to
    (None where there is none)."""
    ep = file == EPISODES
    if name == "episode_id":
        return put(ids[0]) if ep else put(ids[2])       # a repeated id; a step of another episode
    if name == "policy":
        return put("another_policy")
    if name in ("grasp", "touch"):
        return put("no_such_object")
    if name in ("jpeg", "scene"):
        return put(b"not a jpeg")
    if name == "source_episode":
        return put("")
    if name in ("done", "g0_sat") or (name == "aborted" and ep):
        return put(True)
    if name in ("t", "row") and not ep:
        return put(int(arr[r].as_py()) + 1)
    if name == "eef_qw":
        return put(0.5)
    if ep and name == "success":
        return put(not bool(success[r]))
    if ep and name == "n_steps":
        return put(int(n_steps[r]) + 1)
    if ep and name in ("failure_t", "planted_tau"):
        return put(int(n_steps[r]))
    if ep and name == "failure_kind":
        return put("drop")
    if ep and name == "abort_t":
        return put(0.5 + int(n_steps[r]) - 1, pa.float64())
    if kind == contract.IMPORTED and name == "shift":
        return put("occlusion")
    if kind == contract.IMPORTED and name == "strength":
        return put(0.5)
    return None


def cases_of(shard: Path) -> list[Case]:
    """Every (file, column, corruption) case of a shard, built from its files (so a column the
    declaration does not know is corrupted too)."""
    m = json.loads((shard / "manifest.json").read_text())
    kind = contract.kind_of(m)
    eps, steps = pq.read_table(shard / EPISODES), pq.read_table(shard / STEPS)
    success = np.asarray(eps.column("success").to_pylist())
    n_steps = np.asarray(eps.column("n_steps").to_pylist())
    ids = eps.column("episode_id").to_pylist()
    out: list[Case] = []
    files = [EPISODES, STEPS] + ([WORLD] if kind == contract.ROLLOUT else []) + ([FRAMES] if m.get("frames") else [])
    for file in files:
        tab = pq.read_table(shard / file)
        decl = dict(contract.columns(file, m))
        r0 = _value_row(file, steps, eps)
        for name in tab.column_names:
            col, arr = decl.get(name), tab.column(name)
            r = r0
            t = arr.type
            if file == EPISODES and name in ("abort_t",):
                r = len(ids) - 1                         # the aborted episode: abort_t must be there
            if file == EPISODES and name == "planted_tau":
                r = int(np.flatnonzero(~success)[0])     # a failure: planted_tau must be there
            if file == EPISODES and name in ("success", "failure_t"):
                ft = eps.column("failure_t").to_pylist() if "failure_t" in eps.column_names else None
                timed = [k for k in np.flatnonzero(~success) if ft is None or ft[k] is not None]
                r = int(timed[0] if timed else np.flatnonzero(~success)[0])   # a failure (with a time, if any)
            if file == EPISODES and name == "failure_kind":
                r = int(np.flatnonzero(success)[0])

            def put(v, typ=None, name=name, r=r):
                return lambda tb: _replace(tb, name, _set(tb.column(name), r, v, typ))

            # a null where the contract allows one is no corruption (abort_t and planted_tau are
            # corrupted where they must be set)
            null_ok = col is not None and col.null in ("always", "rule") and name not in ("abort_t", "planted_tau")
            if pa.types.is_floating(t):
                out += [Case(file, name, "NaN", put(float("nan")), r), Case(file, name, "inf", put(float("inf")), r),
                        Case(file, name, "-inf", put(float("-inf")), r)]
            if not null_ok:
                out.append(Case(file, name, "null", put(None), r))
            out.append(Case(file, name, "dtype", lambda tb, name=name: _replace(tb, name, _wrong_type(tb.column(name))),
                            None, ("the contract says",)))
            if str(t) in WIDER and not (col is not None and any(contract.TYPES[x].equals(WIDER[str(t)]) for x in col.types)):
                out.append(Case(file, name, "dtype-width", lambda tb, name=name: _replace(
                    tb, name, pc.cast(tb.column(name), WIDER[str(tb.column(name).type)]).combine_chunks()), None,
                    ("the contract says",)))
            # out of range: the declared bound, or the rule the column answers to
            bad = None
            if col is not None and (col.lo is not None or col.hi is not None):
                v = col.lo - 1 if col.lo is not None else col.hi + 1
                bad = put(v if pa.types.is_floating(t) or pa.types.is_null(t) else int(v),
                          pa.float64() if pa.types.is_null(t) else None)
            rule = _rule_edit(file, name, kind, put, arr, r, ids, success, n_steps)
            for what, fn in (("out of range", bad), ("breaks its rule", rule)):
                if fn is not None:
                    out.append(Case(file, name, what, fn, r))
        r = r0
        out.append(Case(file, None, "row dropped", lambda tb, r=r: _rows(tb, [i for i in range(tb.num_rows) if i != r]),
                        r if file != EPISODES else None, (ids[r],) if file == EPISODES else ("column row",)))
        out.append(Case(file, None, "row duplicated",
                        lambda tb, r=r: _rows(tb, list(range(r + 1)) + list(range(r, tb.num_rows))),
                        r + 1, ("column episode_id",) if file == EPISODES else ("column row",)))
    r = _value_row(STEPS, steps, eps)
    for layer in m["layers"]:
        f = layer_file(layer)
        for c in range(int(m["d"])):
            for what, v in (("NaN", np.nan), ("inf", np.inf), ("-inf", -np.inf)):
                def edit(a, c=c, v=v):
                    a = a.copy()
                    a[r, c] = v
                    return a
                out.append(Case(f, f"column {c}", what, edit, r, (f"layer {layer}", "NaN or inf")))
        out.append(Case(f, None, "dtype", lambda a: a.astype(np.float32), None, ("float32", "float16")))
        out.append(Case(f, None, "row dropped", lambda a: np.delete(a, r, axis=0), None, ("has shape",)))
        out.append(Case(f, None, "row duplicated", lambda a: np.insert(a, r, a[r], axis=0), None, ("has shape",)))
    return out


def _load_everything(shard: Path) -> None:
    """What the stages read: the shard (every checksum), its world and frames, every layer."""
    sh = read_shard(shard, verify=True)
    if sh.kind == contract.ROLLOUT:
        sh.world()
        if sh.has_frames:
            sh.frames([0])
    ts = TraceSet([shard])
    for layer in ts.layers:
        ts.gather(layer, np.arange(ts.n_rows))


def _expect(shard: Path, case: Case, msg: str, steps: pa.Table, eps: pa.Table) -> list[str]:
    """What is wrong with the line ``msg`` for ``case`` (empty: it is right)."""
    wrong = []
    if "\n" in msg or not msg.startswith("trace: "):
        wrong.append("not one line starting 'trace: '")
    if str(shard) not in msg or case.file not in msg:
        wrong.append(f"does not name {shard}/{case.file}")
    if case.column and case.column not in msg:
        wrong.append(f"does not name column {case.column}")
    if case.row is not None:
        if f"row {case.row}" not in msg:
            wrong.append(f"does not name row {case.row}")
        skip_ctx = case.file == STEPS and case.column in ("episode_id", "t") or \
            case.file == EPISODES and case.column == "episode_id"
        if case.file == EPISODES:
            ctx = f"episode {eps.column('episode_id')[case.row].as_py()!r}"
        elif case.what == "row duplicated":
            ctx = f"episode {steps.column('episode_id')[case.row - 1].as_py()!r}"
        elif case.what == "row dropped":
            ctx = f"episode {steps.column('episode_id')[case.row + 1].as_py()!r}"
        else:
            ctx = (f"episode {steps.column('episode_id')[case.row].as_py()!r}, "
                   f"t = {steps.column('t')[case.row].as_py()}")
        if not skip_ctx and case.what not in ("row dropped", "row duplicated") and ctx not in msg:
            wrong.append(f"does not name {ctx}")
        if case.what in ("row dropped", "row duplicated") and case.file != EPISODES and ctx not in msg:
            wrong.append(f"does not name {ctx}")
    for s in case.needs:
        if s not in msg:
            wrong.append(f"does not say {s!r}")
    return wrong


def _run_cases(shard: Path) -> tuple[int, list[str]]:
    pristine = {p.relative_to(shard).as_posix(): p.read_bytes() for p in shard.rglob("*") if p.is_file()}
    steps, eps = pq.read_table(shard / STEPS), pq.read_table(shard / EPISODES)
    cases = cases_of(shard)
    failures = []
    for case in cases:
        label = f"{case.file} {case.column or '-'} {case.what}"
        if case.file.endswith(".npy"):
            np.save(shard / case.file, case.edit(np.load(shard / case.file)))
        else:
            pq.write_table(case.edit(pq.read_table(shard / case.file)), shard / case.file)
        _rehash(shard, case.file)
        try:
            contract.check_shard(shard)
            failures.append(f"{label}: check_shard passed it")
            msg = None
        except TraceError as err:
            msg = str(err)
            failures += [f"{label}: {w}: {msg}" for w in _expect(shard, case, msg, steps, eps)]
        try:
            _load_everything(shard)
            failures.append(f"{label}: the readers passed it")
        except TraceError as err:
            if msg is not None and str(err) != msg:
                failures.append(f"{label}: the readers say {str(err)!r}, check_shard {msg!r}")
        for rel, data in pristine.items():
            (shard / rel).write_bytes(data)
    return len(cases), failures


def test_every_corruption_of_every_column_of_a_rollout_shard_is_one_line(tmp_path, capsys):
    shard = _rollout(tmp_path)
    contract.check_shard(shard)                     # healthy before
    n, failures = _run_cases(shard)
    with capsys.disabled():
        print(f"\n[rollout shard: {n} (file, column, corruption) cases tried, {n - len(failures)} caught as asked]")
    assert not failures, f"{len(failures)} of {n} cases:\n" + "\n".join(failures[:40])
    files = {c.file for c in cases_of(shard)}
    assert {EPISODES, STEPS, WORLD, FRAMES, layer_file(0), layer_file(1)} <= files


@pytest.mark.parametrize("layers, failure_times", [((0,), True), ((), False)])
def test_every_corruption_of_every_column_of_an_imported_shard_is_one_line(tmp_path, capsys, layers, failure_times):
    shard = write_imported(tmp_path / "imported", layers=layers, failure_times=failure_times, n_episodes=5)
    contract.check_shard(shard)
    n, failures = _run_cases(shard)
    with capsys.disabled():
        print(f"\n[imported shard (layers {list(layers)}, failure_times {failure_times}): {n} cases tried, "
              f"{n - len(failures)} caught as asked]")
    assert not failures, f"{len(failures)} of {n} cases:\n" + "\n".join(failures[:40])


def test_imported_shards_are_read_and_refuse_world_state(tmp_path):
    shard = write_imported(tmp_path / "imp", layers=(0, 1), d=4)
    sh = read_shard(shard)
    assert sh.kind == contract.IMPORTED and list(sh.layers) == [0, 1]
    assert {"failure_t", "failure_kind", "source_episode"} <= set(sh.episodes.columns)
    with pytest.raises(TraceError) as e:
        sh.world()
    msg = str(e.value)
    assert "\n" not in msg and f"{shard} is an imported shard" in msg and "no world state" in msg
    ts = TraceSet([shard])
    assert ts.kind == contract.IMPORTED and ts.gather(1, np.arange(ts.n_rows)).shape == (ts.n_rows, 4)
    with pytest.raises(TraceError, match="no world state"):
        ts.world(0)


def test_a_rollout_and_an_imported_shard_are_not_read_together(tmp_path):
    e, s, a, w = make_shard("minivla", "clean", 0, 7, [0, 1], layers=(0,), d=4)
    roll = write_shard(tmp_path / "r", e, s, a, {"policy": "minivla", "site": "hidden", "world": WORLD_SPEC}, w)
    imp = write_imported(tmp_path / "i", policy="minivla", layers=(0,), d=4)
    with pytest.raises(TraceError) as err:
        TraceSet([roll, imp])
    assert f"{imp} records trace_kind imported, but {roll} records rollout" in str(err.value)


def test_manifest_of_an_imported_shard_is_checked(tmp_path):
    shard = write_imported(tmp_path / "imp")
    m = json.loads((shard / "manifest.json").read_text())
    for key, edit, says in (("features", lambda m: m.update(features=["gripper_width"]), "feat_speed"),
                            ("source", lambda m: m.pop("source"), "has no 'source'"),
                            ("frames", lambda m: m.update(frames=True), "stores no frames"),
                            ("failure_times", lambda m: m.update(failure_times=False), "failure_times is false"),
                            ("trace_kind", lambda m: m.update(trace_kind="released"), "trace_kind 'released'")):
        mm = json.loads(json.dumps(m))
        edit(mm)
        (shard / "manifest.json").write_text(json.dumps(mm))
        with pytest.raises(TraceError) as e:
            contract.check_shard(shard)
        assert says in str(e.value) and "\n" not in str(e.value), (key, str(e.value))
    (shard / "manifest.json").write_text(json.dumps(m))
    contract.check_shard(shard)


def test_shard_problems_lists_one_line_per_problem(tmp_path):
    """Two independent corruptions: the audit's list names both, the readers stop at the first."""
    shard = _rollout(tmp_path)
    w = pq.read_table(shard / WORLD)
    w = _replace(w, "eef_z", _set(w.column("eef_z"), 5, float("nan")))
    w = _replace(w, "pos_block_1_x", _set(w.column("pos_block_1_x"), 9, float("inf")))
    pq.write_table(w, shard / WORLD)
    _rehash(shard, WORLD)
    probs = list(contract.shard_problems(shard))
    assert len(probs) == 2 and "column eef_z is NaN" in probs[0] and "column pos_block_1_x is inf" in probs[1]
    assert "row 5 " in probs[0] and "row 9 " in probs[1]


def test_the_docs_column_tables_are_the_declaration():
    text = (ROOT / "docs" / "trace_contract.md").read_text()
    block = contract.doc_block(text)
    assert block is not None, "docs/trace_contract.md has no generated contract block"
    assert block == contract.markdown(), ("docs/trace_contract.md's contract block differs from the declaration: "
                                          "python -m earlywarn.traces.contract --write docs/trace_contract.md")
    for name, c in contract.columns(STEPS, {}, contract.ROLLOUT):
        assert f"`{name}`" in block


def test_schemas_the_writer_uses_come_from_the_declaration():
    from earlywarn.traces import shard

    assert shard.EPISODE_SCHEMA.names == [c.name for c in contract.EPISODE_COLUMNS if c.required
                                          and contract.ROLLOUT in c.kinds]
    assert shard.world_schema(WORLD_SPEC).names == ["row"] + contract.world_columns(WORLD_SPEC)
    assert set(shard.OPTIONAL_STEP_FIELDS) >= set(contract.ROBOT_STATE_COLS)


def test_an_object_thrown_far_by_the_simulation_passes_and_garbage_does_not(tmp_path):
    """A contact instability can throw an object far from the table: in the decisive study's first
    shards a task-0 butter went 20 m up and landed 15 m away (a real trace the former ±3 m box
    refused). Such a world row passes (its goal distances too); a position of 1e6 m does not."""
    shard = _rollout(tmp_path)
    tab = pq.read_table(shard / WORLD)
    obj = next(c[len("pos_"):-len("_x")] for c in tab.column_names if c.startswith("pos_") and c.endswith("_x"))
    term_dist = next(c for c in tab.column_names if c.endswith("_dist"))
    thrown = tab
    for axis, value in (("x", 15.5), ("y", 3.2), ("z", 20.2)):
        thrown = _replace(thrown, f"pos_{obj}_{axis}", _set(thrown[f"pos_{obj}_{axis}"], 5, value))
    thrown = _replace(thrown, term_dist, _set(thrown[term_dist], 5, 25.3))
    pq.write_table(thrown, shard / WORLD)
    _rehash(shard, WORLD)
    assert list(contract.shard_problems(shard)) == []
    garbage = _replace(thrown, f"pos_{obj}_x", _set(thrown[f"pos_{obj}_x"], 7, 1e6))
    pq.write_table(garbage, shard / WORLD)
    _rehash(shard, WORLD)
    (line,) = list(contract.shard_problems(shard))
    assert f"column pos_{obj}_x is 1e+06" in line and "objects' box" in line and "row 7" in line, line
