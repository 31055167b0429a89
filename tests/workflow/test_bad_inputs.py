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
