"""Config layering: config.yaml, then each --configfile, then --config; nested maps merge key by
key except collections and protocols, which an override replaces wholesale."""
import pytest

from earlywarn.config import ConfigError, layer, study_config


def test_layer_merges_maps_but_replaces_collections_and_protocols():
    base = {"labels": {"horizon_k": 15, "band_factor": 3},
            "collections": {"main": {"seed": 7}, "test": {"seed": 8}}, "protocols": {"heldout": {"fit": "main"}}}
    out = layer(base, {"labels": {"horizon_k": 20}, "collections": {"quick": {"seed": 1}}})
    assert out["labels"] == {"horizon_k": 20, "band_factor": 3}           # merged
    assert out["collections"] == {"quick": {"seed": 1}}                   # replaced
    assert out["protocols"] == {"heldout": {"fit": "main"}}               # untouched: not set
    assert base["collections"] == {"main": {"seed": 7}, "test": {"seed": 8}}   # base not modified


def test_study_config_layers_files_then_command_line(tmp_path):
    (tmp_path / "base.yaml").write_text("labels: {horizon_k: 15, seed: 0}\ncollections: {main: {seed: 7}}\n")
    (tmp_path / "a.yaml").write_text("labels: {horizon_k: 20}\n")
    (tmp_path / "b.yaml").write_text("collections: {quick: {seed: 3}}\n")
    cfg = study_config(tmp_path / "base.yaml", [tmp_path / "a.yaml", tmp_path / "b.yaml"], {"labels": {"seed": "4"}})
    assert cfg == {"labels": {"horizon_k": 20, "seed": "4"}, "collections": {"quick": {"seed": 3}}}
    with pytest.raises(ConfigError, match=r"config: file .*nope.yaml does not exist"):
        study_config(tmp_path / "base.yaml", [tmp_path / "nope.yaml"])


def test_layer_meets_int_and_str_task_keys_on_one_key():
    """config.yaml's `task_placements: {0: ...}` (an int key) and a later layer's `{"0": ...}`
    (a --configfile or --config names it as str) are the same entry: the later layer wins."""
    base = {"demos": {"task_placements": {0: [1000, 1100]}, "placements": [1000, 1050]}}
    out = layer(base, {"demos": {"task_placements": {"0": [1200, 1300], 4: [5, 6]}}})
    assert out["demos"]["task_placements"] == {"0": [1200, 1300], "4": [5, 6]}
    assert out["demos"]["placements"] == [1000, 1050]


def test_an_override_naming_its_own_collections_drops_the_bases_responses_and_sweep():
    """The base's online responses and strength sweep name the base's collections and protocols:
    a file that sets its own collections runs neither unless it names them too."""
    base = {"collections": {"main": {"seed": 7}, "sweep15": {"seed": 11}},
            "responses": {"protocol": "heldout", "collections": {"noop": {"seed": 17}}},
            "strength_sweep": {"shift": "occlusion", "collections": ["sweep15"], "protocol": "heldout"}}
    out = layer(base, {"collections": {"quick": {"seed": 1}}})
    assert out["responses"] == {"protocol": "heldout", "collections": {}}
    assert out["strength_sweep"] == {"shift": "occlusion", "collections": [], "protocol": "heldout"}
    own = {"collections": {"quick": {"seed": 1}}, "strength_sweep": {"collections": ["quick"]}}
    assert layer(base, own)["strength_sweep"] == {"shift": "occlusion", "collections": ["quick"], "protocol": "heldout"}
    assert layer(base, {"labels": {"horizon_k": 20}})["strength_sweep"]["collections"] == ["sweep15"]


def test_a_configfile_with_its_own_collections_keeps_only_the_protocols_it_can_run():
    """config.yaml's pre-registered protocols evaluate collections a smaller study lacks: a
    --configfile that sets collections but not protocols keeps the protocols whose collections
    it has; one that names none of them keeps them all (the config check then names the key)."""
    from earlywarn.config import layer

    base = {"collections": {"main": {}, "calib": {}, "test": {}, "preocc": {}},
            "protocols": {"heldout": {"fit": "main", "calibrate": "calib", "evaluate": "test"},
                          "prereg": {"fit": "main", "calibrate": "calib", "evaluate": "preocc"}}}
    out = layer(base, {"collections": {"main": {}, "calib": {}, "test": {}}})
    assert list(out["protocols"]) == ["heldout"]
    out = layer(base, {"collections": {"other": {}}})
    assert list(out["protocols"]) == ["heldout", "prereg"]
    out = layer(base, {"collections": {"main": {}}, "protocols": {"x": {"fit": "main", "calibrate": "main",
                                                                       "evaluate": "main"}}})
    assert list(out["protocols"]) == ["x"]
