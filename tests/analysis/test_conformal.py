"""Functional conformal band: the finite-sample quantile, coverage on exchangeable synthetic
episodes (within binomial sampling error of the exact rate, which a wrong quantile misses), the
band's shape rules, episode outcomes, and the table beside the percentile controller."""
import math

import numpy as np
import pandas as pd
import pytest

from earlywarn.analysis import conformal as cf
from earlywarn.analysis.warnings import calibrate_threshold, replay


def test_conformal_rank_is_the_corrected_rank_without_rounding_up():
    assert cf.conformal_rank(19, 0.05) == 19          # (20)(0.95) = 19 exactly, not 20
    assert cf.conformal_rank(10, 0.1) == 10           # ceil(9.9)
    assert cf.conformal_rank(9, 0.1) == 9             # (10)(0.9) = 9 exactly
    assert cf.conformal_rank(4, 0.2) == 4
    assert cf.conformal_rank(3, 0.2) == 4             # > n: infinite quantile
    with pytest.raises(ValueError):
        cf.conformal_rank(5, 0.0)


def test_conformal_quantile_order_statistic_and_infinity():
    s = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 9.0, 8.0, 7.0, 6.0, 10.0])
    assert cf.conformal_quantile(s, 0.1) == 10.0      # k = 10 of n = 10
    assert cf.conformal_quantile(s, 0.2) == 9.0       # k = ceil(8.8) = 9
    assert cf.conformal_quantile(s[:3], 0.2) == np.inf
    assert math.isnan(cf.conformal_quantile(np.array([]), 0.1))


def _curves(rng, n, t_range=(30, 60), drift=0.0):
    """i.i.d. episodes: AR(1) score curves with a random length and a random episode offset
    (so steps within an episode are correlated, episodes exchangeable)."""
    T = t_range[1]
    S = np.full((n, T), np.nan)
    lens = rng.integers(t_range[0], t_range[1] + 1, size=n)
    e = rng.standard_normal((n, T))
    x = np.zeros((n, T))
    x[:, 0] = e[:, 0]
    for t in range(1, T):
        x[:, t] = 0.7 * x[:, t - 1] + e[:, t]
    x += 0.5 * rng.standard_normal((n, 1)) + 0.01 * np.arange(T)[None, :] + drift * np.arange(T)[None, :]
    for i, L in enumerate(lens):
        S[i, :L] = x[i, :L]
    return S


def _false_alarm_rate(n_total, alpha, reps, seed, fit_fraction=0.5):
    rng = np.random.default_rng(seed)
    hits = 0
    for r in range(reps):
        S = _curves(rng, n_total + 1)
        band = cf.fit_band(S[:-1], [alpha], fit_fraction, seed=r)
        hits += int(band.first_flag(S[-1:], alpha)[0] >= 0)
    return hits / reps, band


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_false_alarm_rate_on_fresh_successes_is_within_sampling_error_of_alpha(alpha):
    reps = 1500
    rate, band = _false_alarm_rate(80, alpha, reps, seed=int(100 * alpha))
    n = band.n_cal
    assert n == 40
    exact = 1 - cf.conformal_rank(n, alpha) / (n + 1)           # continuous scores: exact, <= alpha
    assert exact <= alpha
    se = math.sqrt(exact * (1 - exact) / reps)
    assert abs(rate - exact) <= 4 * se, (rate, exact, se)
    assert rate <= alpha + 4 * se                                # coverage 1 - rate >= 1 - alpha


def test_a_wrong_quantile_would_miss_the_exact_rate():
    # n_cal = 10, alpha = 0.1: corrected rank 10 -> P(false alarm) = 1/11; the uncorrected
    # rank ceil(n (1 - alpha)) = 9 (or an off-by-one) gives 2/11, 4 standard errors away
    reps = 2000
    rate, band = _false_alarm_rate(20, 0.1, reps, seed=7)
    assert band.n_cal == 10
    exact, wrong = 1 / 11, 2 / 11
    se = math.sqrt(exact * (1 - exact) / reps)
    assert abs(rate - exact) <= 4 * se, rate
    assert abs(rate - wrong) > 4 * se


