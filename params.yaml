# truckvla study parameters. One section per DVC stage; the sections below are the `default`
# profile (the full study on a 2-core laptop). `profiles:` holds partial overrides; `profile:` picks
# the active one (or run `dvc exp run -S profile=smoke`). Validated on load by truckvla.config.
profile: default
shards:                  # synth and embed run one DVC matrix member per shard (0..n-1; docs/cluster.md);
  - 0                    # a scenario's shard is crc32(scenario_id) mod n. Base only: dvc.yaml builds
  - 1                    # the matrices from it, so no profile may change it
  - 2

compute:                 # where torch runs: embed, base, sft, fvs, sweep and eval read this section
  device: auto           # auto | cpu | cuda | cuda:N; auto = the GPU when torch sees one, else the CPU
  amp: false             # bf16 autocast on CUDA: faster, numbers differ at bf16 precision (docs/perf.md)
  reproducible: true     # cap the CPU kernels at AVX2 on x86-64: the same bits on every x86 host (docs/perf.md)

synth:
  enabled: true          # set false when ingest.sources point at your own logs
  base_seed: 20261215
  duration_s: 12.0       # 5 prediction windows per scenario at 1 Hz (1.5 s history + 6.4 s future)
  image_width: 128
  image_height: 96
  jpeg_quality: 85
  pose_jitter_s: 0.003
  workers: 0             # 0 = one process per CPU core
  car:                   # Base pretraining corpus (car ego, car rig), all families (docs/experiments.md: data scale)
    construction: 250
    accident: 250
    general: 500
  targeted:              # the paper's targeted corpus: 229 scenarios
    accident: 138
    construction: 91
  general:               # general truck driving; the paper has 14,891 (see profiles.paper)
    general: 260
  test:                  # the paper's 26 held-out scenarios of the two long-tail families
    accident: 16
    construction: 10

ingest:
  sources:               # corpus -> its logs: a directory (MCAP files, ROS 2 bag directories), a bag or a file (dvc.yaml tracks these as deps)
    car: data/raw/synth/car
    targeted: data/raw/synth/targeted
    general: data/raw/synth/general
    test: data/raw/synth/test
  topics:                # rename these to read logs with other topic names
    cameras:
      cross_left: /camera/cross_left/compressed
      front_wide: /camera/front_wide/compressed
      cross_right: /camera/cross_right/compressed
      front_tele: /camera/front_tele/compressed
    pose:                # the ego pose (docs/own_logs.md has ROS 2 examples)
      topic: /ego/pose
      kind: pose         # pose | odometry | transform (TF: chained from world_frame to vehicle_frame)
      world_frame: world
      vehicle_frame: base_link
      time_source: header  # header | log_time: the clock every topic of the log is read by
      static_topic: null # transform kind: static transforms, e.g. /tf_static
    metadata: scenario
  scenario_table: null   # CSV/parquet sidecar: file or scenario_id -> family, vehicle[, corpus]
  window:
    rate_hz: 1.0
    history: 16
    future: 64
    frame_offsets_s:
      - -0.3
      - -0.2
      - -0.1
      - 0.0
    max_gap_s: 0.25
  clock_tolerance_s: 0.2 # header stamp vs log_time: a topic's steps, and its clock against the log's
  jump_tolerance_m: 0.5  # a TF/pose sample this far off the line through its neighbours: a jump, rejected
  strict: false          # also rejects a log whose topics' clocks disagree (beyond clock_tolerance_s)
  workers: 0

split:
  seed: 7
  val_fraction: 0.1
  budgets:
    - 2
    - 10
    - 100
    - 200
  draws: 3
  sources:
    - targeted
    - general

embed:                   # the frozen backbone and its context cache (docs/backbones.md)
  backbone: efficientnet_lite0   # EfficientNet-Lite0, ImageNet weights from a pip package
  grid: 2                # 2x2 image tokens per image: 16 images x 4 + 16 history = 80 tokens
  dim: 128               # token width after the fixed, seeded orthogonal reduction (fp16: 20 KB/window)
  seed: 0                # seeds the reduction; part of the backbone id (the cache key)
  input_height: 96       # backbone input; other image sizes are resized (synth renders 128x96)
  input_width: 128
  batch_windows: 16      # windows per worker task
  shard_windows: 1024    # windows per safetensors shard
  workers: 0             # processes of one torch thread each; 0 = one per CPU core
  online: false          # true: no cache; training/eval run the backbone per batch (docs/backbones.md)
  runtime: openvino      # on CPU: openvino (the same features as torch, ~1.8x faster; bench/embed.py) | torch

