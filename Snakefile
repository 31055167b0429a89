# earlywarn study DAG: rollout (or import) -> events -> label -> split -> fit -> score -> metrics,
# bootstrap, conformal, ... -> paper outputs. The stages are one table, earlywarn.pipeline.STAGES;
# workflow/rules/stages.smk makes a rule of each row, and every job is one command into the package.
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
    file="|".join(re.escape(f) for f in PAPER_FILES),

include: "workflow/rules/stages.smk"


rule all:
    input:
        get_final_output(),
    default_target: True
