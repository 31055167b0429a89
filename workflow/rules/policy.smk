# policy stage: scripted-expert demonstrations -> behaviour-cloned mini-VLA checkpoint.
# The default study reads the COMMITTED checkpoint resources/minivla/policy.pt (not an output of
# any rule, so a fresh clone never retrains); `snakemake results/policy/minivla/policy.pt`
# retrains, and policy.minivla.checkpoint can then point at the result (docs/policy.md).


rule demos:
    input:
        code=code("earlywarn.training.demos", skip=BOOKKEEPING),
    output:
        DEMOS,
    params:
        cfg=subset(EW, ["demos", "env.suite", "env.camera_size", "env.max_steps", "env.num_steps_wait",
                        "env.render", "env.observables", "train.model.image_size"]),
    log:
        f"{LOGS}/policy/demos_task{{task}}_part{{part}}.log",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=120,
    run:
        stages.demos(EW, wildcards.task, wildcards.part, output[0], log[0])


rule train_policy:
    input:
        demos=expand(DEMOS, task=EW["env"]["tasks"], part=range(EW["demos"]["shards"])),
        code=code("earlywarn.training.train", skip=BOOKKEEPING),
    output:
        ckpt=f"{POLICY_DIR}/policy.pt",
        prov=f"{POLICY_DIR}/policy.prov.json",
    params:
        cfg=subset(EW, ["train", "demos", "env.tasks"]),
    log:
        f"{LOGS}/policy/train_policy.log",
    threads: EW["train"]["threads"]
    resources:
        mem_mb=6000,
        runtime=240,
    run:
        stages.train_policy(EW, input.demos, output.ckpt, output.prov, log[0])
