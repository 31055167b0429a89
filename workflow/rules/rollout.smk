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
    benchmark:
        f"{BENCHMARKS}/rollout/{POLICY}/{{shift}}/task{{task}}/seed{{seed}}.tsv",
    threads: EW["rollout"]["envs"]     # rollout.envs env worker processes (+ the policy's)
    resources:
        mem_mb=BACKEND.resources(EW)["mem_mb"],
        gpu=BACKEND.resources(EW)["gpu"],
        runtime=rollout_runtime,
    run:
        run_job(params.spec, log[0])


# online-response rollouts (responses.*): the same rule, run with the fit stage's monitor and the
# threshold the warnings stage calibrated, so a refit or another layer reruns these shards only
use rule rollout as rollout_live with:
    input:
        unpack(live_inputs),
        policy=lambda wc: BACKEND.weights(EW),
        code=ROLLOUT_CODE,
    output:
        directory(LIVE_SHARD),
    params:
        cfg=lambda wc, input: live_config(EW, wc.shift, int(wc.seed), wc.kind, wc.layer, input.monitors,
                                          input.warnings, wc.response),
        spec=live_spec,
    log:
        f"{LOGS}/rollout/{POLICY}/{{shift}}/task{{task}}/seed{{seed}}_{{response}}_{{kind}}_L{{layer}}.log",
    benchmark:
        f"{BENCHMARKS}/rollout_live/{POLICY}/{{shift}}/task{{task}}/seed{{seed}}_{{response}}_{{kind}}_L{{layer}}.tsv",
    threads: EW["rollout"]["envs"]
