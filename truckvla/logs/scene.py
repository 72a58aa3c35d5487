"""The logged scene of one drive, as a planning scorer needs it, from the log's `/scene/objects`.

A log's foxglove.SceneUpdate messages (truckvla.world.mcap_writer; RawLog.scene) carry, per message:
the entity "road" (lane lines and road edges as line strips), "statics" (one cube per static object),
"actor/<j>" (one cube per actor, the same id for the same actor in every message) and "ego" (the
tractor and the trailer cubes of a truck, one cube for a car). This module turns those messages into a
`LoggedScene`: the static boxes, each actor's track over the messages' stamps, the road lines, and the
ego trailer's articulation (hitch angle) at any time, interpolated between messages.

The synthetic logs publish the scene at `TopicMap.scene_hz` (2 Hz); actors move smoothly, so linear
interpolation between messages 0.5 s apart is within a few centimetres at highway speed (a 2 m/s^2
manoeuvre moves 2 x 0.25^2 / 2 = 6 cm off the chord). A log without a scene, or whose scene has no
ego entity, is not scorable: `read_scene` raises `SceneMissing` with the reason, never a guess.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from truckvla.logs.mcap_reader import RawLog

EGO, STATICS, ROAD, ACTOR_PREFIX = "ego", "statics", "road", "actor/"


class SceneMissing(ValueError):
    """The log has no scene ground truth a scorer can use: `path` and why."""

    def __init__(self, path, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"{path}: {reason}")

    def __reduce__(self):
        return (type(self), (self.path, self.reason))


@dataclass(frozen=True)
class ActorTrack:
    """One actor over the scene messages that show it (world frame)."""

    id: str  # entity id, "actor/<j>"
    t: np.ndarray  # (K,) seconds on the log's clock (RawLog.t0_ns origin), increasing
    pose: np.ndarray  # (K, 3) x, y, yaw (yaw unwrapped along the track)
    size: np.ndarray  # (2,) length, width

    def at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) poses and (T,) validity at `times`: linear in x, y and the unwrapped yaw between
        messages, constant-velocity extrapolation up to `max_extrapolation_s` past the last one."""
        times = np.asarray(times, dtype=float)
        if len(self.t) == 1:
            return np.repeat(self.pose, len(times), 0), np.abs(times - self.t[0]) <= MAX_EXTRAPOLATION_S
        i = np.clip(np.searchsorted(self.t, times) - 1, 0, len(self.t) - 2)
        w = (times - self.t[i]) / (self.t[i + 1] - self.t[i])
        out = self.pose[i] + w[:, None] * (self.pose[i + 1] - self.pose[i])
        valid = (times >= self.t[0] - MAX_EXTRAPOLATION_S) & (times <= self.t[-1] + MAX_EXTRAPOLATION_S)
        return out, valid


MAX_EXTRAPOLATION_S = 1.0  # an actor is taken to be where its track leads this long past its last message


