# The study's stage graph. Every stage is `python -m stages.<name>`, reads its own params.yaml
# section (plus the active profile) and writes whole directories. `make study` runs `dvc repro`.
stages:
  synth:
    cmd: python -m stages.synth
    deps:
      - stages/synth.py
      - truckvla/world
      - truckvla/logs/mcap_writer.py
      - truckvla/logs/topics.py
    params:
      - profile
      - profiles.${profile}
      - synth
    outs:
      - data/raw/synth

  ingest:
    cmd: python -m stages.ingest
    deps:
      - stages/ingest.py
      - truckvla/logs
      - ${ingest.sources.car}
      - ${ingest.sources.targeted}
      - ${ingest.sources.general}
      - ${ingest.sources.test}
    params:
      - profile
      - profiles.${profile}
      - ingest
    outs:
      - data/windows

  split:
    cmd: python -m stages.split
    deps:
      - stages/split.py
      - truckvla/splits.py
      - data/windows/windows.parquet
    params:
      - profile
      - profiles.${profile}
      - split
    outs:
      - data/splits

  embed:                   # incremental: data/cache persists, only new or changed windows are encoded
    cmd: python -m stages.embed
    deps:
      - stages/embed.py
      - truckvla/backbones
      - truckvla/cache.py
      - truckvla/actions.py
      - data/windows
    params:
      - profile
      - profiles.${profile}
      - embed
    outs:
      - data/cache:
          persist: true

  base:
    cmd: python -m stages.base
    deps:
      - stages/base.py
      - stages/runs.py
      - stages/tracking.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/training.py
      - truckvla/datasets.py
      - truckvla/actions.py
      - truckvla/metrics.py
      - data/windows/windows.parquet
      - data/splits
      - data/cache
    params:
      - profile
      - profiles.${profile}
      - expert
      - base
    outs:
      - data/models/base

  sft:
    cmd: python -m stages.sft
    deps:
      - stages/sft.py
      - stages/runs.py
      - stages/tracking.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/training.py
      - truckvla/datasets.py
      - truckvla/actions.py
      - truckvla/metrics.py
      - data/windows/windows.parquet
      - data/splits
      - data/cache
      - data/models/base
    params:
      - profile
      - profiles.${profile}
      - expert
      - sft
    outs:
      - data/models/sft-targeted
      - data/models/sft-general
      - data/models/sft-general-targeted

  fvs:
    cmd: python -m stages.fvs
    deps:
      - stages/fvs.py
      - stages/runs.py
      - stages/tracking.py
      - truckvla/steering.py
      - truckvla/steer_training.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/training.py
      - truckvla/datasets.py
      - truckvla/actions.py
      - truckvla/metrics.py
      - data/windows/windows.parquet
      - data/splits
      - data/cache
      - data/models/sft-targeted
    params:
      - profile
      - profiles.${profile}
      - expert
      - fvs
    outs:
      - data/models/fvs-mlp
      - data/models/fvs-transformer
      - data/models/far-mlp
      - data/models/far-transformer
