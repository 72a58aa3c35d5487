"""Typed study configuration: `params.yaml` validated into frozen dataclasses.

`params.yaml` holds one section per stage (the `default` profile) plus `profiles:`, a mapping of
profile name -> partial overrides of those sections. `profile:` names the active one. Loading
merges the active profile's overrides into the base sections and validates every key and type;
errors name the key path, the expected type and what was found.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from truckvla.timebase import N_FUTURE, N_HISTORY, RATE_HZ

PROFILES = ("smoke", "default", "paper")
DEVICE_SPEC = re.compile(r"auto|cpu|cuda(:\d+)?")  # compute.device


class ParamsError(ValueError):
    """A params.yaml problem; the message names the key path and the fix."""


def _positive(name: str, value: float) -> None:
    if value <= 0:
        raise ValueError(f"{name}: must be > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if value < 0:
        raise ValueError(f"{name}: must be >= 0, got {value!r}")


@dataclass(frozen=True)
class CorpusMix:
    construction: int = 0  # scenarios of the construction-zone family
    accident: int = 0  # scenarios of the accident-scene family
    general: int = 0  # scenarios of the general-driving family

    def __post_init__(self):
        for f in dataclasses.fields(self):
            _non_negative(f.name, getattr(self, f.name))

    @property
    def total(self) -> int:
        return self.construction + self.accident + self.general


@dataclass(frozen=True)
class SynthConfig:
    enabled: bool  # false when real logs are configured in ingest.sources: writes no files
    base_seed: int  # root of every scenario's world seed
    duration_s: float  # logged length of each scenario
    image_width: int  # camera resolution, pixels
    image_height: int
    jpeg_quality: int  # 1-100
    pose_jitter_s: float  # std of pose timestamp jitter written to the log (exercises ingest interpolation)
    workers: int  # processes; 0 = one per CPU core
    car: CorpusMix  # Base pretraining corpus, car ego with the car rig
    targeted: CorpusMix  # long-tail truck corpus (accident + construction)
    general: CorpusMix  # general truck driving corpus
    test: CorpusMix  # held-out truck test corpus, scenario-disjoint from all training corpora

    def __post_init__(self):
        _positive("duration_s", self.duration_s)
        _positive("image_width", self.image_width)
        _positive("image_height", self.image_height)
        _non_negative("pose_jitter_s", self.pose_jitter_s)
        _non_negative("workers", self.workers)
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: must be in 1..100, got {self.jpeg_quality}")


@dataclass(frozen=True)
class PoseSpec:
    """Where and how a log carries the ego vehicle-control-point pose (params `ingest.topics.pose`).

    topic: the pose topic (~10 Hz or faster); kind: what its messages are (the schemas of each kind:
        truckvla.logs.topics.POSE_KINDS).
    world_frame: the fixed frame the poses are expressed in ("world", "map", "odom").
    vehicle_frame: the vehicle's frame: the child frame of odometry and of the transform chain
        (other transforms on the topic, e.g. sensor mounts, are ignored); a pose-kind message must
        not be expressed in it.
    time_source: the clock every topic of the log is read by: "header" (each message's own stamp;
        log_time where it is unset) or "log_time" (the recorder's receive time).
    static_topic: transform kind: the topic of static transforms (ROS 2: "/tf_static"), or None.
    """

    topic: str = "/ego/pose"
    kind: Literal["pose", "odometry", "transform"] = "pose"
    world_frame: str = "world"
    vehicle_frame: str = "base_link"
    time_source: Literal["header", "log_time"] = "header"
    static_topic: str | None = None

    def __post_init__(self) -> None:
        for key in ("kind", "time_source"):
            allowed = typing.get_args(typing.get_type_hints(PoseSpec)[key])
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key}: expected one of {list(allowed)}, got {getattr(self, key)!r}")
        for key in ("topic", "world_frame", "vehicle_frame"):
            if not isinstance(getattr(self, key), str) or not getattr(self, key):
                raise ValueError(f"{key}: must be a non-empty string, got {getattr(self, key)!r}")
        if self.world_frame == self.vehicle_frame:
            raise ValueError(f"vehicle_frame: must differ from world_frame (both {self.world_frame!r})")
        if self.static_topic is not None and self.kind != "transform":
            raise ValueError(
                f"static_topic: only transform poses have static transforms (kind is {self.kind!r})"
            )


@dataclass(frozen=True)
class TopicsConfig:
    cameras: dict[str, str]  # camera name (cross_left, front_wide, cross_right, front_tele) -> image topic
    pose: PoseSpec  # ego pose: topic, kind, world_frame, vehicle_frame, time_source, static_topic
    metadata: str  # name of the MCAP metadata record holding the scenario description


@dataclass(frozen=True)
class WindowConfig:
    rate_hz: float  # prediction windows per second of log (the paper evaluates at 1 Hz)
    history: int  # history poses ending at t0: must be truckvla.timebase.N_HISTORY
    future: int  # future poses after t0: must be truckvla.timebase.N_FUTURE
    frame_offsets_s: tuple[float, ...]  # camera frames per window, relative to t0 (nearest at or before)
    max_gap_s: float  # longest tolerated gap between logged poses, or age of a camera frame

    def __post_init__(self):
        _positive("rate_hz", self.rate_hz)
        for key, fixed in (("history", N_HISTORY), ("future", N_FUTURE)):
            if getattr(self, key) != fixed:
                raise ValueError(f"{key}: the action space has {fixed} poses here (truckvla.timebase), "
                                 f"got {getattr(self, key)}; set it to {fixed}")
        _positive("max_gap_s", self.max_gap_s)
        if any(o > 0 for o in self.frame_offsets_s):
            raise ValueError("frame_offsets_s: offsets must be <= 0 (frames at or before t0)")


@dataclass(frozen=True)
class IngestConfig:
    # corpus (car, targeted, general, test) -> its logs: a directory (of MCAP files and ROS 2 bag
    # directories, at any depth), one bag directory, or one log file (truckvla.logs.files)
    sources: dict[str, str]
    topics: TopicsConfig
    window: WindowConfig
    # fail the stage on the first rejected file instead of skipping it; also rejects a log one of whose
    # topics' clocks disagrees with the others' by more than clock_tolerance_s (otherwise a warning)
    strict: bool
    workers: int  # processes; 0 = one per CPU core
    # CSV/parquet: log file name or scenario_id -> family, vehicle (truckvla.logs.scenarios); inside a source
    # directory, so that dvc reruns ingest when it changes. None: every log carries a scenario record.
    scenario_table: str | None = None
    # header stamps vs log_time (truckvla.logs.clocks): how far a topic's stamps may step against its
    # receive order (more: those messages are dropped and the windows needing them rejected), and a topic's
    # clock offset differ from the log's (more: reported per topic)
    clock_tolerance_s: float = 0.2
    # a TF or pose sample farther than this from the line through its neighbours is a jump no vehicle
    # drives (two publishers of one link, a relocalisation): the windows across it are rejected
    jump_tolerance_m: float = 0.5

    def __post_init__(self):
        missing = {"car", "targeted", "general", "test"} - set(self.sources)
        if missing:
            raise ValueError(f"sources: missing corpora {sorted(missing)}")
        _non_negative("workers", self.workers)
        _positive("clock_tolerance_s", self.clock_tolerance_s)
        _positive("jump_tolerance_m", self.jump_tolerance_m)


@dataclass(frozen=True)
class SplitConfig:
    seed: int  # seeds the train/val partition and the budget draws
    val_fraction: float  # share of each training corpus's scenarios held out for validation
    budgets: tuple[int, ...]  # training-set sizes (scenarios) for the data-efficiency sweep
    draws: int  # independent subsets per budget
    sources: tuple[str, ...]  # corpora the budget subsets are drawn from

    def __post_init__(self):
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction: must be in (0, 1), got {self.val_fraction}")
        for b in self.budgets:
            _positive("budgets", b)
        _positive("draws", self.draws)


@dataclass(frozen=True)
class ExpertConfig:
    """The flow-matching action expert (truckvla.expert); a checkpoint records it and refuses others."""

    d_model: int  # width of the action tokens (64 / chunk of them)
    n_layers: int  # blocks of self-attention (action tokens), cross-attention (context), MLP
    n_heads: int  # attention heads; must divide d_model
    ffn_mult: int  # MLP hidden width = ffn_mult * d_model
    n_fourier: int  # Fourier frequencies per scalar input (accel, curvature, flow time)
    sample_steps: int  # Euler steps K of the sampler on an even grid over flow time [0, 1]
    prior: Literal["none", "turn_rate"] = "none"  # centre of the flow's noise (truckvla.expert, "Flow space")
    flow_scale: Literal["unit", "fitted"] = "unit"  # per-waypoint noise scale, fitted on the Base corpus
    ego_input: bool = False  # the 16 history poses also enter every action token (not only via attention)
    chunk: int = 1  # waypoints per action token (64 / chunk tokens); it must divide the 64

    def __post_init__(self):
        for name in ("d_model", "n_layers", "n_heads", "ffn_mult", "n_fourier", "sample_steps", "chunk"):
            _positive(name, getattr(self, name))
        if self.d_model % self.n_heads:
            raise ValueError(f"n_heads: must divide d_model={self.d_model}, got {self.n_heads}")
        if self.prior not in ("none", "turn_rate"):
            raise ValueError(f"prior: must be 'none' or 'turn_rate', got {self.prior!r}")
        if self.flow_scale not in ("unit", "fitted"):
            raise ValueError(f"flow_scale: must be 'unit' or 'fitted', got {self.flow_scale!r}")
        if not isinstance(self.ego_input, bool):
            raise ValueError(f"ego_input: must be true or false, got {self.ego_input!r}")


def _check_val_early(steps_list: tuple[int, ...], steps: int) -> None:
    bad = [s for s in steps_list if not 0 < s < steps]
    if bad:
        raise ValueError(f"val_early: steps must lie in (0, steps={steps}), got {bad}")


@dataclass(frozen=True, kw_only=True)
class LoopConfig:
    """What every training loop shares (truckvla.loop): optimizer, schedule, budget, batches, validation."""

    steps: int  # the update budget: optimizer steps of the run (the same for every run of a stage)
    batch_size: int  # windows per step
    lr: float  # peak AdamW learning rate
    weight_decay: float  # AdamW decoupled weight decay (matrices only)
    warmup_steps: int  # linear warm-up from 0, then cosine decay to min_lr_ratio * lr at `steps`
    min_lr_ratio: float  # floor of the cosine schedule, as a share of lr
    grad_clip: float  # max global gradient norm; 0 disables clipping
    val_every: int  # validate (seeded-noise ADE@6.4s) every n steps, plus at the start and the end
    val_max_windows: int  # validation windows, evenly spread over the val scenarios; 0 = all
    val_samples: int  # seeded noise draws per validation window (ADE averaged over them)
    seed: int  # step s's batch, noise and flow times come from (seed, s): resumable, reproducible
    val_seed: int  # seed of the fixed validation noise (the same for every model: matched noise)
    threads: int  # torch CPU threads; 0 = one per core
    val_early: tuple[int, ...] = ()  # also validate after these steps (selection inside a short curve)

    def __post_init__(self):
        _check_val_early(self.val_early, self.steps)
        for name in ("steps", "batch_size", "lr", "val_every", "val_samples"):
            _positive(name, getattr(self, name))
        for name in ("weight_decay", "warmup_steps", "grad_clip", "val_max_windows", "threads"):
            _non_negative(name, getattr(self, name))
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio: must be in [0, 1], got {self.min_lr_ratio}")
        if self.warmup_steps >= self.steps:
            raise ValueError(f"warmup_steps: must be < steps={self.steps}, got {self.warmup_steps}")


@dataclass(frozen=True, kw_only=True)
class TrainConfig(LoopConfig):
    """One training run of the expert (truckvla.training)."""

    tau_beta: float  # flow times 0.999 (1 - u), u ~ Beta(tau_beta, 1): 1 = uniform, > 1 more near the noise
    checkpoint_every: int  # write the resumable last checkpoint every n steps (and at the end)
    ema_decay: float = 0.0  # validate/keep an exponential moving average of the weights; 0 = off

    def __post_init__(self):
        super().__post_init__()
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay: must be in [0, 1), got {self.ema_decay}")
        for name in ("tau_beta", "checkpoint_every"):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class BaseConfig:
    """Stage `base`: the passenger-car pretrained expert (the embedded default's off-the-shelf model)."""

    corpus: str  # training corpus of the manifest (its train split trains, its val split selects)
    train: TrainConfig


@dataclass(frozen=True)
class SFTConfig:
    """Stage `sft`: Targeted, General and General->Targeted truck SFT, all starting from Base."""

    train: TrainConfig  # the common update budget of every SFT run (the sweep reuses it unchanged)


BACKBONE_RUNTIMES = ("openvino", "torch")  # how a backbone runs on a CPU (truckvla.backbones)


@dataclass(frozen=True)
class EmbedConfig:
    """Stage `embed`: the frozen backbone (truckvla.backbones) and its context cache (truckvla.cache)."""

    backbone: str  # frozen encoder, a name of truckvla.backbones.BACKBONES (default efficientnet_lite0)
    grid: int  # image tokens per image = grid x grid (average-pooled cells of the last feature map)
    dim: int  # token width d after the fixed, seeded orthogonal channel reduction (multiple of 32)
    seed: int  # seeds that reduction; with grid, dim and the weights it makes the backbone id
    input_height: int  # images are resized to input_height x input_width before the backbone
    input_width: int
    batch_windows: int  # windows per worker task (16 images each; one backbone forward per window)
    shard_windows: int  # windows per safetensors shard of the cache
    workers: int  # processes, each with one torch thread; 0 = one per CPU core
    online: bool = False  # run even a cacheable backbone inside training/eval (truckvla.cache.OnlineContext)
    runtime: str = "openvino"  # the backbone's CPU route: openvino | torch (same features, not in the id)

    def __post_init__(self):
        for name in ("grid", "dim", "input_height", "input_width", "batch_windows", "shard_windows"):
            _positive(name, getattr(self, name))
        _non_negative("workers", self.workers)
        if self.grid > 4:
            raise ValueError(f"grid: must be in 1..4 (16 x grid^2 image tokens), got {self.grid}")
        if self.dim % 32 or self.dim < 64:
            raise ValueError(f"dim: must be a multiple of 32 and >= 64, got {self.dim}")
        if self.runtime not in BACKBONE_RUNTIMES:
            raise ValueError(f"runtime: must be {' or '.join(BACKBONE_RUNTIMES)}, got {self.runtime!r}")


@dataclass(frozen=True)
class SteerMLPConfig:
    """FVS / final-action residual MLP size (the residual's hidden width is solved to FVS's count)."""

    width: int  # per-waypoint token width
    layers: int  # hidden layers

    def __post_init__(self):
        _positive("width", self.width)
        _positive("layers", self.layers)


@dataclass(frozen=True)
class SteerTransformerConfig:
    """FVS / final-action residual Transformer size (the residual's ffn width is solved to FVS's count)."""

    width: int  # per-waypoint token width
    layers: int  # self-attention blocks over the 64 waypoint tokens
    heads: int  # attention heads; must divide width
    ffn_width: int  # feed-forward width of each block

    def __post_init__(self):
        for name in ("width", "layers", "heads", "ffn_width"):
            _positive(name, getattr(self, name))
        if self.width % self.heads:
            raise ValueError(f"heads: must divide width={self.width}, got {self.heads}")


@dataclass(frozen=True, kw_only=True)
class SteerTrainConfig(LoopConfig):
    """The update budget and optimizer shared by all four Stage II models (truckvla.steer_training); each
    step's windows get one frozen and one steered rollout from the same noise."""


@dataclass(frozen=True)
class FVSConfig:
    """Stage `fvs`: Flow Velocity Steering and the final-action residual on the frozen Targeted SFT expert.

    L = lambda_b L_bridge + lambda_t L_traj + lambda_nr L_nr + regularization * mean |correction|^2, with
    the bridge target eta beta ((x* - x_k) / max(R_k, R_min) - v_k) (truckvla.steering)."""

    alpha: float  # steering strength: x_{k+1} = x_k + dtau (v_k + alpha dv_k); 0 = the frozen SFT sampler
    lambda_b: float  # weight of the bridge loss
    lambda_t: float  # weight of the trajectory imitation loss E_theta
    lambda_nr: float  # weight of the no-regression hinge [E_theta - E_SFT]_+
    beta: float  # scale of the bridge target
    R_min: float  # floor of the remaining flow time R_k in the bridge target
    regularization: float  # weight of the correction magnitude (mean dv^2; FAR: mean delta^2)
    traj_action_weight: float  # E: weight of the mean squared normalized action error
    traj_position_weight: float  # E: weight of the decoded trajectory's mean position error (m)
    eta_quantile: float  # eta = clip(frozen ADE / this quantile of it over the training set, 0, 1)
    eta_max_windows: int  # training windows the quantile is computed on (evenly spread); 0 = all
    far_bound: float  # the final-action residual's bound: |delta| <= far_bound (normalized units)
    n_fourier: int  # Fourier frequencies of tau in FVS's input
    gradient: Literal["exact", "detached"]  # through the frozen expert's Jacobian, or detached states
    mlp: SteerMLPConfig
    transformer: SteerTransformerConfig
    train: SteerTrainConfig

    def __post_init__(self):
        for name in (
            "alpha",
            "lambda_b",
            "lambda_t",
            "lambda_nr",
            "beta",
            "regularization",
            "traj_action_weight",
            "traj_position_weight",
            "eta_max_windows",
        ):
            _non_negative(name, getattr(self, name))
        for name in ("R_min", "far_bound", "n_fourier"):
            _positive(name, getattr(self, name))
        if not 0 < self.eta_quantile <= 1:
            raise ValueError(f"eta_quantile: must be in (0, 1], got {self.eta_quantile}")


@dataclass(frozen=True)
class EvalConfig:
    """Stage `eval` (and the sweep members' test score): the test protocol of docs/protocol.md#test-set."""

    windows_per_scenario: int  # every test scenario contributes exactly this many windows
    seeds: tuple[int, ...]  # inference-noise seeds; a seed's noise is shared by every method
    candidates: int  # K_cand of the oracle best-of metrics (K_cand = 1 is candidate 0 of these)
    workers: int  # processes of one torch thread each (the numbers do not depend on it); 0 = one per core

    def __post_init__(self):
        _positive("windows_per_scenario", self.windows_per_scenario)
        if len(self.seeds) < 2 or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds: need >= 2 distinct seeds (for a sample std), got {list(self.seeds)}")
        if self.candidates < 2:
            raise ValueError(f"candidates: the oracle needs >= 2 candidates, got {self.candidates}")
        _non_negative("workers", self.workers)


@dataclass(frozen=True)
class TrackerConfig:
    """The tracking controller of the score stage's non-reactive simulation (truckvla.scoring.tracker)."""

    preview_time_s: float  # lateral preview length Lp = max(preview_min_m, v * preview_time_s)
    preview_min_m: float
    damping: float  # zeta of the lateral error's return to the path
    speed_gain: float  # 1/s, on the speed error
    position_gain: float  # 1/s^2, on the along-path position error against the plan's timing
    brake_max: float  # m/s^2, hardest deceleration the tracker commands
    accel_max: float  # m/s^2, hardest acceleration it commands

    def __post_init__(self):
        for name in ("preview_time_s", "preview_min_m", "damping", "brake_max", "accel_max"):
            _positive(name, getattr(self, name))
        for name in ("speed_gain", "position_gain"):
            _non_negative(name, getattr(self, name))


@dataclass(frozen=True)
class ComfortConfig:
    """Truck-PDMS comfort and stability limits (truckvla.scoring.planning_score): C = 1 when all hold."""

    lon_accel_min: float  # m/s^2 (negative: braking)
    lon_accel_max: float  # m/s^2
    lat_accel_max: float  # m/s^2
    lon_jerk_max: float  # m/s^3, absolute
    yaw_rate_max: float  # rad/s, absolute
    yaw_accel_max: float  # rad/s^2, absolute
    rollover_threshold_g: float  # static rollover threshold of the loaded semitrailer, in g
    rollover_margin_min: float  # required 1 - |a_lat| / (threshold g) at every step

    def __post_init__(self):
        if not self.lon_accel_min < 0 < self.lon_accel_max:
            raise ValueError(f"lon_accel_min: must be < 0 < lon_accel_max, got {self.lon_accel_min}, "
                             f"{self.lon_accel_max}")
        for name in ("lat_accel_max", "lon_jerk_max", "yaw_rate_max", "yaw_accel_max",
                     "rollover_threshold_g"):
            _positive(name, getattr(self, name))
        if not 0 <= self.rollover_margin_min < 1:
            raise ValueError(f"rollover_margin_min: must be in [0, 1), got {self.rollover_margin_min}")


@dataclass(frozen=True)
class MapSpec:
    """A Lanelet2 map for scoring (params `score.map` for every test log; a scenario table's `map` and
    `map_origin` columns per log): the .osm and the geodetic origin of the frame the log's poses are in,
    by the projector that maps lat/lon to that frame (truckvla.scoring.road_map)."""

    path: str
    origin: tuple[float, ...]  # lat, lon (degrees) of the poses' frame's (0, 0)
    projector: Literal["local_cartesian", "utm"] = "local_cartesian"  # east-north-up, or UTM less the origin

    def __post_init__(self):
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))
        if len(self.origin) != 2 or not (-90 <= self.origin[0] <= 90 and -180 <= self.origin[1] <= 180):
            raise ValueError(f"origin: expected [lat, lon] in degrees, got {list(self.origin)}")
        if self.projector not in ("local_cartesian", "utm"):
            raise ValueError(f"projector: expected local_cartesian or utm, got {self.projector!r}")


