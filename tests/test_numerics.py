"""truckvla.numerics: the AVX2 caps, who set them, and that the libraries obey them (issue 38)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from truckvla import numerics
from truckvla.config import ParamsError, load_params

REPO = Path(__file__).resolve().parents[1]
AVX512_FLAGS = "flags\t\t: fpu sse sse2 avx fma avx2 avx512f avx512bw\n"
AVX2_FLAGS = "processor\t: 0\nflags\t\t: fpu sse sse2 avx fma avx2\n"


def test_host_isa_reads_the_cpu_flags():
    assert numerics.host_isa(AVX512_FLAGS, "x86_64") == "avx512"
    assert numerics.host_isa(AVX2_FLAGS, "x86_64") == "avx2"
    assert numerics.host_isa("flags\t\t: fpu sse sse2 avx avx2\n", "x86_64") == "other"  # no FMA
    assert numerics.host_isa("flags\t\t: fpu sse sse2 avx\n", "x86_64") == "other"
    assert numerics.host_isa(AVX512_FLAGS, "aarch64") == "other"


@pytest.mark.parametrize("isa", ["avx2", "avx512"])
def test_pin_sets_every_cap_and_names_them(isa):
    env: dict[str, str] = {}
    rec = numerics.pin(True, env, isa)
    assert {k: env[k] for k in numerics.CAPS} == numerics.CAPS
    assert env[numerics.PINNED].split() == list(numerics.CAPS)
    assert rec["reproducible"] == "on" and rec["host_isa"] == isa
    assert rec["ATEN_CPU_CAPABILITY"] == "avx2 (pinned)"
    assert all(rec[k].endswith("(pinned)") for k in numerics.CAPS)
    # a child process inherits the environment and pins again: the same record, nothing doubled
    child = dict(env)
    assert numerics.pin(True, child, isa) == rec and child == env


def test_a_users_variable_is_kept_and_recorded_as_theirs():
    env = {"ATEN_CPU_CAPABILITY": "avx512", "MKL_CBWR": "COMPATIBLE"}
    rec = numerics.pin(True, env, "avx512")
    assert env["ATEN_CPU_CAPABILITY"] == "avx512" and env["MKL_CBWR"] == "COMPATIBLE"
    assert rec["ATEN_CPU_CAPABILITY"] == "avx512 (user)" and rec["MKL_CBWR"] == "COMPATIBLE (user)"
    assert "ATEN_CPU_CAPABILITY" not in env[numerics.PINNED].split()
    assert rec["ONEDNN_MAX_CPU_ISA"] == "AVX2 (pinned)"
    # and a child still tells the user's value from the pins
    assert numerics.pin(True, dict(env), "avx512") == rec


def test_off_drops_a_parents_pins_but_not_the_users():
    env = {"ONEDNN_MAX_CPU_ISA": "SSE41"}
    numerics.pin(True, env, "avx512")  # the flow, with compute.reproducible on
    rec = numerics.pin(False, env, "avx512")  # a stage of a params.yaml that turns it off
    assert env == {"ONEDNN_MAX_CPU_ISA": "SSE41"}
    assert rec["reproducible"] == "off" and rec["ATEN_CPU_CAPABILITY"] == "unset"
    assert rec["ONEDNN_MAX_CPU_ISA"] == "SSE41 (user)"


def test_a_host_without_avx2_is_left_alone():
    env: dict[str, str] = {}
    rec = numerics.pin(True, env, "other")
    assert env == {}
    assert rec["reproducible"].startswith("on, not applied") and rec["MKL_CBWR"] == "unset"


def _params(tmp_path: Path, base=None, override=None) -> Path:
    """The repository's params.yaml on the smoke profile, with compute.reproducible set to `base` (None:
    absent) and the smoke profile's override of it to `override` (None: none)."""
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["profile"] = "smoke"
    raw["compute"].pop("reproducible", None)
    raw["profiles"]["smoke"]["compute"] = {}
    if base is not None:
        raw["compute"]["reproducible"] = base
    if override is not None:
        raw["profiles"]["smoke"]["compute"]["reproducible"] = override
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return tmp_path


def test_reproducible_param_is_read_without_the_config(tmp_path):
    assert numerics.reproducible_param(tmp_path) is True  # no params.yaml: on
    assert numerics.reproducible_param(_params(tmp_path)) is True  # the default
    assert numerics.reproducible_param(_params(tmp_path, False)) is False
    assert numerics.reproducible_param(_params(tmp_path, False, True)) is True  # the profile's wins
    # the config agrees with the cheap reader, and validates the value
    def load(*values):
        return load_params(_params(tmp_path, *values) / "params.yaml").compute.reproducible

    assert load(False) is False and load(False, True) is True and load() is True
    with pytest.raises(ParamsError, match=r"compute\.reproducible: expected bool"):
        load("yes please")


PROBE = """
import json, os, sys
from truckvla import numerics
rec = numerics.apply(sys.argv[1])
import torch
x = torch.randn(2, 8, 16, 16)
torch.nn.functional.conv2d(x, torch.randn(8, 8, 3, 3))  # a oneDNN convolution
print(json.dumps({"record": rec, "aten": torch.backends.cpu.get_cpu_capability()}))
"""


