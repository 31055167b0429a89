"""`earlywarn audit paper_outputs/<name>.tex`: every input's sha256 still matches, and which
trace shards the numbers came from; a changed input or shard is reported with exit status 1."""
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offline_fixtures import built_study

EARLYWARN = Path(sys.executable).with_name("earlywarn")


def _audit(cwd, *args):
    return subprocess.run([str(EARLYWARN), "audit", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.fixture(scope="module")
def work():
    return built_study()


def test_fresh_output_audits_clean_and_names_its_shards(work):
    res = _audit(work, "paper_outputs/tab_layer_performance.tex")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "every recorded input still matches" in res.stdout
    # matched_reset: fit and evaluation on collection main (seed 7); rows from the occlusion shard
    assert "results/rollouts/minivla/occlusion/task0/seed7" in res.stdout
    assert "seed8" not in res.stdout
    assert "CHANGED" not in res.stdout and "MISSING" not in res.stdout


def test_heldout_table_traces_back_to_fit_and_evaluation_shards(work):
    res = _audit(work, "paper_outputs/tab_layer_performance_heldout.tex")
    assert res.returncode == 0, res.stdout
    for s in ("occlusion/task0/seed7", "occlusion/task0/seed8", "clean/task0/seed9"):
        assert f"results/rollouts/minivla/{s}" in res.stdout


@pytest.fixture()
def copy(work, tmp_path):
    dst = tmp_path / "w"
    shutil.copytree(work, dst, ignore=shutil.ignore_patterns(".snakemake"))
    return dst


def test_changed_intermediate_is_reported(copy):
    p = copy / "results" / "metrics" / "minivla" / "K5" / "matched_reset.parquet"
    p.write_bytes(p.read_bytes() + b"\0")
    res = _audit(copy, "paper_outputs/tab_layer_performance.tex")
    assert res.returncode == 1
    assert "CHANGED  results/metrics/minivla/K5/matched_reset.parquet" in res.stdout


def test_changed_table_is_reported(copy):
    p = copy / "paper_outputs" / "tab_transfer.tex"
    p.write_text(p.read_text().replace("0.", "9.", 1))
    res = _audit(copy, "paper_outputs/tab_transfer.tex")
    assert res.returncode == 1 and "CHANGED  paper_outputs/tab_transfer.tex" in res.stdout


def test_changed_shard_activations_found_with_shards_flag(copy):
    p = copy / "results" / "rollouts" / "minivla" / "occlusion" / "task0" / "seed7" / "activations" / "L01.npy"
    a = np.load(p)
    a[0, 0] += 1
    np.save(p, a)
    assert _audit(copy, "paper_outputs/tab_layer_performance.tex").returncode == 0   # manifests still match
    res = _audit(copy, "--shards", "paper_outputs/tab_layer_performance.tex")
    assert res.returncode == 1 and "L01.npy does not match its manifest checksum" in res.stdout


def test_no_record(tmp_path):
    (tmp_path / "x.tex").write_text("x")
    res = _audit(tmp_path, "x.tex")
    assert res.returncode == 2 and "no provenance record" in res.stdout


def test_a_shard_breaking_the_trace_contract_is_reported_with_shards_flag(copy):
    """A NaN written into world.parquet with its checksum updated passes the checksums; --shards
    checks the content against the trace contract and names shard, file, column and row."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from earlywarn.traces.shard import sha256_file

    sh = copy / "results" / "rollouts" / "minivla" / "occlusion" / "task0" / "seed7"
    tab = pq.read_table(sh / "world.parquet")
    vals = tab.column("eef_z").to_pylist()
    vals[4] = float("nan")
    i = tab.column_names.index("eef_z")
    pq.write_table(tab.set_column(i, tab.schema.field(i), pa.array(vals, pa.float32())), sh / "world.parquet")
    m = json.loads((sh / "manifest.json").read_text())
    m["files"]["world.parquet"] = sha256_file(sh / "world.parquet")
    (sh / "manifest.json").write_text(json.dumps(m))
    res = _audit(copy, "--shards", "paper_outputs/tab_layer_performance.tex")
    assert res.returncode == 1
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("INVALID")]
    assert len(line) == 1 and "world.parquet row 4 (episode 'minivla/occlusion/t0/s7/r00', t = 4) column eef_z is NaN" \
        in line[0], res.stdout