@dataclass(frozen=True)
class TracksSpec:
    """The topic of the other agents and static objects (params `score.tracks`): kind scene_update is a
    foxglove.SceneUpdate of cubes (the world's /scene/objects), detection3d a vision_msgs/msg/
    Detection3DArray, tracked_objects an autoware_perception_msgs/msg/TrackedObjects
    (truckvla.scoring.tracks)."""

    topic: str
    kind: Literal["scene_update", "detection3d", "tracked_objects"] = "scene_update"

    def __post_init__(self):
        kinds = typing.get_args(typing.get_type_hints(TracksSpec)["kind"])
        if self.kind not in kinds:
            raise ValueError(f"kind: expected one of {list(kinds)}, got {self.kind!r}")


@dataclass(frozen=True)
class ScoreConfig:
    """Stage `score`: Truck-PDMS of every evaluated rollout in its logged test scene (data/score/)."""

    ttc_bound_s: float  # a time to collision below this (constant-velocity projection) fails TTC
    ttc_step_s: float  # spacing of the projection instants over (0, ttc_bound_s]
    stopped_speed: float  # m/s: below it the ego (or an agent) counts as stopped (at-fault rules)
    min_progress_m: float  # expert progress below this makes EP = 1 (nothing to progress against)
    comfort: ComfortConfig
    tracker: TrackerConfig
    figure_windows: int  # test windows drawn in the qualitative footprint figure
    map: MapSpec | None = None  # the Lanelet2 map of test logs whose scenario-table row names none
    tracks: TracksSpec | None = None  # None: the SceneUpdate on ingest.topics.scene

    def __post_init__(self):
        for name in ("ttc_bound_s", "ttc_step_s", "stopped_speed", "figure_windows"):
            _positive(name, getattr(self, name))
        _non_negative("min_progress_m", self.min_progress_m)
        if self.ttc_step_s > self.ttc_bound_s:
            raise ValueError(f"ttc_step_s: must be <= ttc_bound_s={self.ttc_bound_s}, got {self.ttc_step_s}")


