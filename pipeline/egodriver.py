"""Serve a truckvla policy as an alpasim egodriver: `egodriver.EgodriverService` (gRPC) on a host and
port, so alpasim's runtime, truckvla's own closed loop (params closed_loop.drivers) or any egodriver
client drives it.

  python -m pipeline.egodriver --model models:/truckvla-fvs@champion --host 0.0.0.0 --port 50051
  python -m pipeline.egodriver --policy path/to/policy_dir --host 127.0.0.1 --port 50051

--model is any MLflow model URI of a logged policy (pipeline/policy.py packs them; pipeline/registry.py
registers them, e.g. models:/truckvla-fvs@champion), read from MLFLOW_TRACKING_URI (or --tracking-uri);
--policy a policy directory (truckvla/policy.py). What the served policy reads and returns, and what it
returns before it has 1.5 s of history, is truckvla/egodriver_server.py's docstring (docs/closed_loop.md).
--camera RIG=ID names a rig camera as the runtime declares it (repeatable; default the rig's own names).
--mode alpasim (default) or carla: what the contract's two opaque fields carry (carla-driver-interface).
It serves until interrupted (Ctrl-C, SIGTERM).
"""

from __future__ import annotations

import argparse
import logging
import sys

from truckvla.logs.topics import CAMERAS


def load_policy(model: str | None, policy: str | None, tracking_uri: str | None = None):
    """The truckvla.policy.Policy of an MLflow model URI or of a policy directory."""
    if (model is None) == (policy is None):
        raise SystemExit("pass one of --model (an MLflow model URI) or --policy (a policy directory)")
    if policy is not None:
        from truckvla.policy import Policy

        return Policy(policy)
    import mlflow
    import mlflow.pyfunc

    if tracking_uri:
        mlflow.set_tracking_uri(tracking_uri)
    loaded = mlflow.pyfunc.load_model(model)
    served = loaded.unwrap_python_model()
    if not hasattr(served, "policy"):
        raise SystemExit(f"{model} is not a truckvla policy model (pipeline/policy.py packs those)")
    return served.policy


def camera_map(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        rig, sep, logical = pair.partition("=")
        if not sep or rig not in CAMERAS or not logical:
            raise SystemExit(f"--camera {pair!r}: expected RIG=ID with RIG one of {list(CAMERAS)}")
        out[rig] = logical
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", help="MLflow model URI, e.g. models:/truckvla-fvs@champion")
    ap.add_argument("--policy", help="a policy directory (truckvla/policy.py) instead of --model")
    ap.add_argument("--tracking-uri", help="MLflow tracking URI (default MLFLOW_TRACKING_URI)")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (0.0.0.0 for every interface)")
    ap.add_argument("--port", type=int, default=50051)
    ap.add_argument("--mode", choices=("alpasim", "carla"), default="alpasim")
    ap.add_argument("--camera", action="append", default=[], metavar="RIG=ID",
                    help="the runtime's id of a rig camera (repeatable)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per served drive")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    import torch
    from carla_driver_interface.server import run_server

    from truckvla.egodriver_server import PolicyDriver

    torch.set_num_threads(args.threads)
    driver = PolicyDriver(load_policy(args.model, args.policy, args.tracking_uri), camera_map(args.camera),
                          threads=args.threads)
    print(f"serving {driver.name} as an egodriver on {args.host}:{args.port} ({args.mode} mode)", flush=True)
    run_server(driver, port=args.port, host=args.host, mode=args.mode, max_workers=4)


if __name__ == "__main__":
    main(sys.argv[1:])
