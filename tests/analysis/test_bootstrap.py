"""Episode bootstrap: weighted metrics equal scikit-learn's, whole episodes are resampled,
intervals cover a known AUROC at about the nominal rate."""
import numpy as np
import pandas as pd
import pytest
from scipy.stats import norm
from sklearn.metrics import average_precision_score, roc_auc_score

from earlywarn.analysis.bootstrap import bootstrap_ci, bootstrap_table, episode_counts, weighted_auroc_ap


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


def test_bootstrap_table_rows():
    rng = np.random.default_rng(6)
    rows = []
    for e in range(20):
        succ = e % 3 == 0
        for t in range(10):
            y = int(not succ and t >= 7)
            rows.append({"fold": "all", "partition": "evaluate", "episode_id": f"e{e}", "shift": "occlusion",
                         "task_id": e % 2, "seed": 8, "success": succ, "t": t, "y": y, "keep": True,
                         "direction_L03": rng.standard_normal() + 2 * y, "logistic_L03": rng.random(),
                         "disagreement": np.nan})
    tab = bootstrap_table(pd.DataFrame(rows), draws=100, seed=0, protocol="heldout")
    r = tab[(tab["group"] == "episodes") & (tab["monitor"] == "direction") & (tab["variant"] == "failed")].iloc[0]
    assert r["auroc_lo"] <= r["auroc"] <= r["auroc_hi"] and r["valid"] == 100
    assert set(tab["group"]) == {"episodes", "task", "seed"}
    d = tab[(tab["group"] == "episodes") & (tab["monitor"] == "disagreement")].iloc[0]
    assert np.isnan(d["auroc"]) and np.isnan(d["auroc_lo"])
