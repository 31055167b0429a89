"""The import path: every registered source format read into an imported shard holding exactly
what the source holds (checked against the source read here, independently of the importer),
the restricted unpickler, and bad input refused with one line naming the file and the episode
(or the pickle's global) before anything is written."""
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from earlywarn.sources import SOURCES, SourceError
from earlywarn.sources.importer import feature_column, import_source
from earlywarn.traces.shard import layer_file, read_shard
from helpers_sources import FEATURES, WRITERS, episodes_plan, write_jsonl, write_native, write_pkl

SHARED = Path(__file__).resolve().parents[3] / "shared" / "external" / "actprobe"


def test_every_registered_format_has_a_generated_source():
    assert set(SOURCES) == set(WRITERS)          # a new format needs its writer here (and its tests)


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_import_holds_what_the_source_holds(tmp_path, fmt):
    plan = episodes_plan(tasks=3, per_task=6, seed=4)
    src = WRITERS[fmt](tmp_path / "src", plan, seed=4)
    out = tmp_path / "shard"
    summary = import_source(fmt, src, out, "toy", "c")
    sh = read_shard(out, verify=True)
    eps, steps = sh.episodes, sh.steps
    assert summary["episodes"] == len(plan) == len(eps)
    assert summary["failed"] == sum(not ok for *_, ok, _ in plan) == int((~eps["success"]).sum())
    assert sh.manifest["trace_kind"] == "imported" and sh.manifest["source"]["format"] == fmt
    # each episode: its length, outcome, task and steps 0..n-1, as planned
    want = {(t, str(e) if fmt != "native" else f"ep{t}_{e}"): (ok, n) for t, e, ok, n in plan}
    got = {(int(r.task_id), r.source_episode): (bool(r.success), int(r.n_steps)) for r in eps.itertuples()}
    assert got == want
    assert steps.groupby("episode_id")["t"].max().add(1).to_dict() == eps.set_index("episode_id")["n_steps"].to_dict()
    # the feature values, read from the source here (not through the importer)
    first = eps.iloc[0]
    col = steps[steps["episode_id"] == first["episode_id"]]
    if fmt == "actprobe_jsonl":
        lines = (src / "metrics_logs" / f"task_{int(first['task_id'])}.jsonl").read_text().splitlines()
        ep = next(json.loads(x) for x in lines if str(json.loads(x)["episode_id"]) == first["source_episode"])
        for f in FEATURES:
            np.testing.assert_allclose(col[feature_column(f)], [s[f] for s in ep["steps"]], rtol=1e-6)
        assert sh.layers == [] and sh.manifest["failure_times"] is False
    elif fmt == "actprobe_pkl":
        with open(sorted((src / "probe_data").glob("*.pkl"))[int(first["task_id"])], "rb") as fh:
            raw = pickle.load(fh)            # the test's own file: plain pickle is fine here
        ep = next(e for e in raw if str(e["episode_id"]) == first["source_episode"])
        np.testing.assert_allclose(col[feature_column("action_norm")], ep["probe_features_10"][:, 0], rtol=1e-6)
        h = sh.activations(0)[col["row"].to_numpy()]
        np.testing.assert_allclose(h.astype(np.float32), ep["hidden_states"], atol=2e-3)
        assert sh.d == ep["hidden_states"].shape[1] and sh.site == "hidden_state"
    else:
        S = pd.read_csv(src / "steps.csv")
        mine = S[S["episode_id"] == first["source_episode"]]
        np.testing.assert_allclose(col[feature_column("speed")], mine["speed"], rtol=1e-6)
        E = pd.read_csv(src / "episodes.csv").set_index("episode_id")
        failed = eps[~eps["success"]]
        assert failed["failure_t"].tolist() == [int(E.loc[s, "failure_t"]) for s in failed["source_episode"]]
        assert sh.manifest["failure_times"] is True and eps.loc[eps["success"], "failure_t"].isna().all()


def test_native_parquet_tables_import_like_csv(tmp_path):
    a = import_source("native", write_native(tmp_path / "a", fmt="csv"), tmp_path / "sa", "toy", "c")
    b = import_source("native", write_native(tmp_path / "b", fmt="parquet"), tmp_path / "sb", "toy", "c")
    assert a == b
    assert (tmp_path / "sa" / "steps.parquet").read_bytes() == (tmp_path / "sb" / "steps.parquet").read_bytes()