expert:                  # the flow-matching action expert (sized by bench/train.py; docs/models.md)
  d_model: 128
  n_layers: 2
  n_heads: 4
  ffn_mult: 4
  n_fourier: 8
  sample_steps: 10       # Euler steps K over flow time [0, 1]
  prior: turn_rate       # noise centred on the history's constant-turn-rate plan (none: N(0, I))
  flow_scale: fitted     # per-waypoint noise scale = std of (x* - prior) on the Base corpus (unit: 1)
  ego_input: true        # history poses feed every action token directly, not only via attention
  chunk: 4               # waypoints per action token: 16 tokens, ~2.5x cheaper steps (docs/experiments.md s. 8)

base:                    # the car-pretrained expert ("off-the-shelf" model)
  corpus: car
  train:
    steps: 16000         # trained once for the whole study; the curve (docs/experiments.md s. 9)
    batch_size: 32
    lr: 1.0e-3
    weight_decay: 0.01
    warmup_steps: 50
    min_lr_ratio: 0.05
    grad_clip: 1.0
    tau_beta: 1.5        # pi0's; 3 is better on car val, no better a start for trucks (docs/experiments.md s. 14)
    val_every: 500
    val_max_windows: 0   # every car val window: selection on 100 was noise (docs/experiments.md)
    val_samples: 1
    checkpoint_every: 500
    ema_decay: 0.995     # validate and keep an exponential moving average of the weights
    seed: 1
    val_seed: 12345
    threads: 2           # nothing else can run beside base (every later stage needs it); 0 = every core

sft:                     # Targeted / General / General->Targeted truck SFT, all from Base
  train:                 # the common update budget: every SFT and sweep run uses exactly this
    steps: 600
    batch_size: 32
    lr: 1.0e-3
    weight_decay: 0.01
    warmup_steps: 20
    min_lr_ratio: 0.05
    grad_clip: 1.0
    tau_beta: 1.5        # 3 gained nothing from the study's Base (docs/experiments.md s. 15)
    val_every: 50
    val_early:           # also validate after these updates: the 2- and 10-scenario sweep members
      - 1                # can peak within the first 10, and with validations only at 5, 10, ... the
      - 2                # best was the first (docs/experiments.md sections 9 and 10)
      - 3
      - 4
      - 5
      - 6
      - 7
      - 8
      - 9
      - 10
      - 15
      - 20
      - 30
      - 40
    val_max_windows: 0
    val_samples: 2
    checkpoint_every: 50
    ema_decay: 0.98
    seed: 2
    val_seed: 12345
    threads: 1           # also the sweep's: two 1-thread members in parallel use both cores best

fvs:                     # Stage II on the frozen sft-targeted expert: FVS and the final-action residual
  alpha: 1.0             # steering strength: x_{k+1} = x_k + dtau (v_k + alpha dv_k); 0 = the SFT sampler
  lambda_b: 1.0          # bridge loss weight
  lambda_t: 1.0          # trajectory imitation loss weight
  lambda_nr: 1.0         # no-regression hinge weight
  beta: 0.5              # bridge target eta beta ((x* - x_k) / max(R_k, R_min) - v_k)
  R_min: 0.1             # floor of the remaining flow time R_k (one Euler step at K = 10)
  regularization: 0.01   # weight of the mean squared correction (dv for FVS, delta for the residual)
  traj_action_weight: 1.0    # imitation error E: mean squared normalized action error ...
  traj_position_weight: 0.5  # ... + this x mean position error of the decoded trajectory (m)
  eta_quantile: 0.9      # difficulty eta = clip(frozen ADE / its training-set 90th percentile, 0, 1)
  eta_max_windows: 256   # training windows that percentile is computed on; 0 = all
  far_bound: 1.0         # final-action residual: |delta| <= far_bound (normalized action units)
  n_fourier: 4           # Fourier frequencies of tau in FVS's input
  gradient: detached     # exact (through the frozen expert's Jacobian) or detached (cheaper); bench/fvs.py
  mlp:                   # FVS-MLP size; the residual's hidden width is solved to the same parameter count
    width: 64
    layers: 2
  transformer:           # FVS-Transformer size; the residual's ffn width is solved likewise
    width: 32
    layers: 1
    heads: 4
    ffn_width: 64
  train:                 # the same data, optimizer and update budget for all four models
    steps: 240
    batch_size: 16
    lr: 2.0e-3
    weight_decay: 0.01
    warmup_steps: 10
    min_lr_ratio: 0.1
    grad_clip: 1.0
    val_every: 40        # 80 validated three times; FVS-MLP selected the first (docs/experiments.md section 9)
    val_max_windows: 100
    val_samples: 1
    seed: 3
    val_seed: 12345
    threads: 1           # small per-step ops: 1 thread is fast and robust on a busy CPU; 0 = one per core

