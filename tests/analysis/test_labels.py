"""Labels around τ (one K; τ the failure's onset or its confirmation), the omitted band,
post-failure exclusion, the seeded negative cap."""
import json

import numpy as np
import pandas as pd
import pytest

from earlywarn.analysis.labels import eval_rows, fit_subset, label_steps


def _episodes(rows):
    df = pd.DataFrame(rows)
    df["failure_t"] = df["failure_t"].astype("Int64")
    return df


def _one(n=60, tau=40, success=False, eid="e0", seed=7, reset=0):
    ep = {"episode_id": eid, "shift": "occlusion", "task_id": 0, "seed": seed, "reset_id": reset,
          "success": success, "failure_t": None if success else tau, "events": json.dumps([])}
    st = pd.DataFrame({"episode_id": eid, "t": np.arange(n), "row": np.arange(n)})
    return ep, st


def test_roles_around_tau_at_the_onset():
    ep, st = _one(n=60, tau=40)
    lab = label_steps(_episodes([ep]), st, k=5, band_factor=3).set_index("t")
    # tau is the failure's onset (labels.tau: onset): y = 1 iff 1 <= tau - t <= K: steps 35..39
    assert list(lab.index[lab["y"] == 1]) == list(range(35, 40))
    assert (lab.loc[35:39, "role"] == "pos").all()
    # band: K < tau - t <= 3K  -> t in [25, 34]
    assert (lab.loc[25:34, "role"] == "band").all() and (lab.loc[25:34, "y"] == 0).all()
    # negatives more than 3K before tau
    assert (lab.loc[0:24, "role"] == "neg").all()
    # from the onset on the failure is under way: excluded (keep False) from fitting and evaluation alike
    assert (lab.loc[40:, "role"] == "post").all() and not lab.loc[40:, "keep"].any()
    assert lab.loc[:39, "keep"].all()


def test_roles_around_tau_at_the_confirmation():
    ep, st = _one(n=60, tau=40)
    lab = label_steps(_episodes([ep]), st, k=5, band_factor=3, tau="confirm").set_index("t")
    # the reference study's timing: y = 1 iff 0 <= tau - t <= K, steps 35..40; post-failure after 40
    assert list(lab.index[lab["y"] == 1]) == list(range(35, 41))
    assert (lab.loc[41:, "role"] == "post").all() and lab.loc[:40, "keep"].all()
    with pytest.raises(ValueError, match=r"tau = 'first' is not allowed \(allowed values: onset, confirm\)"):
        label_steps(_episodes([ep]), st, k=5, tau="first")


def test_successful_episode_is_all_negative():
    ep, st = _one(success=True)
    lab = label_steps(_episodes([ep]), st, k=5)
    assert (lab["role"] == "neg").all() and (lab["y"] == 0).all() and lab["keep"].all()
    assert lab["tau"].isna().all()


def test_timeout_tau_is_last_step():
    ep, st = _one(n=30, tau=29)
    lab = label_steps(_episodes([ep]), st, k=5)
    assert lab["y"].sum() == 5 and not lab.set_index("t").loc[29, "keep"] and lab["keep"].sum() == 29
    lab = label_steps(_episodes([ep]), st, k=5, tau="confirm")
    assert lab["keep"].all() and lab["y"].sum() == 6


@pytest.mark.parametrize("k", [0, -3])
def test_nonpositive_k_is_refused(k):
    ep, st = _one()
    with pytest.raises(ValueError, match="horizon_k"):
        label_steps(_episodes([ep]), st, k=k)


def test_failed_episode_without_failure_t_is_refused():
    ep, st = _one()
    ep["failure_t"] = None
    with pytest.raises(ValueError, match="failure_t"):
        label_steps(_episodes([ep]), st, k=5)


def _many(n_fail=6, n_succ=6):
    eps, sts, row = [], [], 0
    for i in range(n_fail + n_succ):
        ep, st = _one(n=80, tau=50 + i, success=i >= n_fail, eid=f"e{i}", reset=i)
        st["row"] += row
        row += len(st)
        eps.append(ep)
        sts.append(st)
    return label_steps(_episodes(eps), pd.concat(sts, ignore_index=True), k=5, band_factor=3)


def test_fit_subset_omits_band_and_post_and_caps_negatives():
    lab = _many()
    sub = fit_subset(lab, None, negative_cap=3.0, seed=0)
    assert set(sub["role"]) == {"pos", "neg"}                 # band and post omitted
    n_pos = int((lab["role"] == "pos").sum())
    assert int(sub["y"].sum()) == n_pos                        # every positive kept
    assert int((sub["y"] == 0).sum()) == 3 * n_pos             # negatives capped at 3x
    # negatives come from both failed (far before tau) and successful episodes
    assert sub.loc[sub["y"] == 0, "episode_id"].isin(["e0", "e1"]).any()
    assert sub.loc[sub["y"] == 0, "episode_id"].isin(["e10", "e11"]).any()


def test_negative_cap_is_seeded():
    lab = _many()
    a = fit_subset(lab, None, 3.0, seed=1)
    b = fit_subset(lab, None, 3.0, seed=1)
    c = fit_subset(lab, None, 3.0, seed=2)
    pd.testing.assert_frame_equal(a, b)
    assert not a["row"].equals(c["row"])


def test_cap_not_reached_keeps_all_negatives():
    lab = _many()
    n_neg = int((lab["role"] == "neg").sum())
    sub = fit_subset(lab, None, negative_cap=1000.0, seed=0)
    assert int((sub["y"] == 0).sum()) == n_neg


def test_eval_rows_variants_and_no_mutation():
    lab = _many()
    before = lab.copy()
    main = eval_rows(lab, with_successes=False)
    both = eval_rows(lab, with_successes=True)
    pd.testing.assert_frame_equal(lab, before)                 # the label table is not modified
    assert not main["success"].any() and main["keep"].all()
    assert both["success"].any() and len(both) > len(main)
    assert set(main["role"]) == {"pos", "band", "neg"}         # band steps are evaluated (y = 0)


def test_aborted_episode_without_event_is_censored_not_an_error():
    """An online ``abort`` before any detector fired leaves failure_t null (flaw 5): no labels,
    out of fitting and AUROC/AUPRC — but not a crash."""
    import pandas as pd

    from earlywarn.analysis.labels import eval_rows, label_steps

    eps = pd.DataFrame({"episode_id": ["a", "b"], "shift": "occlusion", "task_id": 0, "seed": 7,
                        "reset_id": [0, 1], "success": [False, False],
                        "failure_t": [None, 8.0], "aborted": [True, False]})
    steps = pd.DataFrame({"episode_id": ["a"] * 5 + ["b"] * 10,
                          "t": list(range(5)) + list(range(10)), "row": range(15)})
    lab = label_steps(eps, steps, k=2, band_factor=1)
    a = lab[lab.episode_id == "a"]
    assert (a["role"] == "censored").all() and not a["keep"].any() and (a["y"] == 0).all()
    assert set(eval_rows(lab, with_successes=True)["episode_id"]) == {"b"}
    # a failed episode that was not aborted still needs its failure time
    eps.loc[0, "aborted"] = False
    with pytest.raises(ValueError, match="has no failure_t"):
        label_steps(eps, steps, k=2, band_factor=1)
