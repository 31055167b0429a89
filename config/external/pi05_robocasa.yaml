# pi0.5's released RoboCasa rollouts with their hidden states (ActProbe's data; docs/external.md)
# through the same evaluation as the study's own rollouts (see pi0_libero.yaml):
#   .venv/bin/snakemake --cores 2 --configfile config/external/pi05_robocasa.yaml
# 18 of the upstream 24 single-stage tasks are in the released copy; unseen holds out 5 of them
# (upstream 6 of 24 = a quarter: 4.5 of 18, rounded up).
collections:
  pi05:
    source: {format: actprobe_pkl, path: ../shared/external/actprobe/pi05_robocasa, policy: pi05}
protocols:
  seen:   {fit: pi05, calibrate: pi05, evaluate: pi05, seeds: [0, 1, 2]}
  unseen: {fit: pi05, calibrate: pi05, evaluate: pi05, seeds: [0, 1, 2], heldout_tasks: 5}
fit:
  shift: clean
evaluate:
  transfer_shifts: []
labels:
  k_sweep: []
  audit_file: null
bootstrap:
  resample: stratified
paper:
  protocol: seen
  external:
    name: pi05_robocasa
    title: "$\\pi_{0.5}$ in RoboCasa"
    published: pi05_robocasa
    tasks_note: "24 single-stage tasks there, the 18 released here"
