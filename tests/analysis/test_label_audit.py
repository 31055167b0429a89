"""The label audit: a sheet per episode (progress, events, frames around the onset and the
confirmation), and an audit file whose verdicts the events stage applies (a corrected onset moves
τ; a not_failure leaves the labels; precision and timing error are counted)."""
import json

import pandas as pd
import pytest

from earlywarn import stages
from earlywarn.analysis.audit import (AuditError, apply_audit, audit_collection, audit_figures, read_audit_file,
                                      sheet_name, sheet_steps)
from earlywarn.analysis.detectors import DetectorParams, failure_times
from earlywarn.traces.shard import write_shard
from earlywarn.traces.synthetic import WORLD_SPEC, make_shard, synthetic_frames
from earlywarn.traces.traceset import TraceSet

CFG = {"labels": {"horizon_k": 5, "band_factor": 3, "post_failure": "exclude", "audit_file": None, "tau": "onset",
                  "detectors": {}}}


@pytest.fixture()
def shard(tmp_path):
    e, s, a, w = make_shard("minivla", "occlusion", 0, 7, list(range(10)), layers=(0,), d=8, success_p=0.3)
    return write_shard(tmp_path / "occ", e, s, a, {"policy": "minivla", "site": "mlp.down_proj", "world": WORLD_SPEC},
                       w, frames=synthetic_frames(s))


def _events(sh, tau="onset"):
    return failure_times(TraceSet([sh]), DetectorParams(), tau)


def _failed(sh):
    eps = _events(sh)
    return eps[~eps["success"]].reset_index(drop=True)


def _csv(path, rows):
    path.write_text("episode_id,verdict,tau,note\n" + "".join(f"{e},{v},{t},n\n" for e, v, t in rows))
    return path


def test_audit_file_errors_name_the_file_and_row(tmp_path):
    with pytest.raises(AuditError, match=r"row 3: verdict 'maybe' is not allowed "
                                         r"\(allowed values: right, wrong, not_failure\)"):
        read_audit_file(_csv(tmp_path / "a.csv", [("e1", "right", ""), ("e2", "maybe", "")]))
    with pytest.raises(AuditError, match=r"row 2: verdict wrong needs the onset the reviewer sees \(tau\)"):
        read_audit_file(_csv(tmp_path / "b.csv", [("e1", "wrong", "")]))
    with pytest.raises(AuditError, match=r"episode 'e1' appears twice"):
        read_audit_file(_csv(tmp_path / "c.csv", [("e1", "right", ""), ("e1", "not_failure", "")]))
    (tmp_path / "d.csv").write_text("episode,verdict\ne1,right\n")
    with pytest.raises(AuditError, match=r"d.csv: missing column\(s\) episode_id, tau"):
        read_audit_file(tmp_path / "d.csv")
    old = read_audit_file(_csv(tmp_path / "e.csv", [("e1", "ok", ""), ("e2", "exclude", "")]))
    assert list(old["verdict"]) == ["right", "not_failure"]          # the older names still read


def test_verdicts_move_tau_exclude_and_measure_the_timing(shard, tmp_path):
    f = _failed(shard)
    a, b, c, d = f["episode_id"][:4]
    on = dict(zip(f["episode_id"], f["tau_onset"].astype(int)))
    audit = read_audit_file(_csv(tmp_path / "v.csv", [(a, "wrong", 7), (b, "not_failure", ""), (c, "right", ""),
                                                      (d, "right", on[d] + 2), ("other/collection/ep", "wrong", 3)]))
    eps, summary = apply_audit(_events(shard), audit, "v.csv")
    assert summary == {"right": 2, "wrong": 1, "not_failure": 1, "stale": 0}
    e = eps.set_index("episode_id")
    assert e.loc[a, "failure_t"] == 7 and e.loc[a, "tau_detected"] == on[a] and e.loc[a, "timing_error"] == 7 - on[a]
    assert bool(e.loc[b, "excluded"]) and not e.drop(index=b)["excluded"].any()
    assert e.loc[c, "failure_t"] == on[c] and e.loc[c, "timing_error"] == 0
    assert e.loc[d, "failure_t"] == on[d] and e.loc[d, "timing_error"] == 2      # right: tau stays, error measured
    fig = audit_figures(eps)
    assert fig["reviewed_failed"] == 4 and fig["precision"] == 0.5
    assert fig["median_abs_timing_error"] == sorted([abs(7 - on[a]), 0, 2])[1]
    # labels.tau = confirm: the corrected onset moves τ by the detected confirmation delay too
    conf, _ = apply_audit(_events(shard, "confirm"), audit, "v.csv", tau="confirm")
    ca = conf.set_index("episode_id").loc[a]
    assert ca["failure_t"] == 7 + int(ca["tau_confirm"]) - int(ca["tau_onset"])
    n = int(f["n_steps"][0])
    with pytest.raises(AuditError, match=rf"episode '{a}' tau = {n} is outside \[0, {n}\)"):
        apply_audit(_events(shard), read_audit_file(_csv(tmp_path / "w.csv", [(a, "wrong", n)])))
    ok = _events(shard)
    won = ok.loc[ok["success"], "episode_id"].iloc[0]
    with pytest.raises(AuditError, match="succeeded: its verdict is right or wrong"):
        apply_audit(ok, read_audit_file(_csv(tmp_path / "s.csv", [(won, "not_failure", "")])))


