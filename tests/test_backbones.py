"""The frozen backbone: real pretrained weights, frozen, deterministic, and the documented token layout."""

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from truckvla.actions import estimate_v0
from truckvla.backbones import (
    BACKBONES,
    N_HISTORY,
    N_IMAGES,
    ImageError,
    base,
    build_backbone,
    decode_image,
    forward_calls,
    history_features,
    history_tokens,
)
from truckvla.backbones.base import HISTORY_SCALES
from truckvla.backbones.efficientnet_lite import (
    FEATURE_SCALE,
    MEAN,
    STD,
    EfficientNetLite0,
    Lite0Features,
    OpenVINOFeatures,
    load_lite0,
    orthogonal_projection,
    weights_digest,
    weights_path,
)
from truckvla.config import EmbedConfig, ParamsError, params_from_dict
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate
from truckvla.world.types import CAMERAS

REPO = Path(__file__).resolve().parents[1]
CFG = EmbedConfig(backbone="efficientnet_lite0", grid=2, dim=128, seed=0, input_height=96, input_width=128,
                  batch_windows=4, shard_windows=8, workers=1)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # the stage encodes on one thread per process


@pytest.fixture(scope="module")
def backbone():
    return build_backbone(CFG)


@pytest.fixture(scope="module")
def drive_images():
    """Real rendered frames of the synthetic world: [3 windows, 16, 96, 128, 3] RGB + straight histories."""
    (spec,) = scenario_specs("targeted", {"construction": 1}, "truck", 4.0, base_seed=5)
    drive = simulate(spec)
    jpegs = render_drive_jpeg(drive, CameraRig.for_vehicle("truck"))
    frames = [[decode_image(jpegs[c][i], (96, 128)) for i in range(10, 22)] for c in CAMERAS]
    windows = np.stack([np.stack([frames[c][w * 4 + f] for c in range(4) for f in range(4)])
                        for w in range(3)])
    t = np.arange(N_HISTORY) * 0.1 - 1.5
    zero = np.zeros_like(t)
    history = np.stack([np.stack([v * t, zero, zero], -1) for v in (10.0, 20.0, 25.0)])
    return windows, history.astype(np.float32), jpegs


def test_the_default_loads_the_packaged_imagenet_weights_frozen(backbone):
    assert isinstance(backbone, EfficientNetLite0) and not backbone.online
    assert set(BACKBONES) >= {"efficientnet_lite0"}
    net = load_lite0((96, 128))  # strict load: every tensor of the packaged file, no download
    assert net._fc.weight.shape == (1000, 1280)  # the ImageNet classifier came with the weights
    assert isinstance(backbone.features, OpenVINOFeatures)  # embed.runtime's default on a CPU
    network = backbone.features.net
    assert isinstance(network, Lite0Features)
    assert list(network.parameters()) == []  # folded weights are buffers, nothing trainable
    assert all(not b.requires_grad for b in network.buffers())
    assert not network.training
    assert len(weights_digest()) == 16


def test_bn_folding_reproduces_the_package_network(backbone, drive_images):
    windows, _, _ = drive_images
    x = (torch.from_numpy(windows[0, ::4]).float() - MEAN) / STD  # one frame of each camera
    x = x.permute(0, 3, 1, 2)
    with torch.inference_mode():
        reference = load_lite0((96, 128)).extract_features(x.contiguous())
        folded = backbone.features(x)
    assert folded.shape == (4, 1280, 3, 4)
    assert torch.allclose(folded, reference, atol=2e-4), (folded - reference).abs().max()


def test_the_openvino_runtime_computes_the_torch_features(backbone, drive_images):
    """The runtime is how, not what: same id, and on one thread (the stage's) the same tokens bit for bit
    on this project's machines; the tolerance is for CPUs whose kernels round differently."""
    windows, history, _ = drive_images
    on_torch = EfficientNetLite0(**_kwargs(runtime="torch"))
    assert isinstance(on_torch.features, Lite0Features)
    assert on_torch.backbone_id == backbone.backbone_id
    expected = on_torch.encode(windows, history)
    got = backbone.encode(windows, history)
    assert torch.allclose(got, expected, rtol=0, atol=1e-5), (got - expected).abs().max()
    assert (got.half() == expected.half()).float().mean() > 0.999  # what the fp16 cache keeps
    with pytest.raises(ValueError, match="runtime must be one of"):
        EfficientNetLite0(**_kwargs(runtime="onnx"))


