"""Orchestration over the DVC stages: the Prefect flows, the MLflow registry, serving and retraining."""

from truckvla import numerics

# before the flows import torch, numpy or OpenVINO; the processes they start inherit it (docs/perf.md)
numerics.apply()
