"""Study configuration: load ``config.yaml``, fill defaults from the JSON schema, check it.

Every error is a :class:`ConfigError` whose message is one line naming the offending key and
the allowed values, e.g. ``config: labels.horizon_k = 0 is not allowed (must be >= 1)``.
The Snakefile calls :func:`load_config` at parse time, so a bad config fails before any job
runs and nothing under ``results/`` is touched.
"""
from __future__ import annotations

import copy
import hashlib
import json
import re
from pathlib import Path
from typing import Any, Iterable, Mapping

import jsonschema
import yaml

REPO_ROOT = Path(__file__).resolve().parents[2]
SCHEMA_PATH = REPO_ROOT / "workflow" / "schemas" / "config.schema.yaml"


def repo_path(path) -> Path:
    """A configured file's path as given (relative to the working directory), else relative to
    the repository when only the repository has it: the committed checkpoint and label audit of
    the default study, for ``snakemake --directory`` runs."""
    p = Path(path)
    if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
        return REPO_ROOT / p
    return p

#: protocols whose fit / calibrate / evaluate partitions must share no episode, reset or seed
DISJOINT_PROTOCOLS = ("heldout", "task_holdout", "prereg", "prereg_persistent")
#: the field's split protocols on one collection (seeded partitions, numbers averaged over seeds)
FIELD_PROTOCOLS = ("seen", "unseen")


def is_imported(col: Mapping) -> bool:
    """Whether a collection's episodes are imported from a source (``collections.<name>.source``)
    instead of rolled out."""
    return "source" in col


def imported_study(cfg: Mapping) -> bool:
    """Whether the config's collections are imported ones (then all are: :func:`check_semantics`)."""
    return any(is_imported(c) for c in cfg["collections"].values())


def collection_strength(cfg: Mapping, col: Mapping) -> float:
    """The shift strength of a collection's rollouts: its own ``strength`` (the strength sweep's
    collections), else ``shift.strength`` (the one place this rule is written)."""
    return float(col["strength"]) if "strength" in col else float(cfg["shift"]["strength"])


def collection_resample(cfg: Mapping, col: Mapping) -> str:
    """How often a collection's shift is drawn: its own ``resample`` (``episode``: one draw per
    episode, a persistent occluder), else ``shift.resample`` (the one place this rule is written)."""
    return str(col["resample"]) if "resample" in col else str(cfg["shift"]["resample"])


def study_policy(cfg: Mapping) -> str:
    """The policy a study's results are filed under: the imported collections' ``source.policy``,
    else ``policy.backend``."""
    for c in cfg["collections"].values():
        if is_imported(c):
            return str(c["source"]["policy"])
    return str(cfg["policy"]["backend"])


class ConfigError(ValueError):
    """A config value is not allowed. ``str(err)`` is one line naming the key."""


def _key(path: Iterable[Any]) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<root>"


def _with_defaults(validator_class):
    validate_props = validator_class.VALIDATORS["properties"]

    def set_defaults(validator, properties, instance, schema):
        if isinstance(instance, dict):
            for name, sub in properties.items():
                if "default" in sub and name not in instance:
                    instance[name] = copy.deepcopy(sub["default"])
        yield from validate_props(validator, properties, instance, schema)

    return jsonschema.validators.extend(validator_class, {"properties": set_defaults})


_Validator = _with_defaults(jsonschema.Draft202012Validator)


def load_schema(names: Mapping[str, Iterable[str]] | None = None) -> dict:
    """The config schema. Name lists that belong to a registry are not written in the YAML: a
    node ``x-registry: <list>`` gets ``enum`` = ``names[<list>]``, and an object node
    ``x-registry-keys: <list>`` gets one property per name (its ``additionalProperties``
    schema each, no other key allowed). ``names`` (:func:`earlywarn.registries.names`: the shift,
    monitor, response and backend registries) is passed by the workflow; without it those nodes
    accept any string (or any key) and only their types are checked."""
    with open(SCHEMA_PATH) as fh:
        schema = yaml.safe_load(fh)
    return _resolve_names(schema, names)


