# bootstrap stage: whole-episode resampling -> 95% intervals on every AUROC/AUPRC of a protocol,
# plus task- and seed-level point summaries.


rule bootstrap:
    input:
        scores=SCORES,
        code=stage_code("bootstrap"),
    output:
        bootstrap=BOOTSTRAP,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k", "bootstrap.draws", "bootstrap.seed",
                                          "bootstrap.level"]), wc.k),
    log:
        f"{OFFLINE_LOGS}/bootstrap_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/bootstrap/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=3000,
        runtime=30,
    run:
        stages.bootstrap(input, output, params, log)