def test_import_is_deterministic(tmp_path):
    src = write_pkl(tmp_path / "src")
    import_source("actprobe_pkl", src, tmp_path / "one", "toy", "c")
    import_source("actprobe_pkl", src, tmp_path / "two", "toy", "c")
    for f in ("episodes.parquet", "steps.parquet", layer_file(0)):
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes()


# ---- the released data (../shared/external/actprobe; CI has it) ------------------------------
def _restricted(path):
    """The test's own reading of a released pickle: numpy's array reconstruction, nothing else."""
    import numpy.core.multiarray as ma

    class U(pickle.Unpickler):
        def find_class(self, m, n):
            ok = {("numpy._core.multiarray", "_reconstruct"): ma._reconstruct, ("numpy", "ndarray"): np.ndarray,
                  ("numpy", "dtype"): np.dtype}
            if (m, n) not in ok:
                raise pickle.UnpicklingError(f"{m}.{n}")
            return ok[(m, n)]
    with open(path, "rb") as fh:
        return U(fh).load()


@pytest.mark.skipif(not (SHARED / "pi0_libero").is_dir(), reason="no copy of the released data here")
def test_pi0_libero_import_matches_the_released_files(tmp_path):
    want = {}
    for f in sorted((SHARED / "pi0_libero" / "metrics_logs").glob("task_*.jsonl")):
        for line in f.read_text().splitlines():
            e = json.loads(line)
            assert e["length"] == len(e["steps"])
            want[(e["task_id"], str(e["episode_id"]))] = (e["success"], e["length"])
    s = import_source("actprobe_jsonl", SHARED / "pi0_libero", tmp_path / "pi0", "pi0", "pi0")
    eps = read_shard(tmp_path / "pi0").episodes
    got = {(int(r.task_id), r.source_episode): (bool(r.success), int(r.n_steps)) for r in eps.itertuples()}
    assert got == want
    assert (len(want), sum(not v[0] for v in want.values())) == (500, 134) == (s["episodes"], s["failed"])
    assert s["rows"] == sum(v[1] for v in want.values())


@pytest.mark.skipif(not (SHARED / "pi05_robocasa").is_dir(), reason="no copy of the released data here")
def test_pi05_robocasa_import_matches_the_released_files(tmp_path):
    want, width = {}, set()
    for k, f in enumerate(sorted((SHARED / "pi05_robocasa" / "probe_data").glob("*.pkl"))):
        for e in _restricted(f):
            assert e["hidden_states"].shape[0] == e["length"]
            width.add(e["hidden_states"].shape[1])
            want[(k, str(e["episode_id"]))] = (bool(e["success"]), int(e["length"]))
    s = import_source("actprobe_pkl", SHARED / "pi05_robocasa", tmp_path / "pi05", "pi05", "pi05")
    sh = read_shard(tmp_path / "pi05", verify=True)
    got = {(int(r.task_id), r.source_episode): (bool(r.success), int(r.n_steps)) for r in sh.episodes.itertuples()}
    assert got == want and width == {1024} == {sh.d}
    assert (len(want), sum(not v[0] for v in want.values()), len(set(k for k, _ in want))) == (897, 140, 18)
    assert sh.activations(0).shape == (s["rows"], 1024)


