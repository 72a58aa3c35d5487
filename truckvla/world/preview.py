"""A PNG montage of one moment of a drive: the four cameras and a bird's-eye view (BEV).

Works from any log (`preview_png("drive.mcap", "out.png")`, through `read_log`) or from a simulated
`Drive` directly. The BEV is centred on the ego at time t, heading up: the road's lines and the
objects come from the log's foxglove.SceneUpdate ground truth when it has one (a real log without
it shows the trajectory only), the ego's logged past (1.5 s, grey) and future (6.4 s, magenta, a dot
per second) from the pose topic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from truckvla.logs.mcap_reader import RawLog, SceneSnapshot, decode_jpeg, read_log, scene_snapshot
from truckvla.logs.topics import DEFAULT_TOPICS, TopicMap
from truckvla.world.types import CAMERAS, Drive, TruckGeometry

FUTURE_S = 6.4
HISTORY_S = 1.5
_ROW = ("cross_left", "front_wide", "front_tele", "cross_right")
_TILE = (256, 192)  # width, height of one camera tile
_BEV_H = 232
_BEV_BACK = 25.0  # metres shown behind the ego; ahead: the future's length + 20 m (at least 80 m)


@dataclass
class _View:
    title: str
    t: float
    images: dict[str, np.ndarray | None]
    pose_t: np.ndarray
    pose: np.ndarray
    snapshot: SceneSnapshot | None
    snapshot_t: float | None
    vehicle: str


def _interp_pose(pose_t: np.ndarray, pose: np.ndarray, t: np.ndarray) -> np.ndarray:
    yaw = np.unwrap(pose[:, 2])
    return np.stack(
        [np.interp(t, pose_t, pose[:, 0]), np.interp(t, pose_t, pose[:, 1]), np.interp(t, pose_t, yaw)],
        axis=-1,
    )


def _default_t(pose_t: np.ndarray, snap_t: np.ndarray | None) -> float:
    lo, hi = float(pose_t[0]), float(pose_t[-1])
    t = min(0.5 * (lo + hi), hi - FUTURE_S)
    t = max(t, min(lo + HISTORY_S, hi))
    if snap_t is not None and len(snap_t):
        t = float(snap_t[np.argmin(np.abs(snap_t - t))])
    return t


def _view_from_log(log: RawLog, t: float | None) -> _View:
    t = _default_t(log.pose_t, log.scene_t) if t is None else float(t)
    images: dict[str, np.ndarray | None] = {}
    for cam in CAMERAS:
        stamps = log.camera_t[cam]
        i = int(np.searchsorted(stamps, t + 1e-3, side="right")) - 1
        images[cam] = decode_jpeg(log.camera_jpeg[cam][max(i, 0)], path=log.path, topic=cam)
    snap = log.scene_at(t)
    snap_t = float(log.scene_t[np.argmin(np.abs(log.scene_t - t))]) if snap is not None else None
    meta = log.metadata
    title = (
        f"{meta.get('scenario_id', log.path.name)} | {meta.get('family', '?')} | {meta.get('vehicle', '?')}"
    )
    return _View(title, t, images, log.pose_t, log.pose, snap, snap_t, meta.get("vehicle", "truck"))


def _view_from_drive(drive: Drive, t: float | None, rig) -> _View:
    from truckvla.world.cameras import CameraRig, render_frame
    from truckvla.world.mcap_writer import road_entity, scene_update

    tt = np.asarray(drive.t, dtype=float)
    t = _default_t(tt, None) if t is None else float(t)
    i = int(np.clip(np.searchsorted(tt, t + 1e-3, side="right") - 1, 0, len(tt) - 1))
    rig = rig or CameraRig.for_vehicle(drive.spec.vehicle)
    images = dict(render_frame(drive, i, rig))
    _, snap = scene_snapshot(
        scene_update(drive, i, road=road_entity(drive), truck=getattr(rig, "truck", None))
    )
    spec = drive.spec
    title = f"{spec.scenario_id} | {spec.family} | {spec.vehicle}"
    return _View(
        title,
        float(tt[i]),
        images,
        tt,
        np.asarray(drive.ego, dtype=float)[:, :3],
        snap,
        float(tt[i]),
        spec.vehicle,
    )


class _Bev:
    """Ego-centred top view, the ego's heading pointing right, its left up."""

    def __init__(self, origin: np.ndarray, width: int, height: int, ahead: float):
        self.x0, self.y0, self.yaw = (float(v) for v in origin)
        self.ppm = min(8.0, width / (_BEV_BACK + ahead))
        self.w, self.h = width, height
        self.c, self.s = math.cos(self.yaw), math.sin(self.yaw)

    def px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        dx, dy = xy[:, 0] - self.x0, xy[:, 1] - self.y0
        fwd, left = self.c * dx + self.s * dy, -self.s * dx + self.c * dy
        return np.stack([(_BEV_BACK + fwd) * self.ppm, self.h / 2 - left * self.ppm], -1)

    def ipx(self, xy: np.ndarray) -> np.ndarray:
        return np.rint(np.clip(self.px(xy), -1e5, 1e5) * 16).astype(np.int32)