eval:                    # the paper's test protocol on the test corpus (docs/protocol.md#test-set)
  windows_per_scenario: 4   # every test scenario contributes exactly this many windows (1 Hz, spread over its drive)
  seeds:                 # inference-noise seeds: mean +- sample std over them; a seed's noise is shared by all methods
    - 0
    - 1
    - 2
    - 3
    - 4
  candidates: 16         # K_cand of the oracle best-of metrics; K_cand = 1 is candidate 0 of the same noise
  workers: 0             # processes of one torch thread each (results do not depend on it); 0 = one per core

score:                   # Truck-PDMS of every evaluated rollout in its test scene (truckvla.scoring; docs/truck_pdms.md)
  ttc_bound_s: 1.5       # nuPlan/NAVSIM use 0.95 s for cars; a loaded truck brakes at 4.5 m/s^2, not 7 (world.vehicles), so 1.5x
  ttc_step_s: 0.1        # projection instants at the log rate
  stopped_speed: 0.05    # m/s, nuPlan's stopped-speed threshold of its at-fault collision rules
  min_progress_m: 5.0    # NAVSIM: below this expert progress every plan gets EP = 1
  comfort:               # NAVSIM's comfort check with a loaded Class 8's limits where they differ from a car's
    lon_accel_min: -4.5  # FMVSS 121 loaded stop from 60 mph in 250 ft is ~4.7 m/s^2 (TruckLimits.b_hard); cars: -4.05
    lon_accel_max: 1.5   # a loaded tractor is power/traction limited near 1 m/s^2 (TruckLimits.a_launch); cars: 2.40
    lat_accel_max: 2.0   # ~0.2 g, what a careful truck driver never exceeds (TruckLimits.a_lat_max); cars: 4.89
    lon_jerk_max: 4.13   # nuPlan/NAVSIM's bound; no truck-specific standard exists
    yaw_rate_max: 0.95   # rad/s, nuPlan/NAVSIM's bound
    yaw_accel_max: 1.93  # rad/s^2, nuPlan/NAVSIM's bound
    rollover_threshold_g: 0.35  # static rollover threshold of a loaded van semitrailer, 0.3-0.4 g (UMTRI)
    rollover_margin_min: 0.3    # kept for the trailer's transient overshoot of the tractor's lateral acceleration
  tracker:               # the non-reactive simulation's controller (truckvla.scoring.tracker)
    preview_time_s: 1.0
    preview_min_m: 8.0
    damping: 1.0         # critically damped return to the path
    speed_gain: 1.0
    position_gain: 0.3
    brake_max: 7.0       # wide on purpose (dry-road tyre limit ~0.7 g): a plan asking more than a truck
    accel_max: 3.0       # should do fails comfort, the tracker does not hide it
  figure_windows: 3      # test windows in data/report/footprints.png
  map: null             # your logs' Lanelet2 map: {path, origin: [lat, lon], projector: utm | local_cartesian} (docs/own_logs.md)
  tracks: null           # your logs' tracks: {topic, kind: detection3d | tracked_objects | scene_update}; null = /scene/objects

closed_loop:             # every method drives the test scenarios in the world, the traffic reacting (README)
  replan_hz: 2.0         # replanning ticks per second; the score stage's tracker follows each plan until the next
  seeds: 1               # noise seeds: the first n of eval.seeds (one noise draw per tick, shared by the methods)
  scenarios_per_family: 0  # test scenarios driven per family, the first by id; 0 = every one
  workers: 0             # processes of one torch thread each (the numbers do not depend on it); 0 = one per core
  reference: false       # true: also the PDM-Closed-style reference planner without foresight (a method row)
  drivers: {}            # external driving policies over alpasim's egodriver gRPC contract, each a method row:
                         # name: {address: host:port, cameras: {rig camera: driver's id}, timeout_s, retries}
                         # (docs/closed_loop.md "Drive your alpasim driver on a truck"); none by default

report:                  # data/report/: tables, the data-sweep figure, consistency, the claims table
  qualitative_windows: 4 # test windows drawn in the qualitative figure
  paper:                 # the paper's headline numbers, % reductions from its Table I (reference values)
    sft_vs_base_ade_pct: 55.8    # Targeted SFT vs Base, ADE@6.4s: 2.636 -> 1.165 m ("approximately 56 %")
    sft_vs_base_fde_pct: 56.0    # ... FDE@6.4s: 7.183 -> 3.159 m
    fvs_vs_sft_ade_pct: 13.9     # FVS (Transformer) vs Targeted SFT, ADE@6.4s: 1.165 -> 1.0035 m
    fvs_vs_sft_fde_pct: 16.5     # ... FDE@6.4s: 3.159 -> 2.638 m
    fvs_vs_far_mlp_ade_pct: 11.4         # FVS vs final-action residual, MLP: 1.1362 -> 1.0065 m
    fvs_vs_far_transformer_ade_pct: 11.0 # ... Transformer: 1.1276 -> 1.0035 m
    fvs_vs_sft_min_ade_pct: 5.7  # FVS (Transformer) vs Targeted SFT, minADE@6.4s of 16: 0.6968 -> 0.6573 m
    targeted_vs_general_pct:     # lower ADE@6.4s of targeted vs general supervision at matched budgets
      - 19.0
      - 26.0
    targeted_vs_large_general_pct: 9.5   # Targeted SFT vs General SFT on ~65x the scenarios: 1.287 -> 1.165 m
    general_corpus_ratio: 65.0   # the paper's general corpus vs its targeted one (14,891 vs 229 scenarios)

