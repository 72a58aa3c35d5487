"""Checks and statistics of simulated drives: is the world physically plausible, truck vs car?

`drive_checks` is the safety audit of one drive (used by the tests); `world_validation` measures what
distinguishes the truck from the car (lane-change duration, braking, clearance to channelizing
devices, off-tracking); `plot_world_validation` draws it.
"""

from __future__ import annotations

import numpy as np

from truckvla.world.road import paved_bounds, road_curvature, to_road
from truckvla.world.scenarios import Scenario, closure_band
from truckvla.world.types import CarGeometry, Drive, TruckGeometry
from truckvla.world.vehicles import (
    box_outline,
    boxes_overlap,
    footprint_boxes,
    limits_for,
    point_box_distance,
    steer_axle_xy,
    trailer_axle_xy,
)

DEVICES = ("cone", "barrel", "barrier", "flare", "arrow_board")
SCENE = ("stopped_car", "emergency", "pedestrian")


def ego_boxes(drive: Drive) -> np.ndarray:
    """(N, K, 5) footprint boxes of the ego (tractor + trailer, or car)."""
    return footprint_boxes(drive.ego, drive.trailer_yaw, drive.spec.vehicle)


def ego_road_coords(drive: Drive) -> tuple[np.ndarray, np.ndarray]:
    """(s, d) of the VCP per frame."""
    s0, _ = to_road(drive.road, drive.ego[:1, 0], drive.ego[:1, 1])
    s_guess = s0[0] + np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(drive.ego[:, :2], axis=0).T))])
    return to_road(drive.road, drive.ego[:, 0], drive.ego[:, 1], s_guess)


def _static_boxes(objs) -> np.ndarray:
    return np.array([[o.x, o.y, o.yaw, o.size[0] / 2, o.size[1] / 2] for o in objs]).reshape(-1, 5)


def _actor_boxes(actors) -> np.ndarray:
    """(N, A, 5) per-frame boxes of actors."""
    if not actors:
        return np.zeros((0, 0, 5))
    poses = np.stack([a.poses for a in actors], 1)
    half = np.array([[a.size[0] / 2, a.size[1] / 2] for a in actors])
    return np.concatenate([poses, np.broadcast_to(half, poses.shape[:2] + (2,))], -1)


def drive_checks(drive: Drive, scn: Scenario, margin: float = 0.15) -> dict:
    """Frames with a violation (closure, off the pavement, touching an object or traffic: all should be
    0) and the extremes of the dynamics (max decel, lateral accel, speed) next to the vehicle limits."""
    boxes = ego_boxes(drive)
    n, k = boxes.shape[:2]
    s_vcp, _ = ego_road_coords(drive)
    pts = box_outline(boxes).reshape(n, -1, 2)
    ps, pd = to_road(drive.road, pts[..., 0], pts[..., 1], np.repeat(s_vcp[:, None], pts.shape[1], 1))
    out = {}
    closed = np.zeros(n, dtype=bool)
    for c in scn.closures:
        lo, hi = closure_band(scn, c, ps)
        inside = (ps >= c.s_full) & (ps <= c.s_end) & (pd > lo) & (pd < hi)
        closed |= inside.any(1)
    out["closure_frames"] = int(closed.sum())
    lo, hi = paved_bounds(drive.road)
    out["offroad_frames"] = int(((pd < lo) | (pd > hi)).any(1).sum())
    obstacles = [o for o in drive.statics if o.kind in DEVICES]
    ob = _static_boxes(obstacles)
    hit = np.zeros(n, dtype=bool)
    if len(ob):
        hit |= boxes_overlap(boxes[:, :, None, :], ob[None, None], margin / 2).any((1, 2))
    still = [a.kind in SCENE or np.ptp(a.poses[:, :2], 0).max() == 0.0 for a in drive.actors]
    scene = [a for a, st in zip(drive.actors, still, strict=True) if st]
    moving = [a for a, st in zip(drive.actors, still, strict=True) if not st]
    sb = _actor_boxes(scene)
    if sb.size:
        hit |= boxes_overlap(boxes[:, :, None, :], sb[:, None], margin / 2).any((1, 2))
    out["object_frames"] = int(hit.sum())
    tb = _actor_boxes(moving)
    out["traffic_frames"] = (
        int(boxes_overlap(boxes[:, :, None, :], tb[:, None]).any((1, 2)).sum()) if tb.size else 0
    )
    lim = limits_for(drive.spec.vehicle)
    v = drive.ego[:, 3]
    acc = np.diff(v) / np.diff(drive.t)
    yaw_rate = np.diff(np.unwrap(drive.ego[:, 2])) / np.diff(drive.t)
    out["max_decel"] = float(max(-acc.min(), 0.0))
    out["max_accel"] = float(acc.max())
    out["max_lat_accel"] = float(np.abs(0.5 * (v[1:] + v[:-1]) * yaw_rate).max())
    out["max_speed"] = float(v.max())
    out["limits"] = lim
    return out


# ---------------------------------------------------------------------------------------------
# truck vs car statistics


def lane_changes(drive: Drive, s=None, d=None) -> list[tuple[float, float]]:
    """(start time, duration) of each lane change: the lateral motion (|dd/dt| > 0.1 m/s) around
    every crossing of a lane line by the VCP."""
    if s is None:
        s, d = ego_road_coords(drive)
    w = drive.road.lane_width
    t = drive.t
    lane = np.floor(d / w)
    dd = np.gradient(d, t)
    moving = np.abs(dd) > 0.1
    out = []
    for i in np.flatnonzero(np.diff(lane) != 0):
        a = i
        while a > 0 and moving[a - 1]:
            a -= 1
        b = i + 1
        while b < len(t) - 1 and moving[b]:
            b += 1
        if a > 0 and b < len(t) - 1:  # only changes seen from start to end
            out.append((float(t[a]), float(t[b] - t[a])))
    return sorted(set(out))


