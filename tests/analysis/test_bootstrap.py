"""Bootstrap: weighted metrics equal scikit-learn's, whole episodes (and tasks) are resampled,
intervals cover a known AUROC at about the nominal rate, paired differences on the same draws."""
import numpy as np
import pandas as pd
import pytest
from scipy.stats import norm
from sklearn.metrics import average_precision_score, roc_auc_score

from earlywarn.analysis.bootstrap import (bootstrap_ci, bootstrap_table, design_counts, episode_counts,
                                         weighted_auroc_ap)


def test_weighted_metrics_equal_sklearn_with_ties():
    rng = np.random.default_rng(1)
    y = rng.random(200) < 0.3
    s = np.round(rng.standard_normal(200) + y, 1)          # many ties
    W = rng.integers(0, 4, size=(5, 200)).astype(float)
    au, ap = weighted_auroc_ap(y, s, W)
    for b in range(5):
        assert au[b] == pytest.approx(roc_auc_score(y, s, sample_weight=W[b]), abs=1e-10)
        assert ap[b] == pytest.approx(average_precision_score(y, s, sample_weight=W[b]), abs=1e-10)


def test_weights_of_a_draw_equal_repeating_episodes():
    rng = np.random.default_rng(2)
    ep = np.repeat(np.arange(10), 8)
    y = (rng.random(80) < 0.3).astype(int)
    s = rng.standard_normal(80) + y
    C = episode_counts(10, 1, np.random.default_rng(0))[0]
    rows = np.concatenate([np.flatnonzero(ep == e).repeat(1) for e in range(10) for _ in range(C[e])])
    au, ap = weighted_auroc_ap(y, s, C[ep][None])
    assert au[0] == pytest.approx(roc_auc_score(y[rows], s[rows]))
    assert ap[0] == pytest.approx(average_precision_score(y[rows], s[rows]))
    assert C.sum() == 10


def test_whole_episodes_are_the_unit():
    """Scores shared within an episode: the episode bootstrap is wider than a step bootstrap."""
    rng = np.random.default_rng(3)
    n_ep, per = 30, 20
    ep = np.repeat(np.arange(n_ep), per)
    y = np.tile((np.arange(per) >= 15).astype(int), n_ep)
    s = np.repeat(rng.standard_normal(n_ep), per) + 0.7 * y + 0.1 * rng.standard_normal(n_ep * per)
    by_ep = bootstrap_ci(y, {"s": s}, ep, draws=400, seed=0)["s"]["auroc"]
    by_step = bootstrap_ci(y, {"s": s}, np.arange(len(y)), draws=400, seed=0)["s"]["auroc"]
    assert (by_ep[1] - by_ep[0]) > 1.5 * (by_step[1] - by_step[0])


def test_interval_coverage_on_a_known_auroc():
    """Scores N(δ,1) for positives, N(0,1) for negatives: AUROC = Φ(δ/√2). Over 120 independent
    data sets the 90% episode-bootstrap interval should cover it about 90% of the time."""
    delta = 1.0
    true = norm.cdf(delta / np.sqrt(2))
    rng = np.random.default_rng(4)
    hits, n_rep = 0, 120
    for rep in range(n_rep):
        n_ep, per = 40, 10
        ep = np.repeat(np.arange(n_ep), per)
        y = (rng.random(n_ep * per) < 0.25).astype(int)
        s = rng.standard_normal(n_ep * per) + delta * y
        lo, hi = bootstrap_ci(y, {"s": s}, ep, draws=300, level=0.90, seed=rep)["s"]["auroc"]
        hits += lo <= true <= hi
    assert 0.80 <= hits / n_rep <= 0.98, hits / n_rep


def test_seeded_and_nan_safe():
    rng = np.random.default_rng(5)
    ep = np.repeat(np.arange(12), 5)
    y = (rng.random(60) < 0.3).astype(int)
    s = rng.standard_normal(60)
    a = bootstrap_ci(y, {"s": s, "u": np.full(60, np.nan)}, ep, draws=50, seed=9)
    b = bootstrap_ci(y, {"s": s, "u": np.full(60, np.nan)}, ep, draws=50, seed=9)
    assert a["s"] == b["s"]
    assert np.isnan(a["u"]["auroc"][0]) and a["u"]["valid"] == 0


def _scores(rng, n_eps=20, gap=2.0):
    rows = []
    for e in range(n_eps):
        succ = e % 3 == 0
        for t in range(10):
            y = int(not succ and t >= 7)
            rows.append({"fold": "all", "partition": "evaluate", "episode_id": f"e{e}", "shift": "occlusion",
                         "task_id": e % 2, "seed": 8, "success": succ, "t": t, "y": y, "keep": True, "t_min": 10,
                         "direction_L03": rng.standard_normal() + gap * y, "logistic_L03": rng.random(),
                         "stepindex": float(t), "disagreement": np.nan})
    return pd.DataFrame(rows)


