# policy stage: scripted-expert demonstrations -> behaviour-cloned mini-VLA checkpoint
# (stages/bc.pt) -> train.dagger.rounds DAgger rounds (rollouts per task in parallel, then one
# training job per round: stages/round{r}.pt) -> policy.pt (the last stage, published).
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
    benchmark:
        f"{BENCHMARKS}/demos/task{{task}}_part{{part}}.tsv",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=120,
    run:
        stages.demos(EW, wildcards.task, wildcards.part, output[0], log[0])


rule train_bc:
    input:
        demos=DEMO_FILES,
        code=code("earlywarn.training.train", skip=BOOKKEEPING),
    output:
        ckpt=f"{POLICY_STAGES}/bc.pt",
        prov=f"{POLICY_STAGES}/bc.prov.json",
    params:
        cfg=subset(EW, ["train", "demos", "env.tasks"]),
    log:
        f"{LOGS}/policy/train_bc.log",
    benchmark:
        f"{BENCHMARKS}/train_bc/train_bc.tsv",
    threads: EW["train"]["threads"]
    resources:
        mem_mb=6000,
        runtime=240,
    run:
        stages.train_bc(EW, input.demos, output.ckpt, output.prov, log[0])


rule dagger_rollouts:
    input:
        ckpt=lambda w: policy_stage(int(w.round)),
        code=code("earlywarn.training.train", skip=BOOKKEEPING),
    output:
        DAGGER,
    params:
        cfg=subset(EW, ["train.dagger.placements", "train.dagger.seed", "train.dagger.max_steps",
                        "env.suite", "env.camera_size", "env.max_steps", "env.num_steps_wait",
                        "env.render", "env.observables"]),
    log:
        f"{LOGS}/policy/dagger{{round}}_task{{task}}.log",
    benchmark:
        f"{BENCHMARKS}/dagger_rollouts/round{{round}}_task{{task}}.tsv",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=120,
    run:
        stages.dagger_rollouts(EW, input.ckpt, wildcards.task, wildcards.round, output[0], log[0])


rule train_dagger:
    input:
        prev=lambda w: policy_stage(int(w.next) - 1),
        demos=DEMO_FILES,
        dagger=lambda w: expand(DAGGER, round=range(int(w.next)), task=EW["env"]["tasks"]),
        code=code("earlywarn.training.train", skip=BOOKKEEPING),
    output:
        ckpt=f"{POLICY_STAGES}/round{{next}}.pt",
        prov=f"{POLICY_STAGES}/round{{next}}.prov.json",
    params:
        cfg=subset(EW, ["train", "demos", "env.tasks"]),
    log:
        f"{LOGS}/policy/train_dagger{{next}}.log",
    benchmark:
        f"{BENCHMARKS}/train_dagger/round{{next}}.tsv",
    threads: EW["train"]["threads"]
    resources:
        mem_mb=8000,
        runtime=240,
    run:
        stages.train_dagger(EW, input.prev, input.demos, input.dagger, int(wildcards.next) - 1,
                            output.ckpt, output.prov, log[0])


rule train_policy:
    input:
        ckpt=policy_stage(EW["train"]["dagger"]["rounds"]),
        prov=policy_stage(EW["train"]["dagger"]["rounds"]).replace(".pt", ".prov.json"),
    output:
        ckpt=f"{POLICY_DIR}/policy.pt",
        prov=f"{POLICY_DIR}/policy.prov.json",
    log:
        f"{LOGS}/policy/train_policy.log",
    benchmark:
        f"{BENCHMARKS}/train_policy/train_policy.tsv",
    threads: 1
    resources:
        mem_mb=500,
        runtime=5,
    run:
        stages.train_policy(input.ckpt, input.prov, output.ckpt, output.prov, log[0])
