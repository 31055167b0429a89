# earlywarn default study. Every key is validated against workflow/schemas/config.schema.yaml
# (which describes each key and holds the defaults). Override on the command line with
#   snakemake --config 'labels={horizon_k: 20}'   or   --configfile my.yaml

policy:
  backend: minivla            # minivla (embedded default, CPU) | openvla (local checkpoint, GPU)
  minivla:
    checkpoint: resources/minivla/policy.pt
  openvla:
    checkpoint_dir: null      # local directory of openvla/openvla-7b-finetuned-libero-10
    unnorm_key: libero_10
    dtype: bfloat16
    device: cuda
    decode: eager             # eager (the model's generate) | fast (static KV cache + CUDA graphs)
    attn_implementation: sdpa # sdpa | eager | flash_attention_2 (decode: fast needs sdpa)
    require_camera_size: true # refuse env.camera_size != 256 (upstream renders agentview at 256)

env:
  suite: libero_10
  # Default: LIBERO-10 tasks 0, 1, 2, 4 and 6. The reference study ran 0-4; task 3 (bowl into the
  # drawer) is replaced by task 6 because no mini-VLA checkpoint ever succeeded on it (no labels;
  # docs/policy.md). The scripted expert solves each (benchmarks/results/expert.md) and the
  # committed mini-VLA is trained on demonstrations of all five from fresh placements. With
  # policy.backend: openvla list the reference study's 0-4 (any of 0-9 can be listed).
  tasks: [0, 1, 2, 4, 6]
  camera_size: 128            # rendered agentview side (openvla: 256)
  max_steps: 520
  num_steps_wait: 10
  render_backend: egl         # egl | osmesa
  render:                     # agentview rendering (docs/rollout.md); upstream: 4, false, 0
    multisample: 0            # MuJoCo offsamples (LIBERO's models: 4)
    frustum_cull: true        # skip geoms outside the camera's view (bit-identical images)
    mesh_cell: 0.004          # visual-mesh vertex clustering grid, metres (0 = original meshes)
  observables: [agentview_image, robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos]   # or all

# Demonstrations for the mini-VLA (rule demos; the rest of the block: schema defaults,
# docs/policy.md). Task 0 gets twice the placement seeds of the others: with 50 its policy
# succeeded 3 of 20 clean, with 100 (the committed checkpoint) 11 of 20.
demos:
  task_placements: {0: [1000, 1100]}

# Rollout collections: each makes one shard per (shift, task) at its seed over init states
# [resets[0], resets[1]). The reference study's scale (issue 32): 20 benchmark scenes per task for
# fitting (main: clean and occlusion), 20 other scenes per task held out (test: every shift, so
# transfer is measured on scenes the monitors were not fitted on), 10 per task for calibration;
# the held-out test is 100 episodes per condition over the five tasks. Action disagreement is
# computed only on the shards its tables read (disagreement: auto = fit.shift of the collections a
# protocol evaluates; or a list of shifts). Sizing: docs/rollout.md ("Sizing"), paper_outputs/RUN.md.
collections:
  main:  {seed: 7, resets: [0, 20],  shifts: [clean, occlusion]}
  test:  {seed: 8, resets: [20, 40], shifts: [clean, occlusion, jitter, color]}
  calib: {seed: 9, resets: [40, 50], shifts: [clean]}
  # fresh placements (LIBERO's own sampler, env.seed(r) for r in resets; no demonstration and no
  # benchmark init state): the policy's clean success on scenes it never saw, beside main's
  fresh: {seed: 10, resets: [2000, 2002], placement: fresh, shifts: [clean]}
  # the strength sweep (strength_sweep below): occlusion at other strengths on 5 held-out scenes
  # per task (test's first five; 0.35 is test itself), disagreement recorded for its figure
  sweep15: {seed: 11, resets: [20, 25], shifts: [occlusion], strength: 0.15, disagreement: [occlusion]}
  sweep25: {seed: 12, resets: [20, 25], shifts: [occlusion], strength: 0.25, disagreement: [occlusion]}
  sweep50: {seed: 13, resets: [20, 25], shifts: [occlusion], strength: 0.5,  disagreement: [occlusion]}
  # the pre-registered held-out sets (paper_outputs/PREREGISTRATION.md: hypotheses H1-H4), on fresh
  # placements no other collection, demonstration or DAgger round uses (3000-3239; demos 1000-1099,
  # DAgger 1500-1509, fresh 2000-2001): 80 scenes per task with the per-step occluder, 40 with an
  # occluder that stays where it is (one draw per episode), 40 clean. preregistered: earlywarn audit
  # checks that every shard of them was rolled out after PREREGISTRATION.md was committed, unchanged since
  preocc:     {seed: 20, resets: [3000, 3080], placement: fresh, shifts: [occlusion], preregistered: true}
  prepersist: {seed: 21, resets: [3100, 3140], placement: fresh, shifts: [occlusion], resample: episode, preregistered: true}
  preclean:   {seed: 22, resets: [3200, 3240], placement: fresh, shifts: [clean], preregistered: true}

strength_sweep:               # fig_strength, tab_strength: success and the monitors' scores on successes per strength
  shift: occlusion
  collections: [sweep15, sweep25, test, sweep50]
  protocol: heldout

shift:
  strength: 0.35
  resample: step              # step (study: redrawn every step) | episode