def _resolve_names(node: Any, names: Mapping[str, Iterable[str]] | None) -> Any:
    if isinstance(node, list):
        return [_resolve_names(v, names) for v in node]
    if not isinstance(node, dict):
        return node
    out = {k: _resolve_names(v, names) for k, v in node.items() if k not in ("x-registry", "x-registry-keys")}
    if names is not None and "x-registry" in node:
        out["enum"] = list(names[node["x-registry"]])
    if names is not None and "x-registry-keys" in node:
        sub = out.get("additionalProperties", {})
        out["properties"] = {n: copy.deepcopy(sub) for n in names[node["x-registry-keys"]]}
        out["additionalProperties"] = False
    return out


def _describe(err: jsonschema.ValidationError) -> str:
    key = _key(err.absolute_path)
    sch = err.schema if isinstance(err.schema, dict) else {}
    if err.validator == "enum":
        allowed = ", ".join(str(v) for v in err.validator_value)
        return f"config: {key} = {err.instance!r} is not allowed (allowed values: {allowed})"
    if err.validator == "additionalProperties":
        allowed = ", ".join(sorted(sch.get("properties", {}))) or "none"
        extra = sorted(set(err.instance) - set(sch.get("properties", {})))
        k = f"{key}.{extra[0]}" if key != "<root>" and extra else (extra[0] if extra else key)
        return f"config: unknown key {k} (allowed keys here: {allowed})"
    if err.validator in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
        op = {"minimum": ">=", "exclusiveMinimum": ">", "maximum": "<=", "exclusiveMaximum": "<"}[
            err.validator]
        return f"config: {key} = {err.instance!r} is not allowed (must be {op} {err.validator_value})"
    if err.validator == "type":
        return f"config: {key} = {err.instance!r} has the wrong type (expected {err.validator_value})"
    if err.validator == "oneOf":
        alts = []
        for s in err.validator_value:
            alts.append("|".join(map(str, s["enum"])) if "enum" in s else (
                f"list of {s.get('items', {}).get('type', 'values')}" if s.get("type") == "array"
                else str(s.get("type", "value"))))
        return f"config: {key} = {err.instance!r} is not allowed (allowed: {' or '.join(alts)})"
    if err.validator == "required":
        return f"config: {key} is missing a required key ({err.message})"
    return f"config: {key}: {err.message}"


_SCALAR_TYPES = {"integer": int, "number": (int, float), "boolean": bool, "null": type(None)}


def _coerce(inst: Any, sch: Mapping, root: Mapping) -> Any:
    """Snakemake's ``--config key='{a: 1}'`` hands nested values over as strings ('1'); turn a
    string back into the YAML value it spells where the schema asks for a non-string there."""
    if "$ref" in sch:
        ref = sch["$ref"].split("/")[-1]
        sch = root.get("$defs", {}).get(ref, {})
    if isinstance(inst, str):
        alts = [sch] + list(sch.get("oneOf", [])) + list(sch.get("anyOf", []))
        types, string_ok = set(), False
        for a in alts:
            t = a.get("type")
            t = set(t) if isinstance(t, list) else ({t} if t else set())
            types |= t
            string_ok |= "string" in t and ("enum" not in a or inst in a["enum"])
        if types and not string_ok or (types and inst.strip()[:1] in "[{"):
            try:
                val = yaml.safe_load(inst)
            except yaml.YAMLError:
                return inst
            if not isinstance(val, str):
                return _coerce(val, sch, root)
        return inst
    if isinstance(inst, dict):
        props = sch.get("properties", {})
        extra = sch.get("additionalProperties")
        pats = sch.get("patternProperties", {})
        for k in list(inst):
            sub = props[k] if k in props else next((v for p, v in pats.items() if re.fullmatch(p, str(k))),
                                                   extra if isinstance(extra, dict) else None)
            if sub is not None:
                inst[k] = _coerce(inst[k], sub, root)
        return inst
    if isinstance(inst, list):
        items = sch.get("items")
        for a in [sch] + list(sch.get("oneOf", [])):
            if isinstance(a.get("items"), dict):
                items = a["items"]
                break
        if isinstance(items, dict):
            return [_coerce(v, items, root) for v in inst]
    return inst


