"""alpasim's egodriver contract both ways (truckvla/egodriver.py, truckvla/egodriver_server.py): a policy
served on 127.0.0.1 and driven by the closed loop through the contract drives as the same policy in
process; drivers that refuse, time out, crash, close the connection or plan badly fail their drive with
the reason, and the stage's drive task completes with every other method's drive."""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
import yaml
from carla_driver_interface.protocol import (
    DriveResponse,
    EgodriverServiceServicer,
    Empty,
    PoseAtTime,
    SessionRequestStatus,
    VersionId,
    add_EgodriverServiceServicer_to_server,
    channel_options,
)
from carla_driver_interface.server import serving
from carla_driver_interface.testing import FakeCamera, FakeLoop

from stages.lib import closed_loop as stage
from stages.lib.report_closed_loop import table4, worst_drives
from stages.lib.synth import corpus_specs, synth_one
from truckvla.backbones import build_backbone, decode_image
from truckvla.closed_loop import ClosedLoopWorld, CTRVPlanner, LearnedPlanner, OnlineEncoder, tick_noise
from truckvla.config import DriverConfig, ExpertConfig, ParamsError, load_params, params_from_dict
from truckvla.egodriver import DriverFailure, EgodriverPlanner, pose_proto, us
from truckvla.egodriver_server import PolicyDriver
from truckvla.expert import ActionExpert, save_expert
from truckvla.logs.topics import CAMERAS
from truckvla.policy import POLICY_FILE, Policy
from truckvla.scoring.tracker import local_to_world
from truckvla.scoring.windows import load_log
from truckvla.timebase import DT, N_FUTURE

REPO = Path(__file__).resolve().parents[1]
P = load_params(REPO / "params.yaml", "default")
SPEC = next(s for s in corpus_specs(P.synth)["test"] if s.family == "construction")
def world(render: bool) -> ClosedLoopWorld:
    return ClosedLoopWorld(SPEC, P.ingest.window, P.score.tracker, P.closed_loop.steps_per_plan,
                           stage.rig_of(P, SPEC.vehicle), render=render)


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory) -> Path:
    """A policy directory (truckvla/policy.py's format) of a small expert on the default backbone: seeded
    weights, so its plans depend on the images and the history as a trained one's do."""
    root = tmp_path_factory.mktemp("egodriver_policy")
    backbone = build_backbone(P.embed)
    torch.manual_seed(7)
    cfg = ExpertConfig(d_model=32, n_layers=1, n_heads=4, ffn_mult=2, n_fourier=4, sample_steps=4)
    expert = ActionExpert(cfg, backbone.dim).eval()
    save_expert(root / "expert", expert, {"inference": {"sample_steps": 4}, "backbone": backbone.backbone_id})
    spec = {"model": "tiny", "kind": "expert", "blind": False,
            "backbone": {"id": backbone.backbone_id, "build": dataclasses.asdict(P.embed), "packages": []},
            "inference": {"sample_steps": 4}}
    (root / POLICY_FILE).write_text(json.dumps(spec))
    return root


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    path = tmp_path_factory.mktemp("egodriver_log") / f"{SPEC.scenario_id}.mcap"
    synth_one((SPEC, str(path), P.synth))
    return load_log(path)


class Recording(PolicyDriver):
    """The served policy, keeping every window it cut from the contract's messages."""

    def __init__(self, policy):
        super().__init__(policy)
        self.windows = []

    def window(self, session, t0):
        cut = super().window(session, t0)
        if cut is not None:
            self.windows.append(cut)
        return cut


def world_plan(plan: np.ndarray, obs) -> np.ndarray:
    return local_to_world(plan, obs.world.ego_log()[1][round(obs.t0 / DT)])


