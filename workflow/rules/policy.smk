# policy stage: scripted-expert demonstrations -> behaviour-cloned mini-VLA checkpoint.
# The default study reads the COMMITTED checkpoint resources/minivla/policy.pt (not an output of
# any rule, so a fresh clone never retrains); `snakemake results/policy/minivla/policy.pt`
# retrains, and policy.minivla.checkpoint can then point at the result (docs/policy.md).
from earlywarn.config import subset

POLICY_DIR = f"{RESULTS}/policy/minivla"
DEMOS = f"{POLICY_DIR}/demos/task{{task}}_part{{part}}.npz"   # demos.shards parts per task


rule demos:
    wildcard_constraints:
        task=r"\d+",
        part=r"\d+",
    input:
        code=pkg("demos", "expert", "env") + [str(PKG_DIR / "policies" / "minivla.py")],
    output:
        DEMOS,
    params:
        cfg=subset(EW, ["demos", "env.suite", "env.camera_size", "env.max_steps", "env.num_steps_wait",
                         "train.model.image_size"]),
    log:
        f"logs/policy/demos_task{{task}}_part{{part}}.log",
    resources:
        mem_mb=4000,
    run:
        from earlywarn.demos import demos_rule  # imported here: torch/LIBERO stay out of parsing

        demos_rule(EW, wildcards.task, output[0], log[0], part=wildcards.part)


rule train_policy:
    input:
        demos=expand(DEMOS, task=EW["env"]["tasks"], part=range(EW["demos"]["shards"])),
        code=pkg("train", "demos", "tokenizer") + [str(PKG_DIR / "policies" / "minivla.py")],
    output:
        ckpt=f"{POLICY_DIR}/policy.pt",
        prov=f"{POLICY_DIR}/policy.prov.json",
    params:
        cfg=subset(EW, ["train", "demos", "env.tasks"]),
    log:
        "logs/policy/train_policy.log",
    threads: EW["train"]["threads"]
    resources:
        mem_mb=6000,
    run:
        from earlywarn.train import train_rule  # imported here: torch stays out of parsing

        train_rule(EW, input.demos, output.ckpt, output.prov, log[0])
