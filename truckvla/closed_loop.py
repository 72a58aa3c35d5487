"""Closed-loop driving in the embedded world: a policy drives the truck and the traffic reacts to it.

A drive replays a test scenario's spec (the layout, seeds and initial traffic of its log) at the log
rate (10 Hz, truckvla.world.simulate):

* Until `t_start` (the first instant a window's history fits: 1.5 s) the world's expert drives, as
  in the log, so every policy takes over from the logged history.
* At every replanning tick from `t_start` on (every `steps_per_plan` steps), the window is cut from
  the drive so far exactly as ingest cuts one from a log: `truckvla.logs.windows.window_poses` and
  `camera_frames` over a `RawLog` of the simulated drive (the stamps, frames and JPEG bytes that the
  drive's MCAP holds). The policy plans 64 waypoints, and the score stage's tracking controller
  (`truckvla.scoring.tracker.PathTracker`) drives the world's tractor-semitrailer along the plan
  until the next tick.
* The traffic (IDM/MOBIL, `truckvla.world.traffic`) reacts to the ego every step. The scenario's
  scripted actors and devices are as in its log.

Every frame is rendered from the simulated state by the world's renderer and rig and JPEG-encoded,
as synth does. So `write_mcap` writes the drive as a log in the world's format, which ingest and
Foxglove read like any other.
"""

from __future__ import annotations

import copy
import time
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from truckvla.actions import estimate_v0
from truckvla.backbones import decode_image, history_tokens
from truckvla.baselines import ctrv_predict
from truckvla.cache import OnlineContext
from truckvla.config import TrackerConfig, WindowConfig
from truckvla.datasets import WindowSet
from truckvla.evaluation import ExpertMethods
from truckvla.logs.mcap_reader import RawLog
from truckvla.logs.topics import CAMERAS, DEFAULT_TOPICS
from truckvla.logs.windows import camera_frames, to_frame, window_poses
from truckvla.scoring.tracker import STATE, InitialState, PathTracker, advance, local_to_world
from truckvla.seeds import step_generator
from truckvla.timebase import DT, N_FUTURE, N_HISTORY
from truckvla.world.cameras import CameraRig, DriveRenderer
from truckvla.world.driver import EgoState
from truckvla.world.mcap_writer import DEFAULT_START_NS, write_drive_mcap
from truckvla.world.road import to_road
from truckvla.world.scenarios import make_scenario
from truckvla.world.simulate import World
from truckvla.world.traffic import EgoView
from truckvla.world.types import Actor, Drive, Road, ScenarioSpec, StaticObject

NOISE_STREAM = 0xC105ED  # keeps closed-loop noise apart from eval's, training's and validation's


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------------------------------ policies


@dataclass(frozen=True)
class Observation:
    """What a policy sees at a replanning tick: the window as ingest would cut it at `t0`."""

    t0: float
    window_id: str  # "<scenario_id>@<t0>", the format of ingest's window ids
    history: np.ndarray  # (16, 3) x, y, yaw in the t0 frame, t0 - 1.5 s .. t0
    image_ids: tuple[str, ...]  # 16 frames, camera-major (empty when the policy reads no cameras)
    images: tuple[bytes, ...]  # their JPEG bytes, as the drive's MCAP holds them
    seed: int  # the drive's noise seed (one of eval.seeds)
    tick: int  # 0, 1, .. replanning ticks of the drive
    world: ClosedLoopWorld  # privileged ground truth: only the expert driver reads it


class Planner:
    """A closed-loop policy: `plan` maps an observation to 64 waypoints (x, y, yaw) in the t0 frame,
    0.1 s apart. `needs_images`: the observation carries the camera frames (rendered before it plans)."""

    name: str = ""
    needs_images: bool = False

    def take_over(self, world: ClosedLoopWorld) -> None:
        """Called once, at t_start, when the policy starts to drive."""

    def view(self, t: float, world: ClosedLoopWorld) -> EgoView | None:
        """What the traffic sees of the ego this step; None: its footprint's lanes, no signal."""
        return None

    def plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        raise NotImplementedError

    def finish(self) -> None:
        """Called once when the drive ends (normally or not): a planner releases what it holds."""


class ConstantVelocity(Planner):
    """Straight ahead at the current speed (from the history's last 0.5 s): no reading of the road."""

    name = "constant-velocity"

    def plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        h = obs.history
        v = float(np.hypot(*(h[-1, :2] - h[-6, :2]))) / (5 * DT)
        t = np.arange(1, N_FUTURE + 1) * DT
        return np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], 1)


