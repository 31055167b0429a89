$schema: "https://json-schema.org/draft/2020-12/schema"
description: earlywarn study configuration (defaults are filled in by earlywarn.config.load_config)
type: object
additionalProperties: false
properties:
  policy:
    type: object
    additionalProperties: false
    default: {}
    properties:
      backend: {type: string, enum: [minivla, openvla], default: minivla}
      minivla:
        type: object
        default: {}
        additionalProperties: true
        properties:
          checkpoint: {type: string, default: resources/minivla/policy.pt}
      openvla:
        type: object
        default: {}
        additionalProperties: false
        properties:
          checkpoint_dir: {type: [string, "null"], default: null}
          unnorm_key: {type: string, default: libero_10}
          dtype: {type: string, enum: [bfloat16, float16, float32], default: bfloat16}
          device: {type: string, default: cuda}
          decode: {type: string, enum: [eager, fast], default: eager}
          attn_implementation: {type: string, enum: [sdpa, eager, flash_attention_2], default: sdpa}
          require_camera_size: {type: boolean, default: true}
  env:
    type: object
    additionalProperties: false
    default: {}
    properties:
      suite: {type: string, enum: [libero_10], default: libero_10}
      tasks:
        type: array
        items: {type: integer, minimum: 0, maximum: 9}
        minItems: 1
        uniqueItems: true
        default: [0, 1, 2, 3, 4]
      camera_size: {type: integer, minimum: 32, maximum: 512, default: 128}
      max_steps: {type: integer, minimum: 1, default: 520}
      num_steps_wait: {type: integer, minimum: 0, default: 10}
      render_backend: {type: string, enum: [egl, osmesa], default: egl}
  collections:
    type: object
    minProperties: 1
    default:
      main: {seed: 7, resets: [0, 20], shifts: [clean, occlusion, jitter, color]}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [seed, resets, shifts]
      properties:
        seed: {type: integer, minimum: 0}
        resets:
          type: array
          items: {type: integer, minimum: 0, maximum: 50}
          minItems: 2
          maxItems: 2
        shifts:
          type: array
          minItems: 1
          uniqueItems: true
          items: {type: string, enum: [clean, occlusion, jitter, color]}
  shift:
    type: object
    additionalProperties: false
    default: {}
    properties:
      strength: {type: number, minimum: 0, maximum: 1, default: 0.35}
      resample: {type: string, enum: [step, episode], default: step}
  capture:
    type: object
    additionalProperties: false
    default: {}
    properties:
      site: {type: string, enum: [mlp.down_proj], default: mlp.down_proj}
      layers:
        oneOf:
          - {type: string, enum: [all]}
          - {type: array, items: {type: integer, minimum: 0}, minItems: 1, uniqueItems: true}
        default: all
  disagreement:
    type: object
    additionalProperties: false
    default: {}
    properties:
      enabled: {type: boolean, default: true}
      samples: {type: integer, minimum: 1, default: 3}
      sigma: {type: number, exclusiveMinimum: 0, default: 5.1}
  labels:
    type: object
    additionalProperties: false
    default: {}
    properties:
      horizon_k: {type: integer, minimum: 1, default: 15}
      band_factor: {type: number, minimum: 1, default: 3}
      negative_cap: {type: number, exclusiveMinimum: 0, default: 3.0}
      post_failure: {type: string, enum: [exclude], default: exclude}
      k_sweep:
        type: array
        items: {type: integer, minimum: 1}
        default: [5, 10, 15, 20, 30]
      seed: {type: integer, minimum: 0, default: 0}
  protocols:
    type: object
    additionalProperties: false
    default:
      matched_reset: {fit: main, calibrate: main, evaluate: main}
    properties:
      matched_reset: {$ref: "#/$defs/protocol"}
      heldout: {$ref: "#/$defs/protocol"}
      task_holdout: {$ref: "#/$defs/protocol"}
  fit:
    type: object
    additionalProperties: false
    default: {}
    properties:
      shift: {type: string, enum: [occlusion, jitter, color], default: occlusion}
      logistic_c: {type: number, exclusiveMinimum: 0, default: 1.0}
      max_iter: {type: integer, minimum: 10, default: 1000}
      clean_successes: {type: boolean, default: true}
  evaluate:
    type: object
    additionalProperties: false
    default: {}
    properties:
      transfer_shifts:
        type: array
        uniqueItems: true
        items: {type: string, enum: [occlusion, jitter, color]}
        default: [jitter, color]
  bootstrap:
    type: object
    additionalProperties: false
    default: {}
    properties:
      draws: {type: integer, minimum: 1, default: 2000}
      seed: {type: integer, minimum: 0, default: 0}
      level: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1, default: 0.95}
  warnings:
    type: object
    additionalProperties: false
    default: {}
    properties:
      percentile: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 100, default: 95}
      consecutive: {type: integer, minimum: 1, default: 2}
      active_steps: {type: integer, minimum: 1, default: 3}
      cooldown: {type: integer, minimum: 0, default: 5}
      window_factor: {type: number, exclusiveMinimum: 0, default: 3}
      online_shards:
        type: object
        default: {}
        additionalProperties: false
        properties:
          noop: {type: array, items: {type: string}}
          hold_last: {type: array, items: {type: string}}
          abort: {type: array, items: {type: string}}
  online_warnings:
    type: object
    additionalProperties: false
    default: {}
    description: optional monitor + warning controller during the rollout (off by default)
    properties:
      enabled: {type: boolean, default: false}
      response: {type: string, enum: [none, noop, hold_last, abort], default: none}
      monitors: {type: [string, "null"], default: null}
      kind: {type: string, enum: [direction, logistic], default: logistic}
      layer: {type: [integer, "null"], minimum: 0, default: null}
      threshold: {type: [number, "null"], default: null}
  demos:
    type: object
    additionalProperties: false
    default: {}
    description: scripted-expert demonstrations for the mini-VLA (rule demos)
    properties:
      seed: {type: integer, minimum: 0, default: 11}
      resets:
        type: array
        items: {type: integer, minimum: 0, maximum: 50}
        minItems: 2
        maxItems: 2
        default: [0, 50]
      stride: {type: integer, minimum: 1, default: 1}
      # files (= parallel jobs) per task; part k records every shards-th of the init states from the k-th
      shards: {type: integer, minimum: 1, maximum: 50, default: 2}
      noise: {type: number, minimum: 0, default: 0.05}
      max_steps: {type: [integer, "null"], minimum: 1, default: 360}
  train:
    type: object
    additionalProperties: false
    default: {}
    description: behaviour cloning of the mini-VLA (rule train_policy)
    properties:
      seed: {type: integer, minimum: 0, default: 0}
      steps: {type: integer, minimum: 1, default: 3000}
      batch: {type: integer, minimum: 1, default: 32}
      lr: {type: number, exclusiveMinimum: 0, default: 0.001}
      warmup: {type: integer, minimum: 1, default: 100}
      weight_decay: {type: number, minimum: 0, default: 0.01}
      threads: {type: integer, minimum: 1, default: 2}
      shift_px: {type: integer, minimum: 0, default: 3}
      only_success: {type: boolean, default: true}
      model:
        type: object
        additionalProperties: false
        default: {}
        properties:
          image_size: {type: integer, minimum: 16, maximum: 512, default: 128}
          enc_channels:
            type: array
            items: {type: integer, minimum: 8}
            minItems: 1
            default: [16, 32, 64, 96, 128]
          hidden: {type: integer, minimum: 8, default: 128}
          intermediate: {type: integer, minimum: 8, default: 384}
          layers: {type: integer, minimum: 1, default: 4}
          heads: {type: integer, minimum: 1, default: 4}
          max_positions: {type: integer, minimum: 64, default: 256}
          # one robot-state token (eef xyz + finger joints) after the image patches; false = image only, as OpenVLA
          proprio: {type: boolean, default: true}
      dagger:
        type: object
        additionalProperties: false
        default: {}
        properties:
          rounds: {type: integer, minimum: 0, default: 0}   # 2026-12-16: BC alone 7/10, after one DAgger round 0/10 (docs/policy.md)
          resets:
            type: array
            items: {type: integer, minimum: 0, maximum: 50}
            minItems: 2
            maxItems: 2
            default: [0, 10]
          seed: {type: integer, minimum: 0, default: 21}
          max_steps: {type: integer, minimum: 1, default: 300}
          steps: {type: integer, minimum: 1, default: 1000}
  paper:
    type: object
    additionalProperties: false
    default: {}
    properties:
      layers:
        oneOf:
          - {type: string, enum: [all]}
          - {type: array, items: {type: integer, minimum: 0}, minItems: 1, uniqueItems: true}
        default: all
      protocol: {type: string, enum: [matched_reset, heldout, task_holdout], default: matched_reset}
      transfer_layer:
        oneOf:
          - {type: string, enum: [deepest]}
          - {type: integer, minimum: 0}
        default: deepest
$defs:
  protocol:
    type: object
    additionalProperties: false
    required: [fit, calibrate, evaluate]
    properties:
      fit: {type: string}
      calibrate: {type: string}
      evaluate: {type: string}
