# bootstrap stage: tasks, then episodes within them, resampled -> 95% intervals on every
# AUROC/AUPRC of a protocol (step-level, episode-level and time-matched variants), task- and
# seed-level point summaries, and the paired differences headline monitor - baseline on the
# same draws (interval and one-sided p-value).


rule bootstrap:
    input:
        scores=SCORES,
        code=stage_code("bootstrap"),
    output:
        bootstrap=BOOTSTRAP,
        paired=PAIRED,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k", "bootstrap.draws", "bootstrap.seed",
                                          "bootstrap.level", "bootstrap.resample"]), wc.k),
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
