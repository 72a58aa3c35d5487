"""The embed stage and the context cache on real windows (synthetic MCAP logs -> ingest -> embed):
contexts are computed once, read back without the backbone, incrementally extended, and bad inputs
are skipped with their reason."""

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import yaml
from safetensors import safe_open

from stages.embed import main as stage_main
from stages.lib.common import StageError, run
from stages.lib.embed import embed
from stages.lib.ingest import IMAGE_SCHEMA, ingest_file
from stages.lib.windows import WindowSource
from truckvla.backbones import (
    BACKBONES,
    FrozenBackbone,
    TokenSpan,
    build_backbone,
    forward_calls,
    history_tokens,
)
from truckvla.cache import (
    ContextCache,
    OnlineContext,
    active_cache,
    active_cache_dirs,
    read_active,
    read_index,
)
from truckvla.config import EmbedConfig, load_params
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
CFG = EmbedConfig(backbone="efficientnet_lite0", grid=2, dim=128, seed=0, input_height=96, input_width=128,
                  batch_windows=2, shard_windows=4, workers=1)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # the stage encodes on one thread per process


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    """data/windows of two real 10 s logs (3 windows each), as the ingest stage writes it."""
    root = tmp_path_factory.mktemp("ingested")
    ingest_cfg = load_params(REPO / "params.yaml").ingest
    rows, images = [], {}
    for corpus, vehicle, family in (("car", "car", "general"), ("targeted", "truck", "accident")):
        (spec,) = scenario_specs(corpus, {family: 1}, vehicle, 10.0, base_seed=21)
        drive = simulate(spec)
        path = root / f"{spec.scenario_id}.mcap"
        write_drive_mcap(drive, render_drive_jpeg(drive, CameraRig.for_vehicle(vehicle)), path,
                         pose_jitter_s=0.003, rng=np.random.default_rng(spec.seed))
        found, _, _ = ingest_file((str(path), corpus, ingest_cfg))
        assert len(found.rows) == 3 and not found.rejections
        rows += found.rows
        images[corpus] = found.images
    return rows, images


def write_windows(directory: Path, rows, images) -> Path:
    (directory / "images").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), directory / "windows.parquet")
    for corpus, store in images.items():
        ids = sorted(store)
        pq.write_table(pa.table({"image_id": ids, "jpeg": [store[i] for i in ids]}, schema=IMAGE_SCHEMA),
                       directory / "images" / f"{corpus}.parquet")
    return directory


@pytest.fixture
def windows(tmp_path, ingested):
    rows, images = ingested
    return write_windows(tmp_path / "windows", rows, {c: dict(s) for c, s in images.items()})


@pytest.fixture(scope="module")
def backbone():
    return build_backbone(CFG)


@pytest.fixture(scope="module")
def pooled(tmp_path_factory, ingested):
    """One run of the stage as `dvc repro embed` runs it: 2 worker processes, here 3 shards of 2 windows."""
    tmp = tmp_path_factory.mktemp("pooled")
    rows, images = ingested
    directory = write_windows(tmp / "windows", rows, images)
    calls = forward_calls()
    report = embed(dataclasses.replace(CFG, workers=2, shard_windows=2), directory, tmp / "cache")
    assert forward_calls() == calls  # the backbone ran in the workers only
    return directory, tmp / "cache", report


def report_of(root: Path) -> dict:
    (directory,) = active_cache_dirs(root)
    return json.loads((directory / "embed_report.json").read_text())


