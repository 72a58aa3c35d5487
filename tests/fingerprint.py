"""The smoke study's golden fingerprint (tests/fingerprint.json): sha256 of its data along the stage chain
(the synthetic logs, the embed cache, a checkpoint per training stage) and of its results' numbers (eval,
score, closed loop), with the host and library versions it was made with (issue 38).

A study's JSON results also hold its wall times and the host it ran on, which differ from run to run;
the fingerprint hashes their numbers: every number of the file by its key path, without the HOST_KEYS
(at any depth), as sorted JSON. A new text or list field does not move it; a new number, a renamed one
or any changed bit does. Safetensors files (the embed cache, checkpoints) are hashed by their tensors
and metadata in sorted order, other files by their bytes.

  .venv/bin/python tests/fingerprint.py ROOT           compare the smoke study at ROOT with the file
  .venv/bin/python tests/fingerprint.py ROOT --update  write the file from the study at ROOT

tests/test_fingerprint.py compares the test session's own smoke study; UPDATE (below) is how to accept
a change that moves the numbers on purpose (and say why in its commit).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from stages.lib import paths  # noqa: E402  (imports stages first: the study's numeric environment)
from stages.lib.catalog import model  # noqa: E402
from truckvla.expert import WEIGHTS_FILE  # noqa: E402

FILE = Path(__file__).with_name("fingerprint.json")
UPDATE = "TRUCKVLA_UPDATE_FINGERPRINT=1 .venv/bin/python -m pytest -p no:xdist tests/test_fingerprint.py"
# keys of the results that say where, how fast or how big, not what: dropped at any depth before hashing
HOST_KEYS = frozenset({"wall_s", "peak_rss_mb", "device", "numerics", "timing", "seconds",
                       "windows_per_s", "rollouts_per_s"})
RESULTS = tuple(str(p) for p in (paths.EVAL_METRICS, paths.SCORE_METRICS, paths.CLOSED_LOOP / "metrics.json"))
# the data along the stage chain, in its order (the first item that differs names where the bits part):
# the synthetic logs (synth: numpy rendering), the embed cache (OpenVINO), one checkpoint per training
# stage, then the results; a tree's hash covers every file of that name pattern under it
TREES = {str(paths.SYNTH): "*.mcap", str(paths.CACHE): "*.safetensors"}
CHECKPOINTS = tuple(str(model(name).directory / WEIGHTS_FILE) for name in ("base", "sft-targeted",
                                                                          "fvs-transformer"))
HEADLINE = str(paths.EVAL_METRICS)  # its numbers are kept in the file, so a failure shows what moved


def _without_host_keys(value):
    if isinstance(value, dict):
        return {k: _without_host_keys(v) for k, v in value.items() if k not in HOST_KEYS}
    if isinstance(value, list):
        return [_without_host_keys(v) for v in value]
    return value


def numbers(path: Path) -> dict[str, float]:
    """Every number of a JSON result file by its key path ('methods.base.k1.ade@6.4s.mean'), without the
    HOST_KEYS."""
    return flat_numbers(_without_host_keys(json.loads(path.read_text())))


def flat_numbers(value, prefix: str = "") -> dict[str, float]:
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in flat_numbers(item, f"{prefix}{key}.").items()}
    if isinstance(value, list):
        return {k: v for i, item in enumerate(value) for k, v in flat_numbers(item, f"{prefix}{i}.").items()}
    return {prefix[:-1]: value} if isinstance(value, int | float) and not isinstance(value, bool) else {}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path) -> str:
    """A file's bytes; a safetensors file's tensors and metadata in sorted order (its header's key order
    is how it was written, not what it holds)."""
    if path.suffix != ".safetensors":
        return sha256(path.read_bytes())
    from safetensors import safe_open

    h = hashlib.sha256()
    with safe_open(str(path), "np") as f:
        h.update(json.dumps(f.metadata() or {}, sort_keys=True).encode())
        for name in sorted(f.keys()):
            tensor = f.get_tensor(name)
            h.update(f"{name} {tensor.dtype} {tensor.shape}".encode())
            h.update(tensor.tobytes())
    return h.hexdigest()


def tree_sha256(root: Path, pattern: str) -> str:
    files = sorted(p for p in root.rglob(pattern) if p.is_file())
    listing = "".join(f"{p.relative_to(root)} {file_sha256(p)}\n" for p in files)
    return sha256(listing.encode()) if files else "missing"


def hashes(root: Path) -> dict[str, str]:
    """{item: sha256} of the study at `root`, in stage order: TREES (`<dir>/<pattern>`: every such file's
    bytes), CHECKPOINTS' bytes, RESULTS' numbers."""
    out = {f"{tree}/{pattern}": tree_sha256(root / tree, pattern) for tree, pattern in TREES.items()}
    for name in CHECKPOINTS:
        out[name] = file_sha256(root / name) if (root / name).is_file() else "missing"
    for name in RESULTS:
        found = (root / name).is_file()
        out[name] = sha256(json.dumps(numbers(root / name), sort_keys=True).encode()) if found else "missing"
    return out


ITEMS = (*(f"{tree}/{pattern}" for tree, pattern in TREES.items()), *CHECKPOINTS, *RESULTS)


def host(root: Path) -> dict[str, str]:
    """Where the study at `root` ran: its CPU and numeric environment as its eval recorded them (else
    this host's), and the libraries installed here."""
    from importlib.metadata import version

    from truckvla.device import cpu_name
    from truckvla.numerics import applied

    protocol = json.loads((root / HEADLINE).read_text())["protocol"] if (root / HEADLINE).is_file() else {}
    numerics = protocol.get("numerics") or {**applied(), "reproducible": "not recorded"}
    out = {"cpu": protocol.get("device", f"cpu ({cpu_name()})"), "host_isa": numerics["host_isa"],
           "reproducible": numerics["reproducible"]}
    for package in ("torch", "numpy", "scipy", "openvino"):
        out[package] = version(package)
    return out


def make(root: Path, commit: str | None = None) -> dict:
    """The fingerprint of the study at `root`, made from `commit` (default: this checkout's HEAD)."""
    repo = Path(__file__).resolve().parents[1]
    commit = commit or subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True,
                                      text=True).stdout.strip()
    return {"profile": "smoke", "made_on": {**host(root), "commit": commit}, "sha256": hashes(root),
            "eval_numbers": numbers(root / HEADLINE)}


