"""The baselines (earlywarn.analysis.monitors: obsstate, obsimage, safemlp, taufree): observation-only probes read the robot state and
the stored frames, not the activations; the SAFE-style MLP learns a separable signal and is
byte-deterministic; the outcome-only contrastive monitor never sees τ; the episode-level variant;
tab_baselines through the paper stage."""
import json

import numpy as np
import pandas as pd
import pytest

from earlywarn import stages
from earlywarn.analysis.monitors import ImageProbe, SafeMLP, StateProbe, TauFree
from earlywarn.analysis.bootstrap import bootstrap_table
from earlywarn.analysis.evaluate import episode_rows, metrics_table, score_split
from earlywarn.analysis.fitting import fit_monitors
from earlywarn.analysis.labels import label_steps
from earlywarn.analysis.monitors import MonitorMeta, load_monitors, save_monitors
from earlywarn.analysis.observations import frame_features, image_features, state_features
from earlywarn.config import load_config, subset
from earlywarn.paper import registry
from earlywarn.traces.shard import shard_dir, write_shard
from earlywarn.traces.synthetic import WORLD_SPEC, make_shard, synthetic_frames
from earlywarn.analysis.detectors import DetectorParams, failure_times
from earlywarn.traces.traceset import TraceSet
from offline_fixtures import tiny_config

NULL = {0: 0.0, 1: 0.0}


def _study(root, signal=NULL, post_signal=0.0, image_signal=0.0, state_signal=0.0, frames=True, n=30):
    """Held-out shards: fit on occlusion seed 7, calibrate on clean seed 9, evaluate on occlusion
    seed 8 → (TraceSet, labels, split, cfg)."""
    specs = [("occlusion", 7, range(0, n)), ("occlusion", 8, range(n, 2 * n)), ("clean", 9, range(2 * n, 2 * n + 8))]
    paths = []
    for shift, seed, resets in specs:
        e, s, a, w = make_shard("minivla", shift, 0, seed, list(resets), layers=(0, 1), d=16, signal=signal,
                             post_signal=post_signal, success_p=0.4, state_signal=state_signal)
        fr = synthetic_frames(s, episodes=e, image_signal=image_signal, seed=seed) if frames else None
        paths.append(write_shard(shard_dir(root, "minivla", shift, 0, seed), e, s, a,
                                 {"policy": "minivla", "site": "mlp.down_proj", "world": WORLD_SPEC}, w, frames=fr))
    ts = TraceSet(paths)
    st = ts.steps.copy()
    st["shard"] = [str(ts.paths[i]) for i in st["shard"]]
    eps = failure_times(ts, DetectorParams())
    lab = label_steps(eps, st, 5)
    split = {"protocol": "heldout", "folds": [{
        "name": "all", "heldout_task": None,
        "fit": sorted(eps.loc[eps["seed"] == 7, "episode_id"]),
        "calibrate": sorted(eps.loc[eps["seed"] == 9, "episode_id"]),
        "evaluate": sorted(eps.loc[eps["seed"] == 8, "episode_id"])}],
        "tmin": {"0": int(eps.loc[(eps["seed"] == 7) & eps["success"], "n_steps"].min())}, "tmin_fallback": 40}
    cfg = load_config(tiny_config(labels={"horizon_k": 5}, baselines={"mlp": {"epochs": 150},
                                                                      "contrast": {"epochs": 150}}))
    return ts, lab, split, cfg


def _metrics(ts, lab, split, cfg):
    fit_lab = lab[lab["episode_id"].isin(set(split["folds"][0]["fit"]))]
    mons = fit_monitors(ts, fit_lab, split, [0, 1], cfg, "heldout")
    sc = score_split(ts, lab, split, mons, [0, 1])
    return mons, sc, metrics_table(sc, "heldout")


def _auroc(m, kind, layer, variant="failed"):
    r = m[(m["monitor"] == kind) & (m["layer"] == layer) & (m["shift"] == "occlusion") & (m["variant"] == variant)]
    return float(r["auroc"].iloc[0])


@pytest.fixture(scope="module")
def image_study(tmp_path_factory):
    ts, lab, split, cfg = _study(tmp_path_factory.mktemp("img"), image_signal=1.0)
    return (ts, lab, split, cfg) + _metrics(ts, lab, split, cfg)


