# evaluate stage: per-step scores of every monitor (+ action disagreement from the trace),
# AUROC/AUPRC tables (failed episodes; with successes), the offline warning replay, the
# functional conformal band beside it, and the summaries of online-response rollouts
# (warnings.online_shards).


rule score:
    input:
        monitors=MONITORS,
        split=SPLIT,
        labels=lambda wc: labels_of(wc.protocol, wc.k, ("calibrate", "evaluate")),
        shards=score_shards,
        code=stage_code("score"),
    output:
        scores=SCORES,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k"]), wc.k),
    log:
        f"{OFFLINE_LOGS}/score_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/score/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=3000,
        runtime=30,
    run:
        stages.score(input, output, params, log)


rule metrics:
    input:
        scores=SCORES,
        split=SPLIT,
        code=stage_code("metrics"),
    output:
        metrics=METRICS,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k"]), wc.k),
    log:
        f"{OFFLINE_LOGS}/metrics_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/metrics/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    run:
        stages.metrics(input, output, params, log)


rule warnings:
    input:
        scores=SCORES,
        code=stage_code("warnings"),
    output:
        warnings=WARNINGS,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k"] + WARNING_KEYS), wc.k),
    log:
        f"{OFFLINE_LOGS}/warnings_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/warnings/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    run:
        stages.warnings(input, output, params, log)


rule conformal:
    input:
        scores=SCORES,
        code=stage_code("conformal"),
    output:
        conformal=CONFORMAL,
        traces=CONFORMAL_TRACES,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, CONFORMAL_KEYS), wc.k),
    log:
        f"{OFFLINE_LOGS}/conformal_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/conformal/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    run:
        stages.conformal(input, output, params, log)


rule online:
    input:
        monitors=MONITORS,
        shards=online_shards,
        code=stage_code("online"),
    output:
        online=ONLINE,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k({**subset(EW, ["labels.horizon_k", "labels.band_factor", "warnings.window_factor"]
                                        + DETECTOR_KEYS),
                               "online_shards": online_shard_map(wc.protocol)}, wc.k),
    log:
        f"{OFFLINE_LOGS}/online_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/online/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    run:
        stages.online(input, output, params, log)


# the strength sweep (strength_sweep.collections: one shift at several strengths, on held-out
# scenes): the protocol's monitors (fold all) score them without refitting; per strength the
# success rate and every monitor's score on successful episodes (fig_strength, tab_strength)
rule strength:
    input:
        monitors=MONITORS,
        sweep=lambda wc: [p for c in EW["strength_sweep"]["collections"]
                          for p in collection_shards(c, [EW["strength_sweep"]["shift"]])],
        reference=lambda wc: collection_shards(role(wc.protocol, "calibrate"), ["clean"]),
        code=stage_code("strength"),
    output:
        strength=STRENGTH,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k", "bootstrap", "strength_sweep"]), wc.k),
    log:
        f"{OFFLINE_LOGS}/strength_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/strength/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=3000,
        runtime=30,
    run:
        stages.strength(input, output, params, log)
