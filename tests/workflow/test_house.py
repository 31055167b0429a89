"""The house rules the layout promises, read from the code itself: no import cycle; the offline
half (traces/, analysis/, paper/) never imports the rollout, policy or training code; the config
schema describes every key and its enums equal the registries; each stage's code inputs are the
files it really imports."""
import ast
import importlib
import pkgutil
import re

from earlywarn.analysis.monitors import MONITORS
from earlywarn.analysis.online import RESPONSES
from earlywarn.collect.shifts import SHIFTS
from earlywarn.config import REPO_ROOT, load_schema
from earlywarn.policies import BACKENDS
from earlywarn.provenance import PACKAGE_DIR, code_files

OFFLINE = ("traces", "analysis", "paper")
ONLINE = ("collect", "policies", "training")


def _module(path):
    rel = path.relative_to(PACKAGE_DIR).with_suffix("")
    parts = ["earlywarn"] + list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph():
    """{module: set of earlywarn modules it imports anywhere in the file (module or function level)}."""
    modules = {_module(p): p for p in PACKAGE_DIR.rglob("*.py")}
    graph = {}
    for mod, path in modules.items():
        deps = set()
        for n in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(n, ast.Import):
                names = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom):
                base = n.module or ""
                if n.level:
                    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
                    base = ".".join(pkg[: len(pkg) - n.level + 1] + ([n.module] if n.module else []))
                names = [base] + [f"{base}.{a.name}" for a in n.names]
            deps |= {m for m in names if m in modules and m != mod}
        graph[mod] = deps
    return graph


def _cycles(graph):
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def _layer(mod):
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_import_cycle():
    assert _cycles(import_graph()) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_offline_half_never_reaches_rollout_policy_or_training_code():
    graph = import_graph()
    for mod in graph:
        if _layer(mod) not in OFFLINE:
            continue
        seen, todo = set(), [mod]
        while todo:                                   # everything it imports, transitively
            for dep in graph[todo.pop()]:
                if dep not in seen:
                    seen.add(dep)
                    todo.append(dep)
        bad = sorted(d for d in seen if _layer(d) in ONLINE)
        assert not bad, f"{mod} reaches {bad}"


def test_every_schema_key_is_described():
    missing = []

    def walk(node, key):
        for name, sub in (node.get("properties") or {}).items():
            if "description" not in sub:
                missing.append(f"{key}{name}")
            walk(sub, f"{key}{name}.")
        extra = node.get("additionalProperties")
        if isinstance(extra, dict):
            if "description" not in extra:
                missing.append(f"{key}<name>")
            walk(extra, f"{key}<name>.")

    schema = load_schema()
    walk(schema, "")
    walk(schema["$defs"]["protocol"], "protocols.<protocol>.")
    assert not missing, missing


def _enum(schema, *path):
    node = schema
    for p in path:
        node = node["properties"][p] if p not in ("*", "items", "oneOf") else (
            node["additionalProperties"] if p == "*" else node[p])
    return node["enum"]