def test_frame_features_shapes_and_statistics():
    img = np.zeros((16, 16, 3), np.uint8)
    img[:8] = 255                                            # top half white, bottom half black
    f = frame_features(img, size=4, dark=0.1)
    assert f.shape == (4 * 4 * 3 + 3,)
    np.testing.assert_allclose(f[:24], 1.0)                  # the two top rows of cells
    np.testing.assert_allclose(f[24:48], 0.0)
    np.testing.assert_allclose(f[-3:], [0.5, 0.25, 0.5])     # grey mean, variance, dark fraction
    odd = frame_features(np.full((10, 10, 3), 51, np.uint8), size=3)   # 10 not a multiple of 3
    np.testing.assert_allclose(odd[:27], 0.2)


def test_image_probe_beats_the_activation_probe_when_only_the_image_carries_the_signal(image_study):
    *_, mons, sc, m = image_study
    img, logi = _auroc(m, "obsimage", -1), _auroc(m, "logistic", 1)
    print(f"\nheld-out AUROC: image probe {img:.3f}, logistic L1 {logi:.3f}")
    assert img > 0.85 and img > logi + 0.25
    assert 0.3 < logi < 0.7                                   # the activations carry nothing
    probe = [x for x in mons if x.kind == "obsimage"][0]
    assert probe.defined_ and probe.meta.layer == -1 and probe.meta.d == 8 * 8 * 3 + 3
    assert "obsimage" in sc.columns and "obsimage_L01" not in sc.columns


def test_image_probe_scores_are_those_of_the_stored_frames(image_study):
    ts, lab, split, cfg, mons, sc, _ = image_study
    probe = [x for x in mons if x.kind == "obsimage"][0]
    ev = sc[(sc["partition"] == "evaluate")].head(50)
    grows = ts.offsets[ev["shard"].map({str(p): i for i, p in enumerate(ts.paths)}).to_numpy()] + ev["row"].to_numpy()
    np.testing.assert_allclose(ev["obsimage"], probe.score(image_features(ts, grows, 8, 0.1)))


def test_image_probe_is_undefined_without_frames(tmp_path):
    ts, lab, split, cfg = _study(tmp_path, frames=False, n=12)
    mons, sc, m = _metrics(ts, lab, split, cfg)
    probe = [x for x in mons if x.kind == "obsimage"][0]
    assert not probe.defined_ and "frames" in probe.reason_
    assert sc["obsimage"].isna().all() and np.isnan(_auroc(m, "obsimage", -1))
    save_monitors(tmp_path / "m.npz", mons)                  # an undefined one persists too
    assert not [x for x in load_monitors(tmp_path / "m.npz") if x.kind == "obsimage"][0].defined_


def test_state_probe_picks_up_a_state_signal(tmp_path):
    ts, lab, split, cfg = _study(tmp_path, state_signal=0.3, frames=False)
    mons, sc, m = _metrics(ts, lab, split, cfg)
    st, logi = _auroc(m, "obsstate", -1), _auroc(m, "logistic", 1)
    print(f"\nheld-out AUROC: state probe {st:.3f}, logistic L1 {logi:.3f}")
    assert st > 0.85 and st > logi + 0.25
    X = state_features(ts, np.arange(5), cfg["env"]["max_steps"])
    assert X.shape == (5, 10)
    np.testing.assert_allclose(X[:, -1], ts.steps["t"].to_numpy()[:5] / cfg["env"]["max_steps"])
    probe = [x for x in mons if x.kind == "obsstate"][0]
    loaded = load_monitors(_saved(tmp_path, mons))
    again = [x for x in loaded if x.kind == "obsstate"][0]
    assert isinstance(again, StateProbe) and again.max_steps == cfg["env"]["max_steps"]
    np.testing.assert_array_equal(again.score(X), probe.score(X))


def _saved(tmp_path, mons):
    save_monitors(tmp_path / "mons.npz", mons)
    return tmp_path / "mons.npz"


@pytest.fixture(scope="module")
def signal_study(tmp_path_factory):
    ts, lab, split, cfg = _study(tmp_path_factory.mktemp("sig"), signal={0: 0.0, 1: 3.0}, post_signal=2.0,
                                 frames=False, n=50)
    return (ts, lab, split, cfg) + _metrics(ts, lab, split, cfg)