def test_after_embed_a_training_pass_and_a_second_embed_make_zero_backbone_calls(pooled, ingested, backbone):
    windows, root, first = pooled
    assert first["embedded"] == 6 and first["skipped"] == 0 and first["workers"] == 2
    assert first["backbone_calls"] == 3  # 2 windows per task, one encode call per task

    calls = forward_calls()
    cache = active_cache(root)
    ids = [r["window_id"] for r in ingested[0]]
    assert sorted(cache.window_ids) == sorted(ids) and all(w in cache for w in ids)
    rng = np.random.default_rng(0)
    for _epoch in range(3):  # an SFT-style pass: shuffled batches over every training window
        order = rng.permutation(len(ids))
        for start in range(0, len(ids), 4):
            batch = [ids[i] for i in order[start : start + 4]]
            z = cache.get(batch)
            assert z.shape == (len(batch), 80, 128) and z.dtype == torch.float32
    assert forward_calls() == calls

    second = embed(dataclasses.replace(CFG, shard_windows=2), windows, root, backbone=backbone)
    assert second["embedded"] == 0 and second["reused"] == 6 and second["backbone_calls"] == 0
    assert forward_calls() == calls and second["shards_written"] == 0


def test_the_cache_holds_exactly_the_one_thread_backbone_output_in_fp16(pooled, backbone):
    """Worker processes and the in-process path give the same bits: both encode on one thread."""
    windows, root, _ = pooled
    (directory,) = active_cache_dirs(root)
    assert directory == root / "shard-0" / backbone.backbone_id
    cache = ContextCache(directory)
    ids = sorted(cache.window_ids, reverse=True)  # any order: get() returns the order asked for
    images, history = WindowSource(windows).load(ids)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        direct = backbone.encode(images, history)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(cache.get(ids), direct.half().float())
    index = read_index(directory)  # fp16 shards that carry their window ids; index rows point into them
    shard, row, _ = index[ids[0]]
    with safe_open(str(directory / shard), framework="pt") as f:
        assert f.get_slice("z").get_dtype() == "F16"
        assert json.loads(f.metadata()["window_ids"])[row] == ids[0]
    assert len({s for s, _, _ in index.values()}) == 3

    online = OnlineContext(backbone, WindowSource(windows).load, ids)
    calls = forward_calls()
    assert torch.allclose(online.get(ids[:2]), cache.get(ids[:2]), atol=1e-2)
    assert forward_calls() == calls + 1 and ids[0] in online and online.n_tokens == cache.n_tokens


def test_new_windows_are_added_and_changed_inputs_recomputed(tmp_path, ingested, backbone):
    rows, images = ingested
    directory = tmp_path / "windows"
    root = tmp_path / "cache"
    write_windows(directory, rows[:4], images)
    assert embed(CFG, directory, root, backbone=backbone)["embedded"] == 4
    before = active_cache(root).get([rows[0]["window_id"]])

    changed = [dict(r) for r in rows]
    changed[1]["history"] = (np.asarray(changed[1]["history"]) * 0.5).tolist()  # same id, new inputs
    write_windows(directory, changed, images)
    report = embed(CFG, directory, root, backbone=backbone)
    assert report["embedded"] == 3 and report["reused"] == 3 and report["backbone_calls"] == 2
    cache = active_cache(root)
    assert len(cache) == 6 and torch.equal(cache.get([rows[0]["window_id"]]), before)
    assert report["index_windows"] == 6 and report["cached"] == 6


def test_a_changed_backbone_config_gets_a_new_id_and_becomes_active(tmp_path, windows, backbone):
    root = tmp_path / "cache"
    first = embed(CFG, windows, root, backbone=backbone)
    other = embed(dataclasses.replace(CFG, seed=1), windows, root)
    assert other["backbone_id"] != first["backbone_id"] and other["embedded"] == 6
    assert active_cache(root).backbone_id == other["backbone_id"]
    shard = root / "shard-0"
    assert {p.name for p in shard.iterdir() if p.is_dir()} == {first["backbone_id"], other["backbone_id"]}
    a = ContextCache(shard / first["backbone_id"])
    b = ContextCache(shard / other["backbone_id"])
    w = a.window_ids[:2]
    assert torch.equal(a.get(w)[:, 64:], b.get(w)[:, 64:])  # history tokens do not use the projection
    assert not torch.equal(a.get(w)[:, :64], b.get(w)[:, :64])