def validate(cfg: dict, names: Mapping[str, Iterable[str]] | None = None) -> dict:
    """Validate ``cfg`` in place against the schema (registry name lists from ``names``, see
    :func:`load_schema`), filling defaults; return it. Strings that spell a number/boolean/list
    where the schema wants one (Snakemake's nested ``--config`` values) are converted first."""
    schema = load_schema(names)
    _coerce(cfg, schema, schema)
    errors = sorted(_Validator(schema).iter_errors(cfg), key=lambda e: (len(e.path), list(map(str, e.path))))
    if errors:
        # the deepest error names the most specific key
        best = max(errors, key=lambda e: len(e.absolute_path))
        raise ConfigError(_describe(best))
    # second pass: defaults inside objects that were created by defaults
    errors = list(_Validator(schema).iter_errors(cfg))
    if errors:
        raise ConfigError(_describe(errors[0]))
    check_semantics(cfg)
    return cfg


def check_semantics(cfg: dict) -> None:
    """Cross-key rules that a JSON schema cannot state."""
    cols = cfg["collections"]
    check_imported(cfg)
    for name, col in cols.items():
        if is_imported(col):
            continue
        lo, hi = col["resets"]
        fresh = col.get("placement", "benchmark") == "fresh"
        if not lo < hi or (not fresh and hi > 50):
            raise ConfigError(
                f"config: collections.{name}.resets = {col['resets']} is not allowed "
                + ("(placement fresh: [start, stop) of placement seeds, start < stop)" if fresh else
                   "(must be [start, stop) with 0 <= start < stop <= 50)"))
    for proto, spec in cfg["protocols"].items():
        for role in ("fit", "calibrate", "evaluate"):
            if spec[role] not in cols:
                raise ConfigError(
                    f"config: protocols.{proto}.{role} = {spec[role]!r} is not a collection "
                    f"(allowed values: {', '.join(cols)}; a --configfile that sets collections "
                    f"replaces config.yaml's, so it sets its protocols too)")
        if "clean" not in cols[spec["calibrate"]]["shifts"]:
            raise ConfigError(
                f"config: protocols.{proto}.calibrate = {spec['calibrate']!r} has no clean shift "
                f"(the warning threshold is calibrated on clean rollouts)")
        if cfg["fit"]["shift"] not in cols[spec["fit"]]["shifts"]:
            raise ConfigError(
                f"config: fit.shift = {cfg['fit']['shift']!r} is not recorded in collection "
                f"{spec['fit']!r} (allowed values: {', '.join(cols[spec['fit']]['shifts'])})")
        if proto in FIELD_PROTOCOLS and len({spec[r] for r in ("fit", "calibrate", "evaluate")}) != 1:
            raise ConfigError(f"config: protocols.{proto} names {spec['fit']!r}, {spec['calibrate']!r}, "
                              f"{spec['evaluate']!r}: the {proto} protocol splits one collection (name it three times)")
        if proto in DISJOINT_PROTOCOLS:
            roles = [(r, spec[r]) for r in ("fit", "calibrate", "evaluate")]
            for i in range(len(roles)):
                for j in range(i + 1, len(roles)):
                    (ra, a), (rb, b) = roles[i], roles[j]
                    ca, cb = cols[a], cols[b]
                    overlap_resets = _overlap(ca["resets"], cb["resets"]) and (
                        ca.get("placement", "benchmark") == cb.get("placement", "benchmark"))
                    if a == b or ca["seed"] == cb["seed"] or overlap_resets:
                        what = "the same collection" if a == b else (
                            f"seed {ca['seed']}" if ca["seed"] == cb["seed"] else "resets")
                        raise ConfigError(
                            f"config: protocols.{proto} partitions overlap: {ra}={a!r} and "
                            f"{rb}={b!r} share {what} (a {proto} protocol needs disjoint seeds and resets)")
    seeds: dict = {}
    # a shard path names only the seed: one seed per collection, online-response ones included
    named = [(f"collections.{n}", c) for n, c in cols.items()] + [
        (f"responses.collections.{n}", c) for n, c in cfg["responses"]["collections"].items()]
    for key, col in named:
        if is_imported(col):
            continue
        s = int(col["seed"])
        if s in seeds:
            raise ConfigError(
                f"config: {key}.seed = {s} is also the seed of {seeds[s]} "
                f"(each collection needs its own seed: a shard path names only the seed)")
        seeds[s] = key
    check_scene_leak(cfg)
    check_responses(cfg)
    check_dip(cfg["demos"]["dip"])
    for shift in cfg["evaluate"]["transfer_shifts"]:
        if not any(shift in c["shifts"] for c in cols.values()):
            raise ConfigError(
                f"config: evaluate.transfer_shifts has {shift!r}, which no collection records "
                f"(allowed values: {', '.join(sorted({s for c in cols.values() for s in c['shifts']}))})")
    sw = cfg.get("strength_sweep") or {}
    for name in sw.get("collections", []):
        if name not in cols:
            raise ConfigError(f"config: strength_sweep.collections has {name!r}, which is not a collection "
                              f"(allowed values: {', '.join(cols)})")
        if sw["shift"] not in cols[name]["shifts"]:
            raise ConfigError(f"config: strength_sweep.collections has {name!r}, which does not record "
                              f"strength_sweep.shift {sw['shift']!r} (it records {', '.join(cols[name]['shifts'])})")
    if sw.get("collections") and sw["protocol"] not in cfg["protocols"]:
        raise ConfigError(f"config: strength_sweep.protocol = {sw['protocol']!r} is not a configured protocol "
                          f"(allowed values: {', '.join(cfg['protocols'])})")
    conf = cfg["conformal"]
    mons = cfg["fit"]["monitors"]
    if mons != "all" and conf["monitor"] not in mons:
        raise ConfigError(f"config: conformal.monitor = {conf['monitor']!r} is not fitted "
                          f"(allowed values: {', '.join(mons)}, the monitors of fit.monitors)")
    if not any(abs(float(conf["figure_alpha"]) - float(a)) < 1e-12 for a in conf["alphas"]):
        raise ConfigError(f"config: conformal.figure_alpha = {conf['figure_alpha']} is not among conformal.alphas "
                          f"(allowed values: {', '.join(str(a) for a in conf['alphas'])})")