def test_safe_mlp_learns_a_separable_signal_scored_max_so_far(signal_study):
    ts, lab, split, cfg, mons, sc, m = signal_study
    assert [x.meta.layer for x in mons if x.kind == "safemlp"] == [1]          # baselines.layers: deepest
    ep = _auroc(m, "safemlp", 1, "episode")
    print(f"\nSAFE-style MLP L1 held out: episode ROC-AUC {ep:.3f}, step AUROC {_auroc(m, 'safemlp', 1):.3f}")
    assert ep > 0.85 and _auroc(m, "safemlp", 1) > 0.8
    ev = sc[sc["partition"] == "evaluate"].sort_values(["episode_id", "t"])
    d = ev.groupby("episode_id")["safemlp_L01"].diff().dropna()
    assert (d >= 0).all() and (d > 0).any()                  # max-so-far: never falls within an episode


def _fit_safe(X, y, g, seed):
    return SafeMLP(MonitorMeta(), hidden=8, epochs=60, seed=seed).fit(X, y, g)


def test_safe_mlp_is_deterministic_for_a_fixed_seed(signal_study, tmp_path):
    ts, lab, split, *_ = signal_study
    fe = lab[lab["episode_id"].isin(set(split["folds"][0]["fit"])) & lab["keep"]]
    grows = ts.offsets[fe["shard"].map({str(p): i for i, p in enumerate(ts.paths)}).to_numpy()] + fe["row"].to_numpy()
    X, y, g = ts.rows(1, grows), (~fe["success"].to_numpy(bool)).astype(int), fe["episode_id"].to_numpy()
    a, b, c = _fit_safe(X, y, g, 0), _fit_safe(X, y, g, 0), _fit_safe(X, y, g, 1)
    for k in ("W1", "b1", "w2", "b2", "mean", "scale"):
        assert a._arrays()[k].tobytes() == b._arrays()[k].tobytes(), k
    assert a._arrays()["W1"].tobytes() != c._arrays()["W1"].tobytes()
    save_monitors(tmp_path / "a.npz", [a])
    save_monitors(tmp_path / "b.npz", [b])
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_safe_mlp_undefined_without_both_outcomes():
    X = np.random.default_rng(0).standard_normal((20, 4))
    m = SafeMLP(MonitorMeta(), epochs=5).fit(X, np.ones(20), np.repeat(["a", "b"], 10))
    assert not m.defined_ and "successful" in m.reason_ and np.isnan(m.score(X)).all()


def test_outcome_only_monitor_ranks_failures_above_successes_without_tau(signal_study):
    ts, lab, split, cfg, mons, sc, m = signal_study
    ep = _auroc(m, "taufree", 1, "episode")
    print(f"\noutcome-only contrastive L1 held out: episode ROC-AUC {ep:.3f}, step AUROC {_auroc(m, 'taufree', 1):.3f}")
    assert ep > 0.85 and _auroc(m, "taufree", 1) > 0.7
    # nothing of τ reaches it: labels with every τ, role, label and keep flag wiped fit the same monitor
    fit_lab = lab[lab["episode_id"].isin(set(split["folds"][0]["fit"]))].copy()
    wiped = fit_lab.assign(tau=np.nan, y=0, role="neg", keep=True)
    a = [x for x in fit_monitors(ts, fit_lab, split, [1], cfg, "heldout") if x.kind == "taufree"][0]
    b = [x for x in fit_monitors(ts, wiped, split, [1], cfg, "heldout") if x.kind == "taufree"][0]
    assert a.defined_ and a.w_.tobytes() == b.w_.tobytes()
    # ... and it reads the post-failure steps (the τ-labelled rows would end at τ)
    assert a.meta.n_fit_rows == len(fit_lab) > int(fit_lab["keep"].sum())


def test_outcome_only_monitor_fit_directly():
    rng = np.random.default_rng(3)
    X, y, g = [], [], []
    for e in range(20):
        fail = e % 2 == 0
        x = rng.standard_normal((30, 5))
        if fail:
            x[:, 0] += np.linspace(0, 3, 30)                  # drifts late in failed episodes only
        X.append(x), y.append(np.full(30, int(fail))), g.append(np.full(30, e))
    m = TauFree(MonitorMeta(), epochs=100).fit(np.vstack(X), np.concatenate(y), np.concatenate(g))
    assert m.defined_ and abs(m.w_[0]) == np.abs(m.w_).max() and m.w_[0] * m.scale_[0] > 0


