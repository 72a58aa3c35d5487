"""The smoke study against its golden fingerprint (tests/fingerprint.json; tests/fingerprint.py).

The same code, data and params must give the same bits on every x86 host (compute.reproducible caps the
CPU kernels at AVX2; docs/perf.md): a change that moves them updates the fingerprint on purpose, with
`fingerprint.UPDATE`, and says why in its commit.
"""

from __future__ import annotations

import json
import os
import shutil

import fingerprint as fp
import numpy as np
import pytest
from safetensors.numpy import save_file


def test_the_smoke_study_matches_the_committed_fingerprint(smoke_study):
    if os.environ.get("TRUCKVLA_UPDATE_FINGERPRINT"):
        fp.FILE.write_text(json.dumps(fp.make(smoke_study.root), indent=2) + "\n")
        pytest.skip(f"wrote {fp.FILE}: commit it, saying why the numbers moved")
    lines = fp.differences(json.loads(fp.FILE.read_text()), smoke_study.root)
    assert not lines, (
        "the smoke study is not the one of tests/fingerprint.json:\n  " + "\n  ".join(lines) + "\n"
        "A change meant to move the numbers: run `" + fp.UPDATE + "` and commit tests/fingerprint.json, "
        "saying why in the commit. Otherwise the code, a library version or the host's kernels moved them "
        "(the fingerprint's host and this one are compared above; docs/perf.md, 'Reproducibility across "
        "hosts')."
    )


def test_the_fingerprint_file_covers_every_item():
    committed = json.loads(fp.FILE.read_text())
    assert list(committed["sha256"]) == list(fp.ITEMS)
    assert all(len(v) == 64 for v in committed["sha256"].values()), "an item was missing when it was made"
    assert committed["eval_numbers"] and committed["made_on"]["cpu"]


@pytest.fixture
def tiny_study(tmp_path):
    """A stand-in study tree with every fingerprinted file: small JSON results and checkpoint bytes."""
    root = tmp_path / "study"
    for i, name in enumerate(fp.RESULTS):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(json.dumps({"methods": {"sft": {"ade@6.4s": {"mean": 2.5 + i}}},
                                                 "protocol": {"device": "cpu (A)", "seeds": [0, 1]},
                                                 "wall_s": 12.5}))
    for i, name in enumerate(fp.CHECKPOINTS):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        save_file({"w": np.full(3, i, np.float32)}, str(root / name), metadata={"spec": name})
    for tree, pattern in fp.TREES.items():
        (root / tree / "shard-0").mkdir(parents=True, exist_ok=True)
        path = root / tree / "shard-0" / pattern.replace("*", "x")
        if path.suffix == ".safetensors":
            save_file({"z": np.zeros(2, np.float16)}, str(path), metadata={"a": "1", "b": "2"})
        else:
            path.write_bytes(tree.encode())
    return root


def test_host_and_timing_keys_do_not_count_but_every_number_does(tiny_study, tmp_path):
    expected = fp.make(tiny_study)
    assert fp.differences(expected, tiny_study) == []
    other = tmp_path / "other"
    shutil.copytree(tiny_study, other)
    metrics = other / fp.HEADLINE
    payload = json.loads(metrics.read_text())
    payload["wall_s"], payload["protocol"]["device"] = 99.0, "cpu (B)"  # another host, another speed
    metrics.write_text(json.dumps(payload, indent=2))
    assert fp.differences(expected, other) == []
    cache = next(p for p in other.rglob("x.safetensors"))
    save_file({"z": np.zeros(2, np.float16)}, str(cache), metadata={"b": "2", "a": "1"})  # header order
    assert fp.differences(expected, other) == []
    payload["methods"]["sft"]["ade@6.4s"]["mean"] = 2.5000001
    metrics.write_text(json.dumps(payload))
    save_file({"w": np.full(3, 1.0000001, np.float32)}, str(other / fp.CHECKPOINTS[1]),
              metadata={"spec": fp.CHECKPOINTS[1]})
    lines = fp.differences(expected, other)
    assert lines[0].startswith(f"{fp.CHECKPOINTS[1]}: sha256 ") and lines[1].startswith(f"{fp.HEADLINE}: ")
    assert "methods.sft.ade@6.4s.mean: 2.5 -> 2.5000001" in "\n".join(lines)
    assert fp.CHECKPOINTS[0] not in "\n".join(lines)  # the earlier stages' bits still agree
    (other / next(iter(fp.TREES)) / "shard-0" / "y.mcap").write_bytes(b"one more log")
    assert fp.differences(expected, other)[0].startswith(f"{fp.ITEMS[0]}: sha256 ")
