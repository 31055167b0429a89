# fit stage: every registered monitor (earlywarn.analysis.monitors.MONITORS, or those of
# fit.monitors) for every recorded layer and fold of one protocol, on its fitting partition only.


rule fit:
    input:
        split=SPLIT,
        labels=lambda wc: LABELS.format(collection=role(wc.protocol, "fit"), k=wc.k),
        shards=lambda wc: collection_shards(role(wc.protocol, "fit"), fit_shifts()),
        code=stage_code("fit"),
    output:
        monitors=MONITORS,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, FIT_KEYS), wc.k),
    log:
        f"{OFFLINE_LOGS}/fit_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/fit/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=60,
    run:
        stages.fit(input, output, params, log)
