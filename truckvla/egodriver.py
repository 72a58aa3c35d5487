"""alpasim's egodriver gRPC contract, the closed loop's end: any driving policy served as an
`egodriver.EgodriverService` (alpasim's `src/driver`, or anything built on carla-driver-interface) drives
the world's tractor-semitrailer as a closed-loop method (truckvla.closed_loop.Planner).

The wire is carla-driver-interface's (its vendored protos are alpasim's, field numbers and service names
unchanged; docs/closed_loop.md says why that package). Per drive:

* `get_version` (the contract revision the server declares in its metadata; a server that declares none,
  as alpasim's own driver, speaks alpasim's convention, revision 2), then `start_session` with the
  session's noise seed (`random_seed`: the closed loop's seed), the scenario id (`debug_info.scene_id`)
  and the truck's vehicle definition: its cameras (the rig's pinhole cameras named by the configured
  camera map, intrinsics and the optical frame's pose in the rig; alpasim's VehicleDefinition carries
  nothing else, so the truck's dimensions cannot be declared, NVlabs/alpasim#174).
* At every replanning tick t0: `submit_egomotion_observation` with the ego's poses not sent before (the
  local frame is the world frame; the rig is the logged ego pose: the tractor's rear axle, x forward, y
  left, z up) and their dynamic states (speed, acceleration, yaw rate in the rig frame);
  `submit_route` with the centre of the ego's lane 150 m ahead (rig frame), the scene's route;
  `submit_image_observation` with the window's JPEG frames of each mapped camera (t0-0.3 .. t0, those not
  sent before, frame_start_us = frame_end_us = the frame's stamp); then `drive` (time_now_us = t0,
  time_query_us = the next tick).
* The returned trajectory (the local frame, led by the pose at t0, as the contract has it) is checked and
  taken into the rig frame at t0: the tracker's plan, resampled onto t0+0.1 .. t0+6.4 s (exact when the
  driver's stamps are that grid). `close_session` when the drive ends.

A driver that refuses the session, times out, crashes, closes the connection, ends the session or returns
a malformed plan (empty, too short, non-finite, timestamps not strictly increasing, not in the local
frame) raises DriverFailure with the reason: the stage scores that drive as failed. Each call waits at most
`timeout_s` (`session_timeout_s` for get_version and start_session); an unreachable driver (UNAVAILABLE)
is called again `retries` times, RETRY_PAUSE_S apart. Time stamps are microseconds from the drive's start.
"""

from __future__ import annotations

import contextlib
import math
import time
import uuid

import grpc
import numpy as np
from carla_driver_interface.contract import (
    CONTRACT_REVISION,
    ContractError,
    cameras_to_revision,
    contract_metadata,
    read_revision,
)
from carla_driver_interface.protocol import (
    AvailableCamera,
    CameraSpec,
    DriveRequest,
    DriveSessionCloseRequest,
    DriveSessionRequest,
    DynamicState,
    EgodriverServiceStub,
    Empty,
    OpenCVPinholeCameraParam,
    Pose,
    PoseAtTime,
    Quat,
    RolloutCameraImage,
    RolloutEgoTrajectory,
    Route,
    RouteRequest,
    ShutterType,
    Vec3,
    channel_options,
)
from scipy.spatial.transform import Rotation

from truckvla.closed_loop import ClosedLoopWorld, Observation, Planner
from truckvla.config import DriverConfig
from truckvla.timebase import DT, N_FUTURE
from truckvla.world.cameras import CameraRig
from truckvla.world.cameras import CameraSpec as RigCamera