def test_the_schema_copies_no_registry_names_and_takes_them_from_the_registries():
    from earlywarn.collect.placement import PLACEMENTS
    from earlywarn.registries import names

    text = (REPO_ROOT / "workflow" / "schemas" / "config.schema.yaml").read_text()
    for name in list(SHIFTS) + list(MONITORS) + [r for r in RESPONSES if r != "none"] + ["minivla", "openvla", "fresh"]:
        assert not re.search(rf"enum: \[[^\]]*\b{name}\b", text), f"the schema copies {name!r} into an enum"
    for resp in RESPONSES:
        assert not re.search(rf"^\s+{resp}:\s*$", text, re.M), f"the schema copies the response key {resp!r}"
    for info in pkgutil.iter_modules([str(PACKAGE_DIR / "policies")]):
        if info.ispkg:
            importlib.import_module(f"earlywarn.policies.{info.name}")   # registers its backend
    s = load_schema(names())
    assert _enum(s, "policy", "backend") == list(BACKENDS)
    assert _enum(s, "collections", "*", "shifts", "items") == list(SHIFTS)
    assert _enum(s, "collections", "*", "placement") == list(PLACEMENTS)
    shifted = [n for n in SHIFTS if n != "clean"]
    assert _enum(s, "fit", "shift") == list(SHIFTS)      # clean fits imported collections
    assert _enum(s, "evaluate", "transfer_shifts", "items") == shifted
    assert s["properties"]["fit"]["properties"]["monitors"]["oneOf"][1]["items"]["enum"] == list(MONITORS)
    assert _enum(s, "warnings", "online", "kind") == list(MONITORS)
    assert _enum(s, "conformal", "monitor") == list(MONITORS)
    assert _enum(s, "warnings", "online", "response") == list(RESPONSES)
    assert list(s["properties"]["warnings"]["properties"]["online_shards"]["properties"]) == \
        [r for r in RESPONSES if r != "none"]
    # monitors that run live are those with a response-policy table of their own
    assert _enum(s, "responses", "monitors", "items") == [k for k in MONITORS if MONITORS[k].warning_table]
    assert list(s["properties"]["responses"]["properties"]["collections"]["properties"]) == \
        [r for r in RESPONSES if r != "none"]
    for resp in [r for r in RESPONSES if r != "none"]:
        assert _enum(s, "responses", "collections", resp, "shifts", "items") == list(SHIFTS)
    # without the registries the same nodes check their types only
    plain = load_schema()
    assert "enum" not in plain["properties"]["fit"]["properties"]["shift"]


def test_stage_code_inputs_are_what_the_stage_imports():
    fit = code_files("earlywarn.stages:fit")
    for f in ("analysis/fitting.py", "analysis/monitors/__init__.py", "analysis/monitors/base.py",
              "analysis/monitors/taskclock.py", "analysis/labels.py", "analysis/splits.py",
              "traces/traceset.py", "config.py"):
        assert f in fit
    assert not any(f.startswith(("collect/", "policies/", "training/", "paper/")) for f in fit)
    score = code_files("earlywarn.stages:score")
    assert {"analysis/splits.py", "analysis/labels.py", "analysis/evaluate.py"} <= set(score)
    for stage in ("metrics", "bootstrap", "warnings", "conformal"):
        assert "analysis/monitors/logistic.py" in code_files(f"earlywarn.stages:{stage}"), stage
    conformal = code_files("earlywarn.stages:conformal")
    assert {"analysis/conformal.py", "analysis/warnings.py", "analysis/evaluate.py"} <= set(conformal)
    assert not any(f.startswith(("collect/", "policies/", "training/", "paper/")) for f in conformal)
    paper = code_files("earlywarn.stages:paper")
    assert "paper/registry.py" in paper and "collect/shifts.py" in paper and "analysis/fitting.py" not in paper


def test_rollout_code_follows_the_backend_and_online_warnings():
    from earlywarn.collect.job import rollout_code
    from earlywarn.config import load_config

    cfg = load_config()
    files = rollout_code(cfg)
    assert {"collect/job.py", "collect/rollout.py", "collect/vector.py", "collect/env.py",
            "policies/minivla/policy.py", "geometry.py", "traces/writer.py"} <= set(files)
    assert not any(f.startswith("analysis/") for f in files) and "config.py" not in files
    cfg["warnings"]["online"]["enabled"] = True
    assert "analysis/online.py" in rollout_code(cfg)


def test_version_names_the_commit():
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run([str(Path(sys.executable).with_name("earlywarn")), "--version"], capture_output=True,
                         text=True, cwd=REPO_ROOT, timeout=60).stdout
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=REPO_ROOT).stdout
    assert out.startswith("earlywarn 0.") and (head[:12] in out or not head)


def test_plain_snakemake_uses_the_default_profile(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    res = subprocess.run([str(Path(sys.executable).with_name("snakemake")), "-n", "--directory", str(tmp_path)],
                         cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)   # no --profile given
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Using workflow specific profile profiles/default" in res.stdout + res.stderr
    assert (REPO_ROOT / "profiles").resolve() == (REPO_ROOT / "workflow" / "profiles").resolve()