class CTRVPlanner(Planner):
    """The CTRV baseline of the eval stage (truckvla.baselines), from the window's history."""

    def __init__(self, name: str):
        self.name = name

    def plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        history = torch.as_tensor(obs.history, dtype=torch.float64)[None]
        t_history = (torch.arange(-(len(obs.history) - 1), 1, dtype=torch.float64) * DT)[None]
        return ctrv_predict(history, t_history)[0].numpy()


class ExpertDriver(Planner):
    """The world's expert driver as a policy: from the simulated state it plans by driving a copy of
    the world (itself, its decisions so far and the traffic) 6.4 s ahead; its turn signal and lane
    changes are what the traffic sees, as in its logs."""

    name = "expert"

    def take_over(self, world: ClosedLoopWorld) -> None:
        self.driver = copy.deepcopy(world.sim.driver)  # its decisions so far carry on

    def plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        w = obs.world
        ahead = copy.copy(w.sim)
        ahead.driver, ahead.traffic = copy.deepcopy(self.driver), copy.deepcopy(w.sim.traffic)
        ahead.ego = copy.copy(w.ego_state())
        s, d, yaw = np.zeros((3, N_FUTURE))
        for k in range(N_FUTURE):
            ahead.expert_step(obs.t0 + k * DT)
            s[k], d[k], yaw[k] = ahead.ego.s, ahead.ego.d, ahead.ego.yaw
        x, y, _ = w.scn.road.to_world(s, d)
        return to_frame(np.stack([x, y, yaw], 1), w.state[:3])

    def view(self, t: float, world: ClosedLoopWorld) -> EgoView:
        e, traffic = world.ego_state(), world.sim.traffic
        view = self.driver.view(e, traffic)
        self.driver.decide(t, e, traffic)
        self.driver.control(t, e, traffic)  # keeps its reaction-delay queue as in its own drives
        return view


class OnlineEncoder:
    """The frozen backbone run on closed-loop windows through truckvla.cache.OnlineContext (nothing from
    the cache), shared by the planners of a scenario's methods. Every method takes over from the same
    logged history, so their first windows are one: its tokens are kept for the next method."""

    def __init__(self, backbone):
        self.backbone = backbone
        self.contexts = OnlineContext(backbone, self._load, batch_windows=1)
        self._window: tuple[np.ndarray, np.ndarray] | None = None
        self._first: tuple[tuple, torch.Tensor] | None = None  # the last first-tick window and its tokens

    def _load(self, window_ids):
        images, history = self._window
        return images[None], history[None]

    def encode(self, obs: Observation) -> torch.Tensor:
        """[1, n_tokens, dim] tokens of the observation's window."""
        key = (obs.window_id, obs.history.tobytes(), obs.images)
        if obs.tick == 0 and self._first is not None and self._first[0] == key:
            return self._first[1]
        size = self.backbone.input_size
        self._window = (np.stack([decode_image(b, size) for b in obs.images]), obs.history.astype(np.float32))
        tokens = self.contexts.get([obs.window_id])
        if obs.tick == 0:
            self._first = (key, tokens)
        return tokens

    def history_only(self, obs: Observation) -> torch.Tensor:
        """The tokens a blind model sees: its image tokens are zeroed (truckvla.training.WithoutImages), so
        only the history span, the fixed map every backbone ends with (backbones.history_tokens), is made."""
        history = torch.as_tensor(obs.history, dtype=torch.float32)[None]
        tokens = torch.zeros(1, self.backbone.n_tokens, self.backbone.dim)
        tokens[:, -N_HISTORY:] = history_tokens(history, self.backbone.dim)
        return tokens


class LearnedPlanner(Planner):
    """A trained model (one method of an ExpertMethods group) run live: the shared OnlineEncoder encodes
    the window, the expert samples one candidate from the tick's noise (tick_noise). A blind model reads
    no cameras (its image tokens are zeroed), so its windows carry none."""

    def __init__(self, name: str, methods: ExpertMethods, encoder: OnlineEncoder):
        if methods.names != [name]:
            raise ValueError(f"{name}: a planner runs one method, its group has {methods.names}")
        self.name, self.methods, self.encoder = name, methods, encoder
        self.needs_images = not methods.blind

    def plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        start = time.perf_counter()
        context = self.encoder.encode(obs) if self.needs_images else self.encoder.history_only(obs)
        encoded = time.perf_counter()
        history = torch.as_tensor(obs.history, dtype=torch.float32)[None]
        ids = (obs.window_id,)
        windows = WindowSet(ids, ids, ("",), ("",), history, torch.zeros(1, N_FUTURE, 3),
                            estimate_v0(history.double()).float(), torch.zeros(1, N_FUTURE, 2))
        noise = tick_noise(obs.seed, obs.world.spec.scenario_id, obs.tick)
        with torch.no_grad():
            out = self.methods.predict(windows, _Fixed(ids, context), noise)[self.name]
        timings["encode"] += encoded - start
        timings["sample"] += time.perf_counter() - encoded
        return out[0, 0].double().numpy()


