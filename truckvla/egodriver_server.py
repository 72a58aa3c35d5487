"""A truckvla policy (truckvla.policy.Policy) as an alpasim egodriver: the policy end of the contract, on
carla-driver-interface's servicer (`BaseDriver`; it keeps the sessions, frames and egomotion and turns the
rig-frame plan into the local frame the response carries). pipeline/egodriver.py serves a registered
model with it (`python -m pipeline.egodriver --model models:/truckvla-fvs@champion`).

At each `drive` (t0 = time_now_us) the window is cut from what the session received, as ingest cuts one:
  history  the ego's poses at t0-1.5 .. t0 every 0.1 s (exact stamps, else interpolated between the
           received ones), in the rig frame at t0
  images   for every camera in CAMERAS order (under the driver's id of the camera map), the frames at
           t0-0.3, -0.2, -0.1, 0.0 s (the nearest received within 50 ms), decoded as the backbone takes them
  noise    truckvla.closed_loop.tick_noise(session seed, scene id, n): n counts this session's model plans,
           so a closed-loop drive through the contract samples the noise the in-process planner does
and the policy's first candidate is returned: 64 poses at t0+0.1 .. t0+6.4 s in the rig frame.

Before the window fits (less than 1.5 s of egomotion, or a camera's four frames not yet received) the
driver returns the constant-velocity plan: straight ahead at the speed of the last received dynamic state
(standing still before any), 64 poses at t0+0.1 .. t0+6.4 s, with debug scalar `warmup` = 1; such a plan
does not count towards n. alpasim's runtime drives from its scene's first frame, so it gets that plan for
the first 1.5 s; truckvla's closed loop takes over only once the history fits and never sees it.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import torch
from carla_driver_interface.driver import BaseDriver, DriveContext, DriveResult, SessionState
from carla_driver_interface.geometry import Pose, Trajectory

from truckvla.backbones import decode_image
from truckvla.backbones.base import N_FRAMES
from truckvla.closed_loop import tick_noise
from truckvla.logs.topics import CAMERAS
from truckvla.logs.windows import to_frame
from truckvla.policy import Policy
from truckvla.timebase import DT, N_FUTURE, N_HISTORY

STEP_US = int(round(DT * 1e6))
FRAME_TOLERANCE_US = STEP_US // 2


class PolicyDriver(BaseDriver):
    """`policy` as a BaseDriver; `cameras` maps the rig's cameras to the ids a client declares (default:
    the rig's own names, as truckvla's closed loop declares them); `threads`: torch threads of the gRPC
    handler threads it runs in (torch's setting is per thread; None: torch's default)."""

    frame_history_length = 2 * N_FRAMES

    def __init__(self, policy: Policy, cameras: dict[str, str] | None = None, threads: int | None = None):
        self.policy, self.threads = policy, threads
        self.name = f"truckvla-{policy.name}"
        self.cameras = {c: (cameras or {}).get(c, c) for c in CAMERAS}
        self._plans: dict[str, int] = {}
        self._lock = threading.Lock()
        self._predicting = threading.Lock()  # one inference at a time: sessions share the policy's runtimes
        self.policy_seconds = 0.0  # the policy's own work (JPEG decode, encode, sample), over every drive

    def on_session_start(self, session: SessionState) -> None:
        missing = [logical for logical in self.cameras.values() if logical not in session.cameras]
        if missing:
            raise ValueError(f"the policy reads cameras {list(self.cameras.values())}; the session declares "
                             f"{sorted(session.cameras)} (missing {missing}): declare them, or serve with "
                             "--camera RIG=ID for the ids your runtime uses")
        with self._lock:
            self._plans[session.uuid] = 0

    def on_session_close(self, session: SessionState) -> None:
        with self._lock:
            self._plans.pop(session.uuid, None)

    def drive(self, ctx: DriveContext) -> DriveResult:
        if self.threads and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        session, t0 = ctx.session, int(ctx.time_now_us)
        with session.lock:
            window = self.window(session, t0)
        stamps = [t0 + (i + 1) * STEP_US for i in range(N_FUTURE)]
        if window is None:
            ahead = session.speed_mps() * DT * np.arange(1, N_FUTURE + 1)
            plan = np.column_stack([ahead, np.zeros((N_FUTURE, 2))])
            return DriveResult(Trajectory(stamps, planar_poses(plan)), debug_scalars={"warmup": 1.0})
        images, history = window
        with self._lock:
            n = self._plans.get(session.uuid, 0)
            self._plans[session.uuid] = n + 1
        noise = tick_noise(session.seed, session.scene_id, n)
        with self._predicting, torch.no_grad():
            began = time.perf_counter()
            plan = self.policy.predict(images[None], history[None], noise)[0, 0].double().numpy()
        with self._lock:
            self.policy_seconds += time.perf_counter() - began
        return DriveResult(Trajectory(stamps, planar_poses(plan)),
                           debug_scalars={"warmup": 0.0, "plan": float(n)})

    def window(self, session: SessionState, t0: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(images uint8 [16, H, W, 3], history float32 [16, 3]) at t0, or None before it fits."""
        ego = session.ego_trajectory
        if not ego or ego.timestamps_us[0] > t0 - (N_HISTORY - 1) * STEP_US or ego.timestamps_us[-1] < t0:
            return None
        by_stamp = dict(zip(ego.timestamps_us, ego.poses, strict=True))
        wanted = [t0 - (N_HISTORY - 1 - i) * STEP_US for i in range(N_HISTORY)]
        poses = [by_stamp.get(t) or ego.interpolate(t) for t in wanted]
        x, y, z, w = np.stack([pose.quat_xyzw for pose in poses]).T
        planar = np.column_stack([np.stack([pose.position[:2] for pose in poses]),
                                  np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))])
        history = to_frame(planar, planar[-1])  # as ingest takes a window's poses into its t0 frame
        images = []
        for logical in self.cameras.values():
            frames = session.frame_history.get(logical, [])
            for j in range(N_FRAMES):
                t = t0 - (N_FRAMES - 1 - j) * STEP_US
                near = [f for f in frames if abs(f.timestamp_us - t) <= FRAME_TOLERANCE_US]
                if not near:
                    return None
                images.append(min(near, key=lambda f: abs(f.timestamp_us - t)).image_bytes)
        began = time.perf_counter()
        decoded = np.stack([decode_image(b, self.policy.input_size) for b in images])
        with self._lock:
            self.policy_seconds += time.perf_counter() - began
        return decoded, history.astype(np.float32)


def planar_poses(plan: np.ndarray) -> list[Pose]:
    """(N, 3) x, y, yaw -> Poses (z 0, yaw-only quaternions), each built once."""
    half = plan[:, 2] / 2
    return [Pose(np.array([x, y, 0.0]), np.array([0.0, 0.0, math.sin(h), math.cos(h)]))
            for (x, y, _), h in zip(plan.tolist(), half.tolist(), strict=True)]


__all__ = ["PolicyDriver", "planar_poses"]
