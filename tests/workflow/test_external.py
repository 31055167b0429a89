"""Imported collections through the real DAG (docs/external.md): a small generated source of
each kind becomes the external table and figure with provenance that ``earlywarn audit``
checks; bad input stops the import rule with its one line and writes nothing under results/;
a monitor setting never plans an import."""
import json
import pickle
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from helpers_sources import external_config, write_jsonl, write_native, write_pkl
from offline_fixtures import snakemake

EARLYWARN = Path(sys.executable).with_name("earlywarn")


def _study(tmp, fmt, writer, **kw):
    src = writer(tmp / "src")
    cfg = external_config(src, fmt, **kw)
    cf = tmp / "ext.yaml"
    cf.write_text(yaml.safe_dump(cfg))
    return src, cf


def _jobs(out: str) -> dict:
    """{rule: count} of a Snakemake dry-run's job table."""
    block = out.split("Job stats:", 1)[1] if "Job stats:" in out else ""
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\w+)\s+(\d+)\s*$", block, re.M) if m.group(1) != "total"}


@pytest.fixture(scope="module")
def native_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("native")
    src, cf = _study(tmp, "native", write_native)
    res = snakemake(tmp, configfile=cf, cores=2, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return tmp, src, cf


def test_native_source_builds_the_external_outputs(native_study):
    tmp, _, _ = native_study
    tab = (tmp / "paper_outputs" / "tab_external_toy.tex").read_text()
    for f in ("tab_external_toy.tex", "fig_external_time_matched_toy.pdf", "fig_external_time_matched_toy.png"):
        assert (tmp / "paper_outputs" / f).is_file() and (tmp / "paper_outputs" / f"{f}.prov.json").is_file()
    # failure times given: step AUROC is a number, and every registered kind that reads what the
    # source holds has a row (hidden states -> the layer monitors; features -> featprobe)
    assert "no failure time" not in tab and "the source gives them" in tab
    for name in ("Logistic probe", "SAFE-style MLP", "Step features (logistic)", "Task failure rate",
                 "Step index", "Full-episode length (diagnostic)"):
        assert name in tab, name
    assert "Robot state" not in tab          # no robot state in the source: left out, not a row of --
    prov = json.loads((tmp / "paper_outputs" / "tab_external_toy.tex.prov.json").read_text())
    assert set(prov["source_files"]) == {str(p) for p in (tmp / "src").rglob("*") if p.is_file()}
    res = subprocess.run([str(EARLYWARN), "audit", "--shards", "paper_outputs/tab_external_toy.tex"], cwd=tmp,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout
    assert "(source of results/imported/toy/c)" in res.stdout


def test_a_changed_source_file_fails_the_audit(native_study):
    tmp, src, _ = native_study
    f = src / "steps.csv"
    keep = f.read_bytes()
    try:
        f.write_bytes(keep + b"\n")
        res = subprocess.run([str(EARLYWARN), "audit", "paper_outputs/tab_external_toy.tex"], cwd=tmp,
                             capture_output=True, text=True)
        assert res.returncode == 1 and "CHANGED" in res.stdout and "steps.csv (source of" in res.stdout
    finally:
        f.write_bytes(keep)


def test_a_monitor_setting_plans_no_import(native_study):
    tmp, src, cf = native_study
    res = snakemake(tmp, "-n", "--config", "fit={logistic_c: 0.25}", configfile=cf)
    jobs = _jobs(res.stdout)
    assert res.returncode == 0 and jobs.get("fit", 0) >= 2, res.stdout[-2000:]
    assert "import_source" not in jobs
    # while a change of the source does plan it (the check above can fail)
    other = tmp / "src2"
    other.mkdir(exist_ok=True)
    for p in src.rglob("*"):
        if p.is_file():
            (other / p.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (other / p.relative_to(src)).write_bytes(p.read_bytes())
    cfg = yaml.safe_load(cf.read_text())
    cfg["collections"]["c"]["source"]["path"] = str(other)
    cf2 = tmp / "ext2.yaml"
    cf2.write_text(yaml.safe_dump(cfg))
    assert "import_source" in _jobs(snakemake(tmp, "-n", configfile=cf2).stdout)


def test_outcome_only_source_says_no_failure_time(tmp_path):
    _, cf = _study(tmp_path, "actprobe_jsonl", write_jsonl)
    target = "paper_outputs/tab_external_toy.tex"
    res = snakemake(tmp_path, target, configfile=cf, cores=2, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    tab = (tmp_path / target).read_text()
    assert "no failure time" in tab and "this source gives none" in tab
    assert "Logistic probe" not in tab       # no hidden states: no layer monitor
    assert "Step features (logistic)" in tab


# ---- bad input through the DAG: one line, non-zero exit, nothing under results/ ----------------
def _truncate(src):
    f = src / "metrics_logs" / "task_1.jsonl"
    lines = f.read_text().splitlines()
    lines[0] = lines[0][:40]
    f.write_text("\n".join(lines) + "\n")
    return [str(f), "line 1: truncated or invalid JSON"]


def _length(src):
    f = src / "metrics_logs" / "task_0.jsonl"
    eps = [json.loads(x) for x in f.read_text().splitlines()]
    eps[2]["length"] = 999
    f.write_text("".join(json.dumps(e) + "\n" for e in eps))
    return [str(f), f"episode '{eps[2]['episode_id']}'", "has length 999 but"]


def _nan(src):
    f = src / "metrics_logs" / "task_2.jsonl"
    eps = [json.loads(x) for x in f.read_text().splitlines()]
    eps[1]["steps"][3]["eef_z"] = float("inf")
    f.write_text("".join(json.dumps(e) + "\n" for e in eps))
    return [str(f), f"episode '{eps[1]['episode_id']}'", "step 3: feature 'eef_z' is inf"]


def _widths(src):
    f = sorted((src / "probe_data").glob("*.pkl"))[2]
    eps = pickle.loads(f.read_bytes())
    eps[1]["hidden_states"] = np.zeros((eps[1]["length"], 5), np.float32)
    f.write_bytes(pickle.dumps(eps))
    return [str(f), f"episode '{eps[1]['episode_id']}'", "are 5 wide"]


def _foreign(src):
    f = sorted((src / "probe_data").glob("*.pkl"))[0]
    f.write_bytes(b"\x80\x04cos\nsystem\n(Vtouch " + str(src / "ran").encode() + b"\ntR.")
    return [str(f), "the global os.system, which is not allowed"]


BAD = {"truncated_json_line": ("actprobe_jsonl", write_jsonl, _truncate),
       "step_count_not_length": ("actprobe_jsonl", write_jsonl, _length),
       "inf_feature": ("actprobe_jsonl", write_jsonl, _nan),
       "two_hidden_widths": ("actprobe_pkl", write_pkl, _widths),
       "pickle_names_os_system": ("actprobe_pkl", write_pkl, _foreign)}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_source_stops_the_import_rule(tmp_path, case):
    fmt, writer, spoil = BAD[case]
    src, cf = _study(tmp_path, fmt, writer)
    needles = spoil(src)
    res = snakemake(tmp_path, "results/imported/toy/c", configfile=cf)
    out = res.stdout + res.stderr
    assert res.returncode != 0
    line = next((ln for ln in out.splitlines() if needles[0] in ln and "source:" in ln), None)
    assert line is not None, out[-3000:]
    for n in needles[1:]:
        assert n in line, line
    results = tmp_path / "results"
    assert not results.exists() or not [p for p in results.rglob("*") if p.is_file()]
    assert not (src / "ran").exists()