# the rig's cameras, in their order (truckvla.logs.topics.CAMERAS: that module imports this one)
RIG_CAMERAS = ("cross_left", "front_wide", "cross_right", "front_tele")


@dataclass(frozen=True)
class DriverConfig:
    """An external driving policy the closed loop drives over alpasim's egodriver gRPC contract
    (params `closed_loop.drivers.<name>`, truckvla/egodriver.py, docs/closed_loop.md)."""

    address: str  # host:port (or unix:///path) of its EgodriverService
    # the rig's camera (CAMERAS) -> the driver's logical camera id; only the cameras named are declared and
    # sent; None = every camera under its own name; {} = none (a driver that reads egomotion only)
    cameras: dict[str, str] | None = None
    timeout_s: float = 10.0  # per call: a call that takes longer fails the drive ("timed out")
    session_timeout_s: float = 60.0  # get_version and start_session, when a driver may load its model
    retries: int = 2  # an unreachable driver (gRPC UNAVAILABLE) is called again this many times per call

    def __post_init__(self):
        if not self.address:
            raise ValueError("address: expected host:port of the driver's EgodriverService")
        unknown = sorted(set(self.cameras or {}) - set(RIG_CAMERAS))
        if unknown:
            raise ValueError(f"cameras: {unknown} are not cameras of the rig {list(RIG_CAMERAS)}")
        for name in ("timeout_s", "session_timeout_s"):
            _positive(name, getattr(self, name))
        _non_negative("retries", self.retries)

    @property
    def camera_map(self) -> dict[str, str]:
        """The rig's camera -> the driver's id, in the rig's order."""
        given = dict.fromkeys(RIG_CAMERAS) if self.cameras is None else self.cameras
        return {c: (given[c] or c) for c in RIG_CAMERAS if c in given}


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Stage `closed_loop`: every method drives the test scenarios in the world (truckvla.closed_loop)."""

    replan_hz: float  # replanning ticks per second; the tracker follows each plan until the next tick
    seeds: int  # noise seeds: the first n of eval.seeds, one noise draw per tick and seed
    scenarios_per_family: int  # test scenarios driven per family (the first by id); 0 = every one
    workers: int  # processes of one torch thread each (the numbers do not depend on it); 0 = one per core
    # external drivers, each a method row after the catalog's: name -> its egodriver service
    drivers: dict[str, DriverConfig] = dataclasses.field(default_factory=dict)
    # also drive the non-privileged PDM-Closed-style reference planner (truckvla/reference_planner.py),
    # a method row after the catalog's
    reference: bool = False

    def __post_init__(self):
        _positive("replan_hz", self.replan_hz)
        steps = RATE_HZ / self.replan_hz  # log-rate steps per plan
        if abs(steps - round(steps)) > 1e-9 or not 1 <= round(steps) <= 64:
            raise ValueError(f"replan_hz: must be 10 / n Hz for a whole number n of 0.1 s steps in 1..64 "
                             f"(a plan is 6.4 s), e.g. 2.0 or 1.0; got {self.replan_hz}")
        _positive("seeds", self.seeds)
        _non_negative("scenarios_per_family", self.scenarios_per_family)
        _non_negative("workers", self.workers)
        for name in self.drivers:
            if not name or "/" in name:
                raise ValueError(f"drivers: {name!r} is not a method name (a drive's directory)")

    @property
    def steps_per_plan(self) -> int:
        return round(RATE_HZ / self.replan_hz)


@dataclass(frozen=True)
class PaperClaims:
    """The paper's headline numbers the report compares this run with (reference values, not results);
    every one is a % reduction of the second method's error by the first."""

    sft_vs_base_ade_pct: float  # Targeted SFT vs Base, full-horizon ADE
    sft_vs_base_fde_pct: float  # ... FDE
    fvs_vs_sft_ade_pct: float  # FVS (Transformer, the paper's headline FVS) vs Targeted SFT, ADE@6.4s
    fvs_vs_sft_fde_pct: float  # ... FDE@6.4s
    fvs_vs_far_mlp_ade_pct: float  # FVS vs the final-action residual, MLP variants, ADE@6.4s
    fvs_vs_far_transformer_ade_pct: float  # ... Transformer variants
    fvs_vs_sft_min_ade_pct: float  # FVS (Transformer) vs Targeted SFT, oracle best-of-16 minADE@6.4s
    targeted_vs_general_pct: tuple[float, ...]  # targeted vs general at matched budgets: [low, high]
    targeted_vs_large_general_pct: float  # Targeted SFT vs General SFT trained on a much larger corpus
    general_corpus_ratio: float  # that general corpus over the targeted one, in scenarios

    def __post_init__(self):
        if len(self.targeted_vs_general_pct) != 2:
            got = list(self.targeted_vs_general_pct)
            raise ValueError(f"targeted_vs_general_pct: expected [low, high], got {got}")


