"""Two synthetic studies through the real DAG (events → label → split → fit → score → bootstrap,
real Snakemake on a frozen copy of the workflow) that a clock must not win:

(a) **clock only**: every activation row is the task plus the elapsed time (``clock``) plus noise,
    nothing about failure. A probe then ranks the K steps before τ well (they come late), which
    is the trap; against the task × time prior its paired ΔAUROC has no interval above 0, and
    the time-matched ROC-AUC (failed and successful episodes compared at the same step) is 0.5
    within its interval at every q, while the length-biased episode variant is far from it.
(b) **a pre-failure signal independent of time**: failed episodes carry a signal from their
    first step on and a ramp before τ. ΔAUROC against the prior is > 0 with its interval above
    0, and the time-matched ROC-AUC is above 0.5 at every q ≥ 0.5.

Each fails if the baseline (no task × time prior row to compare with) or the time matching (the
time-matched variant replaced by the unmatched episode max, which (a) shows is biased) were
removed.
"""
from __future__ import annotations

import pandas as pd
import pytest

from offline_fixtures import frozen_repo, snakemake, write_config, write_shards

pytestmark = pytest.mark.e2e

CFG = {
    "policy": {"backend": "minivla", "minivla": {"checkpoint": "resources/minivla/policy.pt"}},
    "env": {"tasks": [0, 1]},
    "collections": {
        "main": {"seed": 7, "resets": [0, 36], "shifts": ["clean", "occlusion"]},
        "test": {"seed": 8, "resets": [2000, 2036], "placement": "fresh", "shifts": ["clean", "occlusion"]},
        "calib": {"seed": 9, "resets": [3000, 3016], "placement": "fresh", "shifts": ["clean"]},
    },
    "protocols": {"heldout": {"fit": "main", "calibrate": "calib", "evaluate": "test"}},
    "responses": {"collections": {}},
    "capture": {"frames": False},
    "labels": {"horizon_k": 5, "k_sweep": [5], "audit_file": None},   # not the default study's verdicts
    "evaluate": {"transfer_shifts": []},
    "bootstrap": {"draws": 300},
    "baselines": {"mlp": {"epochs": 100}, "contrast": {"epochs": 100}},
}
BOOT = "results/bootstrap/minivla/K5/heldout.parquet"
PAIRED = "results/bootstrap/minivla/K5/heldout_paired.parquet"
ADDED = "results/added/minivla/K5/heldout.parquet"
ADDED_PAIRED = "results/added/minivla/K5/heldout_paired.parquet"
#: the policy's own monitors (roles activations and learned)
ACTIVATION = ("direction", "logistic", "safemlp", "taufree")


def _study(tmp_path_factory, name, success_p=0.5, **plant):
    work = tmp_path_factory.mktemp(name)
    snakefile = frozen_repo(work / "_workflow")
    write_shards(work, CFG, success_p=success_p, post_signal=0.0, **plant)
    conf = write_config(work, CFG)
    res = snakemake(work, BOOT, PAIRED, ADDED_PAIRED, configfile=conf, cores=2, timeout=900, snakefile=snakefile)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-4000:]
    return pd.read_parquet(work / BOOT), pd.read_parquet(work / PAIRED), pd.read_parquet(work / ADDED_PAIRED)


@pytest.fixture(scope="module")
def clock_only(tmp_path_factory):
    return _study(tmp_path_factory, "clock", signal={0: 0.0, 1: 0.0, 2: 0.0}, clock=3.0)


@pytest.fixture(scope="module")
def pre_failure(tmp_path_factory):
    return _study(tmp_path_factory, "signal", signal={0: 0.0, 1: 3.0, 2: 3.0}, doom=1.5)


@pytest.fixture(scope="module")
def task_only(tmp_path_factory):
    # only the task carries the outcome: task 0 fails four times in five, task 1 one in five; the
    # activations are noise (no signal, no clock)
    return _study(tmp_path_factory, "task", success_p={0: 0.2, 1: 0.8}, signal={0: 0.0, 1: 0.0, 2: 0.0})


def _added(added, variant):
    a = added[(added["shift"] == "occlusion") & (added["variant"] == variant)]
    layers = {int(m.split("+L")[1]) for m in a["monitor"] if "+L" in m}
    assert layers == {0, 1, 2} and set(a["baseline"]) == {"clock"}, (layers, set(a["baseline"]))
    return a.set_index("monitor")


def _boot(boot, monitor, variant, layer=None):
    b = boot[(boot["group"] == "episodes") & (boot["shift"] == "occlusion") & (boot["monitor"] == monitor)
             & (boot["variant"] == variant)]
    if layer is not None:
        b = b[b["layer"] == layer]
    assert len(b) == 1, (monitor, variant, layer, len(b))
    return b.iloc[0]


def _versus_prior(paired, variant="failed"):
    p = paired[(paired["shift"] == "occlusion") & (paired["baseline"] == "taskclock") & (paired["variant"] == variant)]
    assert set(p["monitor"]) == set(ACTIVATION), set(p["monitor"])     # the baseline is there to compare with
    return p.set_index("monitor")