@dataclass(frozen=True)
class LoggedScene:
    path: str
    metadata: dict[str, str]  # the scenario record (RawLog.metadata)
    statics: np.ndarray  # (S, 5) boxes x, y, yaw, half_length, half_width (the first message's)
    static_heights: np.ndarray  # (S,)
    actors: tuple[ActorTrack, ...]
    lines: tuple[np.ndarray, ...]  # (P, 2) road lines in the writer's order (right edge .. left edge)
    ego_t: np.ndarray  # (E,) stamps of the messages with an ego entity
    ego_yaw: np.ndarray  # (E,) tractor (or car) yaw, unwrapped
    trailer_yaw: np.ndarray  # (E,) trailer yaw, unwrapped; NaN for a car
    static_kind: tuple[str, ...] | None = None  # class of each static box, where the tracks carry one
    ego_xy: np.ndarray | None = None  # (E, 2) centre of the ego's (tractor's) cube, where the scene has it
    articulation_from_t: float = -np.inf  # before it the trailer yaw is an estimate still settling

    @property
    def articulated(self) -> bool:
        return bool(np.isfinite(self.trailer_yaw).all())

    def hitch_angle(self, t: float) -> float:
        """Articulation tractor yaw - trailer yaw at time t (rad, left turn positive), interpolated."""
        if not self.articulated:
            raise ValueError(f"{self.path}: the ego is not a tractor-semitrailer (one ego cube)")
        gamma = (self.ego_yaw - self.trailer_yaw + np.pi) % (2 * np.pi) - np.pi
        return float(np.interp(t, self.ego_t, gamma))

    def actor_boxes(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, A, 5) boxes of every actor at `times` and (T, A) validity (False where unseen)."""
        times = np.asarray(times, dtype=float)
        boxes = np.zeros((len(times), len(self.actors), 5))
        valid = np.zeros((len(times), len(self.actors)), dtype=bool)
        for j, track in enumerate(self.actors):
            pose, ok = track.at(times)
            boxes[:, j, :3] = pose
            boxes[:, j, 3:] = track.size / 2
            valid[:, j] = ok
        return boxes, valid


def read_scene(log: RawLog) -> LoggedScene:
    """The scene of a decoded log (read_log(..., read_scene=True)); SceneMissing when it has none."""
    if not len(log.scene):
        raise SceneMissing(
            log.path,
            "no scene ground truth: the log has no foxglove.SceneUpdate messages on the scene topic "
            "(ingest.topics.scene; the synthetic world writes /scene/objects). Recorded drives carry "
            "no ground truth of the objects around the ego, so they cannot be scored",
        )
    order = np.argsort(log.scene_t, kind="stable")
    tracks: dict[str, list] = {}
    ego_t, ego_yaw, trailer_yaw, ego_xy = [], [], [], []
    statics = None
    lines: tuple[np.ndarray, ...] = ()
    for k in order:
        snap, t = log.scene[k], float(log.scene_t[k])
        ids = np.array(snap.entity)
        if statics is None and (ids == STATICS).any():
            statics = snap.boxes[ids == STATICS]
        if not lines and snap.lines:
            lines = snap.lines
        ego = snap.boxes[ids == EGO]
        if len(ego):
            ego_t.append(t)
            ego_yaw.append(ego[0, 2])
            ego_xy.append(ego[0, :2])
            trailer_yaw.append(ego[1, 2] if len(ego) > 1 else np.nan)
        for i in np.flatnonzero(np.char.startswith(ids.astype(str), ACTOR_PREFIX)):
            tracks.setdefault(str(ids[i]), []).append((t, snap.boxes[i]))
    if not ego_t:
        raise SceneMissing(log.path, "the scene messages have no 'ego' entity, so the ego's articulation "
                                     "and footprint at t0 are unknown")
    statics = np.zeros((0, 6)) if statics is None else statics
    trailer_yaw = np.array(trailer_yaw)
    actors = tuple(_track(name, rows) for name, rows in sorted(tracks.items()))
    return LoggedScene(
        path=str(log.path),
        metadata=dict(log.metadata),
        statics=np.concatenate([statics[:, :3], statics[:, 3:5] / 2], 1),
        static_heights=statics[:, 5].copy(),
        actors=actors,
        lines=tuple(lines),
        ego_t=np.array(ego_t),
        ego_yaw=np.unwrap(np.array(ego_yaw)),
        trailer_yaw=np.unwrap(trailer_yaw) if np.isfinite(trailer_yaw).all() else trailer_yaw,
        ego_xy=np.array(ego_xy).reshape(-1, 2),
    )


def _track(name: str, rows: list) -> ActorTrack:
    t = np.array([r[0] for r in rows])
    boxes = np.array([r[1] for r in rows])
    pose = boxes[:, :3].copy()
    pose[:, 2] = np.unwrap(pose[:, 2])
    return ActorTrack(name, t, pose, boxes[0, 3:5].copy())