@dataclass(frozen=True)
class ReportConfig:
    """Stage `report`: tables, figures and the paper-vs-this-run claims (data/report/)."""

    qualitative_windows: int  # test windows shown in the qualitative figure
    paper: PaperClaims

    def __post_init__(self):
        _positive("qualitative_windows", self.qualitative_windows)


@dataclass(frozen=True)
class DaskConfig:
    address: str  # scheduler of an existing cluster (tcp://host:8786); empty = start a LocalCluster
    n_workers: int  # LocalCluster worker processes, one stage task each

    def __post_init__(self):
        _positive("n_workers", self.n_workers)


@dataclass(frozen=True)
class RetrainConfig:
    """The scheduled retraining flow (pipeline/retrain.py): where new logs arrive and where they go."""

    drop_dir: str  # new MCAP logs arrive as <drop_dir>/<corpus>/*.mcap, corpus one of car, targeted, general
    accepted_dir: str  # accepted logs, <accepted_dir>/<corpus>/*.mcap, read by ingest as extra corpus logs
    quarantine_dir: str  # logs that failed their checks, each beside a <name>.reason.json
    cron: str  # cron schedule of the served deployment (five fields)
    timezone: str  # time zone of the cron schedule

    def __post_init__(self):
        if len(self.cron.split()) != 5:
            raise ValueError(f"cron: expected five fields (minute hour day month weekday), got {self.cron!r}")
        dirs = {"drop_dir": self.drop_dir, "accepted_dir": self.accepted_dir,
                "quarantine_dir": self.quarantine_dir}
        for name, value in dirs.items():
            if not value:
                raise ValueError(f"{name}: must be a directory path, got an empty string")
        if len(set(dirs.values())) != len(dirs):
            raise ValueError(f"drop_dir, accepted_dir and quarantine_dir must differ, got {dirs}")