def test_small_n_band_is_infinite_and_never_flags():
    rng = np.random.default_rng(0)
    S = _curves(rng, 6)                       # 3 fit, 3 calibration: rank ceil(4 * 0.8) = 4 > 3
    band = cf.fit_band(S, [0.2, 0.5])
    assert band.n_fit == 3 and band.n_cal == 3
    assert band.c[0.2] == np.inf and np.isfinite(band.c[0.5])
    assert (band.first_flag(_curves(rng, 20) + 100, 0.2) == -1).all()
    assert np.isinf(band.threshold(0.2, 5)).all()
    und = cf.fit_band(S[:1], [0.1])
    assert not und.defined and (und.first_flag(S, 0.1) == -1).all()


def test_band_is_mean_plus_c_sigma_and_holds_past_the_longest_fit_episode():
    rng = np.random.default_rng(3)
    S = _curves(rng, 40, t_range=(20, 30))
    band = cf.fit_band(S, [0.1], seed=1, smooth=1, min_episodes=2)
    b = band.threshold(0.1, 50)
    assert len(b) == 50
    np.testing.assert_allclose(b[:30], band.mu[:30] + band.c[0.1] * band.sigma[:30])
    assert np.all(b[30:] == b[29])                              # held past the fitted range
    # mu is the mean over the fit episodes running at t
    perm = np.random.default_rng(1).permutation(40)
    F = S[np.sort(perm[:20])]
    np.testing.assert_allclose(band.mu[:20], np.nanmean(F[:, :20], axis=0))
    # flagged at the first step above the band, and R > c iff flagged
    R = band.nonconformity(S)
    flag = band.first_flag(S, 0.1)
    assert ((R > band.c[0.1]) == (flag >= 0)).all()
    i = int(np.argmax(flag >= 0)) if (flag >= 0).any() else None
    if i is not None:
        z = S[i] > band.threshold(0.1, S.shape[1])
        assert flag[i] == int(np.argmax(z))


def test_smoothing_keeps_the_guarantee_shape():
    rng = np.random.default_rng(5)
    S = _curves(rng, 40)
    raw, sm = cf.fit_band(S, [0.1], smooth=1), cf.fit_band(S, [0.1], smooth=7)
    assert np.nanstd(np.diff(sm.mu)) < np.nanstd(np.diff(raw.mu))
    assert np.isfinite(sm.c[0.1])


def test_outcomes_tpr_tnr_detection_time_and_early():
    first = np.array([10, -1, 2, -1, 5, 30])
    success = np.array([False, False, False, True, True, False])
    tau = np.array([20.0, 40.0, 40.0, np.nan, np.nan, np.nan])      # last: censored, left out
    o = cf.outcomes(first, success, tau, window=15)
    assert o["n_failed"] == 3 and o["n_success"] == 2
    assert o["tpr"] == pytest.approx(2 / 3) and o["tnr"] == pytest.approx(0.5)
    assert o["bal_acc"] == pytest.approx((2 / 3 + 0.5) / 2)
    assert o["det_time"] == pytest.approx((10 / 20 + 2 / 40) / 2)
    assert o["lead_mean"] == pytest.approx((10 + 38) / 2)
    assert o["early"] == pytest.approx(1 / 3)                     # 2 < 40 - 15; 10 >= 20 - 15
    late = cf.outcomes(np.array([25]), np.array([False]), np.array([20.0]), 15)
    assert late["tpr"] == 0.0                                     # a flag after tau is no detection


def _score_frame(rng, n_cal=30, n_ev=40, fold="all", shift_ev="occlusion"):
    rows = []

    def add(part, shift, i, success, L, bump):
        tau = np.nan if success else L - 1
        s = rng.standard_normal(L) * 0.3
        if not success:
            s[-10:] += bump
        for t in range(L):
            rows.append({"fold": fold, "partition": part, "episode_id": f"{part}-{shift}-{i}", "shift": shift,
                         "task_id": i % 2, "success": success, "t": t, "tau": tau, "sc": s[t]})

    for i in range(n_cal):
        add("calibrate", "clean", i, i % 5 != 0, int(rng.integers(30, 50)), 0.0)
    for i in range(n_ev):
        add("evaluate", shift_ev, i, i % 2 == 0, int(rng.integers(30, 50)), 3.0)
        add("evaluate", "clean", i, True, int(rng.integers(30, 50)), 0.0)
    return pd.DataFrame(rows)