def test_a_policy_served_over_the_contract_plans_as_in_process_to_the_wires_precision(policy_dir, logged,
                                                                                      one_torch_thread):
    policy = Policy(policy_dir)
    served = Recording(Policy(policy_dir))
    with serving(served, port=0, host="127.0.0.1", mode="alpasim") as port:
        planner = EgodriverPlanner("served", DriverConfig(f"127.0.0.1:{port}", timeout_s=30.0))
        there = world(render=True).run(planner, seed=0)
    ticks = there.observations
    assert len(served.windows) == len(ticks) == there.plans.shape[0] > 10 and there.bad_plans == 0
    in_process = LearnedPlanner("tiny", policy.methods, OnlineEncoder(policy.backbone))
    worst = {"history": 0.0, "transport": 0.0, "plan": 0.0}
    for i, obs in enumerate(ticks):
        images, history = served.windows[i]
        # the window the server cut is the closed loop's own: the same JPEG frames, and the history to the
        # precision of the contract's float32 poses (in the world frame, some 100 m out)
        assert np.array_equal(images, np.stack([decode_image(b, policy.input_size) for b in obs.images]))
        worst["history"] = max(worst["history"], float(np.abs(history - obs.history).max()))
        # the plan the closed loop follows is the policy's on that window, with the tick's noise: the
        # transport (float32 poses, the rig <-> local frames) moves it by less than a millimetre
        own = policy.predict(images[None], history[None], tick_noise(0, SPEC.scenario_id, i))[0, 0]
        worst["transport"] = max(worst["transport"],
                                 float(np.abs(world_plan(own.double().numpy(), obs) - there.plans[i]).max()))
        # and the in-process planner on the same observation plans the same to that precision
        mine = in_process.plan(obs, defaultdict(float))
        worst["plan"] = max(worst["plan"], float(np.abs(world_plan(mine, obs) - there.plans[i]).max()))
    assert worst["history"] < 1e-4 and worst["transport"] < 1e-4 and worst["plan"] < 5e-3, worst
    assert np.array_equal(there.state[: there.start + 1], world(False).run(CTRVPlanner("c"), 0).state[
        : there.start + 1])
    # the plans are the policy's, not a constant-velocity fallback's: CTRV plans otherwise
    other = world(render=False).run(CTRVPlanner("ctrv"), seed=0)
    assert np.abs(other.plans[0] - there.plans[0]).max() > 0.1


def test_before_it_has_1_5_s_of_history_the_served_policy_plans_constant_velocity(policy_dir):
    cameras = [FakeCamera(logical_id=c, width=128, height=96) for c in CAMERAS]
    with (serving(PolicyDriver(Policy(policy_dir)), port=0, host="127.0.0.1") as port,
          FakeLoop(f"127.0.0.1:{port}", cameras, initial_speed_mps=10.0, timeout_s=30.0) as loop):
        result = loop.run(18)
    warmup = [d.scalars["warmup"] for d in result.debug]
    assert warmup[:15] == [1.0] * 15 and warmup[15:] == [0.0] * 3  # the 16th pose completes the history
    # the warm-up plans hold 10 m/s straight ahead (FakeLoop follows the plan exactly)
    assert np.allclose(np.diff(result.ego.positions[:16, 0]), 1.0, atol=1e-6)


# ------------------------------------------------------------------------------------------ bad drivers


class Scripted(EgodriverServiceServicer):
    """A raw egodriver servicer (no carla-driver-interface bookkeeping) whose `drive` answers a
    constant-velocity plan in the local frame of the last egomotion, spoiled by `fault`."""

    def __init__(self, fault: str):
        self.fault, self.pose, self.server = fault, None, None

    def get_version(self, request, context):
        return VersionId(version_id="scripted")

    def start_session(self, request, context):
        if self.fault == "refuses":
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "no trucks")
        return SessionRequestStatus()

    def close_session(self, request, context):
        return Empty()

    def submit_image_observation(self, request, context):
        return Empty()

    def submit_route(self, request, context):
        return Empty()

    def submit_egomotion_observation(self, request, context):
        self.pose = request.trajectory.poses[-1].pose
        return Empty()

    def drive(self, request, context):
        if self.fault == "times out":
            time.sleep(3.0)
        if self.fault == "crashes":
            raise RuntimeError("segmentation fault in the model")
        if self.fault == "closes the connection":
            threading.Thread(target=self.server.stop, args=(0,)).start()
            time.sleep(1.0)
        t0 = request.time_now_us
        x0, y0 = self.pose.vec.x, self.pose.vec.y
        yaw = math.atan2(2 * self.pose.quat.w * self.pose.quat.z, 1 - 2 * self.pose.quat.z ** 2)
        n = 10 if self.fault == "wrong length" else N_FUTURE
        step = DT / 2 if self.fault == "a finer grid" else DT
        n = 2 * n if self.fault == "a finer grid" else n
        poses = [PoseAtTime(pose=self.pose, timestamp_us=t0)]
        for i in range(1, n + 1):
            d = 10.0 * i * step
            ahead = (x0 + d * math.cos(yaw), y0 + d * math.sin(yaw))
            x, y = (d, 0.0) if self.fault == "wrong frame" else ahead
            stamp = t0 + us(i * step) if not (self.fault == "non-monotone timestamps" and i == 5) else t0
            poses.append(PoseAtTime(pose=pose_proto(x, y, yaw), timestamp_us=stamp))
        if self.fault == "wrong frame":
            poses = poses[1:]
        if self.fault == "NaN":
            poses[20].pose.vec.x = math.nan
        response = DriveResponse()
        response.trajectory.poses.extend(poses)
        return response


