"""Where things live in a drive log: topic names, schemas and the scenario metadata record.

The defaults describe the logs the synthetic world writes. Real logs usually name their topics
differently: override the map (e.g. from params.yaml `ingest.topics`) with `TopicMap.from_dict`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace

CAMERAS = ("cross_left", "front_wide", "cross_right", "front_tele")  # the rig every log must carry
# The values of the scenario record's family and vehicle that the study knows (others are warned about).
FAMILIES = ("construction", "accident", "general")
VEHICLES = ("truck", "car")

CAMERA_SCHEMA = "foxglove.CompressedImage"
# Pose schemas the reader understands (the writer uses PoseInFrame).
POSE_SCHEMAS = (
    "foxglove.PoseInFrame",
    "foxglove.PosesInFrame",
    "foxglove.FrameTransform",
    "foxglove.FrameTransforms",
    "foxglove.Odometry",
)
SCENE_SCHEMA = "foxglove.SceneUpdate"
# Keys of the scenario metadata record: written for every synthetic log; the reader requires
# REQUIRED_METADATA_KEYS (world_seed and duration_s only exist for synthetic drives).
METADATA_KEYS = ("scenario_id", "family", "vehicle", "world_seed", "duration_s")
REQUIRED_METADATA_KEYS = ("scenario_id", "family", "vehicle")


def default_camera_topic(camera: str) -> str:
    return f"/camera/{camera}/compressed"


def _default_cameras() -> tuple[tuple[str, str], ...]:
    return tuple((c, default_camera_topic(c)) for c in CAMERAS)


@dataclass(frozen=True)
class TopicMap:
    """Topic names and conventions of one family of logs (hashable, picklable).

    cameras: camera name (one of `CAMERAS`) -> topic carrying foxglove.CompressedImage; a mapping
        may be passed, it is stored as a tuple of pairs in `CAMERAS` order.
    pose: topic of the ego vehicle-control-point pose (one of `POSE_SCHEMAS`), at ~10 Hz.
    scene: optional foxglove.SceneUpdate ground truth (None: not written / not read).
    metadata: name of the MCAP metadata record describing the scenario.
    frame_id: the fixed frame poses and scene entities are expressed in.
    pose_child_frame: for FrameTransform(s) pose topics, the child frame that is the ego VCP
        (None: any / the first transform of each message).
    time_source: "header" (the message's own timestamp; log_time where it is unset) or "log_time".
    image_format: CompressedImage.format written for camera frames.
    scene_hz: how often the writer publishes the SceneUpdate (it is bulky and mostly static).
    """

    cameras: tuple[tuple[str, str], ...] | Mapping[str, str] = field(default_factory=_default_cameras)
    pose: str = "/ego/pose"
    scene: str | None = "/scene/objects"
    metadata: str = "scenario"
    frame_id: str = "world"
    pose_child_frame: str | None = None
    time_source: str = "header"
    image_format: str = "jpeg"
    scene_hz: float = 2.0

    def __post_init__(self) -> None:
        cams = dict(self.cameras)
        unknown = sorted(set(cams) - set(CAMERAS))
        if unknown:
            raise ValueError(f"TopicMap.cameras: unknown camera(s) {unknown}; expected names from {CAMERAS}")
        missing = [c for c in CAMERAS if c not in cams]
        if missing:
            raise ValueError(f"TopicMap.cameras: no topic for camera(s) {missing}")
        object.__setattr__(self, "cameras", tuple((c, str(cams[c])) for c in CAMERAS))
        if self.time_source not in ("header", "log_time"):
            raise ValueError(f"TopicMap.time_source must be 'header' or 'log_time', not {self.time_source!r}")
        if not self.scene_hz > 0:
            raise ValueError("TopicMap.scene_hz must be positive")

    @property
    def camera_topics(self) -> dict[str, str]:
        return dict(self.cameras)

    def camera_topic(self, camera: str) -> str:
        return self.camera_topics[camera]

    @property
    def topics(self) -> tuple[str, ...]:
        """Every topic of the map (cameras, pose, then the scene if any)."""
        out = tuple(t for _, t in self.cameras) + (self.pose,)
        return out + ((self.scene,) if self.scene else ())

    @classmethod
    def from_dict(cls, overrides: Mapping | None = None) -> TopicMap:
        """The default map with some entries overridden; `cameras` may name only some cameras."""
        overrides = dict(overrides or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown topic-map key(s) {unknown}; expected some of {sorted(known)}")
        base = cls()
        if "cameras" in overrides:
            cams = base.camera_topics
            cams.update(dict(overrides.pop("cameras") or {}))
            overrides["cameras"] = cams
        return replace(base, **overrides)

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["cameras"] = self.camera_topics
        return out


DEFAULT_TOPICS = TopicMap()
