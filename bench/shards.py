"""The synth and embed shards on a Dask LocalCluster, and what the `paper` corpus would cost from them.

Copies this checkout (its committed and untracked-but-not-ignored files, as the tests' repo_copy does) to
a temporary directory, sets the smoke profile with `--scenarios` scenarios per corpus (10 s each) and
`--shards` shards, and runs on a LocalCluster of
`--workers` single-threaded worker processes what the study flow runs for these steps, each stage as
`dvc repro --single-item` (pipeline.dvc.repro): synth@0..n-1 at once, synth_report and ingest, then
embed@0..n-1 at once. Prints each shard's seconds, scenarios/s and images/s from the stages' reports,
each step's wall time, the host's 1-thread fp32 matmul GFLOP/s (a shared machine reads low), and the
`paper` profile's corpus (profiles.paper in params.yaml) scaled from the measured rates.

`--short` (for the test that the bench still runs) takes a tiny corpus, one 10 s scenario per corpus
(SHORT_SCENARIOS), through the same checkout copy, LocalCluster and `dvc repro` of synth@0..n-1 and
synth_report, and skips the heavy part: ingest and embed (the embed stages' start-up alone took a minute
on the shared 2-core host, the whole run over three). It prints the synth figures it measured (dominated
by DVC's and the stage's start-up on so few scenarios) and the paper profile's synth time from them.

Run: .venv/bin/python bench/shards.py [--shards 2] [--workers 2] [--scenarios car=60,targeted=40,...]
                                      [--short]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import yaml
from host import host_line  # bench/host.py: the script's own directory is on sys.path

from pipeline.dvc import repro
from stages.lib import paths
from truckvla.config import load_params

REPO = Path(__file__).resolve().parents[1]
FAMILIES = {"car": ("construction", "accident", "general"), "targeted": ("accident", "construction"),
            "general": ("general",), "test": ("accident", "construction")}
SHORT_SCENARIOS = "car=1,targeted=1,general=1,test=1"


def checkout(root: Path, shards: int, scenarios: dict[str, int]) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split("\0")
    for name in filter(None, files):
        if (REPO / name).is_file():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_bytes((REPO / name).read_bytes())
    raw = yaml.safe_load((root / "params.yaml").read_text())
    raw["profile"], raw["shards"] = "smoke", list(range(shards))
    for corpus, n in scenarios.items():  # split evenly over the corpus's families
        fams = FAMILIES[corpus]
        raw["profiles"]["smoke"]["synth"][corpus] = {f: n // len(fams) + (i < n % len(fams))
                                                     for i, f in enumerate(fams)}
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    (root / paths.RETRAIN).mkdir(parents=True, exist_ok=True)
    commit = ["-c", "user.email=bench@truckvla", "-c", "user.name=bench", "commit", "-qm", "bench"]
    for args in (["init", "-q"], ["add", "-A"], commit):
        subprocess.run(["git", *args], cwd=root, check=True)


def step(client, root: Path, stages: list[str]) -> float:
    start = time.perf_counter()
    futures = [client.submit(repro, str(root), s, str(paths.STAGE_LOGS), pure=False) for s in stages]
    for future in futures:
        future.result()
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shards", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenarios", default="car=60,targeted=40,general=60,test=10")
    ap.add_argument("--short", action="store_true", help=f"a tiny corpus ({SHORT_SCENARIOS}), synth only")
    args = ap.parse_args()
    if args.short:
        args.scenarios = SHORT_SCENARIOS
    scenarios = {k: int(v) for k, v in (kv.split("=") for kv in args.scenarios.split(","))}
    from distributed import Client, LocalCluster

    print(host_line(0.1 if args.short else 0.4))
    with tempfile.TemporaryDirectory() as tmp, \
            LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                         dashboard_address=None) as cluster, Client(cluster) as client:
        root = Path(tmp) / "repo"
        checkout(root, args.shards, scenarios)
        members = range(args.shards)
        walls = {"synth": step(client, root, [f"synth@{k}" for k in members])}
        walls["synth_report"] = step(client, root, ["synth_report"])
        if not args.short:
            walls["ingest"] = step(client, root, ["ingest"])
            walls["embed"] = step(client, root, [f"embed@{k}" for k in members])
        synth = json.loads((root / paths.SYNTH / "synth_report.json").read_text())
        reports = sorted(root.glob(f"{paths.CACHE}/shard-*/*/embed_report.json"))
        embeds = [json.loads(p.read_text()) for p in reports]
        duration = load_params(root / "params.yaml").synth.duration_s
    total = sum(synth["scenarios"].values())
    print(f"{total} scenarios of {duration:.0f} s in {args.shards} shards on a LocalCluster of "
          f"{args.workers} workers ({synth['images']} images rendered, {synth['mb_total']} MB of logs)")
    for s in synth["shards"]:
        print(f"  synth@{s['shard']}: {s['scenarios']:4d} scenarios {s['seconds']:7.1f} s "
              f"{s['scenarios_per_s']:6.2f} scenarios/s {s['images_per_s']:7.1f} images/s "
              f"({s['scenarios_per_cpu_s']} scenarios per worker CPU-s)")
    for e in embeds:
        print(f"  embed@{e['shard']}: {e['windows']:4d} windows    {e['seconds']:7.1f} s "
              f"{e['windows_per_s']:6.2f} windows/s   {e['images_per_s']:7.1f} images/s "
              f"({e['images_per_cpu_s']} images per worker CPU-s)")
    if args.short:
        print("  ingest, embed: not run (--short)")
    for name, wall in walls.items():
        print(f"  step {name}: {wall:.1f} s wall")
    synth_rate = total / walls["synth"]  # scenarios/s of the whole machine, every core busy
    paper = load_params(REPO / "params.yaml", profile="paper").synth
    n_paper = sum(getattr(paper, c).total for c in FAMILIES)
    n_windows = n_paper * (int(paper.duration_s - 7.9) + 1)  # 1 Hz windows: 1.5 s history, 6.4 s future
    synth_h = n_paper * paper.duration_s / duration / synth_rate / 3600  # synth time ~ drive length
    cpu_synth = sum(s["cpu_seconds"] for s in synth["shards"]) / total * paper.duration_s / duration
    if not embeds:
        print(f"paper profile: {n_paper} scenarios of {paper.duration_s:.0f} s: synth {synth_h:.1f} h on "
              f"this machine as loaded ({synth_rate:.2f} scenarios/s, every core busy; embed not measured); "
              f"in CPU time (load-independent) {n_paper * cpu_synth / 3600:.1f} core-h "
              f"({cpu_synth:.2f} CPU-s per scenario)")
        return
    windows = sum(e["windows"] for e in embeds)
    embed_rate = 16 * windows / walls["embed"]  # images/s of the whole machine
    embed_h = n_windows * 16 / embed_rate / 3600
    print(f"paper profile: {n_paper} scenarios of {paper.duration_s:.0f} s, {n_windows} windows: synth "
          f"{synth_h:.1f} h + embed {embed_h:.1f} h on this machine as loaded ({synth_rate:.2f} scenarios/s, "
          f"{embed_rate:.0f} images/s, every core busy); divide by N on N such machines")
    cpu_embed = sum(16 * e["windows"] for e in embeds) / sum(e["encode_cpu_seconds"] for e in embeds)
    print(f"  in CPU time (load-independent): synth {n_paper * cpu_synth / 3600:.1f} core-h "
          f"({cpu_synth:.2f} CPU-s per scenario) + embed {n_windows * 16 / cpu_embed / 3600:.1f} core-h "
          f"({cpu_embed:.0f} images per CPU-s)")


if __name__ == "__main__":
    main()