def test_missing_and_undecodable_images_are_skipped_with_their_reason(tmp_path, ingested, backbone):
    rows, images = ingested
    stores = {c: dict(s) for c, s in images.items()}
    missing_window, broken_window = rows[0], rows[4]
    missing_id = missing_window["image_ids"][5]
    del stores[missing_window["corpus"]][missing_id]
    stores[broken_window["corpus"]][broken_window["image_ids"][9]] = b"\xff\xd8\xff truncated jpeg"
    directory = write_windows(tmp_path / "windows", rows, stores)
    root = tmp_path / "cache"
    report = embed(CFG, directory, root, backbone=backbone)
    assert report["embedded"] == 4 and report["skipped"] == 2
    reasons = {s["window_id"]: s["reason"] for s in report["skips"]}
    reason = reasons[missing_window["window_id"]]
    assert missing_id in reason and "missing from" in reason
    assert "undecodable image 9 of 16" in reasons[broken_window["window_id"]]
    assert report == report_of(root)
    cache = active_cache(root)
    assert missing_window["window_id"] not in cache  # skipped, never zero-filled
    with pytest.raises(KeyError, match=missing_window["window_id"]):
        cache.get([rows[1]["window_id"], missing_window["window_id"]])


def test_nothing_embeddable_fails_the_stage_with_the_reason(tmp_path, ingested, backbone):
    rows, images = ingested
    stores = {c: {i: b"not an image" for i in s} for c, s in images.items()}
    directory = write_windows(tmp_path / "windows", rows, stores)
    with pytest.raises(StageError, match="nothing could be embedded: 6 windows, 6 skipped"):
        embed(CFG, directory, tmp_path / "cache", backbone=backbone)
    (report_dir,) = (tmp_path / "cache" / "shard-0").iterdir()
    report = json.loads((report_dir / "embed_report.json").read_text())
    assert all("undecodable" in s["reason"] for s in report["skips"])
    assert not (tmp_path / "cache" / "shard-0" / "active.json").exists()


def test_the_reader_stays_within_its_memory_bound(pooled):
    _, root, _ = pooled  # 3 shards of 2 windows, 40 KB each
    full = active_cache(root)
    ids = full.window_ids
    expected = full.get(ids)
    assert full.resident_bytes == 3 * 2 * 80 * 128 * 2
    one_shard = active_cache(root, max_resident_mb=50e3 / 2**20)
    for w in ids * 2:
        assert torch.equal(one_shard.get([w]), expected[ids.index(w)][None])
        assert one_shard.resident_bytes <= 50e3
    rows_only = active_cache(root, max_resident_mb=0)  # shards bigger than the bound
    assert torch.equal(rows_only.get(ids[::-1]), expected.flip(0)) and rows_only.resident_bytes == 0
    clone = pickle.loads(pickle.dumps(full))  # e.g. a DataLoader worker: reopens its own handles
    assert torch.equal(clone.get(ids), expected)


def test_missing_cache_and_missing_windows_name_the_stage_to_run(tmp_path, monkeypatch, capsys):
    with pytest.raises(FileNotFoundError, match=r"run the embed stage \(dvc repro embed\)"):
        ContextCache(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match=r"dvc repro embed"):
        active_cache(tmp_path)
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["profile"] = "smoke"
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    monkeypatch.chdir(tmp_path)  # what `python -m stages.embed 0` does in a checkout without data/windows
    n = len(params["shards"])
    monkeypatch.setattr("sys.argv", ["stages/embed.py", str(n)])
    with pytest.raises(SystemExit):
        run(stage_main)
    assert f"a shard of params.yaml's shards 0..{n - 1} (got {n})" in capsys.readouterr().err
    monkeypatch.setattr("sys.argv", ["stages/embed.py", "0"])
    with pytest.raises(SystemExit) as exit_info:
        run(stage_main)
    assert exit_info.value.code == 1
    assert ("error: data/windows/windows.parquet not found: run the ingest stage first (dvc repro ingest)"
            in capsys.readouterr().err)


