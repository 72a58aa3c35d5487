"""Where the study's data lives, relative to the repository root (dvc.yaml's outs name the same paths).
Stages run in the root; pipeline and bench code join these to the root they work on."""

from pathlib import Path

DATA = Path("data")
SYNTH = DATA / "raw/synth"  # the world's MCAP logs, data/raw/synth/<corpus>/shard-<k>
SYNTH_SHARDS = SYNTH / "shards"  # per synth shard: samples.json + report.json for synth_report
WINDOWS_DIR = DATA / "windows"  # ingest: windows.parquet, the image store, ingest_report.json
WINDOWS = WINDOWS_DIR / "windows.parquet"
SPLITS = DATA / "splits"
MANIFEST = SPLITS / "manifest.json"
CACHE = DATA / "cache"  # the frozen backbone's context tokens, data/cache/shard-<k>
MODELS = DATA / "models"  # one directory per catalog model (stages.lib.catalog)
EVAL = DATA / "eval"
EVAL_METRICS = EVAL / "metrics.json"
SWEEP = DATA / "sweep"  # one directory per sweep member
SCORE = DATA / "score"
SCORE_METRICS = SCORE / "metrics.json"
SCORE_MAPS = SCORE / "maps"  # the world's Lanelet2 map of each synthetic test log's scenario
CLOSED_LOOP = DATA / "closed_loop"
REPORT = DATA / "report"
RETRAIN = DATA / "retrain"  # logs the retraining flow accepted (data/retrain.dvc)
STAGE_LOGS = DATA / "logs"  # the study flow's per-stage output
