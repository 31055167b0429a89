"""Every job of the study is one command: ``python -m earlywarn.run JOB``.

``JOB`` is the JSON that the stage's rule builds (``workflow/rules/stages.smk``): the stage's name
(a row of :data:`earlywarn.pipeline.STAGES`), its named inputs and outputs, its params (``cfg``: the
config values that reach it, and what else the stage needs) and its wildcards. The command runs
in a process of its own, so nothing is shared between jobs (a log, matplotlib's state, the
logger); a ``stage`` job's stderr is its log file (the rule redirects it there: the logger, the
progress bars and a traceback go there), a ``rollout`` job manages its own log
(:func:`earlywarn.collect.job.run_job`). A failing job exits non-zero and prints its one-line
error on stdout, which Snakemake shows on the console.
"""
from __future__ import annotations

import json
import sys


def _named(d: dict, **extra):
    from earlywarn.stages import Named

    return Named(**{**d, **extra})


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m earlywarn.run JOB_JSON (built by the stage's rule)", file=sys.stderr)
        return 2
    job = json.loads(argv[0])
    stage = job["stage"]
    from earlywarn.pipeline import STAGES

    st = STAGES[stage]
    if st.command == "rollout":
        from earlywarn.collect.job import run_job
        from earlywarn.collect.rollout import RolloutError

        try:
            run_job(job["params"]["spec"], job["log"])
        except RolloutError as err:
            print(err, flush=True)
            return 1
        return 0
    from earlywarn import stages

    fn = getattr(stages, stage)
    try:
        wc = job.get("wildcards", {})
        params = {**wc, **job["params"], "wildcards": wc}        # params.protocol, params.collection, ...
        fn(_named(job["input"]), _named(job["output"]), _named(params), [None])
    except Exception as err:          # the traceback is in the log (stages.logging_to); the line that says why, last
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(msg if msg.split(" ", 1)[0].endswith(":") else f"{stage}: {msg}", flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