class HistoryOnly(FrozenBackbone):
    """A stand-in for a backbone too big to cache: marked online, encodes only the history."""

    name, online, n_tokens, dim, input_size = "history_only", True, 16, 64, (96, 128)

    def config(self):
        return {"name": self.name}

    def layout(self):
        return [TokenSpan("history", 0, 16, "history tokens")]

    def _encode(self, images, history):
        return history_tokens(history, self.dim)


def test_an_online_backbone_is_not_cached_and_runs_through_online_context(tmp_path, windows, monkeypatch):
    monkeypatch.setitem(BACKBONES, "history_only", lambda cfg: HistoryOnly())
    cfg = dataclasses.replace(CFG, backbone="history_only")
    calls = forward_calls()
    report = embed(cfg, windows, tmp_path / "cache")
    assert report == {"backbone_id": HistoryOnly().backbone_id, "online": True} and forward_calls() == calls
    active = json.loads((tmp_path / "cache" / "shard-0" / "active.json").read_text())
    assert active["online"] and active["directory"] is None and active["build"]["backbone"] == "history_only"
    assert read_active(tmp_path / "cache")["directories"] == []
    with pytest.raises(FileNotFoundError, match="is online and has no cache"):
        active_cache(tmp_path / "cache")
    source = WindowSource(windows, HistoryOnly.input_size)
    online = OnlineContext(HistoryOnly(), source.load, source.rows)
    z = online.get(list(source.rows)[:3])
    assert z.shape == (3, 16, 64) and forward_calls() == calls + 1


def test_the_dvc_stage_tracks_the_backbone_and_persists_each_shards_cache():
    stage = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]["embed"]
    assert stage["matrix"] == {"shard": "${shards}"}
    assert stage["cmd"] == "python -m stages.embed ${item.shard}"
    deps = set(stage["deps"])
    assert {"data/windows", "truckvla/backbones", "stages/embed.py", "truckvla/cache.py"} <= deps
    assert {"embed", "profile", "profiles.${profile}.embed", "shards"} <= set(stage["params"])
    assert stage["outs"] == [{"data/cache/shard-${item.shard}": {"persist": True}}]


def test_shards_hold_their_own_windows_and_the_reader_follows_shard_0s_count(tmp_path, windows, backbone):
    """The two scenarios here are in shard 1 of 2, and in shards 1 and 2 of 3 (crc32 of the id)."""
    one = tmp_path / "one"
    embed(CFG, windows, one, backbone=backbone)
    ids = active_cache(one).window_ids
    expected = active_cache(one).get(ids)

    root = tmp_path / "cache"
    three = [embed(CFG, windows, root, backbone=backbone, shard=k, shards=3) for k in range(3)]
    assert [r["windows"] for r in three] == [0, 3, 3] and three[0]["cached"] == 0  # an empty shard is fine
    union = active_cache(root)
    assert union.window_ids == ids and torch.equal(union.get(ids), expected)
    assert len(union.directories) == 3 and read_active(root)["shards"] == 3

    two = [embed(CFG, windows, root, backbone=backbone, shard=k, shards=2) for k in range(2)]
    assert (two[1]["windows"], two[1]["reused"], two[1]["embedded"]) == (6, 3, 3)
    assert torch.equal(active_cache(root).get(ids), expected)  # shard-2 is left over, and ignored
    assert len(active_cache(root).directories) == 2

    embed(CFG, windows, root, backbone=backbone, shard=0, shards=3)
    with pytest.raises(FileNotFoundError, match="different embed runs"):  # shard 1 still says 2 shards
        active_cache(root)
    again = [embed(CFG, windows, root, backbone=backbone, shard=k, shards=3) for k in (1, 2)]
    assert again[0]["moved_to_other_shards"] == 3 and again[0]["cached"] == 3  # its car windows left it
    assert (again[1]["reused"], again[1]["embedded"]) == (3, 0)  # shard-2 persisted them
    assert torch.equal(active_cache(root).get(ids), expected)
