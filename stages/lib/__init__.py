"""What the stage entry modules share and do: each `stages/<name>.py` holds only its `main`; its work, and
the helpers several stages use (the model catalog, data paths, worker pools, runs, tracking), live here."""
