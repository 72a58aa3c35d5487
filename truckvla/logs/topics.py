"""Where things live in a drive log: topic names, schemas and the scenario metadata record.

The defaults describe the logs the synthetic world writes. Real logs usually name their topics
differently: override the map (e.g. from params.yaml `ingest.topics`) with `TopicMap.from_dict`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace

from truckvla.config import RIG_CAMERAS, PoseSpec

CAMERAS = RIG_CAMERAS  # the rig every log must carry: cross_left, front_wide, cross_right, front_tele
# The values of the scenario record's family and vehicle that the study knows (others are warned about).
FAMILIES = ("construction", "accident", "general")
VEHICLES = ("truck", "car")

# Image schemas by encoding: foxglove protobuf and ROS 2 (ros2msg; "pkg/Type" is read as "pkg/msg/Type").
CAMERA_SCHEMAS = ("foxglove.CompressedImage", "sensor_msgs/msg/CompressedImage")
# Pose message kinds -> the schemas of each kind the reader understands. "pose": a pose in the world
# frame (PosesInFrame: its first pose); "odometry": frame_id = world, child/body frame = vehicle;
# "transform": parent -> child transforms, chained from the world frame to the vehicle frame.
POSE_KINDS = {
    "pose": ("foxglove.PoseInFrame", "foxglove.PosesInFrame", "geometry_msgs/msg/PoseStamped"),
    "odometry": ("foxglove.Odometry", "nav_msgs/msg/Odometry"),
    "transform": ("foxglove.FrameTransform", "foxglove.FrameTransforms", "tf2_msgs/msg/TFMessage"),
}  # the keys are PoseSpec.kind's values (truckvla.config)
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

    cameras: camera name (one of `CAMERAS`) -> topic carrying compressed images (`CAMERA_SCHEMAS`);
        a mapping may be passed, it is stored as a tuple of pairs in `CAMERAS` order.
    pose: the ego pose (`PoseSpec`; a topic name alone means a foxglove.PoseInFrame in "world").
    scene: optional foxglove.SceneUpdate ground truth (None: not written / not read).
    metadata: name of the MCAP metadata record describing the scenario.
    image_format: CompressedImage.format written for camera frames.
    scene_hz: how often the writer publishes the SceneUpdate (it is bulky and mostly static).
    """

    cameras: tuple[tuple[str, str], ...] | Mapping[str, str] = field(default_factory=_default_cameras)
    pose: PoseSpec | str = field(default_factory=PoseSpec)
    scene: str | None = "/scene/objects"
    metadata: str = "scenario"
    image_format: str = "jpeg"
    scene_hz: float = 2.0

    def __post_init__(self) -> None:
        cams = dict(self.cameras)
        unknown = sorted(set(cams) - set(CAMERAS))
        if unknown:
            raise ValueError(f"cameras: unknown camera(s) {unknown}; expected names from {CAMERAS}")
        missing = [c for c in CAMERAS if c not in cams]
        if missing:
            raise ValueError(f"cameras: no topic for camera(s) {missing}")
        object.__setattr__(self, "cameras", tuple((c, str(cams[c])) for c in CAMERAS))
        if isinstance(self.pose, str):
            object.__setattr__(self, "pose", PoseSpec(topic=self.pose))
        elif isinstance(self.pose, Mapping):
            unknown = sorted(set(self.pose) - {f.name for f in fields(PoseSpec)})
            if unknown:
                raise ValueError(
                    f"pose: unknown key(s) {unknown}; expected some of {[f.name for f in fields(PoseSpec)]}"
                )
            object.__setattr__(self, "pose", PoseSpec(**self.pose))
        if not self.scene_hz > 0:
            raise ValueError("scene_hz: must be positive")

    @property
    def time_source(self) -> str:
        return self.pose.time_source

    @property
    def camera_topics(self) -> dict[str, str]:
        return dict(self.cameras)

    def camera_topic(self, camera: str) -> str:
        return self.camera_topics[camera]

    @property
    def topics(self) -> tuple[str, ...]:
        """Every topic of the map (cameras, pose, static transforms and the scene if any)."""
        out = tuple(t for _, t in self.cameras) + (self.pose.topic,)
        out += (self.pose.static_topic,) if self.pose.static_topic else ()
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
        out["pose"] = {f.name: getattr(self.pose, f.name) for f in fields(self.pose)}
        return out


DEFAULT_TOPICS = TopicMap()
