# The reference study's scale (OpenVLA-7B on LIBERO-10 tasks 0-4, 20 trials per task per
# condition, seed 7, strength 0.35) on the default tasks (0, 1, 2, 4, 6: the mini-VLA never
# learned task 3, docs/policy.md; with policy.backend: openvla set env.tasks: [0, 1, 2, 3, 4]):
# ~100 episodes per condition and collection. Layered over
# config.yaml (collections, protocols and responses are replaced wholesale):
#   .venv/bin/snakemake --cores 16 --configfile config/reference.yaml              # many cores
#   make study PROFILE=slurm SNAKEMAKE_ARGS="--configfile config/reference.yaml"   # a cluster
# About 1400 episodes (main/test 4 shifts x 100, calib 50, fresh 100, online responses 4 x 100):
# at ~0.2 s per step and ~350 steps per episode, ~27 CPU-hours of rollouts (README: step cost).
# The committed mini-VLA acts on all five tasks (trained on fresh placements of each, rule
# train_policy); policy.backend: openvla with its checkpoint needs env.camera_size: 256.
env:
  tasks: [0, 1, 2, 4, 6]
collections:
  main:  {seed: 7, resets: [0, 20],  shifts: [clean, occlusion, jitter, color]}
  test:  {seed: 8, resets: [20, 40], shifts: [clean, occlusion, jitter, color]}
  calib: {seed: 9, resets: [40, 50], shifts: [clean]}
  fresh: {seed: 10, resets: [2000, 2020], placement: fresh, shifts: [clean]}
protocols:
  matched_reset: {fit: main, calibrate: main, evaluate: main}
  heldout:       {fit: main, calibrate: calib, evaluate: test}
  task_holdout:  {fit: main, calibrate: calib, evaluate: test}
responses:
  protocol: heldout
  monitors: [logistic, direction]
  layers: [deepest]
  collections:
    noop:      {seed: 17, resets: [20, 40], shifts: [occlusion, clean]}
    hold_last: {seed: 18, resets: [20, 40], shifts: [occlusion]}
    abort:     {seed: 19, resets: [20, 40], shifts: [occlusion]}