# ---- bad input: one line naming the file and the episode (or the global); nothing written ------
def _refused(fmt, src, out, *needles):
    with pytest.raises(SourceError) as err:
        import_source(fmt, src, out, "toy", "c")
    msg = str(err.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, msg
    assert not out.exists() and not list(out.parent.glob(f".{out.name}.tmp-*"))
    return msg


def test_truncated_json_line(tmp_path):
    src = write_jsonl(tmp_path / "src")
    f = src / "metrics_logs" / "task_1.jsonl"
    lines = f.read_text().splitlines()
    lines[2] = lines[2][: len(lines[2]) // 2]
    f.write_text("\n".join(lines) + "\n")
    _refused("actprobe_jsonl", src, tmp_path / "out", str(f), "line 3", "truncated or invalid JSON")


def test_step_count_differs_from_length(tmp_path):
    src = write_jsonl(tmp_path / "src")
    f = src / "metrics_logs" / "task_0.jsonl"
    lines = [json.loads(x) for x in f.read_text().splitlines()]
    lines[1]["length"] += 2
    f.write_text("".join(json.dumps(e) + "\n" for e in lines))
    _refused("actprobe_jsonl", src, tmp_path / "out", str(f), f"episode '{lines[1]['episode_id']}'",
             f"has length {lines[1]['length']} but {lines[1]['length'] - 2} steps")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_feature(tmp_path, bad):
    src = write_jsonl(tmp_path / "src")
    f = src / "metrics_logs" / "task_2.jsonl"
    lines = [json.loads(x) for x in f.read_text().splitlines()]
    lines[0]["steps"][4]["chunk_mse"] = bad
    f.write_text("".join(json.dumps(e) + "\n" for e in lines))      # json writes NaN / Infinity
    _refused("actprobe_jsonl", src, tmp_path / "out", str(f), f"episode '{lines[0]['episode_id']}'", "step 4",
             "'chunk_mse'", "must be finite")


def test_hidden_states_of_two_widths(tmp_path):
    src = write_pkl(tmp_path / "src", d=12)
    f = sorted((src / "probe_data").glob("*.pkl"))[1]
    eps = pickle.loads(f.read_bytes())
    eps[3]["hidden_states"] = np.zeros((eps[3]["length"], 8), np.float32)
    f.write_bytes(pickle.dumps(eps))
    _refused("actprobe_pkl", src, tmp_path / "out", str(f), f"episode '{eps[3]['episode_id']}'", "8 wide",
             "has 12")


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickle_naming_a_foreign_global_is_refused_unrun(tmp_path):
    src = write_pkl(tmp_path / "src")
    f = sorted((src / "probe_data").glob("*.pkl"))[0]
    eps = pickle.loads(f.read_bytes())
    evil = _Evil()
    evil.marker = tmp_path / "ran"
    eps[0]["seed"] = evil
    f.write_bytes(pickle.dumps(eps))
    msg = _refused("actprobe_pkl", src, tmp_path / "out", str(f), "the global posix.system")
    assert not (tmp_path / "ran").exists(), "the pickle's code ran"
    assert "not allowed" in msg


@pytest.mark.parametrize("glob", ["builtins.eval", "subprocess.Popen", "numpy.load", "copyreg._reconstructor"])
def test_restricted_unpickler_refuses_other_globals(tmp_path, glob):
    from earlywarn.sources.unpickle import load_pickle

    mod, name = glob.rsplit(".", 1)
    p = tmp_path / "x.pkl"
    p.write_bytes(b"\x80\x04c" + mod.encode() + b"\n" + name.encode() + b"\n)R.")
    with pytest.raises(SourceError, match=f"the global {glob}, which is not allowed"):
        load_pickle(p)


def test_native_failure_time_rules(tmp_path):
    src = write_native(tmp_path / "src")
    E = pd.read_csv(src / "episodes.csv")
    ok = E.index[E["success"]][0]
    E.loc[ok, "failure_t"] = 3
    E.to_csv(src / "episodes.csv", index=False)
    _refused("native", src, tmp_path / "out", f"episode '{E.loc[ok, 'episode_id']}'", "succeeded but has failure_t")
    E.loc[ok, "failure_t"] = None
    bad = E.index[~E["success"]][0]
    E.loc[bad, "failure_t"] = E.loc[bad, "length"] + 5
    E.to_csv(src / "episodes.csv", index=False)
    _refused("native", src, tmp_path / "out", "is outside its steps")
    E.loc[bad, "failure_t"] = None
    E.to_csv(src / "episodes.csv", index=False)
    _refused("native", src, tmp_path / "out", "has no failure_t", "for every failed episode or for none")


def test_a_missing_source_folder_is_one_line(tmp_path):
    for fmt in SOURCES:
        with pytest.raises(SourceError, match="is not a directory"):
            import_source(fmt, tmp_path / "nowhere", tmp_path / "out", "toy", "c")
    assert not (tmp_path / "out").exists()
