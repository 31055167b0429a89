"""The warning controller step by step, calibration, and lead time inside [τ−W, τ] with false
alarms apart."""
import numpy as np
import pandas as pd
import pytest

from earlywarn.analysis.warnings import (WarningController, calibrate_threshold, episode_outcome, replay, replay_frame,
                              summarize, warning_table)


def test_state_machine_step_by_step():
    c = WarningController(0.5, consecutive=2, active_steps=3, cooldown=5)
    seq = [0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9]
    got = [c.step(s) for s in seq]
    active = [a for a, _ in got]
    onset = [o for _, o in got]
    #          t: 0  1  2  3  4  5  6  7  8  9 10 11 12
    # crossing #1 at 0, onset at 1 (2nd consecutive), active 1..3, cooldown 4..8, count again 9, onset 10
    assert onset == [False, True, False, False, False, False, False, False, False, False, True, False, False]
    assert active == [False, True, True, True, False, False, False, False, False, False, True, True, True]


def test_non_consecutive_crossings_reset_the_count_and_nan_never_crosses():
    a, o = replay(np.array([0.9, 0.1, 0.9, np.nan, 0.9, 0.2, 0.9, 0.9]), 0.5, 2, 3, 5)
    assert list(np.flatnonzero(o)) == [7]
    assert list(np.flatnonzero(a)) == [7]
    # the threshold is strict: equal to theta does not cross
    _, o = replay(np.array([0.5, 0.5, 0.5]), 0.5, 2, 3, 5)
    assert not o.any()


def test_crossings_during_cooldown_do_not_count():
    s = np.array([1, 1, 1, 1, 1, 0, 0, 0, 0, 1, 1, 1], float)
    a, o = replay(s, 0.5, consecutive=2, active_steps=1, cooldown=3)
    # onset at 1 (active 1 only), cooldown 2..4, idle from 5; 9,10 -> onset at 10
    assert list(np.flatnonzero(o)) == [1, 10]
    assert list(np.flatnonzero(a)) == [1, 10]


def test_threshold_is_the_percentile_of_clean_scores():
    s = np.r_[np.arange(100.0), np.nan]
    assert calibrate_threshold(s, 95) == pytest.approx(np.percentile(np.arange(100.0), 95))
    assert np.isnan(calibrate_threshold(np.array([np.nan]), 95))


def test_lead_time_counts_only_onsets_inside_the_window():
    t = np.arange(100)
    onset = np.zeros(100, bool)
    onset[[10, 50, 70, 85]] = True
    out = episode_outcome(t, onset, onset, tau=90.0, window=30.0)
    # window [60, 90]: first onset inside is 70 -> lead 20; 10 and 50 are false alarms
    assert out["lead"] == 20 and out["n_false"] == 2 and out["n_onsets"] == 4
    # the original's first-onset-anywhere lead time would have been 80 (flaw 6)
    none = episode_outcome(t, onset, onset, tau=40.0, window=15.0)
    assert np.isnan(none["lead"]) and none["n_false"] == 1
    succ = episode_outcome(t, onset, onset, tau=np.nan, window=30.0)
    assert np.isnan(succ["lead"]) and succ["n_false"] == 4


def _frame():
    rows = []
    for e, (succ, tau) in enumerate([(False, 30), (False, 40), (True, None), (True, None)]):
        n = 50 if succ else tau + 1                     # post-failure steps are not in score tables
        for t in range(n):
            s = 1.0 if (not succ and tau - 4 <= t <= tau) else 0.0
            if e == 1 and t in (2, 3):
                s = 1.0                                 # an early false alarm
            rows.append({"fold": "all", "partition": "evaluate", "episode_id": f"e{e}", "shift": "occlusion",
                         "success": succ, "t": t, "tau": np.nan if succ else float(tau), "y": 0, "keep": True,
                         "logistic_L01": s})
    return pd.DataFrame(rows)


def test_replay_frame_and_summary():
    out = replay_frame(_frame(), "logistic_L01", 0.5, window=15, consecutive=2, active_steps=3, cooldown=5)
    o = out.set_index("episode_id")
    assert o.loc["e0", "lead"] == 3 and o.loc["e0", "n_false"] == 0     # onset at tau-3
    assert o.loc["e1", "lead"] == 3 and o.loc["e1", "n_false"] == 1     # early onset at 3 is a false alarm
    assert o.loc["e2", "n_onsets"] == 0
    s = summarize(out)
    assert s["detected"] == 1.0 and s["lead_mean"] == 3 and s["false_per_ep"] == 0.25
    assert s["onsets_per_ep"] == pytest.approx(3 / 4)
    assert s["pct_active"] == pytest.approx(100 * 9 / (31 + 41 + 50 + 50))


def test_warning_table_calibrates_on_clean_calibrate_steps():
    ev = _frame()
    cal = ev.copy()
    cal["partition"], cal["shift"] = "calibrate", "clean"
    cal["logistic_L01"] = np.linspace(0, 1, len(cal))
    tab = warning_table(pd.concat([ev, cal]), [("logistic", 1, "logistic_L01")], K=5, percentile=95)
    r = tab[tab["partition"] == "evaluate"].iloc[0]
    assert r["threshold"] == pytest.approx(np.percentile(cal["logistic_L01"], 95))
    assert r["window"] == 15 and r["detected"] == 1.0


def test_censored_episodes_are_not_counted_as_missed_failures():
    """An aborted episode (no failure time: censored) is not a failure the controller missed."""
    from earlywarn.analysis.warnings import replay_frame, summarize

    rows = []
    for eid, tau, success in (("failed", 10.0, False), ("aborted", np.nan, False), ("ok", np.nan, True)):
        for t in range(12):
            rows.append({"episode_id": eid, "t": t, "tau": tau, "success": success,
                         "warning_active": eid != "ok" and t in (7, 8, 9)})
    out = replay_frame(pd.DataFrame(rows), "warning_active", np.nan, 15, active_col="warning_active")
    assert out.set_index("episode_id")["censored"].to_dict() == {"aborted": True, "failed": False, "ok": False}
    s = summarize(out)
    assert (s["n_failed"], s["n_censored"], s["detected"]) == (1, 1, 1.0)    # not 1 of 2
    assert s["lead_mean"] == 3.0 and s["n_episodes"] == 3