def check_imported(cfg: dict) -> None:
    """Imported collections (``source``): all of a config's collections or none (the results
    are filed under one policy, :func:`study_policy`), every source of the same policy. Each gets
    ``shifts: [clean]`` (its episodes are unshifted) so the offline rules read it like a rollout
    collection."""
    cols = cfg["collections"]
    kinds = {n: is_imported(c) for n, c in cols.items()}
    if len(set(kinds.values())) > 1:
        a = next(n for n, v in kinds.items() if v)
        b = next(n for n, v in kinds.items() if not v)
        raise ConfigError(f"config: collections.{a} is imported (source) but collections.{b} is rolled out: a "
                          f"config's collections are all imported or all rolled out")
    pols = {n: c["source"]["policy"] for n, c in cols.items() if is_imported(c)}
    if len(set(pols.values())) > 1:
        (a, pa), (b, pb) = list(pols.items())[:2]
        raise ConfigError(f"config: collections.{b}.source.policy = {pb!r} differs from collections.{a}'s {pa!r} "
                          f"(one study, one policy)")
    for c in cols.values():
        if is_imported(c):
            c["shifts"] = ["clean"]
    if pols and cfg["fit"]["shift"] != "clean":
        raise ConfigError(f"config: fit.shift = {cfg['fit']['shift']!r} is not allowed for imported collections "
                          f"(allowed values: clean: imported episodes have no visual shift)")


