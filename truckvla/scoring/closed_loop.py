"""Closed-loop scores of one drive (truckvla.closed_loop) in its scenario's scoring scene.

The whole driven part of the drive (from the policy's take-over to the end) is scored as one rollout
by planning_score.score_rollout, with the traffic as it reacted to this drive, not as logged:

  Truck-PDMS (closed loop) = NC x DAC x (5 TTC + 5 EP + 2 C) / 12, every term as planning_score defines
  it, over the drive; EP against the expert driver's progress on the same spec over the same interval.

Beside it, the events a closed loop is for, from both footprints (tractor and trailer) at every step:
  collision             the ego touches a vehicle, pedestrian or stopped vehicle (any fault; not one
                        already touching at the take-over)
  static_collision      it touches a sign, barrier or arrow board
  closed_intrusion_m2   the swept envelope's area inside a closed region (work zone or incident)
  road_edge_m2          its area beyond the travelled way's edges (shoulder and beyond)
  device_strikes, device_clearance_m   channelizing devices struck; the smallest clearance to one
  progress_ratio        progress along the road over the expert's (EP before clipping)
  comfort_violations    steps at which a comfort or stability limit of score.comfort is exceeded
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from truckvla.config import ScoreConfig
from truckvla.scoring.planning_score import WindowScene, comfort_steps, score_rollout
from truckvla.scoring.scene import ScoringScene
from truckvla.scoring.tracker import Rollout
from truckvla.timebase import DT
from truckvla.world.vehicles import box_corners, boxes_overlap, footprint_boxes

EVENTS = ("collision", "static_collision", "closed_intrusion_m2", "road_edge_m2", "progress_ratio",
          "comfort_violations")


def agent_boxes(actors, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, A, 5) boxes, (T, A) validity and (T, A, 2) velocities (forward differences, the last step
    repeated) of actors with poses (A, T, 3)."""
    poses = np.asarray(poses, dtype=float)
    half = np.array([[a.size[0] / 2, a.size[1] / 2] for a in actors]).reshape(-1, 2)
    boxes = np.concatenate([poses, np.broadcast_to(half[:, None], (*poses.shape[:2], 2))], -1)
    boxes = boxes.transpose(1, 0, 2)
    valid = np.isfinite(boxes).all(-1)
    velocity = np.zeros((*boxes.shape[:2], 2))
    if len(boxes) > 1:
        velocity[:-1] = (boxes[1:, :, :2] - boxes[:-1, :, :2]) / DT
        velocity[-1] = velocity[-2]
    return np.nan_to_num(boxes, nan=1e9), valid, np.nan_to_num(velocity)


def progress_m(scene: ScoringScene, xy: np.ndarray) -> float:
    """Distance along the road from the first to the last of the points (N, 2)."""
    s = scene.progress(xy[[0, -1]])
    return float(s[1] - s[0])


def score_drive(states: np.ndarray, tracking_error: np.ndarray, actors, actor_poses: np.ndarray,
                scene: ScoringScene, cfg: ScoreConfig, expert_progress: float) -> dict:
    """Scores of a driven interval: states (T, 7) (tracker STATE), the actors' poses (A, T, 3) over the
    same steps."""
    boxes, valid, velocity = agent_boxes(actors, actor_poses)
    ws = WindowScene(boxes, valid, velocity, scene.logged.statics, scene.is_device, scene)
    scores = score_rollout(Rollout(states, tracking_error), ws, cfg, expert_progress)
    fp = footprint_boxes(states[:, :3], states[:, 3], "truck")
    touching = boxes_overlap(fp[:, :, None, :], boxes[:, None, :, :]).any(1) & valid  # (T, A)
    statics = scene.logged.statics[~scene.is_device]
    static_touch = boxes_overlap(fp[:, :, None, :], statics[None, None]).any(1) if len(statics) else None
    envelope = shapely.union_all(shapely.polygons(box_corners(fp)).ravel())
    closed = shapely.union_all(scene.closed) if scene.closed else None
    progress = scores["progress_m"]
    return {
        **scores,
        "collision": float((touching & ~touching[0]).any()),
        "static_collision": float(static_touch is not None and (static_touch & ~static_touch[0]).any()),
        "closed_intrusion_m2": 0.0 if closed is None else float(shapely.intersection(envelope, closed).area),
        "road_edge_m2": float(shapely.difference(envelope, scene.lanes).area),
        "progress_ratio": progress / expert_progress if expert_progress > cfg.min_progress_m else math.nan,
        "comfort_violations": comfort_violations(states, cfg),
    }


def comfort_violations(states: np.ndarray, cfg: ScoreConfig) -> int:
    """Steps at which any comfort or stability limit is exceeded (the C term's checks, per step)."""
    return int((~comfort_steps(states, cfg)[0]).sum())
