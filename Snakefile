# earlywarn study DAG: rollout (or import) -> label -> split -> fit -> evaluate -> bootstrap -> paper outputs.
# All logic lives in src/earlywarn/; each rule is a thin call into one function there.
import os

from snakemake.utils import min_version

min_version("9.0")


configfile: os.path.join(workflow.basedir, "config.yaml")


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"

wildcard_constraints:
    k=r"\d+",
    collection="|".join(EW["collections"]),
    protocol="|".join(EW["protocols"]),
    shift="[a-z_]+",
    task=r"\d+",
    seed=r"\d+",
    part=r"\d+",
    round=r"\d+",
    next=r"[1-9]\d*",
    response="|".join(NAMES["live_responses"]),
    kind="[a-z_]+",
    layer=r"deepest|\d+",

include: "workflow/rules/policy.smk"
include: "workflow/rules/rollout.smk"
include: "workflow/rules/import.smk"
include: "workflow/rules/label.smk"
include: "workflow/rules/split.smk"
include: "workflow/rules/fit.smk"
include: "workflow/rules/evaluate.smk"
include: "workflow/rules/bootstrap.smk"
include: "workflow/rules/paper.smk"


rule all:
    input:
        get_final_output(),
    default_target: True