@dataclass(frozen=True)
class RegistryConfig:
    model_name: str  # MLflow registered model holding the study's FVS policy versions
    alias: str  # alias of the best version; moved only when a new version beats it on ADE@6.4s

    def __post_init__(self):
        for name in ("model_name", "alias"):
            if not getattr(self, name):
                raise ValueError(f"{name}: must not be empty")


@dataclass(frozen=True)
class OrchestrationConfig:
    """The Prefect study flow over the DVC stages (pipeline/flows.py) and retraining (pipeline/retrain.py)."""

    task_runner: Literal["threads", "dask"]  # where stage tasks run: a thread pool or a Dask cluster
    max_workers: int  # threads runner: stage tasks at once
    dask: DaskConfig
    retries: int  # extra attempts of a failed stage task
    retry_delay_s: float  # exponential backoff: the n-th retry waits retry_delay_s * 2^(n-1)
    log_dir: str  # one log file per stage task
    retrain: RetrainConfig
    registry: RegistryConfig

    def __post_init__(self):
        _positive("max_workers", self.max_workers)
        _non_negative("retries", self.retries)
        _non_negative("retry_delay_s", self.retry_delay_s)


@dataclass(frozen=True)
class ComputeConfig:
    """Where torch runs, for every stage that runs a model (truckvla/device.py)."""

    device: str  # auto | cpu | cuda | cuda:N
    amp: bool  # bf16 autocast of the forward passes on CUDA
    # cap torch, MKL, oneDNN, OpenVINO, numpy and OpenBLAS at AVX2 on x86-64, so every x86 host gives the
    # same bits (truckvla/numerics.py reads it from params.yaml before those load; docs/perf.md)
    reproducible: bool = True

    def __post_init__(self):
        if not DEVICE_SPEC.fullmatch(self.device):
            raise ValueError(f"device: expected auto, cpu, cuda or cuda:N, got {self.device!r}")


