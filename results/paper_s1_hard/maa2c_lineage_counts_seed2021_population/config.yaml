algo:
  name: maa2c
  gamma: 0.99
  gae_lambda: 0.95
  entropy_coeff: 0.01
  critic_coeff: 1.0
  max_grad_norm: 5.0
  hidden:
  - 128
  - 128
  reward_scale: 0.05
  epochs: 1
  minibatches: 1
  normalize_advantage: false
  reward_type: local
  action_masking: true
  lr: 0.0005
  critic_lr: 0.0005
  rms_eps: 1.0e-05
  rms_alpha: 0.99
env:
  backend: batched
  num_envs: 8
  parallel: true
  workers: 1
  speed_limit: 30.0
  remove_exited: false
  overrides:
    cav_range:
    - 4
    - 6
    hv_range:
    - 3
    - 5
train:
  episodes: 20000
  steps_per_batch: 100
  update_schedule: batch
  eval_every: 200
  eval_episodes: 3
  max_minutes: null
  progress: log
eval:
  seeds:
  - 0
  - 20
  - 40
  - 60
  - 80
  - 100
  - 120
  - 140
  - 160
  - 180
  - 200
  - 220
  - 240
  - 260
  - 280
  - 300
  - 320
  - 340
  - 360
  - 380
  - 400
  - 420
  - 440
  - 460
  - 480
  - 500
  - 520
  - 540
  - 560
  - 580
  deterministic: false
  interval_seed_offset: 100000
  interval_seeds: fixed
  backend: null
teacher:
  kind: none
  model: ldpd_expert/v1
  engine: auto
  api_base: null
  api_key_env: null
  timeout_s: 10.0
  num_retries: 1
  max_requests: null
  cache_dir: null
  cache_mode: readwrite
  temperature: 0.0
  max_tokens: 512
  concurrency: 16
  supports_tools: null
  round_timeout_s: null
  breaker_failures: 5
  breaker_cooldown_s: 30.0
  setup_failures: 3
  retry_backoff_s: 0.25
  dedupe: true
  straggler_factor: null
  straggler_min_s: 0.25
  max_turns: 4
  use_tools: auto
  loose_parse: false
  query: every
  query_k: 5
  tools_warn_after: 20
  epsilon: 0.01
  enhancer:
    surround_range: 60.0
    perception: 180.0
    conflict_range: 120.0
    ttcp_model: accelerate
    ttcp_accel: 2.0
    ttcp_speed_limit: null
    level_bounds:
    - 2.0
    - 5.0
    - 8.0
    tie_s: 1.0
    desired_speed: 25.0
    headway_time: 1.2
    headway_default: 60.0
    priority_weights:
    - 1.0
    - 1.0
    - 0.5
  expert:
    cruise_speed: 25.0
    min_gap: 4.0
    time_gap: 1.0
    gap_tau: 3.0
    ttc_emergency: 3.0
    obstacle_decel: 3.0
    merge_front_gap: 3.0
    merge_rear_gap: 3.0
    merge_front_time: 0.3
    merge_rear_time: 0.5
    closing_time: 1.5
    urgent_distance: 25.0
    cooperative_lane_change: true
    speed_tolerance: 0.5
teaching:
  episodes: 2000
  lambda0: 10.0
  lambda_floor: 0.0
  lambda_floor_until: 0
  execute: teacher
  update_epochs: 4
  update_minibatches: 4
  extra_steps: full
  labels: sync
  label_wait_s: 0.0
safety:
  teacher: true
  students: false
  n_step: 5
  weights:
  - 1.0
  - 1.0
  - 1.0
  noise_std: 0.001
  margin_threshold: 0.0
  headway_time: 1.2
  headway_default: 60.0
  margin_cap: 60.0
  follow_up: idle
  seed: null
logger:
  kind: csv
  project: ldpd
  wandb_mode: null
record:
  enabled: true
  train_every: 100
  episodes_per_file: 1
scenario: 1
density: hard
seed: 2021
threads: 1
device: cpu
resume: null
checkpoint: null
driver: null
dilu:
  k: 3
  memory: null
  successes: 2
  reflect: true
experiment: paper