def test_without_the_openvino_package_the_backbone_runs_in_torch_and_says_so(drive_images, monkeypatch):
    """openvino is an optional extra: where it is missing, embed.runtime: openvino falls back to torch
    (the same tokens) with a warning naming the extra, instead of failing the stage."""
    import importlib.util

    windows, history, _ = drive_images
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "openvino" else
                        find_spec(name, *a))
    fallback = EfficientNetLite0(**_kwargs(runtime="openvino"))
    with pytest.warns(RuntimeWarning, match=r"truckvla\[openvino\]"):
        assert isinstance(fallback.features, Lite0Features)
    expected = EfficientNetLite0(**_kwargs(runtime="torch")).encode(windows, history)
    assert torch.equal(fallback.encode(windows, history), expected)


def test_the_tf_lite_normalization_matches_the_weights_better_than_imagenet(drive_images):
    """The stem BatchNorm's running statistics say which input scaling the weights were trained with."""
    windows, _, _ = drive_images
    net = load_lite0((96, 128))
    rgb = torch.from_numpy(windows.reshape(-1, 96, 128, 3)).float().permute(0, 3, 1, 2)
    bn = net._bn0
    live = bn.running_var > 1e-4

    def mismatch(mean, std):
        with torch.no_grad():
            y = net._conv_stem((rgb - torch.tensor(mean)[:, None, None]) / torch.tensor(std)[:, None, None])
        z = (y.mean((0, 2, 3)) - bn.running_mean) / bn.running_var.sqrt()
        return z[live].abs().mean().item()

    tf_lite = mismatch([MEAN] * 3, [STD] * 3)
    imagenet = mismatch([123.7, 116.3, 103.5], [58.4, 57.1, 57.4])
    assert tf_lite < 0.6 * imagenet


def test_tokens_have_the_documented_layout(backbone, drive_images):
    windows, history, _ = drive_images
    z = backbone.encode(windows, history)
    assert z.shape == (3, 80, 128) and z.dtype == torch.float32
    assert backbone.n_tokens == 80 and backbone.dim == 128
    spans = backbone.layout()
    assert [(s.name, s.start, s.stop) for s in spans] == [("image", 0, 64), ("history", 64, 80)]
    # History tokens: the first 4 channels are the raw (x, y, yaw, speed) over their fixed scales.
    raw = z[:, 64:, :4] * torch.tensor(HISTORY_SCALES)
    assert torch.allclose(raw[..., :3], torch.from_numpy(history), atol=1e-5)
    v0 = estimate_v0(torch.from_numpy(history).double()).float()
    assert torch.allclose(raw[:, -1, 3], v0, atol=1e-4)
    assert torch.allclose(raw[..., 3], torch.tensor([10.0, 20.0, 25.0])[:, None].expand(3, 16), atol=1e-3)
    # Windows with different images get different image tokens.
    assert (z[0, :64] - z[1, :64]).abs().max() > 0.1


def test_camera_frame_and_cell_embeddings_are_fixed_and_distinct(backbone, drive_images):
    windows, history, _ = drive_images
    same = np.repeat(windows[0, 5:6], N_IMAGES, axis=0)[None]  # one image in all 16 slots
    z = backbone.encode(same, history[:1])[0, :64]
    content = z - backbone.positions
    # Identical images -> identical features in the same cell; tokens differ only by the fixed embedding.
    per_image = content.reshape(16, 4, 128)
    assert torch.allclose(per_image, per_image[:1].expand_as(per_image), atol=1e-5)
    assert len({tuple(p.round(decimals=4).tolist()) for p in backbone.positions}) == 64
    assert torch.equal(backbone.positions, EfficientNetLite0(**_kwargs()).positions)


def _kwargs(**over):
    return {"grid": 2, "dim": 128, "seed": 0, "input_size": (96, 128)} | over


def test_encoding_is_bit_identical_twice_and_alone_or_in_a_batch(backbone, drive_images):
    windows, history, _ = drive_images
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        batch = backbone.encode(windows, history)
        again = backbone.encode(windows, history)
        alone = torch.cat([backbone.encode(windows[i : i + 1], history[i : i + 1]) for i in range(3)])
        other = EfficientNetLite0(**_kwargs()).encode(windows[1:2], history[1:2])
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(batch, again)
    assert torch.equal(batch, alone)
    assert torch.equal(batch[1:2], other)


