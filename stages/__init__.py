"""The study's DVC stages (one module per stage: `python -m stages.<name>`) and the helpers they share."""
