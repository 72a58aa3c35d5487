"""The `compute` section: `auto` picks CUDA when torch sees a GPU, an unusable device is refused naming
`compute.device` and the fix, and the random draws of training and evaluation are made on the CPU, so
a GPU run sees the same noise as a CPU run of the same seeds. The stages' own use of the setting is
checked on the session's smoke study (tests/test_flows.py) and by the stage tests below."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest
import torch
import yaml

from truckvla import device as dev
from truckvla.config import ParamsError, params_from_dict
from truckvla.flow import sample_tau

REPO = Path(__file__).resolve().parents[1]


def test_cpu_is_the_cpu_and_auto_is_the_cpu_without_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert dev.torch_device("cpu") == torch.device("cpu")
    assert dev.torch_device("auto") == torch.device("cpu")
    described = dev.describe(dev.torch_device("auto"))
    assert described.startswith("cpu (") and described.endswith(
        f"torch kernels {torch.backends.cpu.get_cpu_capability()})")


def test_auto_picks_cuda_when_torch_sees_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert dev.torch_device("auto") == torch.device("cuda")
    assert dev.torch_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(dev.DeviceError, match=r"compute.device: 'cuda:2', but torch sees 2 CUDA device"):
        dev.torch_device("cuda:2")


def test_cuda_without_a_gpu_is_refused_naming_the_key_and_the_fix(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ParamsError, match=r"compute.device: 'cuda'.*no CUDA GPU; set compute.device to cpu"):
        dev.torch_device("cuda")


@pytest.mark.parametrize("spec", ["gpu", "cuda:x", "CPU", ""])
def test_a_malformed_device_is_refused_when_params_load(spec):
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["compute"]["device"] = spec
    with pytest.raises(ParamsError, match=r"compute.device: expected auto, cpu, cuda or cuda:N"):
        params_from_dict(raw)


def test_noise_is_drawn_on_the_cpu_and_moved_so_every_device_sees_the_same_numbers():
    """randn and sample_tau draw from a CPU generator whatever the target device is: the 'meta' device
    stands in for a GPU (same shape and dtype, on the target device), and the CPU result is the
    reference a GPU copy equals bit for bit."""
    cpu = dev.randn((3, 64, 2), torch.Generator().manual_seed(5))
    assert torch.equal(cpu, torch.randn(3, 64, 2, generator=torch.Generator().manual_seed(5)))
    moved = dev.randn((3, 64, 2), torch.Generator().manual_seed(5), "meta")
    assert moved.device.type == "meta" and moved.shape == cpu.shape and moved.dtype == cpu.dtype
    taus = sample_tau(8, torch.Generator().manual_seed(1))
    assert torch.equal(taus, sample_tau(8, torch.Generator().manual_seed(1), device="cpu"))
    assert sample_tau(8, torch.Generator().manual_seed(1), device="meta").device.type == "meta"


def test_autocast_is_only_ever_on_for_cuda():
    import contextlib

    assert isinstance(dev.autocast(torch.device("cpu"), True), contextlib.nullcontext)
    assert isinstance(dev.autocast(torch.device("cpu"), False), contextlib.nullcontext)


def test_every_stage_that_runs_a_model_reads_compute_device(smoke_workspace, tmp_path, monkeypatch):
    """On a machine without a GPU, `compute.device: cuda` stops each of them with the key named, before
    any output is touched (so each one reads the setting it is configured with)."""
    import stages.base
    import stages.embed
    import stages.eval
    import stages.fvs
    import stages.sft
    import stages.sweep

    root = smoke_workspace
    shutil.copytree(root / "data", tmp_path / "data")
    raw = yaml.safe_load((root / "params.yaml").read_text())
    raw["compute"]["device"] = "cuda"
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    before = sorted(p.relative_to(tmp_path) for p in (tmp_path / "data").rglob("*"))
    for stage, argv in ((stages.embed, ("0",)), (stages.base, ()), (stages.sft, ()), (stages.fvs, ()),
                        (stages.eval, ()), (stages.sweep, ("targeted", "2", "0"))):
        monkeypatch.setattr(sys, "argv", [stage.__name__, *argv])
        with pytest.raises(ParamsError, match=r"compute.device: 'cuda'.*set compute.device to cpu"):
            stage.main()
    assert sorted(p.relative_to(tmp_path) for p in (tmp_path / "data").rglob("*")) == before


def test_the_smoke_study_records_the_device_each_stage_ran_on(smoke_workspace):
    """`auto` on this machine: every stage that ran a model says which device it used."""
    import json

    from truckvla.cache import active_cache_dirs
    from truckvla.config import load_params

    root = smoke_workspace
    expected = dev.describe(dev.torch_device(load_params(root / "params.yaml").compute.device))

    def read(path):
        return json.loads(path.read_text())

    shards = active_cache_dirs(root / "data/cache")
    assert {read(d / "embed_report.json")["device"] for d in shards} == {expected} and len(shards) >= 2
    models = sorted((root / "data/models").glob("*/metrics.json"))
    assert len(models) >= 9 and {read(m)["device"] for m in models} == {expected}
    members = [read(m) for m in (root / "data/sweep").glob("*/metrics.json")]
    trained = [m for m in members if "skipped" not in m]
    split = load_params(root / "params.yaml").split
    assert len(trained) == len(split.sources) * len(split.budgets) * split.draws
    assert {m["device"] for m in trained} == {expected}
    assert read(root / "data/eval/metrics.json")["protocol"]["device"] == expected