def _box_corners(b: np.ndarray) -> np.ndarray:
    x, y, yaw, length, width = b[:5]
    c, s = math.cos(yaw), math.sin(yaw)
    loc = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    return np.stack([x + c * loc[:, 0] - s * loc[:, 1], y + s * loc[:, 0] + c * loc[:, 1]], -1)


def _draw_bev(view: _View, width: int) -> np.ndarray:
    h = _BEV_H
    img = np.empty((h, width, 3), np.uint8)
    img[:] = (70, 118, 78)
    lo, hi = float(view.pose_t[0]), float(view.pose_t[-1])
    fut_t = np.arange(view.t, min(hi, view.t + FUTURE_S) + 1e-9, 0.1)
    ego = _interp_pose(view.pose_t, view.pose, np.array([view.t]))[0]
    fut = _interp_pose(view.pose_t, view.pose, fut_t)[:, :2]
    reach = float(np.hypot(*(fut[-1] - ego[:2]))) if len(fut) else 0.0
    bev = _Bev(ego, width, h, max(80.0, reach + 20.0))
    snap = view.snapshot
    if snap is not None and len(snap.lines) >= 2:
        outer = np.concatenate([snap.lines[0], snap.lines[-1][::-1]])
        cv2.fillPoly(img, [bev.ipx(outer)], (88, 88, 86), cv2.LINE_AA, 4)
        for k, (line, col) in enumerate(zip(snap.lines, snap.line_colors, strict=True)):
            dashed = 0 < k < len(snap.lines) - 1 and col == (200, 200, 200)
            pts = bev.ipx(line)
            if dashed:
                for a in range(0, len(pts) - 1, 2):
                    cv2.polylines(img, [pts[a : a + 2]], False, (230, 230, 230), 1, cv2.LINE_AA, 4)
            else:
                cv2.polylines(img, [pts], False, col, 1, cv2.LINE_AA, 4)
    if snap is not None:
        for b, col, ent in zip(snap.boxes, snap.colors, snap.entity, strict=True):
            if ent == "ego":
                continue
            colour = tuple(int(c) for c in col)
            if max(b[3], b[4]) * bev.ppm < 4:  # cones, flares: a visible dot rather than a sub-pixel box
                centre = tuple(int(v) for v in bev.ipx(b[:2])[0])
                cv2.circle(img, centre, 2 * 16, colour, -1, cv2.LINE_AA, 4)
                continue
            pts = bev.ipx(_box_corners(b))
            cv2.fillConvexPoly(img, pts, colour, cv2.LINE_AA, 4)
            cv2.polylines(img, [pts], True, (20, 20, 20), 1, cv2.LINE_AA, 4)
    # Trajectory: past (grey) and the logged future the model must predict (magenta).
    past_t = np.arange(max(lo, view.t - HISTORY_S), view.t + 1e-9, 0.1)
    if len(past_t) > 1:
        cv2.polylines(
            img,
            [bev.ipx(_interp_pose(view.pose_t, view.pose, past_t)[:, :2])],
            False,
            (160, 160, 160),
            2,
            cv2.LINE_AA,
            4,
        )
    # The ego: boxes from the scene snapshot when it has them at this instant, else from the pose.
    ego_boxes = (
        [b for b, e in zip(snap.boxes, snap.entity, strict=True) if e == "ego"] if snap is not None else []
    )
    if not ego_boxes or view.snapshot_t is None or abs(view.snapshot_t - view.t) > 0.051:
        g = TruckGeometry()
        front, rear = (
            (g.wheelbase + g.tractor_front_overhang, g.tractor_rear_overhang)
            if view.vehicle == "truck"
            else (3.75, 1.05)
        )
        mid = (front - rear) / 2
        ego_boxes = [
            np.array(
                [
                    ego[0] + mid * math.cos(ego[2]),
                    ego[1] + mid * math.sin(ego[2]),
                    ego[2],
                    front + rear,
                    2.6 if view.vehicle == "truck" else 1.85,
                ]
            )
        ]
    for k, b in enumerate(ego_boxes):
        pts = bev.ipx(_box_corners(b))
        cv2.fillConvexPoly(img, pts, (60, 60, 220) if k == 0 else (225, 225, 225), cv2.LINE_AA, 4)
        cv2.polylines(img, [pts], True, (10, 10, 10), 1, cv2.LINE_AA, 4)
    if len(fut_t) > 1:
        cv2.polylines(img, [bev.ipx(fut)], False, (200, 40, 220), 2, cv2.LINE_AA, 4)
        for j in range(10, len(fut), 10):
            cv2.circle(
                img, tuple(int(v) for v in bev.ipx(fut[j])[0]), 3 * 16, (200, 40, 220), -1, cv2.LINE_AA, 4
            )
    note = (
        f"bird's-eye view: past {HISTORY_S} s (grey), logged future {min(FUTURE_S, hi - view.t):.1f} s "
        f"(magenta, dot per s), {bev.ppm:.1f} px/m"
    )
    if view.snapshot_t is not None and abs(view.snapshot_t - view.t) > 0.051:
        note += f"; objects at t = {view.snapshot_t:.2f} s"
    elif view.snapshot is None:
        note += "; no SceneUpdate in the log"
    cv2.putText(img, note, (6, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _compose(view: _View) -> np.ndarray:
    tw, th = _TILE
    tiles = []
    for cam in _ROW:
        src = view.images.get(cam)
        tile = (
            np.full((th, tw, 3), 40, np.uint8)
            if src is None
            else cv2.resize(
                src, (tw, th), interpolation=cv2.INTER_NEAREST if src.shape[1] * 2 == tw else cv2.INTER_AREA
            )
        )
        cv2.putText(tile, cam, (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(tile, cam, (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    cams = np.concatenate(tiles, axis=1)
    body = np.concatenate([cams, _draw_bev(view, cams.shape[1])], axis=0)
    bar = np.full((24, body.shape[1], 3), 30, np.uint8)
    cv2.putText(
        bar,
        f"{view.title} | t = {view.t:.2f} s",
        (8, 17),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return np.concatenate([bar, body], axis=0)


def preview_image(
    source: RawLog | Drive | str | Path,
    *,
    t: float | None = None,
    rig=None,
    topic_map: TopicMap = DEFAULT_TOPICS,
) -> np.ndarray:
    """The montage as a BGR array (see `preview_png`)."""
    if isinstance(source, str | Path):
        source = read_log(source, topic_map)
    view = _view_from_drive(source, t, rig) if isinstance(source, Drive) else _view_from_log(source, t)
    return _compose(view)


def preview_png(
    source: RawLog | Drive | str | Path,
    out_png,
    *,
    t: float | None = None,
    rig=None,
    topic_map: TopicMap = DEFAULT_TOPICS,
) -> Path:
    """Write the cameras at time t (seconds on the log's clock; default mid-log, on a scene update)
    and the BEV with the ego's 6.4 s future from t to `out_png`. `source` is a RawLog, a Drive or
    the path of an MCAP log (read with `topic_map`)."""
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), preview_image(source, t=t, rig=rig, topic_map=topic_map)):
        raise OSError(f"could not write {out}")
    return out
