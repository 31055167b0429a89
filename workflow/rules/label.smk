# label stage: the shards of one collection -> step labels (y = 1 iff 0 <= tau - t <= K).
# The horizon K is the {k} wildcard of every offline path: the paper tables read
# K = labels.horizon_k, tab_k_sweep every K of labels.k_sweep.


rule label:
    input:
        shards=lambda wc: collection_shards(wc.collection),
        audit=AUDIT_FILE,
        code=stage_code("label"),
    output:
        labels=LABELS,
    params:
        collection=lambda wc: wc.collection,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k", "labels.band_factor", "labels.post_failure",
                                          "labels.audit_file"]), wc.k),
    log:
        f"{OFFLINE_LOGS}/label_{{collection}}.log",
    benchmark:
        f"{BENCHMARKS}/label/{POLICY}/K{{k}}/{{collection}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    run:
        stages.label(input, output, params, log)


# the label audit: what the policy saw around each failure time, one contact sheet per failed
# episode of a collection (frames stored in the shards: capture.frames), and an index page.
rule audit:
    input:
        shards=lambda wc: collection_shards(wc.collection),
        code=stage_code("audit"),
    output:
        index=f"{AUDIT}/index.html",
        sheets=directory(f"{AUDIT}/sheets"),
    params:
        collection=lambda wc: wc.collection,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k"]), wc.k),
    log:
        f"{OFFLINE_LOGS}/audit_{{collection}}.log",
    benchmark:
        f"{BENCHMARKS}/audit/{POLICY}/K{{k}}/{{collection}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    run:
        stages.audit(input, output, params, log)