class _Fixed:
    """A ContextSource of the one window just encoded."""

    def __init__(self, ids, tokens: torch.Tensor):
        self._ids, self._tokens = tuple(ids), tokens
        self.n_tokens, self.dim = tokens.shape[1:]

    def get(self, window_ids):
        if tuple(window_ids) != self._ids:
            raise KeyError(f"contexts of {list(window_ids)} were not encoded (have {list(self._ids)})")
        return self._tokens


def tick_noise(seed: int, scenario_id: str, tick: int) -> torch.Tensor:
    """x_0 noise [1, 1, 64, 2] of one tick: a pure function of (seed, scenario, tick), shared by every
    method (as eval shares a seed's noise), so methods differ only by what they do with it."""
    gen = step_generator(seed, tick, zlib.crc32(scenario_id.encode()) << 24 | NOISE_STREAM)
    return torch.randn(1, 1, N_FUTURE, 2, generator=gen)


# ------------------------------------------------------------------------------------------- the drive


@dataclass
class ClosedLoopDrive:
    """One closed-loop drive: every frame 0 .. n-1 (10 Hz) of its scenario."""

    spec: ScenarioSpec
    method: str
    seed: int
    t: np.ndarray  # (n,) seconds
    state: np.ndarray  # (n, 7) the ego, truckvla.scoring.tracker.STATE
    actors: tuple[Actor, ...]  # the scenario's scripted actors, then the traffic, with their poses
    statics: tuple[StaticObject, ...]
    road: Road
    images: dict[str, list[bytes]]  # camera -> JPEG per frame (empty lists when not rendered)
    observations: list[Observation]  # one per replanning tick
    plans: np.ndarray  # (ticks, 64, 3) the plans in the world frame
    tracking_error: np.ndarray  # (n,) m, the VCP's distance from the plan it tracks (0 before start)
    start: int  # the first frame the policy drives
    bad_plans: int  # plans with non-finite waypoints (the previous plan was held)
    timings: dict[str, float]
    info: dict = field(default_factory=dict)

    def as_drive(self) -> Drive:
        """The drive as the world's `Drive`, which its MCAP writer and renderer take."""
        ego = np.concatenate([self.state[:, :2], _wrap(self.state[:, 2:3]), self.state[:, 4:5]], 1)
        return Drive(self.spec, self.road, self.t, ego, _wrap(self.state[:, 3]), self.statics, self.actors,
                     self.info)


