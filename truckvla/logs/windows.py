"""Prediction windows cut from one decoded log.

A window at time t0 holds the ego's 16 history poses (t0-1.5 s .. t0) and 64 future poses
(t0+0.1 .. t0+6.4 s) on an exact 0.1 s grid, in the t0 vehicle-control-point frame (x forward,
y left, yaw counter-clockwise, yaw continuous from 0), plus references to 4 frames per camera at
t0 + frame_offsets_s (the latest frame at or before each instant).

Logged pose stamps jitter, so poses are interpolated onto the grid: positions linearly, rotation
by slerp. For the planar (yaw-only) rotation a vehicle pose carries, slerp between two yaws is
exactly linear interpolation of the unwrapped yaw, which is what is done here.

The third dimension rides beside the planar poses (`history_3d`, `future_3d`: z, roll, pitch on the same
grid; z relative to the vehicle's at t0, roll and pitch its attitude in the world frame; `pose_3d`
says whether the log has any, zeros otherwise). x, y, yaw are the horizontal projection whatever the
grade, so a window's planar columns, and the action space and metrics built on them, do not change.

A window is rejected, with the reason, when it needs a stretch the reader marked faulty (a clock step
or a TF jump, `RawLog.faults`), a gap in the vehicle's pose longer than max_gap_s, a gap in any other
moving TF link of the chain longer than max(max_gap_s, 1.5 x that link's median period), or a camera
frame it cannot have.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from truckvla.config import WindowConfig
from truckvla.logs.topics import CAMERAS
from truckvla.timebase import DT

JITTER_TOLERANCE_S = 1e-3  # a frame stamped this much after its instant still counts as "at" it
LINK_PERIODS = 1.5  # an upper TF link's gap tolerance in its own median periods (when above max_gap_s)


@dataclass(frozen=True)
class Rejection:
    file: str
    reason: str  # names the topic / field and what to fix
    window: str | None = None  # None when the whole file is rejected


@dataclass(frozen=True)
class LogWindows:
    rows: list[dict]  # one per accepted window (see window_row for the columns)
    images: dict[str, bytes]  # image id -> JPEG bytes, only the frames some window references
    rejections: list[Rejection]
    scenario_id: str | None = None  # None when the file was rejected before its scenario was known
    image_format: str = ""  # "jpeg", "png" or "jpeg+png" (per camera)


def window_times(pose_t: np.ndarray, spec: WindowConfig) -> np.ndarray:
    """t0 values on a 1/rate_hz grid whose history and future fit inside the logged poses."""
    tol = DT / 2
    history_span = (spec.history - 1) * DT
    future_span = spec.future * DT
    first = np.ceil((pose_t[0] - tol + history_span) / DT - 1e-6) * DT
    last = pose_t[-1] + tol - future_span
    if last < first:
        return np.zeros(0)
    return first + np.arange(int(np.floor((last - first) * spec.rate_hz + 1e-6)) + 1) / spec.rate_hz


def interpolate_poses(pose_t: np.ndarray, pose: np.ndarray, query_t: np.ndarray) -> np.ndarray:
    """(x, y, yaw) at query_t; linear extrapolation past the ends (callers keep it within DT/2)."""
    yaw = np.unwrap(pose[:, 2])
    out = np.empty((len(query_t), 3))
    idx = np.clip(np.searchsorted(pose_t, query_t) - 1, 0, len(pose_t) - 2)
    w = (query_t - pose_t[idx]) / (pose_t[idx + 1] - pose_t[idx])
    for col, values in enumerate((pose[:, 0], pose[:, 1], yaw)):
        out[:, col] = values[idx] + w * (values[idx + 1] - values[idx])
    return out


def to_frame(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World poses -> the frame of `origin` (x forward, y left); yaw relative, continuous."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[:, 0] - origin[0], poses[:, 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, poses[:, 2] - origin[2]], axis=1)


def _max_gap_in(pose_t: np.ndarray, start: float, end: float) -> float:
    lo = max(np.searchsorted(pose_t, start, side="right") - 1, 0)
    hi = min(np.searchsorted(pose_t, end, side="left"), len(pose_t) - 1)
    return float(np.max(np.diff(pose_t[lo : hi + 1]))) if hi > lo else 0.0


def make_windows(log, spec: WindowConfig, corpus: str, topics: dict[str, str]) -> LogWindows:
    """Cut every window of a RawLog (see truckvla.logs.mcap_reader); bad windows become Rejections.

    `topics` maps camera name -> topic, used only to name the topic in rejection reasons.
    """
    meta = log.metadata
    scenario_id = meta["scenario_id"]
    file = str(log.path)
    rows, images, rejections = [], {}, []
    decodable: dict[str, bool] = {}
    offsets = np.arange(-(spec.history - 1), spec.future + 1) * DT
    times = window_times(log.pose_t, spec)
    if not len(times):
        need = (spec.history - 1 + spec.future) * DT
        span = float(log.pose_t[-1] - log.pose_t[0])
        reason = (f"{file}: too short for a window: the poses span {span:.2f} s and one window needs "
                  f"{need:.1f} s ({spec.history} history + {spec.future} future poses at {DT} s); "
                  "record longer drives or shorten ingest.window.history/future")
        return LogWindows([], {}, [Rejection(file, reason)], scenario_id)
    for t0 in times:
        window_id = f"{scenario_id}@{t0:.1f}"
        problem = _fault_in(log, t0 + offsets[0], t0 + offsets[-1], t0, spec)
        if problem:
            rejections.append(Rejection(file, problem, window_id))
            continue
        gap = _max_gap_in(log.pose_t, t0 + offsets[0], t0 + offsets[-1])
        if gap > spec.max_gap_s:
            rejections.append(Rejection(file, f"pose topic has a {gap:.2f} s gap (max_gap_s "
                                        f"{spec.max_gap_s})", window_id))
            continue
        problem = _link_gap(log, t0 + offsets[0], t0 + offsets[-1], spec)
        if problem:
            rejections.append(Rejection(file, problem, window_id))
            continue
        image_ids, problem = camera_frames(log, t0, spec, scenario_id, topics, decodable)
        if problem:
            rejections.append(Rejection(file, problem, window_id))
            continue
        poses = window_poses(log, t0, spec)
        rows.append(window_row(window_id, corpus, meta, file, t0, poses, spec, image_ids,
                               window_attitude(log, t0, spec)))
        for image_id in image_ids:
            camera, index = image_id.split("/")[-2:]
            images[image_id] = log.camera_jpeg[camera][int(index)]
    image_format = "+".join(sorted(set(log.image_format.values())))
    return LogWindows(rows, images, rejections, scenario_id, image_format)


def _fault_in(log, start: float, end: float, t0: float, spec: WindowConfig) -> str | None:
    """The reason of the first fault (RawLog.faults) the window [start, end] needs, or None: a pose
    fault anywhere in its span, a camera fault where its frames are looked for."""
    first_frame = t0 + min(spec.frame_offsets_s) - spec.max_gap_s
    for fault in getattr(log, "faults", ()):
        a, b = (fault.start_ns - log.t0_ns) / 1e9, (fault.end_ns - log.t0_ns) / 1e9
        lo, hi = (start, end) if fault.camera is None else (first_frame, t0 + JITTER_TOLERANCE_S)
        if a <= hi and b >= lo:
            return fault.reason
    return None


def _link_gap(log, start: float, end: float, spec: WindowConfig) -> str | None:
    """A gap in a moving TF link above the vehicle's that the window's span crosses, or None."""
    for name, t in getattr(log, "link_t", {}).items():
        if len(t) < 2:
            continue
        period = float(np.median(np.diff(t)))
        allowed = max(spec.max_gap_s, LINK_PERIODS * period)
        gap = _max_gap_in(t, start, end)
        if gap > allowed:
            return (f"{name} has a {gap:.2f} s gap (max_gap_s {spec.max_gap_s}; the link is published "
                    f"every {period:.2f} s, so {allowed:.2f} s is allowed): the transform is unknown there, "
                    "not interpolated over")
    return None


def window_attitude(log, t0: float, spec: WindowConfig) -> np.ndarray | None:
    """(16 + 64, 3) z - z(t0), roll, pitch on the window's grid, or None when the log is planar."""
    if not getattr(log, "has_3d", False):
        return None
    offsets = np.arange(-(spec.history - 1), spec.future + 1) * DT
    query = np.concatenate([[t0], t0 + offsets])
    idx = np.clip(np.searchsorted(log.pose_t, query) - 1, 0, len(log.pose_t) - 2)
    w = ((query - log.pose_t[idx]) / (log.pose_t[idx + 1] - log.pose_t[idx]))[:, None]
    a, b = log.attitude[idx], log.attitude[idx + 1]
    out = a + w * (b - a)
    out[1:, 0] -= out[0, 0]
    return out[1:]