def check_dip(dip: Mapping, key: str = "demos.dip") -> None:
    """``demos.dip.start`` and ``.length`` are inclusive ``[lo, hi]`` ranges (lo <= hi, start >= 0,
    length >= 1): the recovery-dip draws of :func:`earlywarn.training.demos.dip_window`."""
    for name, least in (("start", 0), ("length", 1)):
        lo, hi = dip[name]
        if not least <= int(lo) <= int(hi):
            raise ConfigError(f"config: {key}.{name} = {list(dip[name])} is not allowed "
                              f"(must be [lo, hi] with {least} <= lo <= hi)")


def check_responses(cfg: dict) -> None:
    """The online-response collections: a known protocol, init states 0..50 (their seeds are
    checked with every collection's in :func:`check_semantics`)."""
    r = cfg["responses"]
    if not r["collections"]:
        return
    if r["protocol"] not in cfg["protocols"]:
        raise ConfigError(f"config: responses.protocol = {r['protocol']!r} is not a protocol "
                          f"(allowed values: {', '.join(cfg['protocols'])})")
    for name, col in r["collections"].items():
        lo, hi = col["resets"]
        if not 0 <= lo < hi <= 50:
            raise ConfigError(f"config: responses.collections.{name}.resets = {col['resets']} is not allowed "
                              f"(must be [start, stop) with 0 <= start < stop <= 50)")


def _overlap(a, b) -> bool:
    """Whether the half-open ranges ``[a0, a1)`` and ``[b0, b1)`` share an integer."""
    return max(int(a[0]), int(b[0])) < min(int(a[1]), int(b[1]))


def check_scene_leak(cfg: dict) -> None:
    """Refuse a config whose mini-VLA training scenes could be evaluation scenes (issue 13).

    With ``demos.placement: fresh`` (and for DAgger rounds, which always use fresh placements)
    the placement seeds must be no collection's seed and no fresh collection's placement seed;
    with ``demos.placement: benchmark`` the demonstrated init states must be no benchmark
    collection's. (Whether a drawn scene neighbours a benchmark init state is checked when it is
    drawn: :func:`earlywarn.collect.placement.check_fresh`.) Only the embedded policy is trained
    here, so other backends are not checked."""
    if cfg["policy"]["backend"] != "minivla" or imported_study(cfg):
        return
    cols = cfg["collections"]
    d = cfg["demos"]
    seeds_of = []
    if d.get("placement", "fresh") == "fresh":
        seeds_of.append(("demos.placements", d["placements"]))
        for t, rng in sorted((d.get("task_placements") or {}).items(), key=lambda kv: int(kv[0])):
            if int(rng[0]) >= int(rng[1]):
                raise ConfigError(f"config: demos.task_placements.{t} = {list(rng)} is empty (start >= stop)")
            seeds_of.append((f"demos.task_placements.{t}", rng))
    dag = cfg["train"]["dagger"]
    if int(dag["rounds"]) > 0:
        seeds_of.append(("train.dagger.placements", dag["placements"]))
    for key, rng in seeds_of:
        for name, col in cols.items():
            if int(rng[0]) <= int(col["seed"]) < int(rng[1]):
                raise ConfigError(
                    f"config: {key} = {list(rng)} contains collections.{name}.seed = {col['seed']} "
                    f"(training placement seeds must be disjoint from every collection seed)")
            if col.get("placement", "benchmark") == "fresh" and _overlap(rng, col["resets"]):
                raise ConfigError(
                    f"config: {key} = {list(rng)} overlaps collections.{name}.resets = {list(col['resets'])} "
                    f"(placement fresh: the policy would be evaluated on scenes it was trained on)")
    if d.get("placement", "fresh") == "benchmark":
        for name, col in cols.items():
            if col.get("placement", "benchmark") == "benchmark" and _overlap(d["resets"], col["resets"]):
                raise ConfigError(
                    f"config: demos.resets = {list(d['resets'])} overlaps collections.{name}.resets = "
                    f"{list(col['resets'])} (the policy would be evaluated on init states it was trained on; "
                    f"use demos.placement: fresh)")


