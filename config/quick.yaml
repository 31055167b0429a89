# A quick look at the whole study in about a quarter of an hour on 2 cores: one task, a few init
# states per collection, shorter episodes. Layered over config.yaml (collections and protocols
# are replaced wholesale, everything else merges key by key):
#   .venv/bin/snakemake --cores 2 --configfile config/quick.yaml
# Its numbers are a smoke test of the pipeline, not a study: 4 episodes per condition.
env:
  tasks: [4]
  max_steps: 300
collections:
  main:  {seed: 7, resets: [0, 4],   shifts: [clean, occlusion]}
  test:  {seed: 8, resets: [20, 24], shifts: [clean, occlusion]}
  calib: {seed: 9, resets: [40, 43], shifts: [clean]}
protocols:
  matched_reset: {fit: main, calibrate: main, evaluate: main}
  heldout:       {fit: main, calibrate: calib, evaluate: test}
evaluate:
  transfer_shifts: []
labels:
  k_sweep: [5, 15]
  audit_file: null      # config.yaml's verdicts judge the default study's episodes, not these shorter ones
bootstrap:
  draws: 200
