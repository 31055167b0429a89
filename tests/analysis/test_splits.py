"""Protocols: matched_reset shares episodes; heldout/task_holdout partitions are disjoint."""
import pandas as pd
import pytest

from earlywarn.analysis.splits import SplitError, check_disjoint, make_split


def _col(seed, resets, shifts=("clean", "occlusion"), tasks=(0, 1)):
    rows = []
    for s in shifts:
        for t in tasks:
            for r in resets:
                rows.append({"episode_id": f"p/{s}/t{t}/s{seed}/r{r:02d}", "shift": s, "task_id": t,
                             "seed": seed, "reset_id": r, "success": (r + t) % 2 == 0})
    return pd.DataFrame(rows)


EPS = {"main": _col(7, range(0, 6)), "test": _col(8, range(20, 26)), "calib": _col(9, range(40, 44), ("clean",))}
ALL = pd.concat(EPS.values(), ignore_index=True)


def test_matched_reset_fits_and_evaluates_on_the_same_episodes():
    spec = {"fit": "main", "calibrate": "main", "evaluate": "main"}
    sp = make_split("matched_reset", spec, EPS, "occlusion")
    f = sp["folds"][0]
    assert set(f["fit"]) <= set(f["evaluate"])
    fit = ALL.set_index("episode_id").loc[f["fit"]]
    assert set(fit["shift"]) == {"occlusion"}               # the study's fitting set: the fit shift only
    with_clean = ALL.set_index("episode_id").loc[make_split("matched_reset", spec, EPS, "occlusion",
                                                            clean_successes=True)["folds"][0]["fit"]]
    assert set(with_clean["shift"]) == {"occlusion", "clean"}       # the option adds clean successes
    assert with_clean.loc[with_clean["shift"] == "clean", "success"].all()
    cal = ALL.set_index("episode_id").loc[f["calibrate"]]
    assert set(cal["shift"]) == {"clean"}


def test_heldout_shares_no_episode_reset_or_seed():
    sp = make_split("heldout", {"fit": "main", "calibrate": "calib", "evaluate": "test"}, EPS, "occlusion")
    check_disjoint(sp, ALL)
    ep = ALL.set_index("episode_id")
    f = sp["folds"][0]
    parts = {p: ep.loc[f[p]] for p in ("fit", "calibrate", "evaluate")}
    for a in parts:
        for b in parts:
            if a < b:
                assert not set(parts[a].index) & set(parts[b].index)
                assert not set(parts[a]["seed"]) & set(parts[b]["seed"])
                assert not set(parts[a]["reset_id"]) & set(parts[b]["reset_id"])
    assert len(f["fit"]) and len(f["calibrate"]) and len(f["evaluate"])


@pytest.mark.parametrize("what,eps", [
    ("seed", {**EPS, "test": _col(7, range(20, 26))}),
    ("reset", {**EPS, "test": _col(8, range(4, 10))}),
])
def test_overlapping_heldout_is_refused(what, eps):
    sp = make_split("heldout", {"fit": "main", "calibrate": "calib", "evaluate": "test"}, eps, "occlusion")
    with pytest.raises(SplitError, match=what):
        check_disjoint(sp, pd.concat(eps.values(), ignore_index=True))


def test_same_collection_in_heldout_shares_episodes():
    sp = make_split("heldout", {"fit": "main", "calibrate": "calib", "evaluate": "main"}, EPS, "occlusion")
    with pytest.raises(SplitError, match="episode"):
        check_disjoint(sp, ALL)


def test_task_holdout_folds_leave_one_task_out():
    sp = make_split("task_holdout", {"fit": "main", "calibrate": "calib", "evaluate": "test"}, EPS, "occlusion")
    check_disjoint(sp, ALL)
    ep = ALL.set_index("episode_id")
    assert [f["name"] for f in sp["folds"]] == ["task0", "task1"]
    for f in sp["folds"]:
        t = f["heldout_task"]
        assert set(ep.loc[f["evaluate"], "task_id"]) == {t}
        assert t not in set(ep.loc[f["fit"], "task_id"]) | set(ep.loc[f["calibrate"], "task_id"])
