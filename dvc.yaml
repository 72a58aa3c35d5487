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