def test_a_clock_only_study_shows_no_activation_monitor_beating_the_prior(clock_only):
    boot, paired, _ = clock_only
    # the trap: a probe reading the clock ranks the steps before τ well on failed episodes
    assert _boot(boot, "logistic", "failed", 2)["auroc"] > 0.65
    assert _boot(boot, "taskclock", "failed")["auroc"] > 0.75 and _boot(boot, "stepindex", "failed")["auroc"] > 0.75
    p = _versus_prior(paired)
    for kind, r in p.iterrows():
        assert r["delta_lo"] <= 0, (kind, r["delta"], r["delta_lo"], r["delta_hi"])
    print("\nclock only, delta vs the task x time prior:",
          {k: (round(r["delta"], 3), round(r["delta_lo"], 3), round(r["delta_hi"], 3)) for k, r in p.iterrows()})


def test_a_clock_only_study_is_at_chance_when_time_is_matched(clock_only):
    boot, _, _ = clock_only
    qs = [f"tm{q / 10:.2f}" for q in range(1, 11)] + ["early"]
    for kind in ACTIVATION + ("stepindex", "taskclock"):
        layer = 2 if kind in ACTIVATION else -1
        for variant in qs:
            r = _boot(boot, kind, variant, layer)
            assert r["auroc_lo"] <= 0.5 <= r["auroc_hi"], (kind, variant, r["auroc"], r["auroc_lo"], r["auroc_hi"])
    # without the time matching (failed episodes cut at τ, successes whole) the same scores look
    # informative the other way: the episode variant is far from 0.5
    ep = _boot(boot, "stepindex", "episode")
    assert ep["auroc_hi"] < 0.4, ep["auroc"]


def test_a_pre_failure_signal_beats_the_prior_with_an_interval_above_0(pre_failure):
    boot, paired, _ = pre_failure
    p = _versus_prior(paired)
    for kind in ("direction", "logistic"):
        assert p.loc[kind, "delta"] > 0 and p.loc[kind, "delta_lo"] > 0, (kind, p.loc[kind].to_dict())
        assert p.loc[kind, "p_one_sided"] < 0.05
    for q in (0.5, 0.6, 0.7, 0.8, 0.9, 1.0):
        r = _boot(boot, "logistic", f"tm{q:.2f}", 2)
        assert r["auroc"] > 0.5 and r["auroc_lo"] > 0.5, (q, r["auroc"], r["auroc_lo"])
        clock = _boot(boot, "taskclock", f"tm{q:.2f}")
        assert clock["auroc_lo"] <= 0.5 <= clock["auroc_hi"], (q, clock["auroc"])       # time alone: chance


def test_a_clock_only_study_adds_nothing_to_the_clock(clock_only):
    _, _, added = clock_only
    for variant in ("failed", "wearly", "wtm1.00"):
        a = _added(added, variant)
        for m, r in a[a.index.str.contains("+L", regex=False)].iterrows():
            assert r["delta_lo"] <= 0 <= r["delta_hi"], (variant, m, r["delta"], r["delta_lo"], r["delta_hi"])
    print("\nclock only, clock + layer - clock (step AUROC):",
          {m: (round(r["delta"], 3), round(r["delta_lo"], 3), round(r["delta_hi"], 3), round(r["mdd80"], 3))
           for m, r in _added(added, "failed").iterrows()})


def test_a_pre_failure_signal_adds_to_the_clock(pre_failure):
    _, _, added = pre_failure
    a = _added(added, "failed")
    for layer in (1, 2):                     # the planted layers
        r = a.loc[f"clock+L{layer:02d}"]
        assert r["delta_lo"] > 0, (layer, r["delta"], r["delta_lo"])
    assert a.loc["clock+L00", "delta_lo"] <= 0       # the null layer does not
    assert _added(added, "wtm1.00").loc["clock+L02", "delta_lo"] > 0


def test_a_task_only_study_is_won_by_the_task_rate(task_only):
    boot, paired, added = task_only
    for variant in ("early", "tm0.50", "tm1.00"):
        r = _boot(boot, "taskrate", variant)
        assert r["auroc_lo"] > 0.5, (variant, r["auroc"], r["auroc_lo"])        # the task alone
        w = _boot(boot, "taskrate", "w" + variant)
        assert abs(w["auroc"] - 0.5) < 1e-9, w["auroc"]                          # within a task: nothing
    p = paired[(paired["shift"] == "occlusion") & (paired["baseline"] == "taskrate")]
    assert set(p["monitor"]) == set(ACTIVATION), set(p["monitor"])              # the baseline is there
    # compared at the same step (the task rate is constant in time, so in step AUROC any score
    # rising with t, e.g. the MLP's running max of noise, beats it: the clocks' trap, not the task's)
    for _, r in p[p["variant"].isin(["early", "tm0.50", "tm1.00", "wtm1.00"])].iterrows():
        assert not r["delta_lo"] > 0, (r["monitor"], r["variant"], r["delta"], r["delta_lo"])
    a = _added(added, "wtm1.00")
    assert not (a["delta_lo"] > 0).any(), a[["delta", "delta_lo"]]
