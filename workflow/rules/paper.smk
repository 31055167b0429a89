# paper stage: ONE rule for every paper output (earlywarn.paper.registry): tables (.tex) and
# figures (.pdf, .png), each with <file>.prov.json beside it (git state, config subset + hash,
# sha256 of every input, versions, rule, command, trace shards per row) and its report caption
# (workflow/report/<caption>.rst). Cheap, so it runs locally even under a cluster executor.
import threading

# Under a cluster executor Snakemake runs local jobs (this rule) as threads of its own process,
# several at once. A paper job is not thread-safe as a whole: its stage sends that process's
# stderr and the earlywarn logger to its job's log file (earlywarn.stages.logging_to: two at once
# mixed their logs, and one wrote a warning to the other's closed file and failed), and its
# figures draw in matplotlib's process-wide state (rcParams under plt.rc_context, pyplot's figure
# registry). So the lock is here, around the whole job, not in logging_to alone; the jobs take
# seconds each and run one at a time.
PAPER_JOB = threading.Lock()


rule paper:
    input:
        unpack(paper_inputs),
    output:
        out=report(f"{PAPER}/{{file}}", caption="../report/paper_output.rst", category="Paper outputs",
                   labels={"output": "{file}"}),
        prov=f"{PAPER}/{{file}}.prov.json",
    params:
        name=lambda wc: PAPER_FILES[wc.file].name,
        cfg=lambda wc: paper_cfg(wc.file),
        caption=lambda wc: caption_text(wc.file),
    log:
        f"{PAPER_LOGS}/{{file}}.log",
    benchmark:
        f"{BENCHMARKS}/paper/{POLICY}/{{file}}.tsv",
    wildcard_constraints:
        file="|".join(re.escape(f) for f in PAPER_FILES),
    localrule: True
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    run:
        with PAPER_JOB:
            stages.paper(input, output, params, log)
