"""The study's DVC stages (one module per stage: `python -m stages.<name>`) and the helpers they share."""

from truckvla import numerics

# `python -m stages.<name>` imports this package first: the numeric environment (compute.reproducible:
# the AVX2 caps of torch, MKL, oneDNN, OpenVINO, numpy and OpenBLAS) is set before any of them loads
numerics.apply()