def test_conformal_table_beside_the_percentile_controller():
    rng = np.random.default_rng(11)
    sc = _score_frame(rng)
    tab = cf.conformal_table(sc, [("logistic", 2, "sc")], K=5, alphas=(0.1, 0.2))
    assert set(tab["method"]) == {"percentile", "conformal"}
    assert set(tab["shift"]) == {"clean", "occlusion"}
    n_succ_cal = sc[(sc.partition == "calibrate") & sc.success].episode_id.nunique()
    assert (tab["n_calibration"] == n_succ_cal).all() and (tab["n_fit"] + tab["n_cal"] == n_succ_cal).all()
    occ = tab[(tab["shift"] == "occlusion") & (tab["method"] == "conformal")].set_index("alpha")
    assert occ.loc[0.2, "tpr"] >= occ.loc[0.1, "tpr"] > 0.5          # planted bump before tau
    assert occ.loc[0.2, "n_failed"] == 20 and occ.loc[0.2, "n_success"] == 20
    # the percentile row is the warnings stage's controller: same theta, same onsets
    p = tab[(tab["shift"] == "occlusion") & (tab["method"] == "percentile")].iloc[0]
    cal = sc[(sc.partition == "calibrate") & (sc["shift"] == "clean")]
    assert p["threshold"] == calibrate_threshold(cal["sc"].to_numpy(), 95)
    ev = sc[(sc.partition == "evaluate") & (sc["shift"] == "occlusion")]
    det = 0
    for eid, g in ev.groupby("episode_id"):
        if not g["success"].iloc[0]:
            det += int(replay(g.sort_values("t")["sc"].to_numpy(), p["threshold"])[1].any())
    assert p["tpr"] == pytest.approx(det / 20)


def test_conformal_table_refuses_shared_calibration_and_evaluation_episodes():
    rng = np.random.default_rng(2)
    sc = _score_frame(rng, n_cal=6, n_ev=4)
    dup = sc[sc["partition"] == "calibrate"].assign(partition="evaluate")
    with pytest.raises(ValueError, match="share episode"):
        cf.conformal_table(pd.concat([sc, dup]), [("logistic", 2, "sc")], K=5)


def test_example_traces_pick_failed_and_successful_episodes_with_band_and_onsets():
    rng = np.random.default_rng(4)
    sc = _score_frame(rng)
    tr = cf.example_traces(sc, [("logistic", 2, "sc")], "occlusion", 2, alphas=(0.1, 0.2))
    assert list(tr.columns) == cf.TRACE_COLUMNS
    eps = tr.drop_duplicates("episode_id")
    assert eps["success"].sum() == 2 and (~eps["success"]).sum() == 2
    # one flag at most per (episode, alpha), at the first step above the band
    for (eid, a), g in tr.groupby(["episode_id", "alpha"]):
        assert g["flag"].sum() <= 1
        above = g["score"].to_numpy() > g["band"].to_numpy()
        if g["flag"].any():
            assert int(np.argmax(g["flag"].to_numpy())) == int(np.argmax(above))
        else:
            assert not above.any()
    g = tr[(tr["alpha"] == 0.1)]
    for eid, e in g.groupby("episode_id"):
        _, on = replay(e["score"].to_numpy(), float(e["p95"].iloc[0]))
        assert (on == e["p95_onset"].to_numpy()).all()
    assert cf.pick_examples(cf._episodes(sc[sc.partition == "evaluate"]), 0) == []


def test_the_sigma_floor_keeps_the_band_on_the_scores_scale():
    """Probe-like scores in [0, 1] whose fit episodes all sit at 0 for the first steps (sigma = 0
    there): one calibration episode a little above 0 early then made c_alpha explode (the band
    ran at 5-25 over a [0, 1] score); with the floor the band stays near the scores' range, and
    without it the test's premise holds (c is huge)."""
    rng = np.random.default_rng(0)
    n, T = 20, 60
    S = np.clip(0.3 + 0.1 * rng.standard_normal((n, T)), 0, 1)
    S[:, :10] = 0.0
    cal = np.random.default_rng(1).permutation(n)[n // 2:]   # fit_band's own split (seed 1): the calibration half
    S[cal[:3], 3] = 0.05                                # three of them barely above 0 early on
    band = cf.fit_band(S, [0.1], fit_fraction=0.5, seed=1, smooth=1, min_episodes=3, sigma_floor=0.25)
    top = band.threshold(0.1, T)
    assert np.isfinite(top).all() and top.max() < 1.5, top.max()
    tiny = cf.fit_band(S, [0.1], fit_fraction=0.5, seed=1, smooth=1, min_episodes=3, sigma_floor=1e-6)
    assert tiny.c[0.1] > 100 * band.c[0.1]
