# label stage. events: the shards of one collection -> every episode's detector events, its
# failure (kind, onset, confirmation) and tau (labels.tau), the audit file's verdicts applied;
# label: the events + the steps -> step labels (onset: y = 1 iff 1 <= tau - t <= K). The detectors
# read the trace's world state, so their thresholds and labels.tau rerun these and what follows,
# never a rollout. The horizon K is the {k} wildcard of every path after events: the paper tables
# read K = labels.horizon_k, tab_k_sweep every K of labels.k_sweep.


rule events:
    input:
        shards=lambda wc: collection_shards(wc.collection),
        audit=AUDIT_FILE,
        code=stage_code("events"),
    output:
        events=EVENTS,
    params:
        collection=lambda wc: wc.collection,
        cfg=lambda wc: subset(EW, DETECTOR_KEYS + ["labels.audit_file"]),
    log:
        f"{LOGS}/offline/{POLICY}/events_{{collection}}.log",
    benchmark:
        f"{BENCHMARKS}/events/{POLICY}/{{collection}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    run:
        stages.events(input, output, params, log)


rule label:
    input:
        shards=lambda wc: collection_shards(wc.collection),
        events=EVENTS,
        code=stage_code("label"),
    output:
        labels=LABELS,
    params:
        collection=lambda wc: wc.collection,
        cfg=lambda wc: with_k(subset(EW, ["labels.horizon_k", "labels.band_factor", "labels.post_failure",
                                          "labels.tau"]), wc.k),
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


# the label audit: one sheet per episode of a collection (the goal terms over the episode, the
# events, the scene and the policy's input around the failure's onset and confirmation; frames
# stored in the shards: capture.frames), failed episodes first on an index page.
rule audit:
    input:
        shards=lambda wc: collection_shards(wc.collection),
        events=EVENTS,
        code=stage_code("audit"),
    output:
        index=f"{AUDIT}/index.html",
        sheets=directory(f"{AUDIT}/sheets"),
    params:
        collection=lambda wc: wc.collection,
        cfg=lambda wc: subset(EW, DETECTOR_KEYS),
    log:
        f"{LOGS}/offline/{POLICY}/audit_{{collection}}.log",
    benchmark:
        f"{BENCHMARKS}/audit/{POLICY}/{{collection}}.tsv",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    run:
        stages.audit(input, output, params, log)