def window_poses(log, t0: float, spec: WindowConfig, future: bool = True) -> np.ndarray:
    """The window's history (and future) poses on the 0.1 s grid in the t0 frame: (16 [+ 64], 3).
    The closed loop (truckvla.closed_loop) cuts its windows from a simulated drive with this too."""
    offsets = np.arange(-(spec.history - 1), (spec.future if future else 0) + 1) * DT
    origin = interpolate_poses(log.pose_t, log.pose, np.array([t0]))[0]
    return to_frame(interpolate_poses(log.pose_t, log.pose, t0 + offsets), origin)


def camera_frames(log, t0, spec, scenario_id, topics, decodable) -> tuple[list[str], str | None]:
    """Image ids "<scenario>/<camera>/<frame index>" of the window's frames (camera-major), or the
    reason there are none. `decodable` caches, per image id, whether its bytes decode."""
    image_ids: list[str] = []
    for camera in CAMERAS:
        stamps = log.camera_t[camera]
        for offset in spec.frame_offsets_s:
            target = t0 + offset
            i = int(np.searchsorted(stamps, target + JITTER_TOLERANCE_S, side="right")) - 1
            if i < 0 or target - stamps[i] > spec.max_gap_s:
                return [], (f"{topics[camera]}: no frame within max_gap_s {spec.max_gap_s} s at or "
                            f"before t={target:.2f} s")
            image_id = f"{scenario_id}/{camera}/{i:05d}"
            jpeg = log.camera_jpeg[camera][i]
            if image_id not in decodable:
                pixels = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                decodable[image_id] = pixels is not None
            if not decodable[image_id]:
                return [], f"{topics[camera]}: frame {i} at t={stamps[i]:.2f} s is not a decodable JPEG"
            image_ids.append(image_id)
    return image_ids, None


def window_row(window_id, corpus, meta, file, t0, poses, spec: WindowConfig, image_ids,
               attitude: np.ndarray | None = None) -> dict:
    history, future = poses[: spec.history], poses[spec.history :]
    third = np.zeros((len(poses), 3)) if attitude is None else attitude
    return {
        "window_id": window_id,
        "scenario_id": meta["scenario_id"],
        "corpus": corpus,
        "family": meta.get("family", "unknown"),
        "vehicle": meta.get("vehicle", "unknown"),
        "source_file": file,
        "t0": float(t0),
        "history": history.astype(np.float32).ravel().tolist(),  # 16 x (x, y, yaw), row-major
        "future": future.astype(np.float32).ravel().tolist(),  # 64 x (x, y, yaw), row-major
        "image_ids": image_ids,  # camera-major: CAMERAS order, then frame_offsets_s order
        "history_3d": third[: spec.history].astype(np.float32).ravel().tolist(),  # 16 x (z, roll, pitch)
        "future_3d": third[spec.history :].astype(np.float32).ravel().tolist(),  # 64 x (z, roll, pitch)
        "pose_3d": attitude is not None,  # False: the log's poses are planar, the *_3d columns zeros
    }
