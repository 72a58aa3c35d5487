"""A study's trained model as an MLflow Model that drives: the pyfunc of truckvla/serving.py with the
policy directory of truckvla/policy.py, packed from the study's files:

  the expert         data/models/<model>/ (a steered model: its frozen expert, the catalog's `init`)
  the steering       data/models/<model>/ of an FVS or final-action residual model
  the backbone       data/cache/shard-*/active.json's id, the `embed` params that rebuild it, and the pip
                     packages that ship its weights (checked: the rebuilt backbone has that id)
  the settings       the model's own inference settings (its config.json), as eval samples it

with truckvla's code (code_paths: the model loads where truckvla is not installed), a signature and an
input example (the first test window). pipeline/registry.py logs it on the model's run as `policy`.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
from importlib.metadata import version
from pathlib import Path

import pyarrow.parquet as pq

import truckvla
from stages.lib import paths
from stages.lib.catalog import model
from stages.lib.windows import image_store, read_image_store
from truckvla.backbones import build_backbone
from truckvla.cache import read_active
from truckvla.config import EmbedConfig, load_params
from truckvla.expert import CONFIG_FILE, WEIGHTS_FILE
from truckvla.policy import KINDS, POLICY_FILE
from truckvla.serving import ARTIFACT, HISTORY, IMAGE_COLUMNS

ARTIFACT_PATH = "policy"  # where the MLflow Model lies in its run's artifacts
# What truckvla.serving imports, pinned to this environment's versions (the backbone's own are added).
REQUIREMENTS = ("mlflow", "torch", "numpy", "pandas", "pyarrow", "pyyaml", "safetensors", "scipy",
                "opencv-python-headless")


def _copy_checkpoint(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True)
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        shutil.copy(src / name, dst / name)


def write_policy(root: str | Path, name: str, out: str | Path) -> Path:
    """The policy directory of catalog model `name` of the study in `root`, written to `out`."""
    root, out, m = Path(root), Path(out), model(name)
    if m.kind not in KINDS:
        raise ValueError(f"{name} is not a trained policy (a {m.kind} model; policies are {KINDS})")
    own = root / m.directory
    if not (own / WEIGHTS_FILE).is_file():
        raise FileNotFoundError(f"{own / WEIGHTS_FILE} not found: run {m.hint}")
    config = json.loads((own / CONFIG_FILE).read_text())
    active = read_active(root / paths.CACHE)
    embed = (EmbedConfig(**active["build"]) if active.get("online")
             else load_params(root / "params.yaml").embed)
    backbone = build_backbone(embed)
    if not backbone.backbone_id == active["backbone_id"] == config["backbone"]:
        raise ValueError(f"{name} was trained on backbone {config['backbone']}, the cache is "
                         f"{active['backbone_id']} and params.yaml's embed builds {backbone.backbone_id}: "
                         "re-run the study (dvc repro)")
    expert = m if m.kind == "expert" else model(m.init)
    _copy_checkpoint(root / expert.directory, out / "expert")
    if m.kind != "expert":
        _copy_checkpoint(own, out / "steering")
    spec = {"model": name, "kind": m.kind, "blind": m.blind,
            "backbone": {"id": backbone.backbone_id, "build": dataclasses.asdict(embed),
                         "packages": [f"{d}=={version(d)}" for d in backbone.packages]},
            "inference": config["inference"]}
    (out / POLICY_FILE).write_text(json.dumps(spec, indent=2) + "\n")
    return out


def window_request(root: str | Path, window_ids: list[str], **columns):
    """A request frame (truckvla.serving's input) of windows of the study's data/windows, with
    optional columns (noise_seed, noise_index, candidates: a value for every row, or one per row)."""
    import pandas as pd

    windows = Path(root) / paths.WINDOWS_DIR
    table = pq.read_table(windows / "windows.parquet",
                          columns=["window_id", "corpus", "history", "image_ids"])
    rows = {r["window_id"]: r for r in table.to_pylist()}
    stores, out = {}, []
    for w in window_ids:
        if w not in rows:
            raise KeyError(f"window {w!r} is not in {windows / 'windows.parquet'}")
        row = rows[w]
        if row["corpus"] not in stores:
            stores[row["corpus"]] = read_image_store(image_store(windows, row["corpus"]))
        images = [stores[row["corpus"]][i] for i in row["image_ids"]]
        poses = [list(map(float, row["history"][i : i + 3])) for i in range(0, len(row["history"]), 3)]
        out.append({**dict(zip(IMAGE_COLUMNS, images, strict=True)), HISTORY: poses})
    return pd.DataFrame(out).assign(**columns)


def first_test_window(root: str | Path) -> str:
    table = pq.read_table(Path(root) / paths.WINDOWS, columns=["window_id", "corpus"])
    return min(w for w, c in zip(*(table.column(n).to_pylist() for n in ("window_id", "corpus")), strict=True)
               if c == "test")


def save_policy_model(root: str | Path, name: str, path: str | Path) -> Path:
    """The MLflow Model of catalog model `name` saved at `path` (which must not exist)."""
    import mlflow.pyfunc

    from truckvla.serving import PolicyModel, signature

    with tempfile.TemporaryDirectory() as tmp:
        policy = write_policy(root, name, Path(tmp) / ARTIFACT)
        packages = json.loads((policy / POLICY_FILE).read_text())["backbone"]["packages"]
        mlflow.pyfunc.save_model(
            str(path), python_model=PolicyModel(), artifacts={ARTIFACT: str(policy)},
            code_paths=[str(Path(truckvla.__file__).parent)], signature=signature(),
            input_example=window_request(root, [first_test_window(root)]),
            pip_requirements=[*(f"{d}=={version(d)}" for d in REQUIREMENTS), *packages],
            metadata={"truckvla.model": name})
    return Path(path)


def log_policy_model(client, run_id: str, root: str | Path, name: str) -> str:
    """Log the MLflow Model of `name` on run `run_id` (artifact `policy`); returns its artifact URI."""
    with tempfile.TemporaryDirectory() as tmp:
        path = save_policy_model(root, name, Path(tmp) / ARTIFACT_PATH)
        client.log_artifacts(run_id, str(path), ARTIFACT_PATH)
    return f"{client.get_run(run_id).info.artifact_uri}/{ARTIFACT_PATH}"