@dataclass(frozen=True)
class Params:
    profile: Literal["smoke", "default", "paper"]  # the active profile
    shards: tuple[int, ...]  # synth's and embed's matrix members, 0..n-1 (base only: BASE_ONLY)
    compute: ComputeConfig
    synth: SynthConfig
    ingest: IngestConfig
    split: SplitConfig
    embed: EmbedConfig
    expert: ExpertConfig
    base: BaseConfig
    sft: SFTConfig
    fvs: FVSConfig
    eval: EvalConfig
    score: ScoreConfig
    closed_loop: ClosedLoopConfig
    report: ReportConfig
    orchestration: OrchestrationConfig

    def __post_init__(self):
        if list(self.shards) != list(range(len(self.shards))) or not self.shards:
            raise ValueError(f"shards: must list 0, 1, ..., n-1 for n shards (e.g. [0, 1, 2]), got "
                             f"{list(self.shards)}")
        if self.closed_loop.seeds > len(self.eval.seeds):
            raise ValueError(f"closed_loop.seeds: {self.closed_loop.seeds} seeds, but eval.seeds has only "
                             f"{len(self.eval.seeds)}: the closed loop draws its noise seeds from eval.seeds")


# Top-level keys that are not sections: dvc.yaml builds the synth and embed matrices from the base
# value, so no profile lists or overrides them.
BASE_ONLY = ("shards",)