class ScriptedServer:
    def __init__(self, fault: str):
        self.servicer = Scripted(fault)
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), options=channel_options())
        add_EgodriverServiceServicer_to_server(self.servicer, self.server)
        self.servicer.server = self.server
        self.port = self.server.add_insecure_port("127.0.0.1:0")

    def __enter__(self):
        self.server.start()
        return f"127.0.0.1:{self.port}"

    def __exit__(self, *exc):
        self.server.stop(0).wait()


FAULTS = {  # fault -> (the failure's kind, a word of its reason)
    "refuses": ("refused the session", "no trucks"),
    "times out": ("timed out", "drive"),
    "crashes": ("crashed", "UNKNOWN"),
    "closes the connection": ("closed the connection", "drive"),
    "wrong length": ("malformed plan", "wrong length"),
    "NaN": ("malformed plan", "non-finite"),
    "non-monotone timestamps": ("malformed plan", "not strictly increasing"),
    "wrong frame": ("malformed plan", "wrong frame"),
}


def driver(address: str) -> DriverConfig:
    return DriverConfig(address, cameras={}, timeout_s=1.0, session_timeout_s=1.0, retries=1)


@pytest.mark.parametrize("grid", ["none", "a finer grid"])
def test_a_well_behaved_scripted_driver_drives_the_whole_scenario(grid):
    with ScriptedServer(grid) as address:
        drive = world(render=False).run(EgodriverPlanner("scripted", driver(address)), seed=0)
    assert len(drive.observations) > 10 and drive.bad_plans == 0
    assert np.isfinite(drive.state).all()
    # its plans, 10 m/s straight ahead in the rig frame at each tick, resampled onto 0.1 s from 0.05 s
    first = drive.plans[0]
    x0, y0, yaw0 = drive.state[drive.start, :3]
    along = (first[:, 0] - x0) * np.cos(yaw0) + (first[:, 1] - y0) * np.sin(yaw0)
    assert np.allclose(along, 1.0 * np.arange(1, N_FUTURE + 1), atol=1e-3)


def test_driver_params_are_checked_by_name():
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    for cfg, message in [({"address": "x:1", "cameras": {"rear": "cam"}}, r"drivers\.d\.cameras.*rear"),
                         ({"address": "x:1", "retries": -1}, r"drivers\.d\.retries"),
                         ({"address": "x:1", "timeout_s": 0}, r"drivers\.d\.timeout_s"),
                         ({"cameras": {}}, r"drivers\.d\.address: missing")]:
        raw["closed_loop"]["drivers"] = {"d": cfg}
        with pytest.raises(ParamsError, match=message):
            params_from_dict(raw, "default")
    raw["closed_loop"]["drivers"] = {"ctrv": {"address": "x:1"}}
    with pytest.raises(stage.StageError, match="built-in methods"):
        stage.method_names(params_from_dict(raw, "default"))
    assert DriverConfig("x:1", cameras={"front_wide": "camera_front_wide_120fov"}).camera_map == {
        "front_wide": "camera_front_wide_120fov"}
    assert list(DriverConfig("x:1").camera_map) == list(CAMERAS)


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_bad_driver_fails_its_drive_with_the_reason_in_bounded_time(fault):
    kind, word = FAULTS[fault]
    with ScriptedServer(fault) as address:
        began = time.perf_counter()
        with pytest.raises(DriverFailure) as failure:
            world(render=False).run(EgodriverPlanner("bad", driver(address)), seed=0)
        took = time.perf_counter() - began
    assert failure.value.kind == kind and word in failure.value.reason, failure.value
    assert took < 10.0  # the timeouts (1 s per call, one retry) bound it; the world's own steps are ~1 s


