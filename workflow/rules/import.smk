# import stage: a collection with a source (rollouts recorded elsewhere: released traces of real
# VLAs, a lab robot; docs/external.md) becomes one imported shard, checked whole before anything
# is written. Logic: earlywarn.sources.importer.import_source; the source formats form a registry
# (earlywarn.sources, one file each). Its config is the source alone: no monitor, label or
# bootstrap setting reaches it, so changing one never plans an import.


rule import_source:
    input:
        source=lambda wc: SOURCE_FILES[wc.collection],
        code=stage_code("import_source"),
    output:
        shard=directory(IMPORTED),
    params:
        collection=lambda wc: wc.collection,
        cfg=lambda wc: subset(EW, [f"collections.{wc.collection}.source"]),
    log:
        f"{LOGS}/import/{POLICY}/{{collection}}.log",
    benchmark:
        f"{BENCHMARKS}/import_source/{POLICY}/{{collection}}.tsv",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    run:
        stages.import_source(input, output, params, log)