def _probe(root: Path, **env) -> tuple[dict, str]:
    environ = {k: v for k, v in os.environ.items() if k not in numerics.CAPS and k != numerics.PINNED}
    environ = {**environ, "ONEDNN_VERBOSE": "1", **env}
    out = subprocess.run([sys.executable, "-c", PROBE, str(root)], env=environ, cwd=REPO, capture_output=True,
                         text=True, check=True)
    lines = out.stdout.splitlines()
    isa = [line.split(",isa:")[1] for line in lines if ",isa:" in line]
    conv = [line.split(",")[6] for line in lines if ",exec,cpu,convolution," in line]  # e.g. jit:avx2
    return json.loads(lines[-1]), f"{isa[0] if isa else '?'} / {conv[0] if conv else '?'}"


@pytest.mark.skipif(numerics.host_isa() == "other", reason="the caps apply to x86-64 hosts with AVX2")
def test_torch_and_onednn_obey_the_caps(tmp_path):
    """On an AVX-512 host torch would pick AVX512 kernels and oneDNN 'Intel AVX-512 ...' without the caps."""
    got, onednn = _probe(tmp_path)
    assert got["aten"] == "AVX2" and got["record"]["reproducible"] == "on"
    assert onednn.startswith("Intel AVX2 ") and onednn.endswith("/ jit:avx2"), onednn
    # the variables are really read: a lower one the user sets wins, and is recorded as theirs
    got, onednn = _probe(tmp_path, ATEN_CPU_CAPABILITY="default", ONEDNN_MAX_CPU_ISA="SSE41")
    assert got["aten"] == "DEFAULT" and got["record"]["ATEN_CPU_CAPABILITY"] == "default (user)"
    assert onednn.startswith("Intel SSE4.1 ") and onednn.endswith("/ jit:sse41"), onednn


@pytest.mark.parametrize("package", ["stages", "pipeline"])
def test_every_stage_and_flow_process_pins_before_torch_or_numpy_loads(package, tmp_path):
    """`python -m stages.<name>` imports the stages package first; the flows import pipeline first."""
    code = ("import sys, json; import " + package + "; from truckvla import numerics; "
            "print(json.dumps(numerics.applied()))")
    environ = {k: v for k, v in os.environ.items() if k not in numerics.CAPS and k != numerics.PINNED}
    for value, state in ((None, "on"), (False, "off")):
        root = _params(tmp_path, value)
        out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                             check=True, env={**environ, "PYTHONPATH": str(REPO)})
        rec = json.loads(out.stdout)
        assert rec["loaded_before"] == "none", f"{package} imported {rec['loaded_before']} before pinning"
        if numerics.host_isa() != "other":
            assert rec["reproducible"] == state
            assert rec["MKL_CBWR"] == ("AVX2 (pinned)" if state == "on" else "unset")


def test_every_stage_records_its_numeric_environment_beside_its_device(smoke_workspace):
    """In its metrics (embed reports, every model and sweep member, eval, score, closed loop) and in the
    MLflow params of its runs: what a rerun on another host has to match."""
    from pipeline_helpers import study_runs

    from stages.lib import paths
    from truckvla.cache import active_cache_dirs

    root = smoke_workspace
    expected = numerics.pin(True, dict(os.environ), numerics.host_isa())  # what a stage run from here sets

    def recorded(path):
        payload = json.loads(path.read_text())
        return payload.get("numerics") or payload["protocol"]["numerics"]

    files = [d / "embed_report.json" for d in active_cache_dirs(root / paths.CACHE)]
    files += sorted((root / paths.MODELS).glob("*/metrics.json"))
    members = sorted((root / paths.SWEEP).glob("*/metrics.json"))
    files += [m for m in members if "skipped" not in json.loads(m.read_text())]
    files += [root / paths.EVAL_METRICS, root / paths.SCORE_METRICS]
    files += [root / paths.CLOSED_LOOP / "metrics.json"]
    assert len(files) > 15
    for path in files:
        assert {k: v for k, v in recorded(path).items() if k != "loaded_before"} == {
            k: v for k, v in expected.items() if k != "loaded_before"}, path.relative_to(root)
        assert recorded(path)["loaded_before"] == "none", path.relative_to(root)
    runs, _ = study_runs(root, "base", "sft", "fvs", "eval")

    def logged(run):  # a model's run params hold `numerics`; the eval run's hold it in its protocol
        return run.data.params.get("numerics.MKL_CBWR", run.data.params.get("eval.numerics.MKL_CBWR"))

    assert runs and all(logged(r) == expected["MKL_CBWR"] for r in runs), [
        (r.data.tags.get("mlflow.runName"), logged(r)) for r in runs]


@pytest.mark.skipif(numerics.host_isa() == "other", reason="the caps apply to x86-64 hosts with AVX2")
def test_the_command_line_runs_a_command_with_and_without_the_caps():
    """`python -m truckvla.numerics on|off CMD`: how docs/perf.md times bench/train.py both ways."""
    environ = {k: v for k, v in os.environ.items() if k not in numerics.CAPS and k != numerics.PINNED}
    show = [sys.executable, "-c", "import os; print(os.environ.get('ONEDNN_MAX_CPU_ISA', 'unset'))"]

    def run(mode, **env):
        return subprocess.run([sys.executable, "-m", "truckvla.numerics", mode, *show], cwd=REPO, text=True,
                              capture_output=True, check=True, env={**environ, **env}).stdout.strip()

    assert run("on") == "AVX2" and run("off") == "unset"
    parent: dict[str, str] = {}
    numerics.pin(True, parent, "avx2")
    assert run("off", **parent) == "unset"  # a parent's pins are dropped
    assert run("on", ONEDNN_MAX_CPU_ISA="SSE41") == "SSE41"  # a user's own value is kept