def check_layers(cfg: dict, available: Iterable[int], source: str) -> list[int]:
    """Resolve ``capture.layers`` / ``paper.layers`` against the layers ``source`` holds.

    Returns the sorted list of layers to use; raises :class:`ConfigError` naming the key if a
    requested layer is not available.
    """
    available = sorted(set(int(a) for a in available))
    out = available
    for key in ("capture", "paper"):
        req = cfg[key]["layers"]
        if req == "all":
            continue
        bad = [layer for layer in req if layer not in available]
        if bad:
            raise ConfigError(
                f"config: {key}.layers = {req} has layer {bad[0]} that {source} does not hold "
                f"(allowed values: {available[0]}..{available[-1]})" if available else
                f"config: {key}.layers = {req}: {source} holds no layers")
        if key == "paper":
            out = sorted(req)
    return out


def resolve_layers(cfg: Mapping, available: Iterable[int], key: str = "capture") -> list[int]:
    """The layers a stage uses: ``capture.layers`` (fit/score) or ``paper.layers`` (tables)
    against the ``available`` layers of the traces; a ConfigError names a missing one."""
    available = sorted(set(int(a) for a in available))
    full = {"capture": {"layers": cfg.get("capture", {}).get("layers", "all")},
            "paper": {"layers": cfg.get("paper", {}).get("layers", "all") if key == "paper" else "all"}}
    out = check_layers(full, available, "the traces")
    if key == "capture" and full["capture"]["layers"] != "all":
        out = sorted(full["capture"]["layers"])
    if key == "paper" and full["paper"]["layers"] == "all" and full["capture"]["layers"] != "all":
        out = sorted(set(full["capture"]["layers"]) & set(available))
    return out


