$schema: "https://json-schema.org/draft/2020-12/schema"
description: >-
  earlywarn study configuration. Defaults are filled in by earlywarn.config.load_config; every
  value is checked before any job runs, and a bad one fails with one line naming the key.
type: object
additionalProperties: false
properties:
  policy:
    description: the frozen policy that acts in the simulator
    type: object
    additionalProperties: false
    default: {}
    properties:
      backend:
        description: >-
          policy backend (one folder under src/earlywarn/policies/): minivla, the embedded
          mini-VLA on the CPU; openvla, OpenVLA-7B from a local checkpoint on a GPU
        type: string
        x-registry: backends
        default: minivla
      minivla:
        description: settings of the minivla backend
        type: object
        default: {}
        additionalProperties: false
        properties:
          checkpoint:
            description: >-
              mini-VLA checkpoint (.pt); relative paths are tried against the working directory,
              then the repository (the committed resources/minivla/policy.pt)
            type: string
            default: resources/minivla/policy.pt
      openvla:
        description: settings of the openvla backend
        type: object
        default: {}
        additionalProperties: false
        properties:
          checkpoint_dir:
            description: local directory of openvla/openvla-7b-finetuned-libero-10 (required with openvla)
            type: [string, "null"]
            default: null
          unnorm_key:
            description: action un-normalisation statistics of the checkpoint (falls back to libero_10_no_noops)
            type: string
            default: libero_10
          dtype:
            description: weight and activation dtype on the device
            type: string
            enum: [bfloat16, float16, float32]
            default: bfloat16
          device:
            description: torch device the model runs on
            type: string
            default: cuda
          decode:
            description: eager (the model's own generate) or fast (static KV cache + CUDA graphs, same tokens)
            type: string
            enum: [eager, fast]
            default: eager
          attn_implementation:
            description: transformers attention implementation (decode fast needs sdpa)
            type: string
            enum: [sdpa, eager, flash_attention_2]
            default: sdpa
          require_camera_size:
            description: refuse env.camera_size other than 256, the size upstream renders agentview at
            type: boolean
            default: true
  env:
    description: the LIBERO scenes
    type: object
    additionalProperties: false
    default: {}
    properties:
      placement:
        description: >-
          a shard's own (no default; a study config leaves it unset): the rollout rule sets
          fresh in the config of each shard of a collection with placement fresh, and the env then
          draws the scene from LIBERO's sampler seeded with the reset id (earlywarn.collect.env)
        type: string
        x-registry: placements
      suite:
        description: LIBERO benchmark suite
        type: string
        enum: [libero_10]
        default: libero_10
      tasks:
        description: >-
          task ids of the suite that every collection runs (the mini-VLA checkpoint must have been
          trained on each; the reference study's OpenVLA run used 0-4)
        type: array
        items: {type: integer, minimum: 0, maximum: 9}
        minItems: 1
        uniqueItems: true
        default: [0, 1, 2, 4, 6]
      camera_size:
        description: rendered side of the agentview camera, in pixels (openvla needs 256)
        type: integer
        minimum: 32
        maximum: 512
        default: 128
      max_steps:
        description: control steps per episode after the warm-up (the study's 520 for libero_10)
        type: integer
        minimum: 1
        default: 520
      num_steps_wait:
        description: warm-up steps with the dummy action before the policy acts (objects settle)
        type: integer
        minimum: 0
        default: 10
      render_backend:
        description: headless OpenGL for MuJoCo (EGL, or the slower OSMesa)
        type: string
        enum: [egl, osmesa]
        default: egl
      render:
        description: >-
          how the agentview camera is rendered (earlywarn.collect.render; docs/rollout.md). Demos,
          training rollouts and study rollouts all render with these settings, and every shard's
          manifest records them. None changes the simulation. Upstream LIBERO / OpenVLA renders with
          multisample 4, frustum_cull false, mesh_cell 0
        type: object
        additionalProperties: false
        default: {}
        properties:
          multisample:
            description: >-
              MuJoCo vis.quality.offsamples, samples per pixel for edge antialiasing (LIBERO's models
              ask for 4; 0 = one sample per pixel, which costs ~35% less per rendered step)
            type: integer
            minimum: 0
            maximum: 16
            default: 0
          frustum_cull:
            description: >-
              leave out of each frame the geoms whose bounding sphere is outside the camera's view
              (exact: bit-identical images; turned off automatically for models with shadow-casting
              lights or reflective planes)
            type: boolean
            default: true
          mesh_cell:
            description: >-
              vertex-clustering grid of the visual-only meshes, in metres (0 = the original meshes);
              4 mm is about 0.6 px at the table at 128 px and keeps about half of a scene's triangles
            type: number
            minimum: 0
            maximum: 0.05
            default: 0.004
      observables:
        description: >-
          robosuite observables computed at each step (all = robosuite's full set); the default is
          what the study reads: the agentview image and the mini-VLA's proprio keys
        oneOf:
          - {type: string, enum: [all]}
          - {type: array, items: {type: string}, minItems: 1, uniqueItems: true}
        default: [agentview_image, robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos]
  collections:
    description: >-
      rollout collections by name; each makes one shard per (shift, task) at its own seed over
      init states [resets[0], resets[1]).
    type: object
    minProperties: 1
    default:
      main: {seed: 7, resets: [0, 20], shifts: [clean, occlusion, jitter, color]}
    additionalProperties:
      description: one collection (rollouts, or with source an imported one)
      type: object
      additionalProperties: false
      if: {required: [source]}
      then: {required: [source]}
      else: {required: [seed, resets, shifts]}
      properties:
        source:
          description: >-
            rollouts recorded elsewhere, imported instead of rolled out (docs/external.md): the
            import rule reads them into one shard of this collection; seed, resets, shifts and
            the rollout keys do not apply (its episodes' shift is clean)
          type: object
          additionalProperties: false
          required: [format, path, policy]
          properties:
            format:
              description: the source's format (registered in earlywarn.sources)
              type: string
              x-registry: sources
            path:
              description: the source's folder, as given or relative to the repository
              type: string
            policy:
              description: >-
                the policy the rollouts are of (a word of letters, digits, '_'); names the
                study's results folder, as policy.backend does for rollouts
              type: string
              pattern: "^[A-Za-z0-9_]+$"
        seed:
          description: env seed and shift RNG key; distinct per collection (a shard path names only the seed)
          type: integer
          minimum: 0
        resets:
          description: >-
            "[start, stop)" of the scenes: LIBERO benchmark init states (0..50) with placement
            benchmark, placement seeds with placement fresh
          type: array
          items: {type: integer, minimum: 0}
          minItems: 2
          maxItems: 2
        placement:
          description: >-
            benchmark: each episode starts from benchmark init state r (the study's); fresh: from
            LIBERO's own placement sampler seeded with r (env.seed(r); env.reset(), no init state),
            scenes no benchmark collection has; seeds must not be demo placement seeds
          type: string
          x-registry: placements
          default: benchmark
        shifts:
          description: visual shifts recorded (registered in earlywarn.collect.shifts)
          type: array
          minItems: 1
          uniqueItems: true
          items: {type: string, x-registry: shifts}
        disagreement:
          description: >-
            shifts of this collection whose rollouts compute action disagreement (with
            disagreement.enabled): auto = fit.shift if some protocol evaluates on this collection
            (the only place a table reads it), else none; or an explicit list of its shifts
          oneOf:
            - {type: string, enum: [auto]}
            - {type: array, items: {type: string, x-registry: shifts}, uniqueItems: true}
          default: auto
        strength:
          description: >-
            this collection's shift strength, instead of shift.strength (the strength sweep's
            collections; a shard's config and so its fingerprint carry it)
          type: number
          exclusiveMinimum: 0
        resample:
          description: >-
            this collection's shift redraw, instead of shift.resample: step (redrawn at every
            step, the study's flickering occluder) or episode (one draw per episode: an occluder
            that stays where it is); a shard's config and so its fingerprint and manifest carry it
          type: string
          enum: [step, episode]
        preregistered:
          description: >-
            the collection is one of the held-out sets of paper_outputs/PREREGISTRATION.md:
            earlywarn audit then checks that every shard of it was rolled out at a commit that
            descends from the commit that added that file, and that the file has not changed
            since the earliest such shard's commit (absent: false)
          type: boolean
  shift:
    description: the visual shifts' common settings
    type: object
    additionalProperties: false
    default: {}
    properties:
      strength:
        description: shift strength s (the study's 0.35)
        type: number
        minimum: 0
        maximum: 1
        default: 0.35
      resample:
        description: step (redrawn every step, as the study) or episode (one draw per episode)
        type: string
        enum: [step, episode]
        default: step
  capture:
    description: which activations the rollouts record
    type: object
    additionalProperties: false
    default: {}
    properties:
      site:
        description: the captured module of each decoder layer (its input is recorded)
        type: string
        enum: [mlp.down_proj]
        default: mlp.down_proj
      layers:
        description: decoder layers recorded and analysed (all, or a list of indices)
        oneOf:
          - {type: string, enum: [all]}
          - {type: array, items: {type: integer, minimum: 0}, minItems: 1, uniqueItems: true}
        default: all
      frames:
        description: >-
          also store the policy's input image of every step in the shard (JPEG, frames.parquet):
          the label audit's contact sheets and the image baselines read them
        type: boolean
        default: true
  disagreement:
    description: the action-disagreement baseline (extra policy samples on noisy images, never executed)
    type: object
    additionalProperties: false
    default: {}
    properties:
      enabled:
        description: >-
          compute disagreement at every step of the shards that collections.<name>.disagreement
          selects (false: nowhere)
        type: boolean
        default: true
      samples:
        description: extra action samples per step
        type: integer
        minimum: 1
        default: 3
      sigma:
        description: std of the Gaussian pixel noise, on uint8 pixels (0.02 * 255)
        type: number
        exclusiveMinimum: 0
        default: 5.1
  rollout:
    description: how the rollout stage runs its episodes (never changes what an episode is)
    type: object
    additionalProperties: false
    default: {}
    properties:
      envs:
        description: >-
          environments per rollout job: 1 steps one env in the job's own process (the serial
          path); N > 1 starts N env worker processes whose observations the policy decodes as
          one batch per step (a GPU box with many cores; docs/rollout.md). Batching can change
          activation float bits, so N > 1 is part of the shard's config and fingerprint; for a
          fixed N the shards are deterministic
        type: integer
        minimum: 1
        maximum: 64
        default: 1
  labels:
    description: step labels around the failure time tau
    type: object
    additionalProperties: false
    default: {}
    properties:
      horizon_k:
        description: >-
          horizon K; a step is positive iff 1 <= tau - t <= K with labels.tau onset (0 <= tau - t <= K
          with confirm); one K for fitting and evaluation
        type: integer
        minimum: 1
        default: 15
      band_factor:
        description: fitting negatives of failed episodes lie more than band_factor * K steps before tau
        type: number
        minimum: 1
        default: 3
      negative_cap:
        description: at most this many negatives per positive when fitting the logistic probe (seeded draw)
        type: number
        exclusiveMinimum: 0
        default: 3.0
      post_failure:
        description: steps after tau leave fitting and evaluation alike
        type: string
        enum: [exclude]
        default: exclude
      k_sweep:
        description: horizons of the sensitivity table tab_k_sweep (each labels, fits and evaluates with its K)
        type: array
        items: {type: integer, minimum: 1}
        default: [5, 10, 15, 20, 30]
      seed:
        description: seed of the negative-cap draw
        type: integer
        minimum: 0
        default: 0
      audit_file:
        description: >-
          optional CSV of label-audit verdicts (episode_id, verdict right|wrong|not_failure, tau: the
          onset the reviewer sees, required for wrong, optional onset: the detected onset the verdict
          judged, a verdict on another onset is stale and not applied, note), applied by the events
          stage and recorded in provenance (earlywarn.analysis.audit)
        type: [string, "null"]
        default: null
      tau:
        description: >-
          which step of an episode's failure event is tau: onset (the step the failure began: the last
          improvement before a stall that never recovers, the release of a drop, the first contact of a
          wrong grasp) or confirm (the step a detector could know it: the reference study's timing)
        type: string
        enum: [onset, confirm]
        default: onset
      detectors:
        description: >-
          thresholds of the failure detectors, which the events stage runs on the trace's world state
          (earlywarn.analysis.detectors); changing one reruns events, labels and what follows, never a
          rollout
        type: object
        additionalProperties: false
        default: {}
        properties:
          window:
            description: steps without progress that make a stall (the study's goal_drift window)
            type: integer
            minimum: 1
            default: 25
          tol:
            description: metres a goal term's distance must fall below its best so far to count as progress
            type: number
            exclusiveMinimum: 0
            default: 0.015
          tol_rad:
            description: radians a hinge's distance to its goal position must fall to count as progress
            type: number
            exclusiveMinimum: 0
            default: 0.05
          grasp_width:
            description: the gripper holds what both finger pads touch once its mean finger joint is below this (m)
            type: number
            exclusiveMinimum: 0
            default: 0.036
          drop_fall:
            description: a released object that fell more than this below its height in the hand (m) may be a drop
            type: number
            exclusiveMinimum: 0
            default: 0.06
          drop_dist:
            description: ... and lies more than this far from the end effector (m)
            type: number
            exclusiveMinimum: 0
            default: 0.12
          drop_track_steps:
            description: steps after a release that the object is watched for a fall
            type: integer
            minimum: 1
            default: 40
          settle_speed:
            description: a fallen object is at rest below this speed (m/s), which confirms the drop
            type: number
            exclusiveMinimum: 0
            default: 0.02
          settle_steps:
            description: ... or this many steps after its fall was seen
            type: integer
            minimum: 1
            default: 15
          off_table_fall:
            description: an object this far (m) below its starting height has left the table, a drop whether it was held or not
            type: number
            exclusiveMinimum: 0
            default: 0.15
          control_dt:
            description: seconds per control step (LIBERO runs at 20 Hz)
            type: number
            exclusiveMinimum: 0
            default: 0.05
  protocols:
    description: >-
      which collection fits the monitors, calibrates the warning threshold and is evaluated, per
      protocol; heldout and task_holdout need disjoint seeds and resets
    type: object
    additionalProperties: false
    default:
      matched_reset: {fit: main, calibrate: main, evaluate: main}
    properties:
      matched_reset:
        description: the study's own protocol (fit, calibration and evaluation share task, reset and seed)
        $ref: "#/$defs/protocol"
      heldout:
        description: fit, calibrate and evaluate on three disjoint collections
        $ref: "#/$defs/protocol"
      task_holdout:
        description: as heldout, in leave-one-task-out folds
        $ref: "#/$defs/protocol"
      prereg:
        description: >-
          the pre-registered test (paper_outputs/PREREGISTRATION.md, H1-H3): as heldout (three
          disjoint collections), evaluated on the per-step occluder's fresh held-out set
        $ref: "#/$defs/protocol"
      prereg_persistent:
        description: >-
          the pre-registered test on the persistent occluder (H4): as prereg, evaluated on the
          held-out set whose occluder is drawn once per episode
        $ref: "#/$defs/protocol"
      seen:
        description: >-
          the field's seen-task protocol on one collection (fit, calibrate and evaluate name the
          same one): per seed, per task and per outcome 70 % fit / 15 % calibrate / 15 %
          evaluate; every number is the mean over the seeds
        $ref: "#/$defs/field_protocol"
      unseen:
        description: >-
          the field's unseen-task protocol on one collection: per seed, heldout_tasks tasks drawn
          at random are evaluated whole; the other tasks' episodes, per outcome, 70 % fit / 30 %
          calibrate; every number is the mean over the seeds
        $ref: "#/$defs/field_protocol"
  fit:
    description: fitting the monitors
    type: object
    additionalProperties: false
    default: {}
    properties:
      shift:
        description: >-
          the shift whose rollouts fit the monitors (clean for imported collections, whose
          episodes are all clean)
        type: string
        x-registry: shifts
        default: occlusion
      monitors:
        description: monitors fitted (all registered ones, or a list of their kinds)
        oneOf:
          - {type: string, enum: [all]}
          - {type: array, items: {type: string, x-registry: monitors}, minItems: 1, uniqueItems: true}
        default: all
      logistic_c:
        description: inverse L2 strength C of the logistic probe
        type: number
        exclusiveMinimum: 0
        default: 1.0
      max_iter:
        description: lbfgs iterations of the logistic probe
        type: integer
        minimum: 10
        default: 1000
      clean_successes:
        description: >-
          also fit on the fitting collection's clean successful episodes (off: the study fitted on
          the fit shift only; with them the mean direction mostly measures shifted vs clean)
        type: boolean
        default: false
  baselines:
    description: >-
      the baselines beside the activation probes (earlywarn.analysis.monitors, one file each):
      observation-only probes (obsstate, obsimage, velocity, action), a SAFE-style MLP (safemlp),
      an outcome-only contrastive monitor (taufree) and two clocks (stepindex, taskclock); reported
      together in tab_baselines and beside the activation monitors in every ranking table
    type: object
    additionalProperties: false
    default: {}
    properties:
      layers:
        description: >-
          layers at which the learned layer baselines (safemlp, taufree) are fitted and at which
          tab_baselines reports every layer monitor: deepest (the last analysed layer), all, or a list
        oneOf:
          - {type: string, enum: [deepest, all]}
          - {type: array, items: {type: integer, minimum: 0}, minItems: 1, uniqueItems: true}
        default: deepest
      image:
        description: features of the image baseline (obsimage), from the stored frames (capture.frames)
        type: object
        additionalProperties: false
        default: {}
        properties:
          size:
            description: side of the box-filter downsample of the policy's input image (size x size x 3 values)
            type: integer
            minimum: 1
            maximum: 32
            default: 8
          dark:
            description: a pixel is dark when its grey level (in [0, 1]) is below this (the dark-fraction feature)
            type: number
            exclusiveMinimum: 0
            exclusiveMaximum: 1
            default: 0.1
      mlp:
        description: the SAFE-style MLP (safemlp) on one layer, trained from episode outcomes
        type: object
        additionalProperties: false
        default: {}
        properties:
          hidden:
            description: width of its one hidden layer
            type: integer
            minimum: 1
            default: 32
          epochs:
            description: full-batch Adam steps
            type: integer
            minimum: 1
            default: 300
          lr:
            description: Adam learning rate
            type: number
            exclusiveMinimum: 0
            default: 0.01
          weight_decay:
            description: L2 penalty on the weights
            type: number
            minimum: 0
            default: 0.01
          margin:
            description: margin of the soft hinge on the final running score (failed above +margin, successful below -margin)
            type: number
            exclusiveMinimum: 0
            default: 1.0
          seed:
            description: seed of the weight initialisation
            type: integer
            minimum: 0
            default: 0
          running:
            description: score column = the max-so-far of the per-step outputs (max, as SAFE) or the outputs (none)
            type: string
            enum: [max, none]
            default: max
      clock:
        description: the task x time prior (taskclock)
        type: object
        additionalProperties: false
        default: {}
        properties:
          bandwidth:
            description: Gaussian-kernel bandwidth (steps) smoothing P(positive | task, t) over t
            type: number
            exclusiveMinimum: 0
            default: 5
      velocity:
        description: the robot-motion probe (velocity)
        type: object
        additionalProperties: false
        default: {}
        properties:
          lags:
            description: steps back over which the end effector's and the fingers' motion is measured
            type: array
            items: {type: integer, minimum: 1}
            minItems: 1
            uniqueItems: true
            default: [1, 5, 10]
      contrast:
        description: the outcome-only contrastive monitor (taufree) on one layer, trained without failure times
        type: object
        additionalProperties: false
        default: {}
        properties:
          epochs:
            description: full-batch Adam steps
            type: integer
            minimum: 1
            default: 300
          lr:
            description: Adam learning rate
            type: number
            exclusiveMinimum: 0
            default: 0.05
          l2:
            description: L2 penalty on the projection
            type: number
            minimum: 0
            default: 0.01
          margin:
            description: margin of the inter-trajectory objective (failed episode score above successful)
            type: number
            minimum: 0
            default: 1.0
          intra:
            description: weight of the intra-trajectory objective (later steps of a failed episode above earlier)
            type: number
            minimum: 0
            default: 1.0
          pairs:
            description: step pairs drawn (once, seeded) per failed fitting episode for the intra-trajectory objective
            type: integer
            minimum: 1
            default: 64
          seed:
            description: seed of the step-pair draw
            type: integer
            minimum: 0
            default: 0
  evaluate:
    description: evaluation beyond the fit shift
    type: object
    additionalProperties: false
    default: {}
    properties:
      transfer_shifts:
        description: shifts the fitted monitors are applied to without refitting (tab_transfer)
        type: array
        uniqueItems: true
        items: {type: string, x-registry: shifted}
        default: [jitter, color]
  bootstrap:
    description: >-
      bootstrap intervals (tasks, then episodes within them) on every metric, and the paired
      differences of the headline monitors against each baseline on the same draws
    type: object
    additionalProperties: false
    default: {}
    properties:
      draws:
        description: bootstrap draws
        type: integer
        minimum: 1
        default: 2000
      seed:
        description: seed of the episode draws
        type: integer
        minimum: 0
        default: 0
      level:
        description: coverage of the percentile intervals
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 1
        default: 0.95
      resample:
        description: >-
          what a draw resamples for the reported interval: stratified (the tasks fixed, the
          episodes of each task with replacement: what the interval bounds is "these tasks"),
          tasks (the tasks with replacement, then the episodes of each drawn task: "tasks like
          these"; with few tasks its width has a floor) or episodes (the episodes alone). The
          other task level (stratified or tasks) is drawn too and its interval given beside
        type: string
        enum: [stratified, tasks, episodes]
        default: stratified
      refit:
        description: >-
          draws that also resample the fitting episodes and refit the held-out headline monitors
          (logistic, direction; deepest layer) before scoring (fit-set variability; tab_refit);
          0 = off. Cost: about a tenth of a second a draw per monitor on the default study
        type: integer
        minimum: 0
        default: 0
  added_value:
    description: >-
      the nested added-value test (earlywarn.analysis.added, tab_added_value): one regularised
      logistic learner fitted on the clock (task one-hot x a time basis) and on clock + X for
      every X (each layer's activations, robot state, image features, policy action)
    type: object
    additionalProperties: false
    default: {}
    properties:
      Cs:
        description: inverse L2 strengths the grouped cross-validation chooses C from
        type: array
        items: {type: number, exclusiveMinimum: 0}
        minItems: 1
        default: [0.001, 0.01, 0.1, 1.0, 10.0]
      folds:
        description: folds of whole fitting episodes in the cross-validation that chooses C
        type: integer
        minimum: 2
        default: 5
      degree:
        description: the time basis per task, 1, s, ..., s^degree with s = t / env.max_steps
        type: integer
        minimum: 0
        default: 3
      select_x:
        description: >-
          X enters clock + X only where its grouped cross-validated ROC-AUC on the fitting rows is
          above the clock's; otherwise clock + X is the clock (X's weight 0, its delta 0)
        type: boolean
        default: true
  warnings:
    description: the warning controller, its offline replay, and rollouts that run it live
    type: object
    additionalProperties: false
    default: {}
    properties:
      percentile:
        description: threshold = this percentile of the clean calibration scores
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 100
        default: 95
      consecutive:
        description: consecutive crossings that start a warning
        type: integer
        minimum: 1
        default: 2
      active_steps:
        description: steps a warning stays active
        type: integer
        minimum: 1
        default: 3
      cooldown:
        description: steps after a warning in which crossings are not counted
        type: integer
        minimum: 0
        default: 5
      window_factor:
        description: lead-time window W = window_factor * K before tau; earlier onsets are false alarms
        type: number
        exclusiveMinimum: 0
        default: 3
      online_shards:
        description: >-
          shard directories of rollouts that ran the controller live, per response (warning
          tables; the responses of earlywarn.analysis.online.RESPONSES but none)
        type: object
        default: {}
        x-registry-keys: live_responses
        additionalProperties:
          description: shards run with that response (abort rows are descriptive only)
          type: array
          items: {type: string}
      online:
        description: run a fitted monitor and the controller during the rollouts (off in the study)
        type: object
        additionalProperties: false
        default: {}
        properties:
          enabled:
            description: run the controller live
            type: boolean
            default: false
          response:
            description: >-
              executed action while a warning is active: none; noop (zero motion, gripper
              unchanged); hold_last; abort (ends the episode; descriptive only)
            type: string
            x-registry: responses
            default: none
          monitors:
            description: monitors .npz of the fit stage (results/monitors/...), needed when enabled
            type: [string, "null"]
            default: null
          kind:
            description: >-
              which monitor of that file runs (a layer monitor: the observation-only probes
              obsstate and obsimage read no activations and are refused)
            type: string
            x-registry: monitors
            default: logistic
          layer:
            description: its layer (a captured one, or deepest = the deepest captured), needed when enabled
            oneOf:
              - {type: integer, minimum: 0}
              - {type: "null"}
              - {type: string, enum: [deepest]}
            default: null
          threshold:
            description: >-
              warning threshold (e.g. the calibrated 95th percentile); needed when enabled unless
              threshold_file is set
            type: [number, "null"]
            default: null
          threshold_file:
            description: >-
              a warnings-stage table (results/warnings/...): the threshold is its row for fold all,
              this monitor and layer, calibrate partition (how the online-response rollouts get theirs)
            type: [string, "null"]
            default: null
  responses:
    description: >-
      online-response rollouts (the reference study's No-op / Hold-last / Abort rows): collections
      whose rollouts run a fitted monitor and the warning controller live, with the monitors of
      protocol's fit stage and the threshold its warnings stage calibrated (fold all), one shard
      per (shift, task, monitor, layer) at results/rollouts/{policy}/{shift}/task{t}/seed{s}_{response}_{monitor}_L{layer};
      the online stage summarises them for the warning tables (and clean no-op rows for
      tab_clean_warning). An empty collections map turns them off.
    type: object
    additionalProperties: false
    default: {}
    properties:
      protocol:
        description: protocol whose monitors (fold all) and calibrated threshold drive the live controller
        type: string
        default: heldout
      monitors:
        description: >-
          monitor kinds run live (those of earlywarn.analysis.monitors with a warning table of their
          own; one shard each)
        type: array
        uniqueItems: true
        items: {type: string, x-registry: live_monitors}
        default: [logistic]
      layers:
        description: layers run live (deepest = the deepest captured layer, or layer indices; one shard each)
        type: array
        uniqueItems: true
        items:
          oneOf:
            - {type: string, enum: [deepest]}
            - {type: integer, minimum: 0}
        default: [deepest]
      collections:
        description: >-
          one collection per response (noop: zero arm motion, gripper unchanged; hold_last: repeat
          the last executed action; abort: end the episode, descriptive only; the responses of
          earlywarn.analysis.online.RESPONSES), each with its own seed (distinct from every
          collection's) over benchmark init states
        type: object
        default: {}
        x-registry-keys: live_responses
        additionalProperties:
          description: rollouts with that response
          type: object
          additionalProperties: false
          required: [seed, resets, shifts]
          properties:
            seed:
              description: env seed and shift RNG key (a shard path names it)
              type: integer
              minimum: 0
            resets:
              description: "[start, stop) of the LIBERO benchmark init states (0..50)"
              type: array
              items: {type: integer, minimum: 0, maximum: 50}
              minItems: 2
              maxItems: 2
            shifts:
              description: shifts rolled out (the fit shift for the warning tables; clean for tab_clean_warning)
              type: array
              minItems: 1
              uniqueItems: true
              items: {type: string, x-registry: shifts}
  strength_sweep:
    description: >-
      one shift at several strengths on held-out scenes (fig_strength, tab_strength): collections
      that record the shift with their own strength, scored by the protocol's fitted monitors
      without refitting; per strength the success rate and every monitor's score on the successful
      episodes. Does a monitor track failure, or the shift itself? An empty list turns it off
    type: object
    additionalProperties: false
    default: {}
    properties:
      shift:
        description: the shift swept
        type: string
        x-registry: shifted
        default: occlusion
      collections:
        description: collections of the sweep (each records the shift; a collection's strength or shift.strength)
        type: array
        items: {type: string}
        uniqueItems: true
        default: []
      protocol:
        description: protocol whose monitors (fold all) score the sweep and whose calibration collection's clean successes standardise the scores
        type: string
        default: heldout
  conformal:
    description: >-
      functional conformal warning band (earlywarn.analysis.conformal): a time-varying threshold
      mean(t) + c_alpha * sd(t) calibrated on the successful clean episodes of the calibration
      collection, reported beside the percentile controller (tab_conformal, fig_score_traces)
    type: object
    additionalProperties: false
    default: {}
    properties:
      alphas:
        description: miscoverage levels alpha; a new exchangeable success is flagged with probability <= alpha
        type: array
        items: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
        minItems: 1
        uniqueItems: true
        default: [0.05, 0.1, 0.2]
      fit_fraction:
        description: share of the calibration successes that fit mean(t) and sd(t); the rest calibrate c_alpha
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 1
        default: 0.5
      seed:
        description: seed of the random fit/calibration split of the calibration successes
        type: integer
        minimum: 0
        default: 0
      smooth:
        description: >-
          window (steps) of the centred moving average of mean(t) and sd(t); 1 = none (any window
          keeps the guarantee: the fit half alone sets mean and sd)
        type: integer
        minimum: 1
        default: 9
      min_episodes:
        description: mean(t), sd(t) need this many fit episodes running at t; past that they hold their last value
        type: integer
        minimum: 1
        default: 5
      sigma_floor:
        description: >-
          sigma(t) is floored at this times the standard deviation of every fit-part score (a step
          where the few fit episodes agree cannot make the standardised score explode)
        type: number
        exclusiveMinimum: 0
        default: 0.25
      examples:
        description: failed and successful held-out episodes (each) drawn in fig_score_traces
        type: integer
        minimum: 0
        default: 3
      monitor:
        description: monitor drawn in fig_score_traces (at the layer of paper.transfer_layer for a layer monitor)
        type: string
        x-registry: monitors
        default: logistic
      figure_alpha:
        description: the alpha whose band fig_score_traces draws (one of conformal.alphas)
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 1
        default: 0.1
  demos:
    description: scripted-expert demonstrations for the mini-VLA (rule demos)
    type: object
    additionalProperties: false
    default: {}
    properties:
      seed:
        description: seed of the executed-action noise (with placement benchmark, also the env seed)
        type: integer
        minimum: 0
        default: 11
      placement:
        description: >-
          fresh: each demonstration starts from a scene drawn by LIBERO's placement sampler
          (env.seed(s); env.reset() for s in placements, no benchmark init state), and drawn scenes
          that neighbour a benchmark init state are left out; benchmark: init states resets (refused
          where they overlap a collection's)
        type: string
        x-registry: placements
        default: fresh
      placements:
        description: >-
          "[start, stop)" of the placement seeds demonstrated (placement fresh); disjoint from every
          collection seed and every fresh collection's placement seeds (checked at parse time)
        type: array
        items: {type: integer, minimum: 0}
        minItems: 2
        maxItems: 2
        default: [1000, 1050]
      task_placements:
        description: >-
          per-task "[start, stop)" of placement seeds that replaces placements for that task
          (keys: task ids of env.tasks), e.g. more demonstrations of a task the policy fails
          more often; the same parse-time checks as placements
        type: object
        patternProperties:
          "^[0-9]+$":
            type: array
            items: {type: integer, minimum: 0}
            minItems: 2
            maxItems: 2
        additionalProperties: false
        default: {}
      resets:
        description: "[start, stop) of the init states demonstrated (placement benchmark)"
        type: array
        items: {type: integer, minimum: 0, maximum: 50}
        minItems: 2
        maxItems: 2
        default: [0, 50]
      stride:
        description: every stride-th scene of placements (or resets)
        type: integer
        minimum: 1
        default: 1
      shards:
        description: files (= parallel jobs) per task; part k records every shards-th init state from the k-th
        type: integer
        minimum: 1
        maximum: 50
        default: 2
      noise:
        description: std of the Gaussian noise added to the executed expert actions
        type: number
        minimum: 0
        default: 0.05
      max_steps:
        description: control steps per demonstration (null = env.max_steps)
        type: [integer, "null"]
        minimum: 1
        default: 360
      dip:
        description: >-
          recovery dips: in a fraction of the episodes the executed arm action is a plain descent
          (z -1, no x/y/rotation, the expert's gripper) for a few steps early on, the cloned
          policy's failure on the can tasks, so the demos hold the expert's recovery from it
          (labels stay the expert's; docs/policy.md)
        type: object
        additionalProperties: false
        default: {}
        properties:
          fraction:
            description: share of the episodes with one dip (0 = none, each episode draws from its own seed)
            type: number
            minimum: 0
            maximum: 1
            default: 0.5
          start:
            description: "[lo, hi] control step (inclusive) at which a dip starts"
            type: array
            items: {type: integer, minimum: 0}
            minItems: 2
            maxItems: 2
            default: [8, 30]
          length:
            description: "[lo, hi] steps (inclusive) a dip lasts"
            type: array
            items: {type: integer, minimum: 1}
            minItems: 2
            maxItems: 2
            default: [6, 14]
  train:
    description: behaviour cloning (rule train_bc) and DAgger rounds (rules dagger_rollouts, train_dagger) of the mini-VLA
    type: object
    additionalProperties: false
    default: {}
    properties:
      seed:
        description: seed of initialisation, batches and augmentation
        type: integer
        minimum: 0
        default: 0
      steps:
        description: optimiser steps of behaviour cloning
        type: integer
        minimum: 1
        default: 15000
      batch:
        description: batch size
        type: integer
        minimum: 1
        default: 32
      batches:
        description: >-
          mixed: every batch drawn from all frames (several instructions, prompts left-padded
          and masked); per_instruction: one instruction per batch (checkpoints before 2026-12-16 evening)
        type: string
        enum: [mixed, per_instruction]
        default: mixed
      lr:
        description: peak AdamW learning rate (cosine schedule)
        type: number
        exclusiveMinimum: 0
        default: 0.001
      warmup:
        description: linear warm-up steps
        type: integer
        minimum: 1
        default: 100
      weight_decay:
        description: AdamW weight decay
        type: number
        minimum: 0
        default: 0.01
      threads:
        description: torch CPU threads (and the rule's threads)
        type: integer
        minimum: 1
        default: 2
      shift_px:
        description: >-
          random-translation augmentation of the training images, in pixels (0 = off, the default
          since 2026-12-17: at 128 px one pixel is about 0.5 cm at the objects; with 3 px the
          policy leaned on the robot state and never finished task 1, docs/policy.md)
        type: integer
        minimum: 0
        default: 0
      only_success:
        description: train on successful demonstrations only
        type: boolean
        default: true
      model:
        description: mini-VLA architecture
        type: object
        additionalProperties: false
        default: {}
        properties:
          image_size:
            description: side of the policy's input image
            type: integer
            minimum: 16
            maximum: 512
            default: 128
          enc_channels:
            description: channels of the CNN encoder's stages
            type: array
            items: {type: integer, minimum: 8}
            minItems: 1
            default: [16, 32, 64, 96, 128]
          hidden:
            description: decoder hidden size
            type: integer
            minimum: 8
            default: 128
          intermediate:
            description: decoder MLP intermediate size (the captured width d)
            type: integer
            minimum: 8
            default: 384
          layers:
            description: decoder layers
            type: integer
            minimum: 1
            default: 4
          heads:
            description: attention heads
            type: integer
            minimum: 1
            default: 4
          max_positions:
            description: longest token sequence
            type: integer
            minimum: 64
            default: 256
          proprio:
            description: one robot-state token (eef pose + finger joints) after the image patches; false = image only, as OpenVLA
            type: boolean
            default: true
          keypoints:
            description: >-
              K > 0: one keypoint token after the image patches, the expected (x, y) of K spatial-softmax
              maps of an encoder stage's output (docs/policy.md); 0 = none
            type: integer
            minimum: 0
            default: 0
          keypoint_stage:
            description: 0-based encoder stage whose output map the keypoints are read from (2 = the 16 x 16 map at 128 px)
            type: integer
            minimum: 0
            default: 2
      dagger:
        description: DAgger rounds after behaviour cloning (off by default; docs/policy.md)
        type: object
        additionalProperties: false
        default: {}
        properties:
          rounds:
            description: >-
              DAgger rounds after BC, each one rule dagger_rollouts per task (in parallel) and one
              train_dagger job (off: one round made the five-task policy worse, 14/44 -> 6/44 on fresh placements, 2026-12-17, docs/policy.md)
            type: integer
            minimum: 0
            default: 0
          placements:
            description: >-
              "[start, stop)" of the fresh placement seeds each round rolls out (LIBERO's sampler,
              as the demos; the same parse-time check against the collections)
            type: array
            items: {type: integer, minimum: 0}
            minItems: 2
            maxItems: 2
            default: [1500, 1510]
          seed:
            description: seed of the DAgger rollouts
            type: integer
            minimum: 0
            default: 21
          max_steps:
            description: control steps per DAgger rollout
            type: integer
            minimum: 1
            default: 300
          steps:
            description: optimiser steps after each round (mixed batches of demo and DAgger frames)
            type: integer
            minimum: 1
            default: 1000
          lr:
            description: >-
              constant AdamW learning rate of a round's training (a fresh optimiser continuing the
              previous checkpoint; BC's cosine schedule ends at 0.05 x train.lr)
            type: number
            exclusiveMinimum: 0
            default: 0.0001
          gripper_labels:
            description: >-
              expert: a DAgger frame trains all 7 tokens on the expert's labels; none: its gripper
              token carries no loss (the expert's open/close on a state the policy reached
              contradicts the finger state the policy itself caused; docs/policy.md)
            enum: [expert, none]
            default: expert
          train_frames:
            description: >-
              train on at most this many first frames of each DAgger episode (null: all of them).
              Cutting the stuck tails of failed rollouts did not rescue a round: with 200 the
              round still took tasks 0 and 1 from 7/20 to 0/20 (2026-12-17, docs/policy.md)
            type: [integer, "null"]
            minimum: 1
            default: null
  paper:
    description: what the paper tables and figures show
    type: object
    additionalProperties: false
    default: {}
    properties:
      layers:
        description: layers shown (all recorded, or a list)
        oneOf:
          - {type: string, enum: [all]}
          - {type: array, items: {type: integer, minimum: 0}, minItems: 1, uniqueItems: true}
        default: all
      protocol:
        description: protocol of the study-layout tables (the held-out table is separate)
        type: string
        enum: [matched_reset, heldout, task_holdout, seen, unseen]
        default: matched_reset
      external:
        description: >-
          the tables of a study of imported collections (docs/external.md): tab_external_<name>
          and fig_external_time_matched_<name>; null for a rollout study
        oneOf:
          - {type: "null"}
          - type: object
            additionalProperties: false
            required: [name, title]
            properties:
              name:
                description: the outputs' name (letters, digits, '_')
                type: string
                pattern: "^[A-Za-z0-9_]+$"
              title:
                description: the policy and benchmark in words, for captions (LaTeX)
                type: string
              published:
                description: >-
                  the benchmark's column of the published table set beside ours
                  (earlywarn.paper.published), or null
                type: [string, "null"]
                default: null
              tasks_note:
                description: what the published numbers' task set is beside ours, for the caption
                type: string
                default: ""
        default: null
      transfer_layer:
        description: layer of tab_transfer and tab_k_sweep (deepest shown, or an index)
        oneOf:
          - {type: string, enum: [deepest]}
          - {type: integer, minimum: 0}
        default: deepest
$defs:
  field_protocol:
    type: object
    additionalProperties: false
    required: [fit, calibrate, evaluate]
    properties:
      fit:
        description: the collection (the same for fit, calibrate and evaluate)
        type: string
      calibrate:
        description: the collection (the same for fit, calibrate and evaluate)
        type: string
      evaluate:
        description: the collection (the same for fit, calibrate and evaluate)
        type: string
      seeds:
        description: split seeds; every number is the mean over them
        type: array
        items: {type: integer, minimum: 0}
        minItems: 1
        uniqueItems: true
        default: [0, 1, 2]
      heldout_tasks:
        description: unseen only, the tasks held out per seed (the field's 3 of LIBERO-10's 10)
        type: integer
        minimum: 1
        default: 3
  protocol:
    type: object
    additionalProperties: false
    required: [fit, calibrate, evaluate]
    properties:
      fit:
        description: collection whose fit-shift rollouts fit the monitors
        type: string
      calibrate:
        description: collection whose clean rollouts calibrate the warning threshold
        type: string
      evaluate:
        description: collection the monitors are evaluated on
        type: string
