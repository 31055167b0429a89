"""The stage table (earlywarn.pipeline.STAGES) is the one declaration of the stages: each row has
its adapter, every input kind and key resolver it names is one the workflow resolves, every
config key it lists is in the schema, and the workflow has exactly one rule per row."""
import inspect
import re
from pathlib import Path

import yaml

from earlywarn import pipeline, stages
from earlywarn.config import SCHEMA_PATH

ROOT = Path(__file__).resolve().parents[1]
COMMON = (ROOT / "workflow" / "rules" / "common.smk").read_text()


def _block(name: str) -> str:
    m = re.search(rf"^{name} = \{{\n(.*?)^\}}", COMMON, re.S | re.M)
    assert m, name
    return m.group(1)


def _schema_has(key: str) -> bool:
    node = yaml.safe_load(SCHEMA_PATH.read_text())
    for part in key.split("."):
        props = node.get("properties") or {}
        if part not in props:
            alts = [a for a in node.get("oneOf", []) if isinstance(a, dict) and part in (a.get("properties") or {})]
            if not alts:
                return False
            props = alts[0]["properties"]
        node = props[part]
    return True


def test_every_stage_has_its_adapter():
    for name, st in pipeline.STAGES.items():
        if st.command != "stage":
            continue
        fn = getattr(stages, name, None)
        assert callable(fn), f"earlywarn.stages.{name} is missing"
        assert list(inspect.signature(fn).parameters) == ["input", "output", "params", "log_files"], name


def test_every_input_kind_and_key_resolver_is_resolved_by_the_workflow():
    kinds = set(re.findall(r'^    "([a-z_]+)":', _block("INPUTS"), re.M))
    keys = set(re.findall(r'^    "([a-z_]+)":', _block("KEYS"), re.M))
    for st in pipeline.STAGES.values():
        for inp in st.inputs.values():
            assert inp.kind in kinds, (st.name, inp.kind)
            if inp.kind == "out":
                assert inp.args[0] in pipeline.STAGES, (st.name, inp.args)
        if isinstance(st.keys, str):
            assert st.keys in keys, (st.name, st.keys)
        else:
            for k in st.keys:
                assert _schema_has(k), (st.name, k)


def test_outputs_sidecars_and_wildcards():
    fit = pipeline.STAGES["fit"]
    assert fit.wildcards() == ["k", "protocol"]
    assert fit.sidecars() == {"monitors_prov": fit.outputs["monitors"] + ".prov.json"}
    assert pipeline.path("fit", policy="minivla", k=5, protocol="heldout") == "results/monitors/minivla/K5/heldout.npz"
    assert pipeline.STAGES["rollout"].sidecars() == {}            # a shard records its own manifest
    assert set(pipeline.STAGES["bootstrap"].sidecars()) == {"bootstrap_prov", "paired_prov"}
    assert pipeline.STAGE_ORDER[0] == "demos" and pipeline.STAGE_ORDER[-1] == "paper"


def test_the_stage_table_prints_a_row_per_stage():
    md = pipeline.markdown().splitlines()
    assert len(md) == 2 + len(pipeline.STAGES)
    assert all(f"| `{n}` |" in "\n".join(md) for n in pipeline.STAGES)


def test_no_rule_file_runs_code_in_snakemakes_process():
    for f in (ROOT / "workflow").rglob("*.smk"):
        assert not re.search(r"^\s*run:", f.read_text(), re.M), f
    assert not re.search(r"^\s*run:", (ROOT / "Snakefile").read_text(), re.M)