def work_zone_clearance(drive: Drive) -> np.ndarray:
    """Per frame passing devices: the smallest gap (m) between the ego footprint and a cone/barrel
    beside it (a device within the footprint's longitudinal extent)."""
    devices = [o for o in drive.statics if o.kind in ("cone", "barrel")]
    if not devices:
        return np.zeros(0)
    boxes = ego_boxes(drive)
    dev = np.array([[o.x, o.y, 0.5 * o.size[0]] for o in devices])
    dist = point_box_distance(dev[None, None, :, 0], dev[None, None, :, 1], boxes[:, :, None, :]) - dev[:, 2]
    # beside: the device projects onto the box's length
    f = np.stack([np.cos(boxes[..., 2]), np.sin(boxes[..., 2])], -1)
    along = ((dev[None, None, :, :2] - boxes[:, :, None, :2]) * f[:, :, None, :]).sum(-1)
    beside = np.abs(along) <= boxes[:, :, None, 3]
    gap = np.where(beside, dist, np.inf).min((1, 2))
    return gap[np.isfinite(gap) & (gap < 3.0)]


def off_tracking(drive: Drive) -> np.ndarray:
    """Per frame on a curve (|kappa| > 1/2500): radial offset of the rearmost axle's path inside the
    steer axle's path (SAE J695-style), from the road-frame lateral positions of both axles."""
    road = drive.road
    truck = drive.spec.vehicle == "truck"
    s_vcp, _ = ego_road_coords(drive)
    g = TruckGeometry() if truck else None
    wheelbase = g.wheelbase if truck else CarGeometry().wheelbase
    front = steer_axle_xy(drive.ego[:, :3], wheelbase)
    rear = trailer_axle_xy(drive.ego[:, :3], drive.trailer_yaw, g) if truck else drive.ego[:, :2]
    sf, df = to_road(road, front[:, 0], front[:, 1], s_vcp)
    sr, dr = to_road(road, rear[:, 0], rear[:, 1], s_vcp)
    kappa = np.interp(sr, road.s, road_curvature(road))
    ok = (np.abs(kappa) > 1 / 2500) & (sr > sf[0]) & (np.abs(np.gradient(df, drive.t)) < 0.05)
    d_front_at_rear = np.interp(sr, sf, df)
    return ((dr - d_front_at_rear) * np.sign(kappa))[ok]


def _stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"n": 0, "mean": float("nan"), "p10": float("nan"), "p90": float("nan")}
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "p10": float(np.percentile(x, 10)),
        "p90": float(np.percentile(x, 90)),
    }


def drive_samples(drive: Drive) -> dict:
    """One drive's contribution to `world_validation`, JSON-ready: the synth shards write these and
    `validation_from_samples` merges them."""
    return {
        "scenario_id": drive.spec.scenario_id,
        "vehicle": drive.spec.vehicle,
        "lane_change_s": [float(dur) for _, dur in lane_changes(drive)],
        "max_decel_mps2": float(max(-np.diff(drive.ego[:, 3]).min() / np.diff(drive.t).min(), 0.0)),
        "work_zone_clearance_m": [float(x) for x in work_zone_clearance(drive)],
        "off_tracking_m": [float(x) for x in off_tracking(drive)],
    }


def validation_from_samples(samples: list[dict]) -> dict:
    """`world_validation` of the drives whose `drive_samples` these are, in any order: the drives are
    taken sorted by scenario_id, so the means do not depend on which process made which."""
    samples = sorted(samples, key=lambda d: d["scenario_id"])
    report = {}
    for vehicle in ("truck", "car"):
        ds = [d for d in samples if d["vehicle"] == vehicle]
        if not ds:
            continue
        report[vehicle] = {
            "drives": len(ds),
            "lane_change_s": _stats([x for d in ds for x in d["lane_change_s"]]),
            "max_decel_mps2": _stats([d["max_decel_mps2"] for d in ds]),
            "work_zone_clearance_m": _stats([x for d in ds for x in d["work_zone_clearance_m"]]),
            "off_tracking_m": _stats([x for d in ds for x in d["off_tracking_m"]]),
        }
    return report


def world_validation(drives: list[Drive]) -> dict:
    """Truck vs car: lane-change duration, max deceleration, lateral clearance to cones/barrels
    passing a work zone, off-tracking on curves. Each entry has n, mean, p10, p90."""
    return validation_from_samples([drive_samples(d) for d in drives])


def plot_world_validation(report: dict, path_png) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("lane_change_s", "lane change (s)"),
        ("max_decel_mps2", "max decel per drive (m/s²)"),
        ("work_zone_clearance_m", "clearance to devices (m)"),
        ("off_tracking_m", "off-tracking on curves (m)"),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(12, 3))
    vehicles = [v for v in ("truck", "car") if v in report]
    for ax, (key, title) in zip(axes, panels, strict=True):
        for i, v in enumerate(vehicles):
            st = report[v][key]
            ax.bar(i, st["mean"], color=("tab:orange", "tab:blue")[i], alpha=0.8)
            ax.errorbar(
                i, st["mean"], yerr=[[st["mean"] - st["p10"]], [st["p90"] - st["mean"]]], color="k", capsize=4
            )
        ax.set_xticks(range(len(vehicles)), vehicles)
        ax.set_title(title, fontsize=9)
    fig.suptitle("embedded world: truck vs car (mean, p10-p90)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path_png, dpi=100)
    plt.close(fig)