def test_bootstrap_table_rows():
    tab, paired = bootstrap_table(_scores(np.random.default_rng(6)), draws=100, seed=0, protocol="heldout")
    r = tab[(tab["group"] == "episodes") & (tab["monitor"] == "direction") & (tab["variant"] == "failed")].iloc[0]
    assert r["auroc_lo"] <= r["auroc"] <= r["auroc_hi"] and r["valid"] == 100 and r["resample"] == "stratified"
    # the other task level's interval beside it (tasks, then episodes: wider)
    assert r["resample_alt"] == "tasks" and r["auroc_lo_alt"] <= r["auroc"] <= r["auroc_hi_alt"]
    assert set(tab["group"]) == {"episodes", "task", "seed"}
    assert {"failed", "with_successes", "episode", "early", "tm0.10", "tm1.00"} <= set(tab["variant"])
    d = tab[(tab["group"] == "episodes") & (tab["monitor"] == "disagreement")].iloc[0]
    assert np.isnan(d["auroc"]) and np.isnan(d["auroc_lo"])
    # headline monitors (the policy's, deepest layer) against every baseline (clocks, observations, trace scores)
    assert set(zip(paired["monitor"], paired["baseline"])) == {
        ("direction", "stepindex"), ("direction", "disagreement"), ("logistic", "stepindex"), ("logistic", "disagreement")}


def test_design_counts_resample_tasks_then_episodes():
    rng = np.random.default_rng(0)
    tasks = np.repeat([0, 1], 10)
    C = design_counts(tasks, 2000, rng, "tasks")
    assert C.shape == (2000, 20) and (C.sum(axis=1) == 20).all()       # two tasks of 10: 20 episodes a draw
    one_task = ((C[:, :10].sum(1) == 0) | (C[:, 10:].sum(1) == 0)).mean()
    assert 0.45 < one_task < 0.55                                         # both picks the same task half the time
    flat = design_counts(tasks, 2000, rng, "episodes")
    assert ((flat[:, :10].sum(1) == 0) | (flat[:, 10:].sum(1) == 0)).mean() < 0.01
    with pytest.raises(ValueError, match="bootstrap.resample = 'scenes' is not allowed"):
        design_counts(tasks, 2, rng, "scenes")


def test_a_task_effect_widens_the_task_bootstrap():
    """Scores that differ between tasks: resampling tasks widens the interval (episodes alone hide it)."""
    rng = np.random.default_rng(7)
    n_ep, per = 40, 10
    ep = np.repeat(np.arange(n_ep), per)
    task = ep % 4
    y = np.tile((np.arange(per) >= 7).astype(int), n_ep)
    s = y * (0.2 + 0.8 * (task % 2)) + 0.3 * rng.standard_normal(n_ep * per)      # two tasks easy, two hard
    flat = bootstrap_ci(y, {"s": s}, ep, draws=400, seed=0)["s"]["auroc"]
    design = bootstrap_ci(y, {"s": s}, ep, draws=400, seed=0, tasks=task, resample="tasks")["s"]["auroc"]
    assert (design[1] - design[0]) > 1.3 * (flat[1] - flat[0])


def test_paired_differences_are_on_the_same_draws():
    """A monitor equal to the clock up to noise: its Δ interval holds 0 and is narrower than the
    two separate intervals allow; a better monitor: Δ > 0 with a small one-sided p-value."""
    rng = np.random.default_rng(8)
    sc = _scores(rng, n_eps=60, gap=3.0)
    sc["stepindex"] = sc["t"] + 4.0 * rng.standard_normal(len(sc))                 # a noisy clock
    sc["logistic_L03"] = sc["stepindex"] + 0.01 * rng.standard_normal(len(sc))   # the clock, in disguise
    tab, paired = bootstrap_table(sc, draws=400, seed=1, protocol="heldout")
    p = paired[(paired["variant"] == "failed") & (paired["baseline"] == "stepindex")].set_index("monitor")
    assert p.loc["logistic", "delta_lo"] <= 0 <= p.loc["logistic", "delta_hi"]
    assert p.loc["logistic", "delta_hi"] - p.loc["logistic", "delta_lo"] < 0.05
    t = tab[(tab["group"] == "episodes") & (tab["variant"] == "failed")].set_index("monitor")
    assert t.loc["logistic", "auroc_hi"] - t.loc["logistic", "auroc_lo"] > 0.05       # each alone is wide
    assert p.loc["direction", "delta_lo"] > 0 and p.loc["direction", "p_one_sided"] < 0.01
    assert p.loc["direction", "delta"] == pytest.approx(t.loc["direction", "auroc"] - t.loc["stepindex", "auroc"])
