# split stage: label tables -> fit / calibrate / evaluate episode ids of one protocol
# (task_holdout: leave-one-task-out folds). heldout/task_holdout partitions are checked disjoint.


rule split:
    input:
        labels=lambda wc: labels_of(wc.protocol, wc.k),
        code=stage_code("split"),
    output:
        split=SPLIT,
    params:
        protocol=lambda wc: wc.protocol,
        collections=lambda wc: PROTO_COLS[wc.protocol],
        cfg=lambda wc: with_k(subset(EW, [f"protocols.{wc.protocol}", "fit.shift", "fit.clean_successes"]
                                     + [f"collections.{c}" for c in PROTO_COLS[wc.protocol]]), wc.k),
    log:
        f"{OFFLINE_LOGS}/split_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/split/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    run:
        stages.split(input, output, params, log)
