# The study's stage graph. Every stage is `python -m stages.<name>`, reads its own params.yaml
# sections (plus the active profile's override of each: every profile lists every section) and writes
# whole directories. `make study` runs `dvc repro`.
#
# deps name each stage's whole first-party import closure (a whole package where the stage imports
# most of it; tests/test_dvc_graph.py computes the closures from the imports and fails naming the
# stage and the missing file), then its data. params name exactly the sections the stage reads, each
# with its `profiles.${profile}.<section>` override (a test edits one profile key and checks with
# `dvc status` that only the stages reading it are stale).
stages:
  synth:                   # one member per shard of scenarios (params `shards`; docs/cluster.md)
    matrix:
      shard: ${shards}
    cmd: python -m stages.synth ${item.shard}
    deps:
      - stages/__init__.py
      - stages/lib/__init__.py
      - stages/lib/common.py
      - stages/lib/paths.py
      - stages/lib/pool.py
      - stages/lib/synth.py
      - stages/synth.py
      - truckvla/__init__.py
      - truckvla/config.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/numerics.py
      - truckvla/sharding.py
      - truckvla/timebase.py
      - truckvla/world
    params:
      - profile
      - shards                  # base only: a profile cannot change it (truckvla.config)
      - synth
      - profiles.${profile}.synth
    outs:
      - data/raw/synth/car/shard-${item.shard}
      - data/raw/synth/targeted/shard-${item.shard}
      - data/raw/synth/general/shard-${item.shard}
      - data/raw/synth/test/shard-${item.shard}
      - data/raw/synth/shards/shard-${item.shard}   # samples.json + report.json for synth_report

  synth_report:            # world validation and the synth report over every shard's drives
    cmd: python -m stages.synth_report
    deps:
      - stages/__init__.py
      - stages/lib/__init__.py
      - stages/lib/common.py
      - stages/lib/paths.py
      - stages/lib/synth_report.py
      - stages/synth_report.py
      - truckvla/__init__.py
      - truckvla/config.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/numerics.py
      - truckvla/timebase.py
      - truckvla/world
      - data/raw/synth/shards
    params:
      - profile
      - shards
    outs:
      - data/raw/synth/world_validation.json
      - data/raw/synth/world_validation.png
      - data/raw/synth/synth_report.json

  ingest:
    cmd: python -m stages.ingest
    deps:
      - stages/__init__.py
      - stages/ingest.py
      - stages/lib/__init__.py
      - stages/lib/common.py
      - stages/lib/ingest.py
      - stages/lib/paths.py
      - stages/lib/pool.py
      - stages/lib/topics.py
      - truckvla/__init__.py
      - truckvla/config.py
      - truckvla/logs
      - truckvla/numerics.py
      - truckvla/timebase.py
      - ${ingest.sources.car}
      - ${ingest.sources.targeted}
      - ${ingest.sources.general}
      - ${ingest.sources.test}
      - ${orchestration.retrain.accepted_dir}   # logs the retraining flow accepted (data/retrain.dvc)
    params:
      - profile
      - ingest
      - profiles.${profile}.ingest
      - orchestration.retrain.accepted_dir    # a profile cannot move it (truckvla.config refuses)
    outs:
      - data/windows

  split:
    cmd: python -m stages.split
    deps:
      - stages/__init__.py
      - stages/lib/__init__.py
      - stages/lib/common.py
      - stages/lib/paths.py
      - stages/lib/split.py
      - stages/split.py
      - truckvla/__init__.py
      - truckvla/config.py
      - truckvla/numerics.py
      - truckvla/splits.py
      - truckvla/timebase.py
      - data/windows/windows.parquet
    params:
      - profile
      - split
      - profiles.${profile}.split
    outs:
      - data/splits

  embed:                   # one member per shard (params `shards`), each incremental: its cache persists
    matrix:
      shard: ${shards}
    cmd: python -m stages.embed ${item.shard}
    deps:
      - stages/__init__.py
      - stages/embed.py
      - stages/lib/__init__.py
      - stages/lib/common.py
      - stages/lib/embed.py
      - stages/lib/paths.py
      - stages/lib/pool.py
      - stages/lib/windows.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/cache.py
      - truckvla/config.py
      - truckvla/device.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/numerics.py
      - truckvla/sharding.py
      - truckvla/timebase.py
      - data/windows
    params:
      - profile
      - shards
      - compute                 # the torch device (truckvla/device.py)
      - profiles.${profile}.compute
      - embed
      - profiles.${profile}.embed
    outs:
      - data/cache/shard-${item.shard}:   # the readers (deps: data/cache) read every shard's
          persist: true

  base:
    cmd: python -m stages.base
    deps:
      - stages/__init__.py
      - stages/base.py
      - stages/lib/__init__.py
      - stages/lib/base.py
      - stages/lib/catalog.py
      - stages/lib/common.py
      - stages/lib/mlflow_scores.py
      - stages/lib/paths.py
      - stages/lib/runs.py
      - stages/lib/tracking.py
      - stages/lib/windows.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/cache.py
      - truckvla/config.py
      - truckvla/contexts.py
      - truckvla/datasets.py
      - truckvla/device.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/loop.py
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/seeds.py
      - truckvla/timebase.py
      - truckvla/training.py
      - data/windows            # windows.parquet; the images too when the backbone runs online
      - data/splits
      - data/cache
    params:
      - profile
      - compute
      - profiles.${profile}.compute
      - expert
      - profiles.${profile}.expert
      - base
      - profiles.${profile}.base
    outs:
      - data/models/base

  sft:
    cmd: python -m stages.sft
    deps:
      - stages/__init__.py
      - stages/lib/__init__.py
      - stages/lib/catalog.py
      - stages/lib/common.py
      - stages/lib/mlflow_scores.py
      - stages/lib/paths.py
      - stages/lib/runs.py
      - stages/lib/sft.py
      - stages/lib/tracking.py
      - stages/lib/windows.py
      - stages/sft.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/cache.py
      - truckvla/config.py
      - truckvla/contexts.py
      - truckvla/datasets.py
      - truckvla/device.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/loop.py
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/seeds.py
      - truckvla/timebase.py
      - truckvla/training.py
      - data/windows
      - data/splits
      - data/cache
      - data/models/base
    params:
      - profile
      - compute
      - profiles.${profile}.compute
      - expert
      - profiles.${profile}.expert
      - sft
      - profiles.${profile}.sft
    outs:
      - data/models/sft-targeted
      - data/models/sft-general
      - data/models/sft-general-targeted
      - data/models/sft-targeted-history-only

  fvs:
    cmd: python -m stages.fvs
    deps:
      - stages/__init__.py
      - stages/fvs.py
      - stages/lib/__init__.py
      - stages/lib/catalog.py
      - stages/lib/common.py
      - stages/lib/fvs.py
      - stages/lib/mlflow_scores.py
      - stages/lib/paths.py
      - stages/lib/runs.py
      - stages/lib/tracking.py
      - stages/lib/windows.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/cache.py
      - truckvla/config.py
      - truckvla/contexts.py
      - truckvla/datasets.py
      - truckvla/device.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/loop.py
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/seeds.py
      - truckvla/steer_training.py
      - truckvla/steering.py
      - truckvla/timebase.py
      - truckvla/training.py
      - data/windows
      - data/splits
      - data/cache
      - data/models/sft-targeted
    params:
      - profile
      - compute
      - profiles.${profile}.compute
      - expert
      - profiles.${profile}.expert
      - fvs
      - profiles.${profile}.fvs
    outs:
      - data/models/far-mlp
      - data/models/far-transformer
      - data/models/fvs-mlp
      - data/models/fvs-transformer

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
      - stages/__init__.py
      - stages/lib/__init__.py
      - stages/lib/catalog.py
      - stages/lib/common.py
      - stages/lib/mlflow_scores.py
      - stages/lib/paths.py
      - stages/lib/runs.py
      - stages/lib/sweep.py
      - stages/lib/sweep_member.py
      - stages/lib/tracking.py
      - stages/lib/windows.py
      - stages/sweep.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/baselines.py
      - truckvla/cache.py
      - truckvla/config.py
      - truckvla/contexts.py
      - truckvla/datasets.py
      - truckvla/device.py
      - truckvla/evaluation.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/loop.py
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/seeds.py
      - truckvla/steering.py
      - truckvla/timebase.py
      - truckvla/training.py
      - data/windows
      - data/splits
      - data/cache
      - data/models/base
    params:
      - profile
      - compute
      - profiles.${profile}.compute
      - split
      - profiles.${profile}.split
      - expert
      - profiles.${profile}.expert
      - sft
      - profiles.${profile}.sft
      - eval
      - profiles.${profile}.eval
    outs:
      - data/sweep/${item.source}-${item.budget}-${item.draw}

  eval:
    cmd: python -m stages.eval
    deps:
      - stages/__init__.py
      - stages/eval.py
      - stages/lib/__init__.py
      - stages/lib/catalog.py
      - stages/lib/common.py
      - stages/lib/eval.py
      - stages/lib/methods.py
      - stages/lib/mlflow_scores.py
      - stages/lib/paths.py
      - stages/lib/pool.py
      - stages/lib/runs.py
      - stages/lib/tracking.py
      - stages/lib/windows.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/baselines.py
      - truckvla/cache.py
      - truckvla/config.py
      - truckvla/contexts.py
      - truckvla/datasets.py
      - truckvla/device.py
      - truckvla/evaluation.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/logs/__init__.py
      - truckvla/logs/topics.py
      - truckvla/loop.py
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/seeds.py
      - truckvla/steering.py
      - truckvla/timebase.py
      - truckvla/training.py
      - data/windows
      - data/splits
      - data/cache
      - data/models/base
      - data/models/sft-targeted
      - data/models/sft-general
      - data/models/sft-general-targeted
      - data/models/sft-targeted-history-only
      - data/models/far-mlp
      - data/models/far-transformer
      - data/models/fvs-mlp
      - data/models/fvs-transformer
    params:
      - profile
      - compute
      - profiles.${profile}.compute
      - expert.sample_steps     # compared with each model's own, never applied
      - profiles.${profile}.expert
      - fvs.alpha               # likewise
      - profiles.${profile}.fvs
      - eval
      - profiles.${profile}.eval
    outs:
      - data/eval/per_window.parquet
      - data/eval/per_scenario.parquet
      - data/eval/trajectories.safetensors
    metrics:
      - data/eval/metrics.json

  score:                   # Truck-PDMS of every evaluated rollout in its logged test scene (docs/truck_pdms.md)
    cmd: python -m stages.score
    deps:
      - stages/__init__.py
      - stages/lib/__init__.py
      - stages/lib/catalog.py
      - stages/lib/common.py
      - stages/lib/paths.py
      - stages/lib/score.py
      - stages/lib/score_figure.py
      - stages/lib/topics.py
      - stages/score.py
      - truckvla/__init__.py
      - truckvla/config.py
      - truckvla/logs
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/scoring
      - truckvla/timebase.py
      - truckvla/world
      - data/windows/windows.parquet
      - data/eval
      - ${ingest.sources.test}    # the test logs: their scenes
    params:
      - profile
      - ingest.topics           # how the logs are read, as ingest reads them
      - ingest.scenario_table
      - profiles.${profile}.ingest
      - score
      - profiles.${profile}.score
    outs:
      - data/score/per_window.parquet
      - data/score/footprints.png
      - data/score/maps            # the world's Lanelet2 map of each synthetic test log (docs/truck_pdms.md)
    metrics:
      - data/score/metrics.json

  closed_loop:             # every method drives the test scenarios in the world, the traffic reacting (docs/closed_loop.md)
    cmd: python -m stages.closed_loop
    deps:
      - stages/__init__.py
      - stages/closed_loop.py
      - stages/lib/__init__.py
      - stages/lib/catalog.py
      - stages/lib/closed_loop.py
      - stages/lib/common.py
      - stages/lib/methods.py
      - stages/lib/mlflow_scores.py
      - stages/lib/paths.py
      - stages/lib/pool.py
      - stages/lib/runs.py
      - stages/lib/topics.py
      - stages/lib/tracking.py
      - stages/lib/windows.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/baselines.py
      - truckvla/cache.py
      - truckvla/closed_loop.py
      - truckvla/config.py
      - truckvla/contexts.py
      - truckvla/datasets.py
      - truckvla/device.py
      - truckvla/egodriver.py
      - truckvla/evaluation.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/logs
      - truckvla/loop.py
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/reference_planner.py
      - truckvla/scoring
      - truckvla/seeds.py
      - truckvla/steering.py
      - truckvla/timebase.py
      - truckvla/training.py
      - truckvla/world
      - data/models/base
      - data/models/sft-targeted
      - data/models/sft-general
      - data/models/sft-general-targeted
      - data/models/sft-targeted-history-only
      - data/models/far-mlp
      - data/models/far-transformer
      - data/models/fvs-mlp
      - data/models/fvs-transformer
      - ${ingest.sources.test}    # the test logs: their scenarios' specs, scenes and camera rig
    params:
      - profile
      - ingest.topics           # how the logs are read, as ingest reads them
      - ingest.scenario_table
      - ingest.window           # the windows are cut as ingest cuts them
      - profiles.${profile}.ingest
      - synth.image_width       # the rig the test logs were rendered with
      - synth.image_height
      - synth.jpeg_quality
      - profiles.${profile}.synth
      - embed                   # the frozen backbone, run online
      - profiles.${profile}.embed
      - eval.seeds              # the noise seeds are the first closed_loop.seeds of these
      - profiles.${profile}.eval
      - score                   # the tracker and the Truck-PDMS limits
      - profiles.${profile}.score
      - closed_loop
      - profiles.${profile}.closed_loop
    outs:
      - data/closed_loop/per_scenario.parquet
      - data/closed_loop/drives
    metrics:
      - data/closed_loop/metrics.json

  report:
    cmd: python -m stages.report
    deps:
      - stages/__init__.py
      - stages/lib/__init__.py
      - stages/lib/catalog.py
      - stages/lib/common.py
      - stages/lib/paths.py
      - stages/lib/report.py
      - stages/lib/report_closed_loop.py
      - stages/lib/report_figures.py
      - stages/lib/report_score.py
      - stages/lib/score_figure.py
      - stages/lib/tracking.py
      - stages/report.py
      - truckvla/__init__.py
      - truckvla/actions.py
      - truckvla/backbones
      - truckvla/baselines.py
      - truckvla/config.py
      - truckvla/contexts.py
      - truckvla/datasets.py
      - truckvla/device.py
      - truckvla/evaluation.py
      - truckvla/expert.py
      - truckvla/flow.py
      - truckvla/logs
      - truckvla/metrics.py
      - truckvla/numerics.py
      - truckvla/scoring
      - truckvla/seeds.py
      - truckvla/steering.py
      - truckvla/timebase.py
      - truckvla/world
      - data/eval
      - data/sweep
      - data/score
      - data/closed_loop      # metrics.json, per_scenario.parquet and the drives' MCAP logs (the figure)
      - data/windows
      - data/splits
    params:
      - profile
      - report
      - profiles.${profile}.report
    outs:
      - data/report