RETRY_PAUSE_S = 0.5  # between calls to an unreachable driver (times the attempt)
CLOSE_TIMEOUT_S = 2.0  # close_session at a drive's end (its failure is not the drive's)
ROUTE_AHEAD_M, ROUTE_STEP_M = 150.0, 5.0
MAX_SPEED = 45.0  # m/s: a plan's first waypoint farther from the ego than this allows is in another frame
ANCHOR_TOLERANCE_M, ANCHOR_TOLERANCE_RAD = 0.05, 0.01
REFUSALS = {grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.INVALID_ARGUMENT,
            grpc.StatusCode.ALREADY_EXISTS, grpc.StatusCode.PERMISSION_DENIED,
            grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.UNIMPLEMENTED,
            grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.NOT_FOUND}
CRASHES = {grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL, grpc.StatusCode.DATA_LOSS}
CLOSED = {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED, grpc.StatusCode.ABORTED}


class DriverFailure(RuntimeError):
    """An external driver could not drive: `kind` (refused, timed out, crashed, closed the connection,
    ended the session, malformed plan) and the reason in words."""

    def __init__(self, kind: str, reason: str):
        super().__init__(f"{kind}: {reason}")
        self.kind, self.reason = kind, reason
        self.t: float | None = None  # s after the take-over, when the drive knows it
        self.ticks = 0  # plans the driver gave before it failed


def us(t: float) -> int:
    """Seconds from the drive's start -> the contract's microsecond stamps."""
    return int(round(t * 1e6))


def pose_proto(x: float, y: float, yaw: float) -> Pose:
    """A planar pose as the contract's Pose (z 0, a yaw-only quaternion)."""
    return Pose(vec=Vec3(x=float(x), y=float(y), z=0.0),
                quat=Quat(w=math.cos(yaw / 2), x=0.0, y=0.0, z=math.sin(yaw / 2)))


def quat_yaw(w, x, y, z):
    """The yaw (rotation about z) of quaternions (any shape)."""
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def available_camera(camera: RigCamera, logical_id: str) -> AvailableCamera:
    """One rig camera as the contract declares it (revision 2): OpenCV pinhole intrinsics and the pose of
    its optical frame (x right, y down, z along the optical axis) in the rig."""
    spec = CameraSpec(logical_id=logical_id, resolution_w=camera.width, resolution_h=camera.height,
                      shutter_type=ShutterType.GLOBAL,
                      opencv_pinhole_param=OpenCVPinholeCameraParam(
                          principal_point_x=camera.cx, principal_point_y=camera.cy,
                          focal_length_x=camera.fx, focal_length_y=camera.fy))
    qx, qy, qz, qw = Rotation.from_matrix(camera.rotation.T).as_quat()  # rig <- optical
    mount = Pose(vec=Vec3(x=camera.x, y=camera.y, z=camera.z), quat=Quat(w=qw, x=qx, y=qy, z=qz))
    return AvailableCamera(intrinsics=spec, rig_to_camera=mount, logical_id=logical_id)


def rig_cameras(rig: CameraRig, camera_map: dict[str, str]) -> list[AvailableCamera]:
    """The mapped cameras of the rig, in the rig's order, under the driver's ids."""
    return [available_camera(rig[c], logical) for c, logical in camera_map.items()]


