# Every rule of the study, one per row of the stage table (earlywarn.pipeline.STAGES): its inputs
# (the kinds in common.smk's INPUTS), outputs (every file output with its .prov.json), params (the
# config values that reach it, and the job's JSON), log, benchmark, threads, resources and cluster
# group all come from the row. Every job is one command in a process of its own:
#   python -m earlywarn.run JOB      (module earlywarn.run calls the stage's adapter in earlywarn.stages)
# Adding a stage is its row, its adapter and its test; nothing here changes.

for _st in pipeline.STAGES.values():

    rule:
        name:
            _st.name
        input:
            unpack(lambda wc, st=_st: stage_inputs(st, wc)),
        output:
            **stage_outputs(_st),
        params:
            **stage_params(_st),
        log:
            _st.log.format_map(pipeline._Keep(policy=POLICY)),
        benchmark:
            _st.benchmark.format_map(pipeline._Keep(policy=POLICY)),
        threads: stage_threads(_st)
        resources:
            **stage_resources(_st),
        group:
            _st.group
        localrule: _st.local
        shell:
            COMMANDS[_st.command]