orchestration:           # Prefect flows over the DVC stages (pipeline/flows.py, pipeline/retrain.py)
  task_runner: threads   # threads | dask: where stage tasks run (independent ones, e.g. the sweep, at once)
  max_workers: 2         # threads runner: stage tasks running at once
  dask:
    address: ""          # scheduler of an existing Dask cluster (tcp://host:8786); empty = a LocalCluster
    n_workers: 2         # LocalCluster worker processes (one stage task each)
  retries: 2             # extra attempts of a failed stage task
  retry_delay_s: 10.0    # backoff: the n-th retry waits retry_delay_s * 2^(n-1) seconds
  log_dir: data/logs     # one log per stage task (dvc's stdout and stderr, every attempt)
  retrain:
    drop_dir: data/incoming          # new logs arrive as <drop_dir>/<corpus>/*.mcap (car, targeted, general)
    accepted_dir: data/retrain       # accepted logs, read by ingest as extra logs of their corpus
    quarantine_dir: data/quarantine  # logs that failed checks, each with <name>.reason.json
    cron: "0 3 * * *"                # schedule of the served retraining deployment
    timezone: UTC                    # time zone of the cron schedule
  registry:
    model_name: truckvla-fvs  # MLflow registered model of the study's FVS policy
    alias: champion           # moved to a new version only when it beats the current one on ADE@6.4s

profiles:                # every profile lists every section ({} = no override): dvc.yaml tracks
                         # profiles.${profile}.<section> for each section a stage reads
  smoke:                 # the test suite's end-to-end profile: a few minutes
    compute: {}
    synth:
      duration_s: 10.0
      car:
        construction: 2
        accident: 2
        general: 4
      targeted:          # 10 train scenarios per source, so the sweep's budgets 2 and 10 both run
        accident: 7
        construction: 7
      general:
        general: 14
      test:
        accident: 2
        construction: 2
    ingest: {}
    split:
      val_fraction: 0.25
      budgets:           # a subset of the base budgets (dvc.yaml's sweep matrix); 100 and 200 are skipped
        - 2
        - 10
      draws: 2           # of the base 3 (draw 2 skipped): an interval over draws, 8 trained members
    embed: {}
    expert:
      d_model: 64
      chunk: 1           # a chunk-4 Base this small leaves 100 SFT updates nothing to gain (experiments.md s. 8)
    base:
      train:
        steps: 200
        batch_size: 16
        warmup_steps: 10
        val_every: 100
        val_max_windows: 0
        val_samples: 4
        checkpoint_every: 50
        threads: 1
    sft:
      train:
        steps: 100
        batch_size: 16
        warmup_steps: 10
        val_every: 25
        val_early: []
        val_max_windows: 0
        val_samples: 4
        checkpoint_every: 50
    fvs:
      eta_max_windows: 0
      train:
        steps: 48
        batch_size: 16
        warmup_steps: 3
        val_every: 24
        val_max_windows: 0
        val_samples: 4
    eval:
      windows_per_scenario: 3
      seeds: [0, 1, 2]   # enough for a std; every eval run of the suite is 40 % cheaper than with 5
    score: {}
    closed_loop:
      scenarios_per_family: 1  # 2 of the 4 smoke test scenarios
    report: {}
    orchestration: {}
  default:
    compute: {}
    synth: {}
    ingest: {}
    split: {}
    embed: {}
    expert: {}
    base: {}
    sft: {}
    fvs: {}
    eval: {}
    score: {}
    closed_loop: {}
    report: {}
    orchestration: {}
  paper:                 # the paper's scenario counts (needs a large machine)
    compute: {}
    synth:
      car:
        construction: 1000
        accident: 1000
        general: 4000
      general:
        general: 14891
    ingest: {}
    split: {}
    embed: {}
    expert: {}
    base: {}
    sft: {}
    fvs: {}
    eval: {}
    score: {}
    closed_loop: {}
    report: {}
    orchestration: {}