def test_episode_rows_take_the_max_and_propagate_nan():
    rows = pd.DataFrame({"fold": "all", "episode_id": ["a", "a", "b", "b", "c"], "task_id": 0, "seed": 1,
                         "success": [False, False, True, True, True], "s": [0.1, 0.7, 0.2, 0.3, np.nan]})
    er = episode_rows(rows, ["s"]).set_index("episode_id")
    assert er.loc["a", "s"] == 0.7 and er.loc["b", "s"] == 0.3 and np.isnan(er.loc["c", "s"])
    assert er["y"].tolist() == [1, 0, 0]


def test_episode_variant_counts_every_episode_and_ignores_post_failure_steps(signal_study):
    ts, lab, split, cfg, mons, sc, m = signal_study
    ev = set(split["folds"][0]["evaluate"])
    r = m[(m["variant"] == "episode") & (m["monitor"] == "logistic") & (m["layer"] == 1)].iloc[0]
    assert r["n_episodes"] == len(ev)
    assert r["n_failed"] == int((~ts.episodes.set_index("episode_id").loc[sorted(ev), "success"]).sum())
    # the score table holds the steps from τ on, flagged; the episode variant's max never reads them
    post = sc["role"] == "post"
    assert post.any() and not sc.loc[post, "keep"].any()
    from earlywarn.analysis.evaluate import variant_rows
    ep = variant_rows(sc[(sc["partition"] == "evaluate") & (sc["shift"] == "occlusion")], "episode", ["logistic_L01"])
    kept = sc[(sc["partition"] == "evaluate") & (sc["shift"] == "occlusion") & sc["keep"]]
    assert ep.set_index("episode_id")["logistic_L01"].equals(kept.groupby("episode_id")["logistic_L01"].max())


def test_tab_baselines_through_the_paper_stage(image_study, tmp_path):
    ts, lab, split, cfg, mons, sc, m = image_study
    boot, _ = bootstrap_table(sc, draws=50, level=0.95, seed=0, protocol="heldout")
    assert {"failed", "with_successes", "episode"} <= set(boot["variant"])
    b = boot[(boot["group"] == "episodes") & (boot["variant"] == "episode") & (boot["monitor"] == "obsimage")].iloc[0]
    assert b["auroc_lo"] <= b["auroc"] <= b["auroc_hi"]
    boot.to_parquet(tmp_path / "boot.parquet")
    lab.assign(collection=lab["seed"].map({7: "main", 8: "test", 9: "calib"})).to_parquet(tmp_path / "labels.parquet")
    out = tmp_path / "tab_baselines.tex"
    full = load_config(tiny_config(labels={"horizon_k": 5}, protocols={
        "heldout": {"fit": "main", "calibrate": "calib", "evaluate": "test"}}))
    params = stages.Named(name="tab_baselines",
                          cfg=subset(full, registry.config_keys(registry.outputs(full)["tab_baselines"])))
    stages.paper(stages.Named(bootstrap=[str(tmp_path / "boot.parquet")], labels=[str(tmp_path / "labels.parquet")]),
                 stages.Named(out=str(out), prov=str(out) + ".prov.json"), params, [str(tmp_path / "log")])
    text = out.read_text()
    for name in ("Mean direction & layer 1", "Logistic probe & layer 1", "SAFE-style MLP & layer 1",
                 "Outcome-only contrastive & layer 1", "Robot state + time (logistic)", "Input image (logistic)",
                 "Action disagreement"):
        assert name in text, name
    assert "Early ROC-AUC" in text and "\\label{tab:baselines}" in text and " nan" not in text.lower()
    line = next(x for x in text.splitlines() if x.strip().startswith("Input image"))
    assert line.count("[") == 4                               # four metrics, each with its interval
    prov = json.loads((tmp_path / "tab_baselines.tex.prov.json").read_text())
    assert prov["config"]["baselines"]["layers"] == "deepest" and prov["row_shards"]["all rows"]


def test_an_observation_probe_cannot_run_online():
    from earlywarn.analysis.online import OnlineWarnings
    from earlywarn.config import ConfigError

    cfg = {"warnings": {"online": {"enabled": True, "kind": "obsimage", "monitors": "m.npz", "layer": 1,
                                   "threshold": 0.5, "response": "none"}}}
    with pytest.raises(ConfigError, match="warnings.online.kind = 'obsimage' reads no activations"):
        OnlineWarnings.from_config(cfg, [0, 1])
