# truckvla study parameters. One section per DVC stage; the sections below are the `default`
# profile (the full study on a 2-core laptop). `profiles:` holds partial overrides; `profile:` picks
# the active one (or run `dvc exp run -S profile=smoke`). Validated on load by truckvla.config.
profile: default

synth:
  enabled: true          # set false when ingest.sources point at your own logs
  base_seed: 20261215
  duration_s: 12.0       # 5 prediction windows per scenario at 1 Hz (1.5 s history + 6.4 s future)
  image_width: 128
  image_height: 96
  jpeg_quality: 85
  pose_jitter_s: 0.003
  workers: 0             # 0 = one process per CPU core
  car:                   # Base pretraining corpus (car ego, car rig), all families
    construction: 50
    accident: 50
    general: 100
  targeted:              # the paper's targeted corpus: 229 scenarios
    accident: 138
    construction: 91
  general:               # general truck driving; the paper has 14,891 (see profiles.paper)
    general: 260
  test:                  # the paper's 26 held-out scenarios of the two long-tail families
    accident: 16
    construction: 10

ingest:
  sources:               # corpus -> directory of MCAP logs (dvc.yaml tracks these as deps)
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
    pose: /ego/pose
    metadata: scenario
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
  strict: false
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

expert:                  # the flow-matching action expert (sized by bench/train.py; see README)
  d_model: 128
  n_layers: 2
  n_heads: 4
  ffn_mult: 4
  n_fourier: 8
  sample_steps: 10       # Euler steps K over flow time [0, 1]

base:                    # the car-pretrained expert ("off-the-shelf" model)
  corpus: car
  train:
    steps: 900
    batch_size: 32
    lr: 1.0e-3
    weight_decay: 0.01
    warmup_steps: 50
    min_lr_ratio: 0.05
    grad_clip: 1.0
    tau_schedule: beta
    val_every: 300
    val_max_windows: 100
    checkpoint_every: 100
    seed: 1
    val_seed: 12345
    threads: 0

sft:                     # Targeted / General / General->Targeted truck SFT, all from Base
  train:                 # the common update budget: every SFT and sweep run uses exactly this
    steps: 300
    batch_size: 32
    lr: 5.0e-4
    weight_decay: 0.01
    warmup_steps: 20
    min_lr_ratio: 0.05
    grad_clip: 1.0
    tau_schedule: beta
    val_every: 100
    val_max_windows: 100
    checkpoint_every: 100
    seed: 2
    val_seed: 12345
    threads: 0

profiles:
  smoke:                 # the test suite's end-to-end profile: a few minutes
    synth:
      duration_s: 10.0
      car:
        construction: 2
        accident: 2
        general: 4
      targeted:
        accident: 4
        construction: 4
      general:
        general: 8
      test:
        accident: 2
        construction: 2
    split:
      val_fraction: 0.25
      budgets:
        - 2
        - 4
  default: {}
  paper:                 # the paper's scenario counts (needs a large machine)
    synth:
      car:
        construction: 1000
        accident: 1000
        general: 4000
      general:
        general: 14891
