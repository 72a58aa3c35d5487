"""The `truckvla` command: small user-facing tools around the study.

  truckvla params [--profile NAME]    print the validated, profile-resolved parameters
  truckvla preview LOG [-o PNG]       camera montage + bird's-eye view of one log (an MCAP file, a ROS 2
                                      bag directory or a .db3), read by the active params' topic map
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
    from stages.lib.common import StageError
    from stages.lib.ingest import scenario_table
    from stages.lib.topics import topic_map
    from truckvla.logs.mcap_reader import LogError, read_log
    from truckvla.logs.topics import TopicMap
    from truckvla.world.preview import preview_png

    log_path = Path(args.log)
    # beside the log: a bag directory keeps only its parts (an extra file there is warned about)
    default_out = (log_path.with_name(f"{log_path.name}.preview.png") if log_path.is_dir()
                   else log_path.with_suffix(".preview.png"))
    out = Path(args.output or default_out)
    scenarios = None
    if Path(args.params).is_file():
        try:
            cfg = load_params(args.params, profile=args.profile).ingest
            topics = topic_map(cfg)
            if cfg.scenario_table and Path(cfg.scenario_table).is_file():
                scenarios = scenario_table(cfg)
        except StageError as e:
            print(f"error: {args.params}: {e}", file=sys.stderr)
            return 1
    elif args.params != "params.yaml":
        print(f"error: {args.params}: no such params file", file=sys.stderr)
        return 1
    else:  # outside a project: the embedded world's topics
        print("note: no params.yaml here: reading the log by the default topic map", file=sys.stderr)
        topics = TopicMap()
    try:
        log = read_log(log_path, topics, scenarios=scenarios, require_scenario=False)
    except LogError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for warning in log.warnings:
        print(f"warning: {warning}", file=sys.stderr)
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
    p.add_argument("log", help="an MCAP file, a ROS 2 bag directory or a .db3 file")
    p.add_argument("-o", "--output", help="PNG path (default: next to the log)")
    p.add_argument("--params", default="params.yaml", help="whose ingest.topics to read the log by")
    p.add_argument("--profile", choices=PROFILES, default=None, help="default: the file's `profile:`")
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