def parse_overrides(items: Iterable[str]) -> dict:
    """``["labels.horizon_k=20", ...]`` → nested dict (values parsed as YAML)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"config: override {item!r} is not KEY=VALUE")
        k, v = item.split("=", 1)
        _set_dotted(out, k, yaml.safe_load(v))
    return out


def _set_dotted(out: dict, key: str, value: Any) -> None:
    """``out["a"]["b"] = value`` for ``key = "a.b"`` (intermediate dicts created)."""
    parts = key.split(".")
    for p in parts[:-1]:
        out = out.setdefault(p, {})
    out[parts[-1]] = value


def _str_keys(d: Any) -> Any:
    """``d`` with every int map key spelled as a str (YAML reads ``{0: ...}`` with int keys, the
    schema and ``--config`` name them as str), so that layers meet on the same key."""
    if isinstance(d, Mapping):
        return {(str(k) if isinstance(k, int) and not isinstance(k, bool) else k): _str_keys(v) for k, v in d.items()}
    return d


def deep_merge(base: dict, over: Mapping) -> dict:
    """``over`` merged into a copy of ``base`` (maps key by key, other values replaced); int map
    keys of either are spelled as str first (:func:`_str_keys`), so that they meet."""
    def merge(out: dict, over: Mapping) -> dict:
        for k, v in over.items():
            out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else copy.deepcopy(v)
        return out

    return merge(copy.deepcopy(_str_keys(base)), _str_keys(over))


#: maps that an override replaces wholesale instead of merging into: their entries are named by the
#: user (collections, protocols), so a small --configfile that lists two collections means those two
REPLACED = ("collections", "protocols", "responses")


def layer(base: Mapping, over: Mapping) -> dict:
    """``over`` merged into ``base`` (nested maps merged key by key, other values replaced), except
    the maps of :data:`REPLACED`, which ``over`` replaces wholesale when it sets them. An
    ``over`` that sets ``collections`` or ``protocols`` but not ``responses`` turns the
    online-response rollouts off, and one that sets them but not ``strength_sweep`` the strength
    sweep (a smaller study names its own: both name collections and a protocol). One that sets
    ``collections`` but not ``protocols`` keeps the base's protocols whose collections it still
    has (config.yaml's pre-registered protocols evaluate collections a smaller study does not
    have); where none is left, all of them stay, and the config check names the missing one."""
    out = deep_merge(dict(base), {k: v for k, v in over.items() if k not in REPLACED})
    for k in REPLACED:
        if k in over:
            out[k] = copy.deepcopy(over[k])
    if "collections" in over and "protocols" not in over and isinstance(out.get("protocols"), Mapping):
        cols = over["collections"] or {}
        kept = {p: spec for p, spec in out["protocols"].items()
                if all((spec or {}).get(r) in cols for r in ("fit", "calibrate", "evaluate"))}
        if kept:
            out["protocols"] = kept
    if ("protocols" in over or "collections" in over) and "responses" not in over and "responses" in out:
        out["responses"] = {**out["responses"], "collections": {}}
    if ("protocols" in over or "collections" in over) and "strength_sweep" not in over and "strength_sweep" in out:
        out["strength_sweep"] = {**out["strength_sweep"], "collections": []}
    return out


def study_config(base: str | Path, configfiles: Iterable[str | Path] = (), cli: Mapping | None = None) -> dict:
    """The study's config before validation: ``base`` (the workflow's config.yaml), then each
    ``--configfile`` in order, then the ``--config`` values, layered with :func:`layer`."""
    def read(path):
        try:
            with open(path) as fh:
                return yaml.safe_load(fh) or {}
        except FileNotFoundError:
            raise ConfigError(f"config: file {path} does not exist") from None

    cfg = read(base)
    for f in configfiles:
        cfg = layer(cfg, read(f))
    return layer(cfg, dict(cli or {}))


def load_config(source: str | Path | Mapping | None = None, overrides: Mapping | None = None,
                names: Mapping[str, Iterable[str]] | None = None) -> dict:
    """Load and validate a config.

    Parameters
    ----------
    source : path to a YAML file, an already-parsed mapping, or None for ``config.yaml``.
    overrides : nested mapping merged on top (e.g. Snakemake's ``--config``).
    names : the registries' name lists (:func:`earlywarn.registries.names`; the workflow passes
        them) that the schema's shift, monitor, response and backend keys must be among.
    """
    if source is None:
        source = REPO_ROOT / "config.yaml"
    if isinstance(source, Mapping):
        cfg = copy.deepcopy(dict(source))
    else:
        try:
            with open(source) as fh:
                cfg = yaml.safe_load(fh) or {}
        except FileNotFoundError:
            raise ConfigError(f"config: file {source} does not exist") from None
    cfg = _str_keys(cfg)                # YAML's `{0: ...}` is an int key; the schema names str keys
    if overrides:
        cfg = deep_merge(cfg, overrides)
    return validate(cfg, names)


def subset(cfg: Mapping, keys: Iterable[str]) -> dict:
    """The config values under dotted ``keys`` (what reached one output), as a nested dict."""
    out: dict = {}
    for key in keys:
        src: Any = cfg
        for p in key.split("."):
            src = src[p]
        _set_dotted(out, key, copy.deepcopy(src))
    return out


def with_k(cfg: Mapping, k) -> dict:
    """``cfg`` (a config subset) with ``labels.horizon_k`` = ``k``: the horizon of an offline
    rule is the ``{k}`` wildcard of its paths, not a global."""
    out = copy.deepcopy(dict(cfg))
    out.setdefault("labels", {})["horizon_k"] = int(k)
    return out


def config_hash(obj: Any) -> str:
    """sha256 of the canonical JSON of ``obj`` (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()
