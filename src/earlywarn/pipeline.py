"""The study's stages, one row each: the single declaration the workflow is generated from.

Each :class:`Stage` row says what a stage is called (its Snakemake rule and its adapter
``earlywarn.stages.<name>``), what it reads (:class:`In`: a kind the workflow resolves, e.g. another
stage's output or a protocol's label tables), what it writes (path templates; every file output
gets a declared ``<output>.prov.json`` beside it), which config keys reach it, its resources and
its cluster group. From this table come:

* the rules (``workflow/rules/stages.smk`` defines one per row, in a loop; every job is one
  command, ``python -m earlywarn.run``, in a process of its own);
* the path helpers (:func:`path`) and each stage's config keys (:attr:`Stage.keys`);
* the run-time table's stage order (:data:`STAGE_ORDER`, ``earlywarn runtimes``);
* the Slurm job groups (:attr:`Stage.group`: rules of one group run as one cluster job);
* the docs' stage table (``earlywarn stages`` prints it: :func:`markdown`).

Adding a stage is its row here, its adapter in :mod:`earlywarn.stages` and its test. This module
imports nothing of the package: every layer may read it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

RESULTS = "results"
LOGS = "logs"
PAPER = "paper_outputs"
#: an offline stage's results folder below results/<stage>/<policy>/K<k>/
OFFLINE = f"{RESULTS}/{{stage}}/{{policy}}/K{{k}}"


@dataclass(frozen=True)
class In:
    """One input of a stage: ``kind`` names how the workflow resolves it (``workflow/rules/common.smk``,
    ``INPUTS``), ``args`` are that kind's arguments (e.g. the stage and output an ``out`` input reads,
    the protocol roles of a ``labels`` input)."""

    kind: str
    args: tuple = ()


def out(stage: str, key: str | None = None) -> In:
    """Another stage's output (its first one, or ``key``) at this job's wildcards."""
    return In("out", (stage, key))


@dataclass(frozen=True)
class Stage:
    """One stage of the study (module docstring).

    name : the rule, and the adapter ``earlywarn.stages.<name>`` its job calls.
    doc : what it makes, in one line (the stage table).
    outputs : {key: path template} with ``{policy}`` and the stage's wildcards; the first is the
        stage's main output.
    inputs : {key: :class:`In`}; every stage also reads its code (the package files its adapter
        imports, derived from the imports).
    keys : the config keys that reach it (dotted), or the name of a key-list resolver of the
        workflow (``KEYS`` there: keys that depend on the job's wildcards or on the registries).
    directories : output keys that are directories (no sidecar; a shard records its own manifest).
    prov : whether every file output gets a declared ``<output>.prov.json``.
    log, benchmark : path templates (``logs/…``); the benchmark holds the job's wall and CPU time.
    mem_mb, runtime : resources (MB, minutes); ``runtime`` may name a resolver of the workflow.
    threads : an int, or the name of a config key (``rollout.envs``).
    group : the cluster job group (rules of one group run as one Slurm job).
    local : run on the submit host even under a cluster executor (the paper outputs: cheap).
    command : ``stage`` (``earlywarn.run`` calls the adapter) or ``rollout`` (a rollout job:
        :func:`earlywarn.collect.job.run_job`).
    report : for the paper outputs, the report category (the output goes into ``snakemake --report``).
    """

    name: str
    doc: str
    outputs: Mapping[str, str]
    inputs: Mapping[str, In] = field(default_factory=dict)
    keys: Sequence[str] | str = ()
    directories: Sequence[str] = ()
    prov: bool = True
    log: str = ""
    benchmark: str = ""
    mem_mb: int = 2000
    runtime: int | str = 10
    threads: int | str = 1
    group: str | None = None
    local: bool = False
    command: str = "stage"
    report: str | None = None

    @property
    def main(self) -> str:
        return next(iter(self.outputs))

    def sidecars(self) -> dict[str, str]:
        """{``<key>_prov``: ``<template>.prov.json``} of every file output (when :attr:`prov`)."""
        if not self.prov:
            return {}
        return {f"{k}_prov": f"{v}.prov.json" for k, v in self.outputs.items() if k not in self.directories}

    def wildcards(self) -> list[str]:
        """The wildcards of the stage's main output, in order."""
        import string

        return [f for _, f, _, _ in string.Formatter().parse(self.outputs[self.main]) if f and f != "policy"]


def _offline(stage: str, name: str = "{protocol}", ext: str = "parquet") -> str:
    return f"{OFFLINE.format(stage=stage, policy='{policy}', k='{k}')}/{name}.{ext}"


def _olog(name: str) -> str:
    return f"{LOGS}/offline/{{policy}}/K{{k}}/{name}.log"


def _bench(stage: str, job: str) -> str:
    return f"{LOGS}/benchmark/{stage}/{{policy}}/{job}.tsv"


#: the config keys of the failure detectors (what reaches the events, audit and online stages and
#: the tables of failures): one list
DETECTOR_KEYS = ("labels.tau", "labels.detectors")

SHARD = f"{RESULTS}/rollouts/{{policy}}/{{shift}}/task{{task}}/seed{{seed}}"
LIVE_SHARD = f"{SHARD}_{{response}}_{{kind}}_L{{layer}}"
POLICY_DIR = f"{RESULTS}/policy/minivla"
POLICY_STAGES = f"{POLICY_DIR}/stages"

#: every stage, in the order the study runs them (also the run-time table's order)
STAGES: dict[str, Stage] = {}


def register(stage: Stage) -> Stage:
    if stage.name in STAGES:
        raise ValueError(f"pipeline: stage {stage.name!r} is declared twice")
    STAGES[stage.name] = stage
    return stage


# ---- the policy (retraining the embedded mini-VLA; the default study reads the committed checkpoint)
register(Stage("demos", "scripted-expert demonstrations of one task (one part of its scenes)",
               {"demos": f"{POLICY_DIR}/demos/task{{task}}_part{{part}}.npz"},
               {"code": In("code", ("earlywarn.training.demos",))},
               keys=("demos", "env.suite", "env.camera_size", "env.max_steps", "env.num_steps_wait", "env.render",
                     "env.render_backend", "env.observables", "train.model.image_size"),
               prov=False, log=f"{LOGS}/policy/demos_task{{task}}_part{{part}}.log",
               benchmark=f"{LOGS}/benchmark/demos/task{{task}}_part{{part}}.tsv", mem_mb=4000, runtime=120))
register(Stage("train_bc", "the behaviour-cloned mini-VLA from every task's demonstrations",
               {"ckpt": f"{POLICY_STAGES}/bc.pt", "prov": f"{POLICY_STAGES}/bc.prov.json"},
               {"demos": In("demo_files"), "code": In("code", ("earlywarn.training.train",))},
               keys=("train", "demos", "env.tasks", "env.camera_size", "env.render"), prov=False, log=f"{LOGS}/policy/train_bc.log",
               benchmark=f"{LOGS}/benchmark/train_bc/train_bc.tsv", mem_mb=6000, runtime=240,
               threads="train.threads"))
register(Stage("dagger_rollouts", "one DAgger round's rollouts of one task: the checkpoint drives, the expert labels",
               {"frames": f"{POLICY_STAGES}/dagger{{round}}_task{{task}}.npz"},
               {"ckpt": In("policy_stage", ("round",)), "code": In("code", ("earlywarn.training.train",))},
               keys=("train.dagger.placements", "train.dagger.seed", "train.dagger.max_steps", "train.model.image_size",
                     "env.suite", "env.camera_size", "env.max_steps", "env.num_steps_wait", "env.render",
                     "env.render_backend", "env.observables"),
               prov=False, log=f"{LOGS}/policy/dagger{{round}}_task{{task}}.log",
               benchmark=f"{LOGS}/benchmark/dagger_rollouts/round{{round}}_task{{task}}.tsv", mem_mb=4000, runtime=120))
register(Stage("train_dagger", "the checkpoint after a DAgger round (demonstrations and every round's frames)",
               {"ckpt": f"{POLICY_STAGES}/round{{next}}.pt", "prov": f"{POLICY_STAGES}/round{{next}}.prov.json"},
               {"prev": In("policy_stage", ("next",)), "demos": In("demo_files"), "dagger": In("dagger_files"),
                "code": In("code", ("earlywarn.training.train",))},
               keys=("train", "demos", "env.tasks", "env.camera_size", "env.render"), prov=False, log=f"{LOGS}/policy/train_dagger{{next}}.log",
               benchmark=f"{LOGS}/benchmark/train_dagger/round{{next}}.tsv", mem_mb=8000, runtime=240,
               threads="train.threads"))
register(Stage("train_policy", "the last training stage's checkpoint published as policy.pt",
               {"ckpt": f"{POLICY_DIR}/policy.pt", "prov": f"{POLICY_DIR}/policy.prov.json"},
               {"stage_ckpt": In("last_policy_stage"), "stage_prov": In("last_policy_stage", ("prov",))},
               prov=False, log=f"{LOGS}/policy/train_policy.log",
               benchmark=f"{LOGS}/benchmark/train_policy/train_policy.tsv", mem_mb=500, runtime=5))

# ---- the rollouts, or an imported source
register(Stage("rollout", "one trace shard: a collection's episodes of one (shift, task) in LIBERO",
               {"shard": SHARD}, {"policy": In("policy_weights"), "code": In("rollout_code")},
               keys="rollout", directories=("shard",), log=f"{LOGS}/rollout/{{policy}}/{{shift}}/task{{task}}/seed{{seed}}.log",
               benchmark=f"{LOGS}/benchmark/rollout/{{policy}}/{{shift}}/task{{task}}/seed{{seed}}.tsv",
               mem_mb="rollout_mem", runtime="rollout_runtime", threads="rollout.envs", command="rollout"))
register(Stage("import_source", "a collection's source (released rollouts, your own) as one checked imported shard",
               {"shard": f"{RESULTS}/imported/{{policy}}/{{collection}}"},
               {"source": In("source_files")}, keys="import_source", directories=("shard",),
               log=f"{LOGS}/import/{{policy}}/{{collection}}.log",
               benchmark=_bench("import_source", "{collection}"), mem_mb=4000, runtime=20))

# ---- the offline half
register(Stage("events", "failure events and tau of every episode of a collection (the detectors on the world state)",
               {"events": f"{RESULTS}/events/{{policy}}/{{collection}}.parquet"},
               {"shards": In("collection_shards"), "audit": In("audit_file")},
               keys=DETECTOR_KEYS + ("labels.audit_file",),
               log=f"{LOGS}/offline/{{policy}}/events_{{collection}}.log", benchmark=_bench("events", "{collection}"),
               group="prepare"))
register(Stage("label", "step labels of a collection: y = 1 iff 1 <= tau - t <= K",
               {"labels": _offline("labels", "{collection}")},
               {"shards": In("collection_shards"), "events": out("events")},
               keys=("labels.horizon_k", "labels.band_factor", "labels.post_failure", "labels.tau"),
               log=_olog("label_{collection}"), benchmark=_bench("label", "K{k}/{collection}"), group="prepare"))
register(Stage("audit", "the label audit's sheets of a collection (the scene and the policy's input around tau)",
               {"index": f"{RESULTS}/audit/{{policy}}/{{collection}}/index.html",
                "sheets": f"{RESULTS}/audit/{{policy}}/{{collection}}/sheets"},
               {"shards": In("collection_shards"), "events": out("events")},
               keys=DETECTOR_KEYS, directories=("sheets",),
               log=f"{LOGS}/offline/{{policy}}/audit_{{collection}}.log", benchmark=_bench("audit", "{collection}"),
               runtime=20))
register(Stage("split", "a protocol's fit / calibrate / evaluate episodes (folds; T_min per task)",
               {"split": _offline("splits", ext="json")}, {"labels": In("labels")}, keys="split",
               log=_olog("split_{protocol}"), benchmark=_bench("split", "K{k}/{protocol}"), mem_mb=1000, runtime=5,
               group="prepare"))
register(Stage("fit", "every registered monitor at every layer and fold, on the fitting partition",
               {"monitors": _offline("monitors", ext="npz")},
               {"split": out("split"), "labels": In("labels", ("fit",)), "shards": In("role_shards", ("fit", "fit"))},
               keys="fit", log=_olog("fit_{protocol}"), benchmark=_bench("fit", "K{k}/{protocol}"), mem_mb=4000,
               runtime=60, group="protocol"))
register(Stage("score", "per-step scores of every monitor on the calibrate and evaluate partitions",
               {"scores": _offline("scores")},
               {"monitors": out("fit"), "split": out("split"), "labels": In("labels", ("calibrate", "evaluate")),
                "shards": In("score_shards")},
               keys=("labels.horizon_k",), log=_olog("score_{protocol}"), benchmark=_bench("score", "K{k}/{protocol}"),
               mem_mb=3000, runtime=30, group="protocol"))
register(Stage("metrics", "AUROC / AUPRC of every score column and variant",
               {"metrics": _offline("metrics")}, {"scores": out("score"), "split": out("split")},
               keys=("labels.horizon_k",), log=_olog("metrics_{protocol}"),
               benchmark=_bench("metrics", "K{k}/{protocol}"), group="protocol"))
register(Stage("bootstrap", "bootstrap intervals of every metric and the paired differences on shared draws",
               {"bootstrap": _offline("bootstrap"), "paired": _offline("bootstrap", "{protocol}_paired")},
               {"scores": out("score"), "split": out("split")},
               keys=("labels.horizon_k", "bootstrap.draws", "bootstrap.seed", "bootstrap.level", "bootstrap.resample"),
               log=_olog("bootstrap_{protocol}"), benchmark=_bench("bootstrap", "K{k}/{protocol}"), mem_mb=3000,
               runtime=30, group="protocol"))
register(Stage("refit", "the held-out headline monitors' intervals with the fit set resampled and refitted",
               {"refit": _offline("bootstrap", "{protocol}_refit")},
               {"split": out("split"), "labels": In("labels", ("fit", "evaluate")), "shards": In("refit_shards")},
               keys="refit", log=_olog("refit_{protocol}"), benchmark=_bench("refit", "K{k}/{protocol}"),
               mem_mb=4000, runtime=120, group="protocol"))
register(Stage("added_value", "the nested test: clock + X against the clock (task x time), for every X",
               {"added": f"{RESULTS}/added/{{policy}}/K{{k}}/{{protocol}}.parquet",
                "paired": f"{RESULTS}/added/{{policy}}/K{{k}}/{{protocol}}_paired.parquet"},
               {"split": out("split"), "labels": In("labels", ("fit", "evaluate")), "shards": In("added_shards")},
               keys="added_value", log=_olog("added_value_{protocol}"),
               benchmark=_bench("added_value", "K{k}/{protocol}"), mem_mb=4000, runtime=60, group="protocol"))
register(Stage("warnings", "the warning controller replayed offline on every score column",
               {"warnings": _offline("warnings")}, {"scores": out("score")}, keys="warnings",
               log=_olog("warnings_{protocol}"), benchmark=_bench("warnings", "K{k}/{protocol}"), group="protocol"))
register(Stage("conformal", "the functional conformal band beside the percentile controller; example traces",
               {"conformal": _offline("conformal"), "traces": _offline("conformal", "{protocol}_traces")},
               {"scores": out("score")}, keys="conformal", log=_olog("conformal_{protocol}"),
               benchmark=_bench("conformal", "K{k}/{protocol}"), group="protocol"))
register(Stage("rollout_live", "an online-response shard: the fitted monitor and its threshold run live",
               {"shard": LIVE_SHARD},
               {"monitors": In("live_monitors"), "warnings": In("live_warnings"), "policy": In("policy_weights"),
                "code": In("rollout_code")},
               keys="rollout_live", directories=("shard",),
               log=f"{LOGS}/rollout/{{policy}}/{{shift}}/task{{task}}/seed{{seed}}_{{response}}_{{kind}}_L{{layer}}.log",
               benchmark=(f"{LOGS}/benchmark/rollout_live/{{policy}}/{{shift}}/task{{task}}/"
                          f"seed{{seed}}_{{response}}_{{kind}}_L{{layer}}.tsv"),
               mem_mb="rollout_mem", runtime="rollout_runtime", threads="rollout.envs", command="rollout"))
register(Stage("online", "one summary row per (response, monitor, layer) of the online-response shards",
               {"online": _offline("online")}, {"monitors": out("fit"), "shards": In("online_shards")},
               keys="online", log=_olog("online_{protocol}"), benchmark=_bench("online", "K{k}/{protocol}")))
# (online is in no group: it reads the live shards, which read this protocol's fit and warnings, and a
# group may not depend on itself through a job outside it)
register(Stage("strength", "success and every monitor's score on successful episodes, per shift strength",
               {"strength": f"{RESULTS}/strength/{{policy}}/K{{k}}/{{protocol}}.parquet"},
               {"monitors": out("fit"), "sweep": In("sweep_shards"), "reference": In("role_shards", ("calibrate", "clean"))},
               keys=("labels.horizon_k", "bootstrap", "strength_sweep"), log=_olog("strength_{protocol}"),
               benchmark=_bench("strength", "K{k}/{protocol}"), mem_mb=3000, runtime=30, group="protocol"))
register(Stage("paper", "one paper table or figure (earlywarn.paper.registry), with its caption",
               {"out": f"{PAPER}/{{file}}"}, {"named": In("paper_inputs")}, keys="paper",
               log=f"{LOGS}/paper/{{policy}}/{{file}}.log", benchmark=_bench("paper", "{file}"), mem_mb=1000, runtime=5,
               local=True, report="Paper outputs"))

#: the stages in the order the study runs them (the run-time table's rows)
STAGE_ORDER = tuple(STAGES)
#: stages whose jobs write one trace shard each, at ``results/rollouts/<job>``
ROLLOUT_STAGES = tuple(n for n, s in STAGES.items() if s.command == "rollout")


def path(stage: str, key: str | None = None, **values) -> str:
    """The path of ``stage``'s output ``key`` (default: its main one) with ``values`` filled in
    (``policy`` and wildcards; a value left out stays a ``{wildcard}``)."""
    st = STAGES[stage]
    template = st.outputs[key or st.main]
    return template.format_map(_Keep(values))


class _Keep(dict):
    def __missing__(self, key):
        return "{" + key + "}"


def markdown() -> str:
    """The stage table as Markdown (``earlywarn stages``): every stage, what it reads and writes,
    its config keys, resources and cluster group."""
    lines = ["| stage | what it makes | reads | writes | config | resources | group |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for s in STAGES.values():
        reads = ", ".join(sorted(s.inputs)) or "—"
        writes = "<br>".join(f"`{t}`" for t in s.outputs.values())
        if s.prov and s.sidecars():
            writes += " (+ `.prov.json`)"
        keys = (", ".join(f"`{k}`" for k in s.keys) if not isinstance(s.keys, str) else f"see `{s.keys}`") or "—"
        res = f"{s.mem_mb} MB, {s.runtime} min, {s.threads} thread(s)" + (", local" if s.local else "")
        lines.append(f"| `{s.name}` | {s.doc} | {reads} | {writes} | {keys} | {res} | {s.group or '—'} |")
    return "\n".join(lines)
