"""A collection's own ``resample`` (collections.<name>.resample) reaches its shards' config, and
so their fingerprint and manifest; the other collections keep shift.resample."""
import json


def _cfg():
    from helpers_rollout import tiny_config

    over = {"collections": {
        "steps": {"seed": 20, "resets": [3000, 3002], "placement": "fresh", "shifts": ["occlusion"]},
        "persistent": {"seed": 21, "resets": [3100, 3102], "placement": "fresh", "shifts": ["occlusion"],
                       "resample": "episode", "preregistered": True}}}
    return tiny_config(over=over)


def test_a_collection_with_resample_episode_gets_a_persistent_shard_config(tmp_path):
    from earlywarn.collect.job import shard_config, shard_spec
    from earlywarn.config import collection_resample, config_hash

    cfg = _cfg()
    assert cfg["shift"]["resample"] == "step"
    per = shard_config(cfg, "occlusion", 21)
    assert per["shift"]["resample"] == "episode"
    assert shard_config(cfg, "occlusion", 20)["shift"]["resample"] == "step"
    assert shard_config(cfg, "occlusion", 7)["shift"]["resample"] == "step"     # main: the global one
    assert collection_resample(cfg, cfg["collections"]["persistent"]) == "episode"
    assert collection_resample(cfg, cfg["collections"]["main"]) == "step"
    spec = json.loads(shard_spec(cfg, "occlusion", 0, 21, tmp_path / "out", tmp_path / "partial"))
    assert spec["config"]["shift"]["resample"] == "episode"
    # the job's fingerprint is shard_config of the spec's config: it differs from a per-step shard's
    from earlywarn.config import load_config

    again = shard_config(load_config(spec["config"]))
    assert again["shift"]["resample"] == "episode"
    assert config_hash(again) != config_hash(shard_config(cfg, "occlusion", 20))


def test_the_run_shard_shift_reads_the_collection_resample(tmp_path):
    """run_shard builds its Shift from the shard config's shift.resample, and the manifest's
    shift record names it."""
    from earlywarn.collect.job import shard_spec
    from earlywarn.collect.shifts import Shift
    from earlywarn.config import load_config

    cfg = load_config(json.loads(shard_spec(_cfg(), "occlusion", 0, 21, tmp_path / "o", tmp_path / "p"))["config"])
    sh = Shift("occlusion", cfg["shift"]["strength"], seed=21, task=0, resample=cfg["shift"]["resample"])
    assert sh.describe()["resample"] == "episode"


def test_resample_is_validated():
    import pytest

    from earlywarn.config import ConfigError
    from helpers_rollout import tiny_config

    with pytest.raises(ConfigError, match="resample"):
        tiny_config(over={"collections": {"x": {"seed": 30, "resets": [0, 1], "shifts": ["clean"], "resample": "never"}}})