def plan_in_rig(trajectory, t0_us: int, anchor: np.ndarray) -> np.ndarray:
    """The contract's trajectory (local frame, PoseAtTime list) as the tracker's plan: 64 waypoints (x, y,
    yaw) at t0+0.1 .. t0+6.4 s in the rig frame at t0 (`anchor`: the ego's pose x, y, yaw at t0 in the
    local frame). DriverFailure("malformed plan", ...) for a plan the tracker cannot follow."""
    entries = list(trajectory.poses)
    if not entries:
        raise DriverFailure("malformed plan", "the trajectory is empty")
    stamps = np.array([int(e.timestamp_us) for e in entries], dtype=np.int64)
    values = np.array([[e.pose.vec.x, e.pose.vec.y, e.pose.quat.w, e.pose.quat.x, e.pose.quat.y,
                        e.pose.quat.z] for e in entries], dtype=float)
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values).all(1))[0])
        raise DriverFailure("malformed plan",
                            f"non-finite values (NaN or inf) at pose {bad} of {len(entries)}")
    steps = np.diff(stamps)
    if (steps <= 0).any():
        i = int(np.flatnonzero(steps <= 0)[0])
        raise DriverFailure("malformed plan", f"timestamps not strictly increasing: pose {i + 1} at "
                                              f"{stamps[i + 1]} us after pose {i} at {stamps[i]} us")
    yaw = quat_yaw(*values[:, 2:].T)
    c, s = math.cos(anchor[2]), math.sin(anchor[2])
    dx, dy = values[:, 0] - anchor[0], values[:, 1] - anchor[1]
    rig = np.stack([c * dx + s * dy, -s * dx + c * dy, (yaw - anchor[2] + np.pi) % (2 * np.pi) - np.pi], 1)
    at_t0 = stamps == t0_us
    if at_t0.any():
        i = int(np.flatnonzero(at_t0)[0])
        off, turn = float(np.hypot(*rig[i, :2])), abs(float(rig[i, 2]))
        if off > ANCHOR_TOLERANCE_M or turn > ANCHOR_TOLERANCE_RAD:
            raise DriverFailure("malformed plan", f"wrong frame: its pose at t0 is {off:.2f} m and "
                                                  f"{turn:.3f} rad from the ego's (the plan must be in the "
                                                  "egomotion's local frame)")
    ahead = stamps > t0_us
    grid = t0_us + np.arange(1, N_FUTURE + 1, dtype=np.int64) * us(DT)
    if not ahead.any() or stamps[ahead][0] > grid[0] or stamps[-1] < grid[-1]:
        span = (f"t0{(stamps[ahead][0] - t0_us) / 1e6:+.2f} .. t0{(stamps[-1] - t0_us) / 1e6:+.2f} s"
                if ahead.any() else "nothing after t0")
        raise DriverFailure("malformed plan", f"wrong length: {len(entries)} poses covering {span}; the "
                                              f"tracker needs t0+{DT:g} .. t0+{N_FUTURE * DT:g} s")
    first = int(np.flatnonzero(ahead)[0])
    reach = MAX_SPEED * (stamps[first] - t0_us) / 1e6 + 2.0
    if (away := float(np.hypot(*rig[first, :2]))) > reach:
        raise DriverFailure("malformed plan", f"wrong frame: its first waypoint is {away:.1f} m from the "
                                              f"ego, {stamps[first] - t0_us} us ahead (the plan must be in "
                                              "the egomotion's local frame)")
    exact = np.searchsorted(stamps, grid)
    if (exact < len(stamps)).all() and (stamps[np.minimum(exact, len(stamps) - 1)] == grid).all():
        return rig[exact]
    # another grid: resample (the anchor, the ego at t0, leads when the driver omitted it)
    known = np.concatenate([[t0_us], stamps[ahead]]) if not at_t0.any() else stamps[stamps >= t0_us]
    points = np.concatenate([np.zeros((1, 3)), rig[ahead]]) if not at_t0.any() else rig[stamps >= t0_us]
    out = np.empty((N_FUTURE, 3))
    for j, values_j in enumerate((points[:, 0], points[:, 1], np.unwrap(points[:, 2]))):
        out[:, j] = np.interp(grid, known, values_j)
    return out