def load_params(path: str | Path = "params.yaml", profile: str | None = None) -> Params:
    """Read, merge the active profile (the `profile:` key unless given) and validate."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: not found; run from the repository root or pass the path")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ParamsError(f"{path}: not valid YAML: {e}") from e
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: expected a mapping at the top level")
    return params_from_dict(raw, profile=profile, source=str(path))


def params_from_dict(raw: Mapping[str, Any], profile: str | None = None, source: str = "params") -> Params:
    raw = dict(raw)
    profiles = raw.get("profiles") or {}
    if not isinstance(profiles, dict):
        raise ParamsError(f"{source}: profiles: expected a mapping of profile name -> overrides")
    active = profile if profile is not None else raw.get("profile", "default")
    if active not in PROFILES:
        raise ParamsError(f"{source}: profile: expected one of {list(PROFILES)}, got {active!r}")
    for name in profiles:
        if name not in PROFILES:
            raise ParamsError(f"{source}: profiles.{name}: unknown profile (known: {list(PROFILES)})")
    base = {k: v for k, v in raw.items() if k not in ("profile", "profiles")}
    hints = typing.get_type_hints(Params)
    for name in (f.name for f in dataclasses.fields(Params) if f.name != "profile"):
        if name not in base:  # before the profiles' overrides of it are checked
            raise ParamsError(f"{source}: {name}: missing (expected {_type_name(hints[name])})")
    _check_profiles_list_every_section(profiles, base, source)
    overrides = profiles.get(active) or {}
    _check_override_keys(overrides, base, f"profiles.{active}", source)
    _check_sweep_matrix(overrides, base, f"profiles.{active}", source)
    merged = _deep_merge(base, overrides)
    merged["profile"] = active
    return _build(Params, merged, "", source)


def _check_profiles_list_every_section(profiles: Mapping[str, Any], base: Mapping[str, Any],
                                       source: str) -> None:
    """dvc.yaml tracks `profiles.${profile}.<section>` for each section a stage reads, and DVC refuses a
    params key that does not exist, so every profile names every section (`{}`: no override)."""
    for name, over in profiles.items():
        if not isinstance(over, dict):
            raise ParamsError(f"{source}: profiles.{name}: expected a mapping of section -> overrides")
        for key in BASE_ONLY:
            if key in over:
                raise ParamsError(f"{source}: profiles.{name}.{key}: dvc.yaml builds the synth and embed "
                                  f"matrices from the base `{key}`, so a profile cannot change it; set it "
                                  "at the top level of params.yaml")
        missing = [section for section in base if section not in over and section not in BASE_ONLY]
        if missing:
            raise ParamsError(
                f"{source}: profiles.{name}.{missing[0]}: missing; every profile lists every section "
                f"(write `{missing[0]}: {{}}` for no override) because dvc.yaml tracks "
                f"profiles.${{profile}}.<section> per stage"
            )


def _check_sweep_matrix(over: Mapping[str, Any], base: Mapping[str, Any], path: str, source: str) -> None:
    """dvc.yaml builds the sweep matrix from the base split.sources and split.budgets: a profile may
    sweep a subset of those budgets (the other members record that they are not in the profile), but
    not new ones, and not other sources."""
    split = over.get("split") or {}
    base_split = base.get("split") or {}
    if "sources" in split and list(split["sources"]) != list(base_split.get("sources", [])):
        raise ParamsError(f"{source}: {path}.split.sources: dvc.yaml's sweep matrix is built from the base "
                          "split.sources, so a profile cannot change them")
    extra = [b for b in split.get("budgets", []) if b not in base_split.get("budgets", [])]
    if extra:
        raise ParamsError(f"{source}: {path}.split.budgets: {extra} are not in the base split.budgets "
                          f"{base_split.get('budgets')} that dvc.yaml's sweep matrix is built from; "
                          "use a subset of them")


def _check_override_keys(over: Any, base: Any, path: str, source: str) -> None:
    if not isinstance(over, dict):
        return
    if not isinstance(base, dict):
        raise ParamsError(f"{source}: {path}: overrides a value that is not a section")
    for key, value in over.items():
        if key not in base:
            raise ParamsError(f"{source}: {path}.{key}: unknown key (known: {sorted(base)})")
        if f"{path}.{key}".endswith("orchestration.retrain.accepted_dir"):
            raise ParamsError(
                f"{source}: {path}.{key}: dvc.yaml reads the accepted logs' directory as a stage dep, "
                "so it cannot vary by profile; set it in the base `orchestration:` section"
            )
        if f"{path}.{key}".endswith("ingest.sources"):
            raise ParamsError(
                f"{source}: {path}.{key}: dvc.yaml reads ingest.sources as stage deps, "
                "so it cannot vary by profile; set it in the base `ingest:` section"
            )
        if isinstance(value, dict) and isinstance(base[key], dict):
            _check_override_keys(value, base[key], f"{path}.{key}", source)


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _build(tp: Any, value: Any, path: str, source: str) -> Any:
    where = f"{source}: {path or '<top>'}"
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ParamsError(f"{where}: expected a mapping ({tp.__name__}), got {type(value).__name__}")
        hints = typing.get_type_hints(tp)
        fields = {f.name: f for f in dataclasses.fields(tp)}
        unknown = set(value) - set(fields)
        if unknown:
            key = sorted(unknown)[0]
            raise ParamsError(f"{source}: {_join(path, key)}: unknown key (known: {sorted(fields)})")
        kwargs = {}
        for name, f in fields.items():
            if name not in value:
                if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                    continue
                expected = _type_name(hints[name])
                raise ParamsError(f"{source}: {_join(path, name)}: missing (expected {expected})")
            kwargs[name] = _build(hints[name], value[name], _join(path, name), source)
        try:
            return tp(**kwargs)
        except ValueError as e:
            raise ParamsError(f"{source}: {_join(path, str(e))}") from None
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ParamsError(f"{where}: expected one of {list(typing.get_args(tp))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _build(inner, value, path, source)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ParamsError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        (inner, _ellipsis) = typing.get_args(tp)
        return tuple(_build(inner, v, f"{path}[{i}]", source) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ParamsError(f"{where}: expected a mapping, got {type(value).__name__} {value!r}")
        key_tp, val_tp = typing.get_args(tp)
        return {
            _build(key_tp, k, path, source): _build(val_tp, v, _join(path, str(k)), source)
            for k, v in value.items()
        }
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParamsError(f"{where}: expected float, got {type(value).__name__} {value!r}")
        return float(value)
    if tp in (int, str, bool):
        if not isinstance(value, tp) or (tp is int and isinstance(value, bool)):
            raise ParamsError(f"{where}: expected {tp.__name__}, got {type(value).__name__} {value!r}")
        return value
    raise TypeError(f"unsupported params type {tp!r} at {path}")


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key
