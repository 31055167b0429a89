# rollout stage: one shard per (policy, shift, task, seed) of a collection, in real LIBERO.
# The seed names the collection, whose resets [start, stop) are the shard's episodes. Finished
# episodes are kept OUTSIDE the declared output (results/rollouts/.partial/...), so a killed or
# failed job (whose incomplete output Snakemake deletes) resumes at the next episode. Logic:
# earlywarn.collect.job.run_shard, in a process of its own (earlywarn.collect.job); with
# rollout.envs = N > 1 that process decodes for N env worker processes (earlywarn.collect.vector).


rule rollout:
    input:
        policy=lambda wc: BACKEND.weights(EW),
        code=ROLLOUT_CODE,
    output:
        directory(SHARD),
    params:
        # per shard (disagreement resolved for its collection); rollout_spec reads output, so
        # Snakemake leaves it out of its params-change check: this one is what that check sees
        cfg=lambda wc: shard_config(EW, wc.shift, int(wc.seed)),
        spec=rollout_spec,
    log:
        f"{LOGS}/rollout/{POLICY}/{{shift}}/task{{task}}/seed{{seed}}.log",
    threads: EW["rollout"]["envs"]     # rollout.envs env worker processes (+ the policy's)
    resources:
        mem_mb=BACKEND.resources(EW)["mem_mb"],
        gpu=BACKEND.resources(EW)["gpu"],
        runtime=rollout_runtime,
    run:
        run_job(params.spec, log[0])