def differences(expected: dict, root: Path) -> list[str]:
    """What differs between the fingerprint `expected` and the study at `root`; [] when nothing does."""
    got = hashes(root)
    lines = [f"{name}: sha256 {expected['sha256'].get(name, 'absent')[:16]} in the fingerprint, "
             f"{value[:16]} here" for name, value in got.items() if expected["sha256"].get(name) != value]
    if lines and (root / HEADLINE).is_file():
        now = numbers(root / HEADLINE)
        moved = [f"  {key}: {value!r} -> {now.get(key)!r}" for key, value in expected["eval_numbers"].items()
                 if now.get(key) != value]
        if moved:
            total = len(expected["eval_numbers"])
            lines.append(f"{len(moved)} of {total} numbers of {HEADLINE} moved, e.g.:")
            lines += sorted(moved, key=lambda line: "ade@6.4s.mean" not in line)[:8]
    if lines:
        made, here = expected["made_on"], host(root)
        other = {k: (v, here.get(k)) for k, v in made.items() if k != "commit" and here.get(k) != v}
        lines.append(f"fingerprint made at {made.get('commit')} on {made['cpu']} ({made['host_isa']}, "
                     f"reproducible {made['reproducible']})")
        if other:
            lines.append("this host differs in: " + ", ".join(f"{k} {a!r} there, {b!r} here"
                                                              for k, (a, b) in other.items()))
    return lines


def main(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print(__doc__)
        return 2
    root = Path(argv[0])
    if "--update" in argv:
        FILE.write_text(json.dumps(make(root), indent=2) + "\n")
        print(f"wrote {FILE} from {root}")
        return 0
    lines = differences(json.loads(FILE.read_text()), root)
    print("\n".join(lines) if lines else f"{root}: identical to {FILE}")
    return 1 if lines else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
