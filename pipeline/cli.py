"""The `truckvla` command: small user-facing tools around the study.

  truckvla params [--profile NAME]    print the validated, profile-resolved parameters
  truckvla preview LOG.mcap [-o PNG]  camera montage + bird's-eye view of one log
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from truckvla.config import PROFILES, ParamsError, load_params


def _params(args: argparse.Namespace) -> int:
    params = load_params(args.params, profile=args.profile)
    print(json.dumps(dataclasses.asdict(params), indent=2))
    return 0


def _preview(args: argparse.Namespace) -> int:
    from truckvla.logs.mcap_reader import LogError, read_log
    from truckvla.logs.topics import TopicMap
    from truckvla.world.preview import preview_png

    out = Path(args.output or Path(args.log).with_suffix(".preview.png"))
    try:
        log = read_log(args.log, TopicMap())
    except LogError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    preview_png(log, out, t=args.time)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="truckvla", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("params", help="print the validated parameters")
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--profile", choices=PROFILES, default=None, help="default: the file's `profile:`")
    p.set_defaults(func=_params)
    p = sub.add_parser("preview", help="write a PNG montage of a log's cameras and a bird's-eye view")
    p.add_argument("log", help="an MCAP log")
    p.add_argument("-o", "--output", help="PNG path (default: next to the log)")
    p.add_argument("-t", "--time", type=float, help="seconds from the log start (default: mid-log)")
    p.set_defaults(func=_preview)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ParamsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
