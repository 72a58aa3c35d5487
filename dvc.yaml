# The study's stage graph. Every stage is `python -m stages.<name>`, reads its own params.yaml
# section (plus the active profile) and writes whole directories. `make study` runs `dvc repro`.
stages:
  synth:
    cmd: python -m stages.synth
    deps:
      - stages/synth.py
      - truckvla/world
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
      - orchestration.retrain.accepted_dir   # logs the retraining flow accepted join their corpus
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

  sweep:                   # data efficiency: SFT from Base on each budget subset, scored on test
    matrix:
      source: ${split.sources}
      budget: ${split.budgets}
      draw:                # range(split.draws)
        - 0
        - 1
        - 2
    cmd: python -m stages.sweep ${item.source} ${item.budget} ${item.draw}
    deps:
      - stages/sweep.py
      - stages/sweep_member.py
      - stages/runs.py
      - stages/tracking.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/training.py
      - truckvla/datasets.py
      - truckvla/evaluation.py
      - truckvla/metrics.py
      - truckvla/actions.py
      - data/windows/windows.parquet
      - data/splits
      - data/cache
      - data/models/base
    params:
      - profile
      - profiles.${profile}
      - split
      - expert
      - sft
      - eval
    outs:
      - data/sweep/${item.source}-${item.budget}-${item.draw}

  eval:
    cmd: python -m stages.eval
    deps:
      - stages/eval.py
      - stages/runs.py
      - truckvla/evaluation.py
      - truckvla/metrics.py
      - truckvla/baselines.py
      - truckvla/steering.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/actions.py
      - data/windows/windows.parquet
      - data/splits
      - data/cache
      - data/models/base
      - data/models/sft-targeted
      - data/models/sft-general
      - data/models/sft-general-targeted
      - data/models/fvs-mlp
      - data/models/fvs-transformer
      - data/models/far-mlp
      - data/models/far-transformer
    params:
      - profile
      - profiles.${profile}
      - expert
      - fvs.alpha
      - eval
    outs:
      - data/eval/per_window.parquet
      - data/eval/per_scenario.parquet
      - data/eval/trajectories.safetensors
    metrics:
      - data/eval/metrics.json

  report:
    cmd: python -m stages.report
    deps:
      - stages/report.py
      - stages/report_figures.py
      - truckvla/evaluation.py
      - data/eval
      - data/sweep
      - data/windows
      - data/splits
    params:
      - profile
      - profiles.${profile}
      - report
    outs:
      - data/report