class EgodriverPlanner(Planner):
    """An external egodriver as a closed-loop policy (the module docstring says what it sends)."""

    def __init__(self, name: str, cfg: DriverConfig, rig: CameraRig | None = None):
        self.name, self.cfg = name, cfg
        self.rig = rig or CameraRig.for_vehicle("truck")
        self.camera_map = cfg.camera_map
        self.needs_images = bool(self.camera_map)
        self._channel = None
        self._session: str | None = None

    # -- the drive ------------------------------------------------------------------------------------

    def take_over(self, world: ClosedLoopWorld) -> None:
        self.finish()
        self.world = world
        self._poses_sent = 0
        self._frames_sent = {c: -1 for c in self.camera_map}
        self._channel = grpc.insecure_channel(self.cfg.address, options=channel_options())
        self._stub = EgodriverServiceStub(self._channel)

    def plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        try:
            return self._plan(obs, timings)
        except DriverFailure as e:
            e.t, e.ticks = round(obs.t0 - self.world.start * DT, 6), obs.tick
            raise

    def _plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        begin = time.perf_counter()
        if self._session is None:
            self._start(obs)
        t, poses, states = self.world.ego_log()
        t0_us = us(obs.t0)
        # the observations of the tick go out at once (each its own call, as the contract has them); all
        # have landed before `drive`
        self._submit([("submit_egomotion_observation", self._egomotion(t, poses, states)),
                      *self._route(poses[-1]), *self._images(obs)])
        query = us(obs.t0 + self.world.steps_per_plan * DT)
        response = self._call("drive", DriveRequest(session_uuid=self._session, time_now_us=t0_us,
                                                    time_query_us=query), self.cfg.timeout_s)
        if response.terminate_session:
            raise DriverFailure("ended the session", f"the driver ended the session at t0={obs.t0:.1f} s")
        plan = plan_in_rig(response.trajectory, t0_us, poses[-1])
        timings["plan"] += time.perf_counter() - begin
        return plan

    def finish(self) -> None:
        if self._session is not None:
            # the drive is over; a driver that cannot close has nothing left to say
            with contextlib.suppress(grpc.RpcError):
                self._stub.close_session(DriveSessionCloseRequest(session_uuid=self._session),
                                         timeout=CLOSE_TIMEOUT_S)
            self._session = None
        if self._channel is not None:
            self._channel.close()
            self._channel = None

    # -- calls ----------------------------------------------------------------------------------------

    def _submit(self, calls: list[tuple[str, object]]) -> None:
        """Unary calls [(method, request)] in flight together; each answered before this returns."""
        pending = [(method, request, getattr(self._stub, method).future(request, timeout=self.cfg.timeout_s))
                   for method, request in calls]
        for method, request, future in pending:
            try:
                future.result()
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.UNAVAILABLE or not self.cfg.retries:
                    raise self._failure(method, e.code(), e.details(), self.cfg.timeout_s, 1) from None
                self._call(method, request, self.cfg.timeout_s)  # its retries, one call at a time

    def _call(self, method: str, request, timeout: float, metadata=None, with_call: bool = False):
        rpc = getattr(self._stub, method)
        for attempt in range(self.cfg.retries + 1):
            try:
                if with_call:
                    return rpc.with_call(request, timeout=timeout, metadata=metadata)
                return rpc(request, timeout=timeout, metadata=metadata)
            except grpc.RpcError as e:
                code = e.code()
                if code == grpc.StatusCode.UNAVAILABLE and attempt < self.cfg.retries:
                    time.sleep(RETRY_PAUSE_S * (attempt + 1))
                    continue
                raise self._failure(method, code, e.details(), timeout, attempt + 1) from None
        raise AssertionError("unreachable")  # pragma: no cover

    def _failure(self, method: str, code, details: str, timeout: float, tries: int) -> DriverFailure:
        where = f"{method} ({self.cfg.address})"
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            return DriverFailure("timed out", f"{where} took longer than {timeout:g} s")
        if code in CLOSED:
            tried = f"{tries} tr{'y' if tries == 1 else 'ies'}"
            return DriverFailure("closed the connection", f"{where}: {code.name} after {tried}: {details}")
        if method in ("get_version", "start_session") and code in REFUSALS:
            return DriverFailure("refused the session", f"{where}: {code.name}: {details}")
        if code in CRASHES:
            return DriverFailure("crashed", f"{where}: {code.name}: {details}")
        return DriverFailure("failed", f"{where}: {code.name}: {details}")

    def _start(self, obs: Observation) -> None:
        revision = CONTRACT_REVISION
        try:
            _, call = self._call("get_version", Empty(), self.cfg.session_timeout_s, with_call=True)
            revision = read_revision(call.initial_metadata(), CONTRACT_REVISION)
        except DriverFailure as e:
            if "UNIMPLEMENTED" not in e.reason:  # a driver without get_version speaks alpasim's convention
                raise
        except ContractError as e:
            raise DriverFailure("refused the session", f"get_version ({self.cfg.address}): {e}") from None
        session = f"{obs.world.spec.scenario_id}-seed{obs.seed}-{uuid.uuid4().hex[:12]}"
        request = DriveSessionRequest(session_uuid=session, random_seed=int(obs.seed))
        request.debug_info.scene_id = obs.world.spec.scenario_id
        request.rollout_spec.vehicle.available_cameras.extend(
            cameras_to_revision(rig_cameras(self.rig, self.camera_map), CONTRACT_REVISION, revision))
        self._call("start_session", request, self.cfg.session_timeout_s, metadata=contract_metadata(revision))
        self._session = session

    def _egomotion(self, t: np.ndarray, poses: np.ndarray, states: np.ndarray) -> RolloutEgoTrajectory:
        new = range(self._poses_sent, len(t))
        request = RolloutEgoTrajectory(session_uuid=self._session)
        for k in new:
            request.trajectory.poses.append(PoseAtTime(pose=pose_proto(*poses[k]), timestamp_us=us(t[k])))
            yaw_rate = 0.0 if k == 0 else float(_wrap(poses[k, 2] - poses[k - 1, 2])) / DT
            request.dynamic_states.append(DynamicState(
                linear_velocity=Vec3(x=float(states[k, 4]), y=0.0, z=0.0),
                angular_velocity=Vec3(x=0.0, y=0.0, z=yaw_rate),
                linear_acceleration=Vec3(x=float(states[k, 5]), y=0.0, z=0.0)))
        self._poses_sent = len(t)
        return request

    def _route(self, pose: np.ndarray) -> list[tuple[str, RouteRequest]]:
        """The centre of the lane the ego is in, ROUTE_AHEAD_M ahead, in the rig frame."""
        w = self.world
        road, e = w.scn.road, w.ego_state()
        s = np.arange(e.s, min(e.s + ROUTE_AHEAD_M, float(road.s[-1])), ROUTE_STEP_M)
        if not len(s):
            return []
        shift = np.interp(s, road.s, w.scn.shift)
        lane = int(np.clip(np.floor((e.d - float(np.interp(e.s, road.s, w.scn.shift))) / road.lane_width), 0,
                           road.n_lanes - 1))
        x, y, _ = road.to_world(s, shift + (lane + 0.5) * road.lane_width)
        c, sn = math.cos(pose[2]), math.sin(pose[2])
        dx, dy = np.asarray(x) - pose[0], np.asarray(y) - pose[1]
        route = Route(timestamp_us=us(float(w.ego_log()[0][-1])),
                      waypoints=[Vec3(x=float(a), y=float(b), z=0.0)
                                 for a, b in zip(c * dx + sn * dy, -sn * dx + c * dy, strict=True)])
        return [("submit_route", RouteRequest(session_uuid=self._session, route=route))]

    def _images(self, obs: Observation) -> list[tuple[str, RolloutCameraImage]]:
        out = []
        for image_id, jpeg in zip(obs.image_ids, obs.images, strict=True):
            camera, index = image_id.split("/")[-2], int(image_id.split("/")[-1])
            if camera not in self.camera_map or index <= self._frames_sent[camera]:
                continue
            request = RolloutCameraImage(session_uuid=self._session)
            image = request.camera_image
            image.logical_id, image.image_bytes = self.camera_map[camera], jpeg
            image.frame_start_us = image.frame_end_us = us(index * DT)
            out.append(("submit_image_observation", request))
            self._frames_sent[camera] = index
        return out


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


__all__ = ["DriverFailure", "EgodriverPlanner", "available_camera", "plan_in_rig", "rig_cameras", "us"]
