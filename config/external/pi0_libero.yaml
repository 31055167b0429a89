# pi0's released LIBERO-10 rollouts (ActProbe's data; docs/external.md) through the same
# evaluation as the study's own rollouts: import -> events -> labels -> seen/unseen splits -> fit ->
# score -> metrics, bootstrap, conformal -> tab_external_pi0_libero, fig_external_time_matched_pi0_libero.
#   .venv/bin/snakemake --cores 2 --configfile config/external/pi0_libero.yaml
# The source: a clone of github.com/air-embodied-brain/actprobe, its benchmarks/pi0_libero/data
# folder (set source.path to it); the tests and the committed tables read ../shared/external's copy.
collections:
  pi0:
    source: {format: actprobe_jsonl, path: ../shared/external/actprobe/pi0_libero, policy: pi0}
protocols:
  seen:   {fit: pi0, calibrate: pi0, evaluate: pi0, seeds: [0, 1, 2]}
  unseen: {fit: pi0, calibrate: pi0, evaluate: pi0, seeds: [0, 1, 2], heldout_tasks: 3}
fit:
  shift: clean                # imported episodes are unshifted
evaluate:
  transfer_shifts: []
labels:
  k_sweep: []
  audit_file: null            # the label audit judges the study's own rollouts
bootstrap:
  resample: stratified        # the tasks fixed, their episodes resampled ("these tasks")
paper:
  protocol: seen
  external:
    name: pi0_libero
    title: "$\\pi_0$ in LIBERO-10"
    published: pi0_libero
    tasks_note: "the same 10 tasks and 500 episodes"