class ClosedLoopWorld:
    """The world of one closed-loop drive (module docstring). `run(planner, seed)` drives it once."""

    def __init__(self, spec: ScenarioSpec, window: WindowConfig, tracker: TrackerConfig, steps_per_plan: int,
                 rig: CameraRig | None = None, render: bool = True):
        if spec.vehicle != "truck":
            raise ValueError(f"{spec.scenario_id}: the closed loop drives a tractor-semitrailer (the score "
                             f"stage's tracker), not a {spec.vehicle}")
        if not 1 <= steps_per_plan <= N_FUTURE:
            raise ValueError(f"steps_per_plan must be in 1..{N_FUTURE} (a plan is {N_FUTURE} steps), got "
                             f"{steps_per_plan}")
        self.spec, self.window, self.tracker_cfg, self.steps_per_plan = spec, window, tracker, steps_per_plan
        self.scn = make_scenario(spec)
        self.rig = rig or CameraRig.for_vehicle(spec.vehicle)
        self.render = render
        self.start = window.history - 1  # the first frame whose history fits

    # the state the traffic and the planners read
    def ego_state(self) -> EgoState:
        return self._ego if self._ego is not None else self.sim.ego

    @property
    def state(self) -> np.ndarray:
        return self._state[self._k]

    def ego_log(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, poses, states) of frames 0 .. now: the times, the logged poses (x, y, yaw in the world
        frame, as the drive's MCAP holds them) and the tracker states (STATE): the ego's own motion, what
        any driver of the truck knows (no other agent, no road)."""
        k = self._k + 1
        return self._t[:k], self._pose_log[:k], self._state[:k]

    def run(self, planner: Planner, seed: int) -> ClosedLoopDrive:
        try:
            return self._run(planner, seed)
        finally:
            planner.finish()

    def _run(self, planner: Planner, seed: int) -> ClosedLoopDrive:
        scn, n = self.scn, self.scn.n_frames
        if n <= self.start + 1:
            raise ValueError(f"{self.spec.scenario_id}: {n} frames leave no time to drive after the "
                             f"{self.start + 1}-pose history")
        self.sim = World(scn)
        self._ego = None
        self._k = 0
        road, traffic = scn.road, self.sim.traffic
        t = np.arange(n) * DT
        stamps = np.rint(t * 1e9) / 1e9  # what ingest reads back from the drive's MCAP stamps
        p = scn.traffic
        moving = tuple(Actor(p.kind[j], np.full((n, 3), np.nan), tuple(float(v) for v in p.size[j]),
                             tuple(int(v) for v in p.color[j])) for j in range(traffic.n))
        actors = tuple(scn.actors) + moving
        n_scripted = len(scn.actors)
        poses = np.full((len(actors), n, 3), np.nan)
        for j, a in enumerate(scn.actors):
            known = np.asarray(a.poses, dtype=float).reshape(-1, 3)[:n]
            poses[j, : len(known)] = known
        traffic_s, traffic_d = np.zeros((n, traffic.n)), np.zeros((n, traffic.n))
        self._state = state = np.full((n, len(STATE)), np.nan)
        self._t, self._pose_log = t, (pose_log := np.zeros((n, 3)))
        images = {name: [] for name in self.rig.names}
        drive = Drive(self.spec, road, t, np.zeros((n, 4)), np.zeros(n), scn.statics, actors, dict(scn.info))
        renderer = DriveRenderer(drive, self.rig) if self.render else None
        timings: dict[str, float] = defaultdict(float)
        jpeg = [cv2.IMWRITE_JPEG_QUALITY, int(self.rig.jpeg_quality)]
        topics = DEFAULT_TOPICS.camera_topics
        decodable: dict[str, bool] = {}
        observations, plans, errors = [], [], np.zeros(n)
        vehicle, tracker, world_plan, plan_step, bad, s_guess = None, None, None, 0, 0, None

        def traffic_frame(k: int) -> None:
            """Frame k's traffic poses (the world's own: heading of the road plus the lane-change
            angle from the centred difference of s and d, one-sided at the ends)."""
            if not traffic.n:
                return
            lo, hi = max(k - 1, 0), min(k + 1, n - 1)
            ds = (traffic_s[hi] - traffic_s[lo]) / (hi - lo)
            dd = (traffic_d[hi] - traffic_d[lo]) / (hi - lo)
            x, y, heading = road.to_world(traffic_s[k], traffic_d[k])
            poses[n_scripted:, k] = np.stack([x, y, _wrap(heading + np.arctan2(dd, np.maximum(ds, 0.05)))], 1)

        def render(k: int) -> None:
            """Frame k, once the traffic has stepped to k + 1 (its heading needs both neighbours)."""
            if k < n - 1:
                traffic_s[k + 1], traffic_d[k + 1] = traffic.s, traffic.d
            traffic_frame(k)
            if renderer is None:
                return
            begin = time.perf_counter()
            renderer.set_frame(k, state[k, [0, 1, 2, 4]], state[k, 3], poses[:, k])
            for name, img in renderer.frame(k).items():
                ok, buf = cv2.imencode(".jpg", img, jpeg)
                if not ok:
                    raise RuntimeError("OpenCV could not encode a JPEG image")
                images[name].append(buf.tobytes())
            timings["render"] += time.perf_counter() - begin

        def observe(k: int, tick: int, with_images: bool) -> Observation:
            begin = time.perf_counter()
            log = RawLog(Path(f"{self.spec.scenario_id}.mcap"), {"scenario_id": self.spec.scenario_id},
                         stamps[: k + 1], pose_log[: k + 1],
                         {c: stamps[: len(images[c])] for c in CAMERAS}, images)
            history = window_poses(log, t[k], self.window, future=False)
            ids: list[str] = []
            if with_images:
                ids, problem = camera_frames(log, t[k], self.window, self.spec.scenario_id, topics, decodable)
                if problem:
                    raise RuntimeError(f"closed loop {self.spec.scenario_id} at t={t[k]:.1f} s: {problem}")
            frames = tuple(images[i.split("/")[-2]][int(i.split("/")[-1])] for i in ids)
            timings["window"] += time.perf_counter() - begin
            window_id = f"{self.spec.scenario_id}@{t[k]:.1f}"
            return Observation(float(t[k]), window_id, history, tuple(ids), frames, seed, tick, self)

        for k in range(n):
            self._k = k
            if vehicle is None:  # the expert drives (road coordinates)
                e = self.sim.ego
                x, y, _ = road.to_world(e.s, e.d)
                state[k] = (float(x), float(y), e.yaw, e.yaw2, e.v, e.acc, e.steer)
            else:
                state[k] = vehicle
                s, d = to_road(road, np.array([vehicle[0]]), np.array([vehicle[1]]), s_guess)
                s_guess = s
                self._ego = EgoState(float(s[0]), float(d[0]), vehicle[2], vehicle[3], vehicle[4], vehicle[5],
                                     vehicle[6])
            pose_log[k] = (state[k, 0], state[k, 1], _wrap(state[k, 2]))
            traffic_s[k], traffic_d[k] = traffic.s, traffic.d
            if k == n - 1:
                break
            if k < self.start:
                begin = time.perf_counter()
                self.sim.expert_step(float(t[k]))
                timings["simulate"] += time.perf_counter() - begin
                render(k)
                continue
            if k == self.start:
                planner.take_over(self)
                vehicle = tuple(float(v) for v in state[k])
            tick = (k - self.start) % self.steps_per_plan == 0
            plan = None
            if tick and not planner.needs_images:
                obs = observe(k, len(observations), False)
                begin, own = time.perf_counter(), timings["encode"] + timings["sample"]
                plan = planner.plan(obs, timings)  # a model times its own encode and sample
                timings["plan"] += time.perf_counter() - begin - (timings["encode"] + timings["sample"] - own)
                observations.append(obs)
            begin = time.perf_counter()
            view = planner.view(float(t[k]), self) or self._footprint_view()
            traffic.step(float(t[k]), DT, view)
            timings["simulate"] += time.perf_counter() - begin
            render(k)
            if tick and planner.needs_images:
                obs = observe(k, len(observations), True)
                plan = planner.plan(obs, timings)
                observations.append(obs)
            begin = time.perf_counter()
            if tick:
                plan = np.asarray(plan, dtype=float)
                if not np.isfinite(plan).all():  # not drivable: hold the previous plan (counted)
                    bad += 1
                    plan = None if tracker is not None else np.zeros((N_FUTURE, 3))  # or stand still
                if plan is not None:
                    world_plan = local_to_world(plan, pose_log[k])
                    tracker, plan_step = PathTracker(world_plan, InitialState(*vehicle), self.tracker_cfg), 0
                plans.append(world_plan)
            projection = tracker.project(vehicle[0], vehicle[1])
            errors[k] = abs(projection[2])
            vehicle = advance(vehicle, *tracker.command(min(plan_step, N_FUTURE - 1), vehicle, projection))
            plan_step += 1
            timings["simulate"] += time.perf_counter() - begin
        self._k = n - 1
        render(n - 1)
        for j in range(n_scripted, len(actors)):
            actors[j].poses[:] = poses[j]
        info = dict(scn.info)
        info.update({"closed_loop_policy": planner.name, "closed_loop_seed": str(seed),
                     "closed_loop_start_s": f"{t[self.start]:.1f}"})
        return ClosedLoopDrive(self.spec, planner.name, seed, t, state, actors, scn.statics, road,
                               images if self.render else {c: [] for c in self.rig.names}, observations,
                               np.stack(plans), errors, self.start, bad, dict(timings), info)

    def _footprint_view(self) -> EgoView:
        """The traffic's view of an ego that signals nothing: the lanes its footprint covers."""
        driver, e, road = self.sim.driver, self.ego_state(), self.scn.road
        shift = float(np.interp(e.s, road.s, self.scn.shift))
        driver.lane = int(np.clip(np.floor((e.d - shift) / road.lane_width), 0, road.n_lanes - 1))
        driver.lc = driver.signal = None
        return driver.view(e, self.sim.traffic)


def write_mcap(drive: ClosedLoopDrive, path, rig: CameraRig | None = None) -> Path:
    """The drive as an MCAP log in the embedded world's format (truckvla.world.mcap_writer); its
    pose stamps are exact (a simulator's clock: no jitter)."""
    rig = rig or CameraRig.for_vehicle(drive.spec.vehicle)
    if not all(len(v) == len(drive.t) for v in drive.images.values()):
        raise ValueError(f"{drive.spec.scenario_id}: the drive was run without rendering; it has no "
                         "camera frames to write")
    return write_drive_mcap(drive.as_drive(), drive.images, path, pose_jitter_s=0.0, rig=rig,
                            start_time_ns=DEFAULT_START_NS)
