# bootstrap stage: tasks, then episodes within them, resampled -> 95% intervals on every
# AUROC/AUPRC of a protocol (step-level, episode-level and time-matched variants), task- and
# seed-level point summaries, and the paired differences headline monitor - baseline on the
# same draws (interval and one-sided p-value).


rule bootstrap:
    input:
        scores=SCORES,
        split=SPLIT,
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


# the held-out headline monitors with the fit set resampled too (bootstrap.refit draws, each
# refitting the monitor on the drawn fitting episodes before scoring the drawn evaluation ones);
# built only when bootstrap.refit > 0 (tab_refit reads it)
rule refit:
    input:
        split=SPLIT,
        labels=lambda wc: labels_of(wc.protocol, wc.k, ("fit", "evaluate")),
        shards=lambda wc: list(dict.fromkeys(collection_shards(role(wc.protocol, "fit"), fit_shifts())
                                             + collection_shards(role(wc.protocol, "evaluate"), [EW["fit"]["shift"]]))),
        code=stage_code("refit"),
    output:
        refit=REFIT,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, FIT_KEYS + ["bootstrap"]), wc.k),
    log:
        f"{OFFLINE_LOGS}/refit_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/refit/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=120,
    run:
        stages.refit(input, output, params, log)


# the nested added-value test (earlywarn.analysis.added): the clock (task x time basis) and
# clock + X for every X, one logistic learner with C chosen by grouped CV on the fit set; Δ of
# every clock + X against the clock on shared draws (tab_added_value)
rule added_value:
    input:
        split=SPLIT,
        labels=lambda wc: labels_of(wc.protocol, wc.k, ("fit", "evaluate")),
        shards=lambda wc: list(dict.fromkeys(collection_shards(role(wc.protocol, "fit"), fit_shifts())
                                             + collection_shards(role(wc.protocol, "evaluate"), [EW["fit"]["shift"]]))),
        code=stage_code("added_value"),
    output:
        added=ADDED,
        paired=ADDED_PAIRED,
    params:
        protocol=lambda wc: wc.protocol,
        cfg=lambda wc: with_k(subset(EW, FIT_KEYS + ["added_value", "bootstrap", "fit.max_iter", "env.max_steps"]),
                              wc.k),
    log:
        f"{OFFLINE_LOGS}/added_value_{{protocol}}.log",
    benchmark:
        f"{BENCHMARKS}/added_value/{POLICY}/K{{k}}/{{protocol}}.tsv",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=60,
    run:
        stages.added_value(input, output, params, log)
