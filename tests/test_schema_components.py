"""A component's parameters are written once: where it is declared (a monitor's ``config_keys``, a
policy backend's settings section), and the config schema is checked against those declarations,
not copied from them: every key a monitor reads is a schema key with a description, every
monitor-parameter section of the schema is read by some monitor, and the schema has one settings
section per registered policy backend and no other."""
import yaml

from earlywarn.analysis.monitors import MONITORS
from earlywarn.config import SCHEMA_PATH
from earlywarn.registries import names

SCHEMA = yaml.safe_load(SCHEMA_PATH.read_text())


def _node(key):
    node = SCHEMA
    for part in key.split("."):
        node = (node.get("properties") or {}).get(part)
        if node is None:
            return None
    return node


def _leaves(node, prefix):
    props = node.get("properties") or {}
    if not props:
        yield prefix
    for k, v in props.items():
        yield from _leaves(v, f"{prefix}.{k}")


def test_every_monitor_parameter_is_a_described_schema_key():
    for kind, cls in MONITORS.items():
        for key in cls.config_keys:
            node = _node(key)
            assert node is not None, (kind, key)
            assert node.get("description"), (kind, key)


def test_every_baselines_parameter_is_read_by_a_monitor():
    read = {k for cls in MONITORS.values() for k in cls.config_keys}
    for section in ("baselines.mlp", "baselines.contrast", "baselines.clock", "baselines.image", "baselines.velocity"):
        for leaf in _leaves(_node(section), section):
            assert any(leaf == k or leaf.startswith(k + ".") or k.startswith(leaf) for k in read), leaf


def test_one_settings_section_per_policy_backend():
    sections = set(_node("policy")["properties"]) - {"backend"}
    assert sections == set(names()["backends"]), sections ^ set(names()["backends"])