def test_the_backbone_id_is_name_plus_config_hash(backbone):
    assert backbone.backbone_id.startswith("efficientnet_lite0-")
    assert EfficientNetLite0(**_kwargs()).backbone_id == backbone.backbone_id
    ids = {EfficientNetLite0(**_kwargs(**o)).backbone_id for o in ({"seed": 1}, {"grid": 1}, {"dim": 64})}
    assert len(ids) == 3 and backbone.backbone_id not in ids
    assert EfficientNetLite0(**_kwargs(grid=1)).n_tokens == 32
    d = backbone.describe()
    assert d["backbone_id"] == backbone.backbone_id and d["config"]["weights_sha256"] == weights_digest()
    assert weights_digest().startswith(weights_path().stem.rsplit("-", 1)[1])  # the file's own sha256 tag


def test_a_change_to_the_history_map_or_v0_estimate_changes_the_id(backbone, monkeypatch):
    before = backbone.backbone_id
    monkeypatch.setattr(base, "estimate_v0", lambda h: torch.zeros(h.shape[:-2], dtype=h.dtype))
    base.history_map_digest.cache_clear()
    try:
        assert EfficientNetLite0(**_kwargs()).backbone_id != before
    finally:
        monkeypatch.undo()
        base.history_map_digest.cache_clear()
    assert EfficientNetLite0(**_kwargs()).backbone_id == before


def test_the_projection_is_orthonormal_and_seeded(backbone):
    p = backbone.projection.double() / FEATURE_SCALE
    assert torch.allclose(p.T @ p, torch.eye(128, dtype=torch.float64), atol=1e-5)
    assert torch.equal(orthogonal_projection(1280, 128, 0), orthogonal_projection(1280, 128, 0))
    assert not torch.equal(orthogonal_projection(1280, 128, 3), orthogonal_projection(1280, 128, 0))


def test_history_speed_and_token_map():
    t = np.arange(16) * 0.1 - 1.5
    yaw = 0.3
    h = torch.tensor(np.stack([12 * t * np.cos(yaw), 12 * t * np.sin(yaw), np.full(16, yaw)], -1))[None]
    f = history_features(h)
    assert torch.allclose(f[0, :, 3], torch.full((16,), 12.0, dtype=torch.float32), atol=1e-3)
    tokens = history_tokens(h, 96)
    assert tokens.shape == (1, 16, 96)
    assert not torch.equal(tokens[0, 0, 4:24], tokens[0, 1, 4:24])  # time-step sinusoid differs per pose
    with pytest.raises(ValueError, match="multiple of 32"):
        history_tokens(h, 100)


def test_decode_image_converts_bgr_to_rgb_and_resizes():
    bgr = np.zeros((48, 64, 3), np.uint8)
    bgr[..., 0] = 255  # pure blue in OpenCV's BGR order
    ok, png = cv2.imencode(".png", bgr)
    rgb = decode_image(png.tobytes(), (96, 128))
    assert rgb.shape == (96, 128, 3) and (rgb[..., 2] == 255).all() and (rgb[..., :2] == 0).all()
    with pytest.raises(ImageError, match="not a decodable image"):
        decode_image(b"\xff\xd8\xff not a jpeg", (96, 128))
    with pytest.raises(ImageError, match="empty"):
        decode_image(b"", (96, 128))


def test_bad_inputs_are_refused_and_not_counted(backbone, drive_images):
    windows, history, _ = drive_images
    before = forward_calls()
    with pytest.raises(ValueError, match="uint8"):
        backbone.encode(windows.astype(np.float32), history)
    with pytest.raises(ValueError, match=r"history must be \[3, 16, 3\]"):
        backbone.encode(windows, history[:, :8])
    bad = history.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        backbone.encode(windows, bad)
    assert forward_calls() == before
    with pytest.raises(ValueError, match="unknown backbone 'vit'"):
        build_backbone(EmbedConfig(**{**CFG.__dict__, "backbone": "vit"}))


@pytest.mark.parametrize(("key", "value", "message"), [
    ("dim", 100, "embed.dim: must be a multiple of 32 and >= 64, got 100"),
    ("grid", 5, "embed.grid: must be in 1..4"),
    ("shard_windows", 0, "embed.shard_windows: must be > 0"),
    ("backbone", 3, "embed.backbone: expected str"),
    ("runtime", "onnx", "embed.runtime: must be openvino or torch, got 'onnx'"),
])
def test_bad_embed_params_are_refused_with_their_key(key, value, message):
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    assert params_from_dict(raw, profile="default").embed.backbone == "efficientnet_lite0"
    raw["embed"][key] = value
    with pytest.raises(ParamsError, match=re.escape(message)):
        params_from_dict(raw, profile="default")