capture:
  site: mlp.down_proj
  layers: all                 # all | list of decoder layer indices
  frames: true                # store the policy's input images (JPEG) for the label audit

disagreement:
  enabled: true
  samples: 3
  sigma: 5.1                  # 0.02 * 255, on uint8 pixels

rollout:
  envs: 1                     # env worker processes decoded as one batch per step (1: serial, in-process)

labels:
  horizon_k: 15
  band_factor: 3              # fitting negatives are > band_factor*K steps before tau
  negative_cap: 3.0           # at most this many negatives per positive when fitting
  post_failure: exclude       # steps from tau on (onset) / after tau (confirm): exclude (fit and eval alike)
  tau: onset                  # onset (the failure began) | confirm (its detector fired: the reference study)
  k_sweep: [5, 10, 15, 20, 30]
  seed: 0
  audit_file: paper_outputs/audit/verdicts.csv   # the label audit carried out (issue 30): paper_outputs/audit/README.md
  detectors:                  # thresholds of the failure detectors (the events stage; rest: schema defaults)
    window: 25                # steps without progress that make a stall (the study's goal_drift window)
    tol: 0.015                # m a goal term's distance must improve on its best to be progress

protocols:
  matched_reset: {fit: main, calibrate: main, evaluate: main}
  heldout:       {fit: main, calibrate: calib, evaluate: test}
  task_holdout:  {fit: main, calibrate: calib, evaluate: test}   # leave one task out (tab_task_holdout)
  # the pre-registered tests (H1-H3 on the per-step occluder, H4 on the persistent one): fit and
  # calibration as heldout, evaluation on the fresh held-out sets (tab_prereg and its protocols' tables)
  prereg:            {fit: main, calibrate: calib, evaluate: preocc}
  prereg_persistent: {fit: main, calibrate: calib, evaluate: prepersist}

fit:
  shift: occlusion            # monitors are fitted on this shift's episodes (as the study did)
  monitors: all               # every registered monitor (earlywarn.analysis.monitors), or a list
  logistic_c: 1.0
  max_iter: 1000
  clean_successes: false      # true: also fit on the fitting collection's clean successful episodes

baselines:                    # earlywarn.analysis.monitors (one file each), reported in tab_baselines (held out)
  layers: deepest             # layers of the learned baselines (safemlp, taufree): deepest | all | list
  image: {size: 8, dark: 0.1} # obsimage: size x size x 3 downsample + grey mean/variance/dark fraction
  mlp: {hidden: 32, epochs: 300, lr: 0.01, weight_decay: 0.01, margin: 1.0, seed: 0, running: max}
  contrast: {epochs: 300, lr: 0.05, l2: 0.01, margin: 1.0, intra: 1.0, pairs: 64, seed: 0}
  clock: {bandwidth: 5}       # taskclock: the smoothing (steps) of P(positive | task, t)
  velocity: {lags: [1, 5, 10]}  # velocity: end-effector and finger motion over the last 1, 5, 10 steps

evaluate:
  transfer_shifts: [jitter, color]

bootstrap:
  draws: 2000
  resample: stratified        # episodes within each task, the tasks fixed ("these tasks") | tasks (then episodes: "tasks like these", given beside) | episodes
  seed: 0
  level: 0.95

warnings:
  percentile: 95
  consecutive: 2
  active_steps: 3
  cooldown: 5
  window_factor: 3            # lead-time window W = window_factor * K
  online_shards: {}           # {noop|hold_last|abort: [shard dirs]} of online-response rollouts
  # Optional online monitor during rollouts (off in the study): response to an active warning is
  # none | noop (zero motion, gripper unchanged) | hold_last | abort (abort results are descriptive).
  online:
    enabled: false
    response: none
    monitors: null            # monitors .npz (results/monitors/...), needed when enabled
    kind: logistic            # direction | logistic
    layer: null               # a captured layer, needed when enabled
    threshold: null           # warning threshold (e.g. the calibrated 95th percentile), needed when enabled

# Online-response rollouts (the warning tables' No-op / Hold-last / Abort rows, and clean no-op
# rows for tab_clean_warning): the monitor fitted by `protocol` and the threshold its warnings
# stage calibrated run live in the rollout; one shard per (shift, task, monitor, layer).
responses:
  protocol: heldout
  monitors: [logistic, direction]
  layers: [deepest]
  collections:                # per monitor: no-op on 50 occlusion + 50 clean episodes, hold-last and abort on 25
    noop:      {seed: 17, resets: [20, 30], shifts: [occlusion, clean]}
    hold_last: {seed: 18, resets: [20, 25], shifts: [occlusion]}
    abort:     {seed: 19, resets: [20, 25], shifts: [occlusion]}

conformal:                    # functional conformal band beside the percentile controller (held-out)
  alphas: [0.05, 0.1, 0.2]
  fit_fraction: 0.5           # calibration successes that fit mean(t), sd(t); the rest set c_alpha
  seed: 0
  smooth: 9                   # moving-average window of mean(t), sd(t) (1: none)
  min_episodes: 5             # fewer fit episodes running at t: mean, sd hold their last value
  examples: 3                 # fig_score_traces: failed and successful episodes each
  monitor: logistic
  figure_alpha: 0.1

paper:
  layers: all                 # layers shown in tables/figures: all recorded, or a list
  protocol: matched_reset     # protocol of the study-layout tables (the heldout table is separate)
  transfer_layer: deepest     # layer of tab_transfer: deepest shown, or an index
