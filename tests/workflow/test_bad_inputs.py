"""A bad input through real Snakemake: the stage that reads it fails (exit status != 0) with the
one-line error naming the file, layer and row, and leaves no output of its own behind."""
import json

import numpy as np

from earlywarn.traces.shard import layer_file, sha256_file
from offline_fixtures import snakemake, tiny_config, write_config, write_shards


def test_nan_activation_stops_the_fit_rule(tmp_path):
    cfg = tiny_config(env={"tasks": [0]})
    write_shards(tmp_path, cfg)
    sh = tmp_path / "results" / "rollouts" / "minivla" / "occlusion" / "task0" / "seed7"
    a = np.load(sh / layer_file(2))
    a[3, 0] = np.nan
    np.save(sh / layer_file(2), a)
    m = json.loads((sh / "manifest.json").read_text())
    m["files"][layer_file(2)] = sha256_file(sh / layer_file(2))
    (sh / "manifest.json").write_text(json.dumps(m))
    target = "results/monitors/minivla/K5/matched_reset.npz"
    res = snakemake(tmp_path, target, configfile=write_config(tmp_path, cfg), cores=1)
    out = res.stdout + res.stderr
    assert res.returncode != 0
    assert "occlusion/task0/seed7/activations/L02.npy row 3 (layer 2" in out and "holds NaN or inf" in out
    assert not (tmp_path / target).exists() and not (tmp_path / (target + ".prov.json")).exists()
    assert (tmp_path / "results" / "labels" / "minivla" / "K5" / "main.parquet").exists()   # upstream kept


def _corrupt(shard, rel, col, row, value):
    """Set one value of a parquet file of a shard (the manifest's checksum updated)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tab = pq.read_table(shard / rel)
    vals = tab.column(col).to_pylist()
    vals[row] = value
    i = tab.column_names.index(col)
    pq.write_table(tab.set_column(i, tab.schema.field(i), pa.array(vals, tab.column(col).type)), shard / rel)
    m = json.loads((shard / "manifest.json").read_text())
    m["files"][rel] = sha256_file(shard / rel)
    (shard / "manifest.json").write_text(json.dumps(m))
    steps = pq.read_table(shard / "steps.parquet")
    return steps.column("episode_id")[row].as_py(), steps.column("t")[row].as_py()


def test_nan_or_inf_in_the_world_or_robot_state_stops_the_label_stage(tmp_path):
    """Issue 45: a NaN in world.parquet's eef_z, an inf in an object's position, a NaN in the
    robot state of steps.parquet, one per collection (--keep-going): each collection's events
    rule fails with the one line naming the shard, file, column, row and episode, and neither its
    events table nor its labels are written."""
    cfg = tiny_config(env={"tasks": [0]})
    write_shards(tmp_path, cfg)
    root = tmp_path / "results" / "rollouts" / "minivla"
    cases = {"main": (root / "occlusion" / "task0" / "seed7", "world.parquet", "eef_z", 12, float("nan"), "NaN"),
             "test": (root / "occlusion" / "task0" / "seed8", "world.parquet", "pos_block_1_z", 20, float("inf"), "inf"),
             "calib": (root / "clean" / "task0" / "seed9", "steps.parquet", "eef_x", 30, float("nan"), "NaN")}
    want = {}
    for col, (sh, rel, c, row, v, word) in cases.items():
        eid, t = _corrupt(sh, rel, c, row, v)
        want[col] = (f"trace: {sh.relative_to(tmp_path)}/{rel} row {row} (episode {eid!r}, t = {t}) column {c} "
                     f"is {word}")
    targets = [f"results/labels/minivla/K5/{c}.parquet" for c in cases]
    res = snakemake(tmp_path, *targets, "--keep-going", configfile=write_config(tmp_path, cfg), cores=1)
    out = res.stdout + res.stderr
    assert res.returncode != 0
    for col, line in want.items():
        assert line in out, (line, out[-3000:])
        assert not (tmp_path / "results" / "events" / "minivla" / f"{col}.parquet").exists()
        assert not (tmp_path / f"results/labels/minivla/K5/{col}.parquet").exists()
        assert not (tmp_path / f"results/labels/minivla/K5/{col}.parquet.prov.json").exists()