def test_an_unreachable_driver_fails_after_its_retries():
    with ScriptedServer("none") as address:
        pass  # stopped: nothing listens there now
    began = time.perf_counter()
    with pytest.raises(DriverFailure, match="closed the connection") as failure:
        world(render=False).run(EgodriverPlanner("gone", driver(address)), seed=0)
    assert "2 tries" in failure.value.reason and time.perf_counter() - began < 10.0


def test_the_stage_scores_a_bad_drivers_drive_as_failed_and_drives_every_other_method(logged, monkeypatch):
    with ScriptedServer("NaN") as address:
        p = dataclasses.replace(P, closed_loop=dataclasses.replace(
            P.closed_loop, drivers={"nan-driver": driver(address)}))
        monkeypatch.setattr(stage, "DRIVES", Path(str(logged.log.path)).parent / "drives")
        planners = {"ctrv": CTRVPlanner("ctrv"), **stage.driver_planners(p)}
        monkeypatch.setitem(stage._WORKER, "p", p)
        monkeypatch.setitem(stage._WORKER, "planners", planners)
        rows = stage.drive_task((str(logged.log.path), SPEC, 0))
    by = {r["method"]: r for r in rows}
    assert list(by) == ["ctrv", "nan-driver"]
    bad, good = by["nan-driver"], by["ctrv"]
    assert bad["failure"] == "malformed plan" and "non-finite" in bad["failure_reason"]
    assert bad["pdms"] == 0.0 and bad["first_violation"] == "driver failure"
    assert good["failure"] is None and good["failure_reason"] is None and 0.0 <= good["pdms"] <= 1.0
    assert set(bad) == set(good)  # one schema: per_scenario.parquet takes both
    summary = stage.summarize(rows, [(str(logged.log.path), SPEC)], [0], [], 1.0, 1, p)
    assert summary["methods"]["nan-driver"]["all"]["pdms"]["mean"] == 0.0
    assert summary["failures"] == [{"method": "nan-driver", "seed": 0, "scenario_id": SPEC.scenario_id,
                                    "failure": "malformed plan", "reason": bad["failure_reason"]}]
    # the report: the driver is a Table IV row after the models; its failed drive is not drawn
    table, csv = table4(summary)
    assert [r[0] for r in csv[1:]] == ["ctrv", "nan-driver"] and "| nan-driver (egodriver) | 0.000 |" in table
    assert list(worst_drives(rows)) == ["ctrv"]


def test_the_serve_command_serves_a_logged_policy_model_until_terminated(policy_dir, tmp_path):
    """`python -m pipeline.egodriver --model URI` on 127.0.0.1: an MLflow model of the policy (what
    pipeline/policy.py logs and the registry's models:/ URIs resolve to), driven for a few ticks."""
    import mlflow.pyfunc

    from truckvla.serving import ARTIFACT, PolicyModel

    model = tmp_path / "model"
    mlflow.pyfunc.save_model(str(model), python_model=PolicyModel(), artifacts={ARTIFACT: str(policy_dir)})
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "pipeline.egodriver", "--model", str(model),
                               "--host", "127.0.0.1", "--port", str(port), "--mode", "carla"], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            grpc.channel_ready_future(channel).result(timeout=180)  # it imports torch and MLflow first
        cameras = [FakeCamera(logical_id=c, width=128, height=96) for c in CAMERAS]
        with FakeLoop(f"127.0.0.1:{port}", cameras, initial_speed_mps=10.0, timeout_s=60.0) as loop:
            result = loop.run(17)
        assert [d.scalars["warmup"] for d in result.debug][-2:] == [0.0, 0.0]  # the policy planned
    finally:
        server.send_signal(signal.SIGTERM)
        out = server.communicate(timeout=60)[0]
    assert server.returncode == 0, out
    assert f"serving truckvla-tiny as an egodriver on 127.0.0.1:{port}" in out
