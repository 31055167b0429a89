"""The label audit: contact sheets of the frames around τ, and an audit file whose verdicts the
label stage applies (a corrected τ moves the labels; an excluded episode leaves the study)."""
import json

import numpy as np
import pandas as pd
import pytest

from earlywarn import stages
from earlywarn.analysis.audit import AuditError, apply_audit, audit_collection, read_audit_file, sheet_steps
from earlywarn.traces.shard import read_shard, write_shard
from earlywarn.traces.synthetic import make_shard, synthetic_frames

LABEL_CFG = {"labels": {"horizon_k": 5, "band_factor": 3, "post_failure": "exclude", "audit_file": None}}


@pytest.fixture()
def shard(tmp_path):
    e, s, a = make_shard("minivla", "occlusion", 0, 7, list(range(8)), layers=(0,), d=8, success_p=0.3)
    return write_shard(tmp_path / "occ", e, s, a, {"policy": "minivla", "site": "mlp.down_proj"},
                       frames=synthetic_frames(s))


def _failed(sh):
    eps = read_shard(sh).episodes
    return eps[~eps["success"]].reset_index(drop=True)


def _csv(path, rows):
    path.write_text("episode_id,verdict,tau\n" + "".join(f"{e},{v},{t}\n" for e, v, t in rows))
    return path


def test_audit_file_errors_name_the_file_and_row(tmp_path):
    with pytest.raises(AuditError, match=r"row 3: verdict 'maybe' is not allowed \(allowed values: ok, wrong, exclude\)"):
        read_audit_file(_csv(tmp_path / "a.csv", [("e1", "ok", ""), ("e2", "maybe", "")]))
    with pytest.raises(AuditError, match=r"row 2: verdict wrong needs the corrected tau"):
        read_audit_file(_csv(tmp_path / "b.csv", [("e1", "wrong", "")]))
    with pytest.raises(AuditError, match=r"episode 'e1' appears twice"):
        read_audit_file(_csv(tmp_path / "c.csv", [("e1", "ok", ""), ("e1", "exclude", "")]))
    (tmp_path / "d.csv").write_text("episode,verdict\ne1,ok\n")
    with pytest.raises(AuditError, match=r"d.csv: missing column\(s\) episode_id, tau"):
        read_audit_file(tmp_path / "d.csv")


def test_verdicts_correct_exclude_and_confirm(shard, tmp_path):
    f = _failed(shard)
    a, b, c = f["episode_id"][:3]
    n = int(f["n_steps"][0])
    audit = read_audit_file(_csv(tmp_path / "v.csv", [(a, "wrong", 7), (b, "exclude", ""), (c, "ok", ""),
                                                      ("other/collection/ep", "exclude", "")]))
    eps, summary = apply_audit(read_shard(shard).episodes, audit, "v.csv")
    assert summary == {"ok": 1, "wrong": 1, "exclude": 1}
    e = eps.set_index("episode_id")
    assert e.loc[a, "failure_t"] == 7 and e.loc[a, "tau_detected"] == f["failure_t"][0] and e.loc[a, "audit"] == "wrong"
    assert b not in e.index and e.loc[c, "audit"] == "ok"
    with pytest.raises(AuditError, match=rf"episode '{a}' tau = {n} is outside \[0, {n}\)"):
        apply_audit(read_shard(shard).episodes, read_audit_file(_csv(tmp_path / "w.csv", [(a, "wrong", n)])))
    ok = read_shard(shard).episodes
    won = ok.loc[ok["success"], "episode_id"].iloc[0]
    with pytest.raises(AuditError, match="succeeded, it has no tau to correct"):
        apply_audit(ok, read_audit_file(_csv(tmp_path / "s.csv", [(won, "wrong", 3)])))


def test_the_label_stage_applies_the_audit_file(shard, tmp_path):
    f = _failed(shard)
    a, b = f["episode_id"][:2]
    path = _csv(tmp_path / "audit.csv", [(a, "wrong", 9), (b, "exclude", "")])
    cfg = {"labels": dict(LABEL_CFG["labels"], audit_file=str(path))}
    out = tmp_path / "labels.parquet"
    stages.label(stages.Named(shards=[str(shard)], audit=[str(path)]), stages.Named(labels=str(out)),
                 stages.Named(collection="main", cfg=cfg), [str(tmp_path / "label.log")])
    lab = pd.read_parquet(out)
    la = lab[lab["episode_id"] == a]
    assert (la["tau"] == 9).all() and la.loc[la["y"] == 1, "t"].tolist() == list(range(4, 10))   # 0 <= 9 - t <= 5
    assert b not in set(lab["episode_id"]) and set(lab.loc[lab["episode_id"] == a, "audit"]) == {"wrong"}
    prov = json.loads((tmp_path / "labels.parquet.prov.json").read_text())
    assert prov["audit"] == {"file": str(path), "ok": 0, "wrong": 1, "exclude": 1}
    assert str(path) in prov["inputs"]                      # its sha256 is recorded


def test_contact_sheets_and_index_of_every_failed_episode(shard, tmp_path):
    f = _failed(shard)
    summary = audit_collection([read_shard(shard)], "main", 5, tmp_path / "index.html", tmp_path / "sheets")
    assert summary["failed"] == len(f) and sum(summary["kinds"].values()) == len(f)
    page = (tmp_path / "index.html").read_text()
    for e in f.itertuples():
        png = tmp_path / "sheets" / (e.episode_id.replace("/", "_") + ".png")
        assert png.stat().st_size > 2000 and f"sheets/{png.name}" in page
        assert f"<td>{e.failure_kind}</td><td>{int(e.failure_t)}</td>" in page


def test_sheet_steps_cover_tau_minus_k_to_tau_plus_5():
    assert sheet_steps(40, 60, 15) == sorted(set(range(25, 46, 2)) | {40})
    assert sheet_steps(3, 6, 15) == [0, 1, 2, 3, 4, 5]          # clipped to the episode
    assert 59 in sheet_steps(59, 60, 15)
