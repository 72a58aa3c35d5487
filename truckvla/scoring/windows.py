"""Score the plans of one prediction window in its log's scene: the logged future (the reference,
whose simulated progress EP is measured against) and any number of predicted trajectories."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from truckvla.config import ScoreConfig
from truckvla.logs.mcap_reader import RawLog, read_log
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.scene import read_scene
from truckvla.logs.topics import DEFAULT_TOPICS, TopicMap
from truckvla.logs.windows import interpolate_poses
from truckvla.scoring.planning_score import score_rollout, window_scene
from truckvla.scoring.scene import ScoringScene, scoring_scene
from truckvla.scoring.tracker import Rollout, initial_state, local_to_world, track

LOGGED = "logged"  # the key of the logged future among a window's plans


@dataclass(frozen=True)
class LoadedLog:
    log: RawLog
    scene: ScoringScene


def load_log(path, topic_map: TopicMap = DEFAULT_TOPICS, scenarios: ScenarioTable | None = None) -> LoadedLog:
    """The log and its scoring scene; LogError (unreadable) or SceneMissing (no usable scene)."""
    log = read_log(path, topic_map, read_scene=True, scenarios=scenarios)
    return LoadedLog(log, scoring_scene(read_scene(log), log.pose[:, :2]))


@dataclass(frozen=True)
class WindowResult:
    scores: dict[str, dict]  # plan key -> score_rollout's dict
    rollouts: dict[str, Rollout]
    origin: np.ndarray  # (3,) world pose of the window's t0 frame


def score_window(loaded: LoadedLog, t0: float, history: np.ndarray, future: np.ndarray,
                 plans: dict[str, np.ndarray], cfg: ScoreConfig) -> WindowResult:
    """history (16, 3), future (64, 3) and every plan (64, 3) in the t0 frame, as in windows.parquet."""
    log, scene = loaded.log, loaded.scene
    origin = interpolate_poses(log.pose_t, log.pose, np.array([t0]))[0]
    init = initial_state(history, origin, scene.logged.hitch_angle(t0))
    ws = window_scene(scene, t0, len(future), origin[:2])
    rollouts = {LOGGED: track(local_to_world(future, origin), init, cfg.tracker)}
    scores = {LOGGED: score_rollout(rollouts[LOGGED], ws, cfg, None)}
    for key, plan in plans.items():
        rollouts[key] = track(local_to_world(plan, origin), init, cfg.tracker)
        scores[key] = score_rollout(rollouts[key], ws, cfg, scores[LOGGED]["progress_m"])
    return WindowResult(scores, rollouts, origin)