def test_a_verdict_given_on_another_onset_is_stale_and_not_applied(shard, tmp_path):
    f = _failed(shard)
    a, b, c = f["episode_id"][:3]
    on = dict(zip(f["episode_id"], f["tau_onset"].astype(int)))
    (tmp_path / "v.csv").write_text(
        "episode_id,verdict,tau,onset,note\n"
        f"{a},wrong,{on[a] + 9},{on[a] + 1},judged a detector that said onset+1\n"   # stale
        f"{b},right,,{on[b]},judged this very onset\n"
        f"{c},wrong,{on[c] + 4},,no onset recorded: applies\n")
    eps, summary = apply_audit(_events(shard), read_audit_file(tmp_path / "v.csv"), "v.csv")
    assert summary == {"right": 1, "wrong": 1, "not_failure": 0, "stale": 1}
    e = eps.set_index("episode_id")
    assert e.loc[a, "audit"] == "stale" and e.loc[a, "failure_t"] == on[a] and pd.isna(e.loc[a, "timing_error"])
    assert e.loc[b, "audit"] == "right" and e.loc[c, "failure_t"] == on[c] + 4
    fig = audit_figures(eps)
    assert fig["stale"] == 1 and fig["reviewed_failed"] == 2 and fig["precision"] == 0.5
    # a verdict on a failure (it has an onset) naming an episode that succeeded here: stale too
    won = eps.loc[eps["success"], "episode_id"].iloc[0]
    (tmp_path / "s.csv").write_text(f"episode_id,verdict,tau,onset\n{won},wrong,3,5\n")
    eps2, summary2 = apply_audit(_events(shard), read_audit_file(tmp_path / "s.csv"), "s.csv")
    assert summary2["stale"] == 1 and eps2.set_index("episode_id").loc[won, "audit"] == "stale"
    (tmp_path / "bad.csv").write_text("episode_id,verdict,tau,onset\ne1,right,,soon\n")
    with pytest.raises(AuditError, match=r"bad.csv row 2: onset 'soon' is not a step"):
        read_audit_file(tmp_path / "bad.csv")


def test_the_events_stage_applies_the_audit_file_and_the_labels_follow(shard, tmp_path):
    f = _failed(shard)
    a, b = f["episode_id"][:2]
    path = _csv(tmp_path / "audit.csv", [(a, "wrong", 9), (b, "not_failure", "")])
    cfg = {"labels": dict(CFG["labels"], audit_file=str(path))}
    ev = tmp_path / "events.parquet"
    stages.events(stages.Named(shards=[str(shard)], audit=[str(path)]), stages.Named(events=str(ev)),
                  stages.Named(collection="main", cfg=cfg), [str(tmp_path / "events.log")])
    prov = json.loads((tmp_path / "events.parquet.prov.json").read_text())
    assert prov["audit"] == {"file": str(path), "right": 0, "wrong": 1, "not_failure": 1, "stale": 0}
    assert prov["tau"] == "onset" and prov["detectors"]["window"] == 25
    assert str(path) in prov["inputs"]                      # its sha256 is recorded
    out = tmp_path / "labels.parquet"
    stages.label(stages.Named(shards=[str(shard)], events=str(ev)), stages.Named(labels=str(out)),
                 stages.Named(collection="main", cfg=cfg), [str(tmp_path / "label.log")])
    lab = pd.read_parquet(out)
    la = lab[lab["episode_id"] == a]
    assert (la["tau"] == 9).all() and la.loc[la["y"] == 1, "t"].tolist() == list(range(4, 9))   # 1 <= 9 - t <= 5
    assert b not in set(lab["episode_id"]) and set(la["audit"]) == {"wrong"}


def test_a_sheet_for_every_episode_failed_first(shard, tmp_path):
    ts = TraceSet([shard])
    ev = _events(shard)
    summary = audit_collection(ts, ev, "main", DetectorParams(), tmp_path / "index.html", tmp_path / "sheets")
    n_f = int((~ev["success"]).sum())
    assert summary["failed"] == n_f and summary["sheets"] == len(ev) and sum(summary["kinds"].values()) == len(ev)
    page = (tmp_path / "index.html").read_text()
    pos = []
    for e in ev.itertuples():
        jpg = tmp_path / "sheets" / sheet_name(e.episode_id)
        assert jpg.stat().st_size > 5000 and f"sheets/{jpg.name}" in page
        pos.append((page.index(f"<tr id='{e.episode_id}'>"), bool(e.success)))
        if not e.success:
            assert f"<td>{e.failure_kind}</td><td>onset {int(e.tau_onset)}, confirm {int(e.tau_confirm)}</td>" in page
    assert [s for _, s in sorted(pos)] == sorted(s for _, s in pos)          # every failure above every success


def test_sheet_steps_around_the_onset_and_the_confirmation():
    assert sheet_steps({"tau_onset": 40, "tau_confirm": 65}, 100) == [20, 30, 40, 50, 65, 99]
    assert sheet_steps({"tau_onset": 3, "tau_confirm": 28}, 30) == [0, 3, 13, 28, 29]     # clipped, unique
    ok = sheet_steps({"tau_onset": None, "events": json.dumps([{"kind": "pause", "t_onset": 33}])}, 101)
    assert ok == [0, 25, 33, 50, 75, 100]              # the last step (the success) is shown
    two = json.dumps([{"kind": "pause", "t_onset": 10}, {"kind": "pause", "t_onset": 60}, {"kind": "pause", "t_onset": 80}])
    assert sheet_steps({"tau_onset": None, "events": two}, 31) == [0, 10, 20, 30]   # two pauses, clipped, unique
