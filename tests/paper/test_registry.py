"""One registration per extension point: a toy monitor reaches the layer table and the figure, a
toy shift reaches tab_success, a toy table is one registry entry the paper stage builds."""
import json

import numpy as np
import pandas as pd
import pytest

from earlywarn import stages
from earlywarn.analysis.evaluate import metrics_table, score_split
from earlywarn.analysis.fitting import fit_monitors
from earlywarn.analysis.monitors import MONITORS, Monitor, load_monitors, register_monitor, save_monitors
from earlywarn.collect import shifts
from earlywarn.config import load_config, subset
from earlywarn.paper import registry, tables
from earlywarn.paper.figures import layer_figure
from offline_fixtures import shard_set, tiny_config


class ToyNorm(Monitor):
    """Scores a row by its Euclidean norm (fits nothing)."""

    kind, name, short, title, marker, color = "toynorm", "Toy norm", "Toy", "Toy-norm", "^", "#2a9d8f"
    fit_rows = "labelled"

    def fit(self, X, y, groups=None):
        self.meta.d = int(X.shape[1])
        self.defined_, self.reason_ = True, ""
        return self

    def _score_block(self, block):
        return np.linalg.norm(block.astype(np.float64), axis=1)

    def _arrays(self):
        return {}

    def _set_arrays(self, arrays):
        pass


@pytest.fixture()
def toy_monitor():
    register_monitor(ToyNorm)
    yield ToyNorm
    MONITORS.pop("toynorm")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("reg")
    fit = shard_set(root / "fit", [("occlusion", 0, 7, range(0, 24)), ("clean", 0, 7, range(0, 24))], layers=(0, 1))
    ev = shard_set(root / "ev", [("occlusion", 0, 8, range(24, 48)), ("clean", 0, 9, range(48, 60))], layers=(0, 1))
    return fit, ev


def _split(fit_lab, ev_ts):
    eps = ev_ts.episodes
    return {"protocol": "heldout", "folds": [{
        "name": "all", "heldout_task": None, "fit": sorted(fit_lab["episode_id"].unique()),
        "calibrate": sorted(eps.loc[eps["seed"] == 9, "episode_id"]),
        "evaluate": sorted(eps.loc[eps["seed"] == 8, "episode_id"])}]}


def test_a_registered_monitor_reaches_the_layer_table_and_the_figure(toy_monitor, study, tmp_path):
    (fts, flab), (ets, elab) = study
    cfg = load_config(tiny_config(labels={"horizon_k": 5}))
    split = _split(flab, ets)
    mons = fit_monitors(fts, flab, split, [0, 1], cfg, "heldout")
    assert [m.kind for m in mons if m.meta.layer == 0] == ["direction", "logistic", "toynorm"]
    save_monitors(tmp_path / "m.npz", mons)                       # persists and loads back by kind
    assert [m.kind for m in load_monitors(tmp_path / "m.npz")].count("toynorm") == 2
    sc = score_split(ets, elab, split, mons, [0, 1])
    ev0 = sc[(sc["partition"] == "evaluate") & (sc["shard"] == str(ets.paths[0]))]   # its score column
    X = np.asarray(ets.rows(0, ets.offsets[0] + ev0["row"].to_numpy(np.int64)), np.float64)
    np.testing.assert_allclose(ev0["toynorm_L00"], np.linalg.norm(X, axis=1))
    m = metrics_table(sc, "heldout")
    assert {"direction", "logistic", "toynorm", "disagreement"} <= set(m["monitor"])
    t = tables.tab_layer_performance(m, [0, 1], "occlusion", 5, "heldout")
    assert "Toy norm & AUROC" in t and "Logistic probe & AUROC" in t
    tr = tables.tab_transfer(m, 1, "occlusion", [], 5)
    assert "\\multicolumn{2}{c}{Toy}" in tr and "\\cmidrule(lr){7-8}" in tr      # then the clocks' groups
    assert "\\multicolumn{2}{c}{Task x time}" in tr
    entries = layer_figure(m, [0, 1], "occlusion", 5, [str(tmp_path / "f.png")])
    assert ("Toy norm", "^") in entries and ("Logistic probe", "s") in entries
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_a_registered_shift_appears_in_tab_success(tmp_path):
    @shifts.register_shift("toyblur", "Toy blur")
    def toyblur(img, strength, rng):
        return img.copy()
    try:
        ev = pd.DataFrame({"episode_id": ["a", "b", "c"], "collection": "main", "seed": 7, "task_id": 0,
                           "shift": ["clean", "toyblur", "toyblur"], "success": [True, False, True],
                           "shard_path": "s"})
        ev.to_parquet(tmp_path / "events.parquet")
        cfg = load_config(tiny_config())
        out = tmp_path / "tab_success.tex"
        params = stages.Named(name="tab_success", cfg=subset(cfg, registry.config_keys(registry.outputs()["tab_success"])))
        stages.paper(stages.Named(events=[str(tmp_path / "events.parquet")]),
                     stages.Named(out=str(out), prov=str(out) + ".prov.json"), params, [str(tmp_path / "log")])
        text = out.read_text()
        assert "& Toy blur & 1/2 & 50\\%" in text
        assert text.index("Clean") < text.index("Toy blur")         # registration order
        assert json.loads((tmp_path / "tab_success.tex.prov.json").read_text())["row_shards"]["main/toyblur"] == ["s"]
    finally:
        shifts.SHIFTS.pop("toyblur")


def test_a_table_is_one_registry_entry(tmp_path):
    def writer(ctx):
        n = ctx.frame("labels")["episode_id"].nunique()
        ctx.sources["all rows"] = ["s"]
        return f"\\begin{{table}}[H]\n{n} episodes at K={ctx.K}\n\\end{{table}}\n"

    registry.register_output("tab_toy", writer, {"labels": registry.Input("labels", "all")})
    try:
        cfg = load_config(tiny_config(labels={"horizon_k": 5}))
        out = registry.outputs(cfg)["tab_toy"]
        assert out.files() == ["tab_toy.tex"] and out.caption_file == "tab_toy.rst"
        pd.DataFrame({"episode_id": ["a", "a", "b"]}).to_parquet(tmp_path / "l.parquet")
        rows = registry.build("tab_toy", {"labels": [str(tmp_path / "l.parquet")]}, [str(tmp_path / "t.tex")],
                              subset(cfg, registry.config_keys(out)))
        assert (tmp_path / "t.tex").read_text() == "\\begin{table}[H]\n2 episodes at K=5\n\\end{table}\n"
        assert rows == {"all rows": ["s"]}
    finally:
        registry.OUTPUTS.pop("tab_toy")
    assert "tab_toy" not in registry.outputs()


def test_every_output_has_its_report_caption():
    from earlywarn.config import REPO_ROOT

    for name, out in registry.outputs().items():
        cap = REPO_ROOT / "workflow" / "report" / out.caption_file
        assert cap.is_file() and len(cap.read_text().split()) > 10, name
