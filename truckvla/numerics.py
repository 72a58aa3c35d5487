"""One numeric environment on every x86-64 host: the CPU kernel libraries capped at AVX2.

torch, MKL, oneDNN, OpenVINO, numpy and OpenBLAS each pick their kernels by the CPU's instruction set,
and kernels of another vector width sum in another order: the same seeds give other bits on an AVX2
and an AVX-512 host (issue 38; docs/perf.md "Reproducibility across hosts"). With
``compute.reproducible`` on (the default), :func:`apply` caps every one of them at AVX2 through the
variables below, before any of them is loaded: ``stages/__init__.py`` calls it first in every stage
process (``python -m stages.<name>`` imports the package before the stage module), ``pipeline/__init__.py``
in the flows. Child processes (dvc, the stages it runs, Dask workers) inherit the variables.

* A variable the user set is kept and recorded as theirs; the ones :func:`apply` set are named in
  ``TRUCKVLA_PINNED``, so a child tells them from a user's, and with ``compute.reproducible: false``
  drops the ones a parent set.
* A host without AVX2 and FMA, or that is not x86-64, is left alone (capping up would crash torch).
* Nothing here imports torch, numpy or the config module: it reads ``params.yaml`` with yaml alone.
  A library already loaded when :func:`apply` runs keeps its kernels; :func:`record` says which.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import MutableMapping
from pathlib import Path

import yaml

# variable -> the AVX2 cap. Each is read once, when its library loads.
CAPS = {
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's own vectorized kernels (ATen, SLEEF)
    # MKL's conditional numerical reproducibility: its AVX2 branch on Intel CPUs (on AMD ones MKL runs
    # AUTO, and only COMPATIBLE is honoured there: docs/perf.md)
    "MKL_CBWR": "AVX2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # oneDNN: torch's and OpenVINO's CPU plugin's own copy
    "DNNL_MAX_CPU_ISA": "AVX2",  # the same, for oneDNN releases before 2.0
    # numpy's dispatch targets above AVX2: numpy >= 2.4's groups (X86_V4 ...), then older numpy's names;
    # numpy disables those it dispatches (`numpy._core._multiarray_umath.__cpu_dispatch__`) and skips the
    # others with an ImportWarning (ignored by default)
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR AVX512F AVX512CD AVX512_KNL AVX512_KNM "
                                "AVX512_SKX AVX512_CLX AVX512_CNL",
    "OPENBLAS_CORETYPE": "Haswell",  # numpy's and scipy's OpenBLAS: its AVX2 kernels (matmul, linalg)
}
PINNED = "TRUCKVLA_PINNED"  # the CAPS variables apply() set (space separated)
LIBRARIES = ("torch", "numpy", "scipy", "openvino")  # modules that read CAPS when they load


def host_isa(cpuinfo: str | None = None, machine: str | None = None) -> str:
    """'avx512', 'avx2' or 'other' (not x86-64, or no AVX2 + FMA): what the host could run."""
    if (machine or platform.machine()).lower() not in ("x86_64", "amd64"):
        return "other"
    if cpuinfo is None:
        path = Path("/proc/cpuinfo")
        cpuinfo = path.read_text() if path.exists() else ""
    flags = next((set(line.split(":", 1)[1].split()) for line in cpuinfo.splitlines()
                  if line.startswith("flags")), set())
    if not {"avx2", "fma"} <= flags:
        return "other"
    return "avx512" if "avx512f" in flags else "avx2"


def reproducible_param(root: str | Path = ".") -> bool:
    """`compute.reproducible` of `root`/params.yaml: the active profile's override, else the base value,
    else on (also when there is no params.yaml; truckvla.config validates the file)."""
    path = Path(root) / "params.yaml"
    try:
        raw = yaml.safe_load(path.read_text()) if path.is_file() else {}
    except yaml.YAMLError:
        return True  # the stage's own load_params reports the broken file
    if not isinstance(raw, dict):
        return True
    base = raw.get("compute") if isinstance(raw.get("compute"), dict) else {}
    profiles = raw.get("profiles") if isinstance(raw.get("profiles"), dict) else {}
    override = profiles.get(raw.get("profile", "default")) or {}
    override = override.get("compute") if isinstance(override, dict) else None
    value = (override or {}).get("reproducible", base.get("reproducible", True))
    return value if isinstance(value, bool) else True


def pin(reproducible: bool, environ: MutableMapping[str, str] | None = None,
        isa: str | None = None) -> dict[str, str]:
    """Set (or, off, unset the inherited) caps in `environ` (default os.environ); returns :func:`record`."""
    env = os.environ if environ is None else environ
    isa = isa or host_isa()
    ours = set(env.get(PINNED, "").split())
    for name in ours & set(CAPS):  # a parent's pins: re-decided here
        if env.get(name) == CAPS[name]:
            del env[name]
    env.pop(PINNED, None)
    if reproducible and isa != "other":
        mine = [name for name, value in CAPS.items() if name not in env]
        for name in mine:
            env[name] = CAPS[name]
        if mine:
            env[PINNED] = " ".join(mine)
    state = "on" if reproducible else "off"
    if reproducible and isa == "other":
        state = "on, not applied: the host is not x86-64 with AVX2 and FMA"
    return record(state, env, isa)


def record(state: str, environ: MutableMapping[str, str] | None = None,
           isa: str | None = None) -> dict[str, str]:
    """What a run records beside its CPU model (flat strings: metrics.json and MLflow params):
    {"reproducible": `state`, "host_isa": ..., <variable>: "<value> (pinned)" | "<value> (user)" |
    "unset" for each of CAPS, "loaded_before": the LIBRARIES loaded before the caps were set}."""
    env = os.environ if environ is None else environ
    isa = isa or host_isa()
    ours = set(env.get(PINNED, "").split())
    out = {"reproducible": state, "host_isa": isa}
    for name in CAPS:
        value = env.get(name)
        out[name] = "unset" if value is None else f"{value} ({'pinned' if name in ours else 'user'})"
    out["loaded_before"] = " ".join(m for m in LIBRARIES if m in _loaded_at_pin) or "none"
    return out


_loaded_at_pin: tuple[str, ...] = ()
_applied: dict[str, str] | None = None


def apply(root: str | Path = ".") -> dict[str, str]:
    """Pin this process (and its children) by `root`/params.yaml; call before torch, numpy, scipy or
    OpenVINO is imported. Returns what it set (also :func:`applied`)."""
    global _loaded_at_pin, _applied
    _loaded_at_pin = tuple(m for m in LIBRARIES if m in sys.modules)
    _applied = pin(reproducible_param(root))
    return _applied


def applied() -> dict[str, str]:
    """The numeric environment of this process as recorded: :func:`apply`'s record, or (when it was
    never called) what the environment holds."""
    return dict(_applied) if _applied is not None else record("not applied in this process")


def main(argv: list[str]) -> int:
    """`python -m truckvla.numerics on|off|params CMD...`: run CMD with the caps set (on), without the
    ones this module would set (off), or as `compute.reproducible` of ./params.yaml says (params); e.g.
    bench/train.py both ways on one host (docs/perf.md)."""
    if len(argv) < 2 or argv[0] not in ("on", "off", "params"):
        print(main.__doc__, file=sys.stderr)
        return 2
    pin(reproducible_param(".") if argv[0] == "params" else argv[0] == "on")  # a user's variables stay
    print("numerics: " + ", ".join(f"{k}={os.environ.get(k, 'unset')}" for k in CAPS), file=sys.stderr)
    os.execvp(argv[1], argv[1:])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
