"""Camera rendering + JPEG throughput on ONE core, and the size of a 16 s scenario's MCAP log.

The synth stage renders ~700 scenarios x 160 frames x 4 cameras (~450k images) in parallel
processes; to finish in <= 6 minutes on 2 cores a single core must render and encode >= 800
images/s. Scenes come from the simulator (one per family, truck and car), or from a hand-made
construction + accident scene when the simulator is not importable.

`--short` renders 2 s of two of the scenes (construction truck, general car) once, and reports the floor
without enforcing it (the same renderer, JPEG and MCAP round trip; fewer frames to average).

Run: .venv/bin/python bench/render.py [--repeats 3] [--short]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from truckvla.logs.mcap_reader import read_log  # noqa: E402
from truckvla.world.cameras import CameraRig, DriveRenderer  # noqa: E402
from truckvla.world.mcap_writer import write_drive_mcap  # noqa: E402
from truckvla.world.types import Actor, Drive, Road, ScenarioSpec, StaticObject  # noqa: E402

FLOOR = 800.0  # images/s per core, render + JPEG


def _hand_made(vehicle: str, n: int = 160) -> Drive:
    """A curved 3-lane road with a lane closure (taper of cones, barrels, arrow board, signs), a
    stopped emergency vehicle with flares, and ten cars/trucks of traffic."""
    s = np.arange(0.0, 3000.0, 2.0)
    h = np.where(s > 400, (s - 400) / 800.0, 0.0)  # radius 800 m from s = 400
    x = np.concatenate([[0.0], np.cumsum(np.cos(h[:-1]) * 2.0)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(h[:-1]) * 2.0)])
    road = Road(s=s, xy=np.stack([x, y], -1), heading=h, n_lanes=3)
    t = np.arange(n) * 0.1
    v = 24.0
    ex, ey, eh = road.to_world(150.0 + v * t, np.full(n, road.lane_center(1)))
    statics = []

    def put(kind, s_, d, size, color, flashing=False):
        px, py, ph = road.to_world(s_, d)
        statics.append(StaticObject(kind, float(px), float(py), float(ph), size, color, flashing))

    for k in range(40):  # taper closing lane 0 then the tangent
        s_ = 320.0 + 12.0 * k
        d = min(road.lane_width, 0.3 + road.lane_width * k / 20)
        put("cone", s_, d, (0.36, 0.36, 0.71), (0, 110, 255))
    for k in range(10):
        put("barrel", 560.0 + 20.0 * k, 0.5, (0.6, 0.6, 0.9), (0, 100, 255))
    put("arrow_board", 300.0, 1.8, (0.3, 2.4, 3.2), (0, 200, 255), True)
    for k in range(3):
        put("sign", 120.0 + 80.0 * k, -2.0, (0.1, 1.2, 2.4), (0, 140, 255))
    for k in range(4):
        put("flare", 420.0 + 8.0 * k, -0.6, (0.3, 0.05, 0.05), (30, 30, 255), True)
    actors = [
        Actor(
            "emergency",
            np.tile([*road.to_world(450.0, -1.8)[:2], float(road.to_world(450.0, 0)[2])], (n, 1)),
            (5.5, 2.0, 2.2),
            (240, 240, 240),
            True,
        )
    ]
    rng = np.random.default_rng(0)
    for k in range(10):
        lane = int(rng.integers(0, 3))
        kind = "truck" if k % 4 == 0 else "car"
        size = (20.0, 2.6, 4.0) if kind == "truck" else (4.6, 1.85, 1.45)
        ax, ay, ah = road.to_world(
            100.0 + 30.0 * k + rng.uniform(18, 27) * t, np.full(n, road.lane_center(lane))
        )
        actors.append(
            Actor(kind, np.stack([ax, ay, ah], -1), size, tuple(int(c) for c in rng.integers(30, 220, 3)))
        )
    spec = ScenarioSpec(f"bench-construction-{vehicle}", "construction", vehicle, 1, n * 0.1)
    trailer = eh - 0.02 if vehicle == "truck" else np.full(n, np.nan)
    return Drive(
        spec, road, t, np.stack([ex, ey, eh, np.full(n, v)], -1), trailer, tuple(statics), tuple(actors)
    )


def _scenes(short: bool = False) -> tuple[str, list[Drive]]:
    cells = [("construction", "truck"), ("accident", "truck"), ("general", "truck"), ("general", "car")]
    try:
        from truckvla.world.simulate import simulate

        specs = [
            ScenarioSpec(f"bench-{fam}-{veh}", fam, veh, 11 + k, 2.0 if short else 16.0)
            for k, (fam, veh) in enumerate(cells)
            if not short or k in (0, 3)
        ]
        return "simulator", [simulate(s) for s in specs]
    except Exception as e:  # the simulator is not there (yet) or broke: still measure the renderer
        print(f"(simulator unavailable: {type(e).__name__}: {e}; using hand-made scenes)")
        n = 20 if short else 160
        return "hand-made", [_hand_made("truck", n), _hand_made("car", n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="passes over the scenes; the best is reported")
    ap.add_argument("--short", action="store_true", help="2 s of two scenes, once: a quick check")
    args = ap.parse_args()
    if args.short:
        args.repeats = 1
    cv2.setNumThreads(1)
    source, drives = _scenes(args.short)
    params = [cv2.IMWRITE_JPEG_QUALITY, 85]
    best_render = best_total = 0.0
    jpeg_bytes = n_jpeg = 0
    for _ in range(args.repeats):
        n_img = 0
        t_render = t_total = 0.0
        for d in drives:
            rig = CameraRig.for_vehicle(d.spec.vehicle)
            t0 = time.perf_counter()
            r = DriveRenderer(d, rig)
            for i in range(len(d.t)):
                t1 = time.perf_counter()
                frames = r.frame(i)
                t2 = time.perf_counter()
                for img in frames.values():
                    buf = cv2.imencode(".jpg", img, params)[1]
                    jpeg_bytes += len(buf)
                    n_jpeg += 1
                t_render += t2 - t1
                n_img += len(frames)
            t_total += time.perf_counter() - t0
        best_render = max(best_render, n_img / t_render)
        best_total = max(best_total, n_img / t_total)

    # One scenario end to end: render, write the MCAP, read it back.
    d = drives[0]
    rig = CameraRig.for_vehicle(d.spec.vehicle)
    r = DriveRenderer(d, rig)
    images: dict[str, list[bytes]] = {c: [] for c in rig.names}
    for i in range(len(d.t)):
        for cam, img in r.frame(i).items():
            images[cam].append(cv2.imencode(".jpg", img, params)[1].tobytes())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        write_drive_mcap(d, images, path, pose_jitter_s=0.002, rig=rig)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        log = read_log(path)
        t_read = time.perf_counter() - t0
        size = path.stat().st_size
    jpeg_total = sum(len(b) for v in images.values() for b in v)

    w, h = rig.cameras[0].width, rig.cameras[0].height
    print(
        f"scenes: {source}, {len(drives)} x {len(drives[0].t)} frames x 4 cameras, {w}x{h}, JPEG q85, "
        f"cv2 {cv2.__version__}, cv2 threads {cv2.getNumThreads()}"
    )
    print(f"render only                  : {best_render:8.0f} images/s (1 core)")
    print(f"render + JPEG                : {best_total:8.0f} images/s (1 core; floor {FLOOR:.0f})")
    print(f"JPEG size                    : {jpeg_bytes / max(n_jpeg, 1):8.0f} bytes/image")
    label = f"MCAP, {log.duration_s + 0.1:.0f} s scenario"
    print(
        f"{label:29s}: {size / 1e3:8.0f} kB "
        f"(JPEG payload {jpeg_total / 1e3:.0f} kB; zstd also squeezes the repeated JPEG headers)"
    )
    print(f"MCAP write / read            : {t_write * 1e3:8.0f} ms / {t_read * 1e3:.0f} ms")
    print(f"synth estimate (450k images) : {450_000 / (2 * best_total):8.0f} s of rendering on 2 cores")
    if args.short:
        print("(short mode: the floor is reported, not enforced)")
    elif best_total < FLOOR:
        raise SystemExit(f"render + JPEG {best_total:.0f} images/s is below the {FLOOR:.0f}/s floor")


if __name__ == "__main__":
    main()
