"""The ego pose track of one log: the vehicle frame's pose in the world frame over time, planar
(x, y, yaw) and its third dimension (z, roll, pitch; ZYX Euler angles, so yaw is the heading whatever
the grade or banking).

Every pose kind (`truckvla.logs.topics.POSE_KINDS`) becomes a set of parent -> child transform
series; the vehicle's pose is the chain of them from `PoseSpec.world_frame` down to
`PoseSpec.vehicle_frame` (a pose or odometry message is a one-link chain). It is evaluated at the
stamps of the link nearest the vehicle, the other moving links interpolated there (translation
linearly, rotation by slerp), static links (`PoseSpec.static_topic`) constant. Transforms off the
chain (sensor mounts, other robots) are ignored. Each series is ordered by the configured time source
before it is checked: a stamp that repeats with different values rejects the log.

Every moving link of the chain is checked, not only the one nearest the vehicle:
- clock (`truckvla.logs.clocks`): header stamps that step back or jump ahead against log_time are
  dropped and become window-local faults; the link's clock offset is returned for the log-wide check;
- jumps: a pose farther than `jump_tolerance_m` from the straight line through its two neighbours
  (at their stamps) is inconsistent with any vehicle's motion at these rates: two publishers of the
  same parent/child pair interleaved (another vehicle under the same frame names), or a relocalisation
  jump. The stretch is a fault naming the link and the measured jump;
- gaps: the stamps of every moving link above the vehicle's are returned (`EgoTrack.links`) for the
  per-link gap check of the windows (truckvla.logs.windows);
- a parent/child pair on both the static and the moving topic must agree within `jump_tolerance_m`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from truckvla.logs.clocks import Fault, Offset, clock_steps
from truckvla.logs.errors import LogError
from truckvla.logs.messages import Transform, transforms_of
from truckvla.logs.topics import PoseSpec


class _Link:
    """One parent -> child transform series: stamps (N,) ns, translations (N, 3), quaternions (N, 4)."""

    def __init__(self, parent: str, child: str, rows: list[tuple[int, Transform]], static: bool):
        self.parent, self.child, self.static = parent, child, static
        self.log_t = np.array([lt for lt, _ in rows], dtype=np.int64)
        self.t = np.array([r.stamp_ns for _, r in rows], dtype=np.int64)
        self.values = np.array([r[3:] for _, r in rows], dtype=float).reshape(-1, 7)

    def keep(self, mask: np.ndarray) -> None:
        self.log_t, self.t, self.values = self.log_t[mask], self.t[mask], self.values[mask]

    @property
    def name(self) -> str:
        return f"{self.parent}->{self.child}"

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.static or len(self.t) == 1:
            v = np.broadcast_to(self.values[-1], (len(t), 7))
            return v[:, :3], v[:, 3:]
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        w = ((t - self.t[i]) / (self.t[i + 1] - self.t[i]))[:, None]
        a, b = self.values[i], self.values[i + 1]
        return a[:, :3] + w * (b[:, :3] - a[:, :3]), _slerp(a[:, 3:], b[:, 3:], w)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=1,
    )


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    u, w = q[:, :3], q[:, 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    dot = (q0 * q1).sum(1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    s = np.sin(theta)
    small = theta < 1e-9
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
    b = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@dataclass(frozen=True)
class EgoTrack:
    """The vehicle's pose in the world frame at the stamps of the link nearest it, and what was found."""

    t: np.ndarray  # (N,) ns on the configured clock
    pose: np.ndarray  # (N, 3) x, y, yaw
    attitude: np.ndarray  # (N, 3) z, roll, pitch
    faults: tuple[Fault, ...] = ()  # stretches the windows must not use (clock steps, jumps)
    links: dict[str, np.ndarray] = field(default_factory=dict)  # moving links above the vehicle's: stamps ns
    offsets: tuple[Offset, ...] = ()  # each moving link's clock (header - log_time)


def _rows(msgs, schema: str, time_source: str) -> list[tuple[int, Transform]]:
    out = []
    for log_time, msg in msgs:
        for tf in transforms_of(msg, schema):
            if time_source == "log_time" or not tf.stamp_ns:
                tf = tf._replace(stamp_ns=int(log_time))
            out.append((int(log_time), tf))
    return out


def _links_found(rows) -> str:
    pairs = sorted({f"{r.parent or '<empty>'}->{r.child or '<vehicle>'}" for _, r in rows})
    return ", ".join(pairs[:12]) + (f", ... ({len(pairs)} in all)" if len(pairs) > 12 else "")


def _pose_links(path, spec: PoseSpec, schema: str, rows: list[Transform], warnings: list[str]) -> list[_Link]:
    """pose / odometry: every message must be the vehicle frame in the world frame."""
    unset = {"frame_id": (sum(1 for _, r in rows if not r.parent), spec.world_frame)}
    if spec.kind == "odometry":  # a pose-kind message has no child frame: it is the vehicle's pose
        unset["child frame"] = (sum(1 for _, r in rows if not r.child), spec.vehicle_frame)
    for what, (n, frame) in unset.items():
        if n:
            warnings.append(
                f"{spec.topic}: {n} of {len(rows)} pose messages have an empty {what}; read as {frame!r}"
            )
    rows = [
        (lt, r._replace(parent=r.parent or spec.world_frame, child=r.child or spec.vehicle_frame))
        for lt, r in rows
    ]
    if any(r.parent == spec.vehicle_frame for _, r in rows):
        raise LogError(
            path,
            spec.topic,
            f"{schema} frame_id is the vehicle frame {spec.vehicle_frame!r} itself: "
            "that is the vehicle relative to itself, not its pose in the world; point "
            f"ingest.topics.pose.topic at the pose in {spec.world_frame!r}, or fix the recorder",
        )
    bad = [(lt, r) for lt, r in rows if (r.parent, r.child) != (spec.world_frame, spec.vehicle_frame)]
    if bad:
        raise LogError(
            path,
            spec.topic,
            f"expected the pose of {spec.vehicle_frame!r} in {spec.world_frame!r}, "
            f"found {_links_found(bad)}; set ingest.topics.pose.world_frame / vehicle_frame to "
            "the frames the log uses",
        )
    return [_Link(spec.world_frame, spec.vehicle_frame, rows, static=False)]


def _chain(
    path, spec: PoseSpec, rows: list, static_rows: list, jump_tolerance_m: float
) -> list[_Link]:
    """transform: the links from the world frame down to the vehicle frame."""
    groups: dict[tuple[str, str], list] = {}
    static_groups: dict[tuple[str, str], list] = {}
    for rs, into in ((rows, groups), (static_rows, static_groups)):
        for lt, r in rs:
            into.setdefault((r.parent, r.child), []).append((lt, r))
    for pair in set(groups) & set(static_groups):  # one link from two sources: they must agree
        fixed = np.array(static_groups[pair][-1][1][3:6])
        moving = np.array([r[3:6] for _, r in groups[pair]])
        worst = float(np.linalg.norm(moving - fixed, axis=1).max())
        if worst > jump_tolerance_m:
            raise LogError(
                path,
                spec.topic,
                f"{pair[0]}->{pair[1]} is published on both {spec.topic} and {spec.static_topic}, and they "
                f"disagree by up to {worst:.2f} m (jump_tolerance_m {jump_tolerance_m}): two publishers of "
                "one link; remove one of them from the recording, or rename the frames of the other",
            )
        del groups[pair]
    static = set(static_groups)
    groups.update(static_groups)
    parents: dict[str, str] = {}
    for parent, child in groups:
        if child in parents:
            raise LogError(
                path,
                spec.topic,
                f"frame {child!r} has two parents ({parents[child]!r} and {parent!r}); "
                "a transform tree gives each frame one parent: fix the recorder's TF tree",
            )
        parents[child] = parent
    found = _links_found(list(rows) + list(static_rows)) or "none"
    chain, frame = [], spec.vehicle_frame
    while frame != spec.world_frame:
        if frame not in parents:
            where = (
                f"{spec.vehicle_frame!r} chains up to {frame!r}, which has no parent"
                if frame != spec.vehicle_frame
                else f"no transform has the child frame {frame!r}"
            )
            raise LogError(
                path,
                spec.topic,
                f"no transform chain from {spec.world_frame!r} to "
                f"{spec.vehicle_frame!r}: {where} (transforms found: {found}); set "
                "ingest.topics.pose.world_frame / vehicle_frame to frames of the log's tree",
            )
        if len(chain) > len(parents):
            raise LogError(
                path, spec.topic, f"the transform tree has a cycle through {frame!r}: fix the recorder"
            )
        link = (parents[frame], frame)
        chain.append(_Link(*link, groups[link], static=link in static))
        frame = parents[frame]
    return chain[::-1]


def _order(path, topic: str, link: _Link) -> None:
    """Sort by stamp, drop exact repeats, reject a stamp that repeats with other values."""
    order = np.argsort(link.t, kind="stable")
    t, v, lt = link.t[order], link.values[order], link.log_t[order]
    repeat = np.diff(t) == 0
    if repeat.any():
        same = repeat & np.all(v[1:] == v[:-1], axis=1)
        if (repeat & ~same).any():
            clash = repeat & ~same
            j = int(np.argmax(clash)) + 1
            apart = np.linalg.norm(v[1:, :3] - v[:-1, :3], axis=1)[clash]
            raise LogError(
                path,
                topic,
                f"{link.name}: two different poses stamped {t[j]} ns ({int(clash.sum())} stamps carry two "
                f"poses, up to {apart.max():.2f} m apart): two publishers of {link.name} (another vehicle "
                "under the same frame names: remove or rename it), or the recorder's clock: fix it, or set "
                "ingest.topics.pose.time_source to 'log_time' if only the header stamps are wrong",
            )
        keep = np.concatenate([[True], ~same])
        t, v, lt = t[keep], v[keep], lt[keep]
    link.t, link.values, link.log_t = t, v, lt


def _jumps(topic: str, link: _Link, tolerance_m: float) -> list[Fault]:
    """Stretches where a pose leaves the line through its neighbours by more than tolerance_m."""
    if len(link.t) < 3:
        return []
    t, p = link.t.astype(float), link.values[:, :3]
    w = ((t[1:-1] - t[:-2]) / (t[2:] - t[:-2]))[:, None]
    off = np.linalg.norm(p[1:-1] - (p[:-2] + w * (p[2:] - p[:-2])), axis=1)
    bad = np.flatnonzero(off > tolerance_m) + 1
    if not len(bad):
        return []
    faults, start = [], 0
    for k in range(1, len(bad) + 1):  # runs of flagged poses, each with its two neighbours
        if k == len(bad) or bad[k] > bad[k - 1] + 2:
            a, b = bad[start] - 1, bad[k - 1] + 1
            worst = float(off[bad[start] - 1 : bad[k - 1]].max())
            faults.append(
                Fault(
                    int(link.t[a]),
                    int(link.t[b]),
                    f"{topic}: {link.name}: {k - start} pose(s) jump up to {worst:.2f} m off the path "
                    f"through their neighbours (jump_tolerance_m {tolerance_m}), which no vehicle drives: "
                    f"two publishers of {link.name} (another vehicle under the same frame names?) or a "
                    "relocalisation jump; remove or rename the other publisher",
                )
            )
            start = k
    return faults


def _check_values(path, topic: str, link: _Link) -> None:
    bad = ~np.isfinite(link.values).all(1)
    if bad.any():
        j = int(np.argmax(bad))
        raise LogError(
            path,
            f"{topic}.pose",
            f"{link.name}: pose {j} (stamp {link.t[j]} ns) has NaN/inf position or "
            f"orientation ({int(bad.sum())} such poses); drop or repair those messages",
        )
    qn = np.linalg.norm(link.values[:, 3:], axis=1)
    if (qn < 1e-9).any():
        j = int(np.argmax(qn < 1e-9))
        raise LogError(
            path,
            f"{topic}.pose.orientation",
            f"{link.name}: pose {j} has a zero quaternion "
            "(orientation unset); the recorder must write the vehicle's heading",
        )
    link.values[:, 3:] /= qn[:, None]


def _attitude(quat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ZYX Euler angles (yaw, pitch, roll) of (N, 4) x, y, z, w quaternions."""
    qx, qy, qz, qw = quat.T
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    pitch = np.arcsin(np.clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
    roll = np.arctan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    return yaw, pitch, roll


def ego_poses(
    path,
    spec: PoseSpec,
    schema: str,
    msgs,
    static_schema: str | None = None,
    static_msgs=(),
    warnings: list[str] | None = None,
    *,
    clock_tolerance_s: float = 0.2,
    jump_tolerance_m: float = 0.5,
    origin_ns: int = 0,
) -> EgoTrack:
    """The vehicle's track in the world frame (`EgoTrack`: stamps on the configured clock, x, y, yaw and
    z, roll, pitch, the faults found on the way).

    msgs / static_msgs: [(log_time, decoded message)] of the pose topic / the static transforms topic.
    Raises LogError naming the topic and the frames found when no usable pose track exists.
    """
    warnings = warnings if warnings is not None else []
    rows = _rows(msgs, schema, spec.time_source)
    if spec.kind == "transform":
        static_rows = _rows(static_msgs, static_schema, spec.time_source) if static_msgs else []
        chain = _chain(path, spec, rows, static_rows, jump_tolerance_m)
    else:
        chain = _pose_links(path, spec, schema, rows, warnings)
    moving = [link for link in chain if not link.static]
    if not moving:
        raise LogError(
            path,
            spec.topic,
            f"every link from {spec.world_frame!r} to {spec.vehicle_frame!r} is static "
            f"({', '.join(link.name for link in chain)}): the vehicle never moves; the ego "
            "pose must come from a moving transform (e.g. odom->base_link on /tf)",
        )
    faults: list[Fault] = []
    offsets: list[Offset] = []
    for link in chain:
        if not link.static and spec.time_source == "header":
            order = np.argsort(link.log_t, kind="stable")
            link.keep(order)
            name = f"{spec.topic}: {link.name}"
            keep, found, offset = clock_steps(
                name, link.log_t, link.t, clock_tolerance_s, origin_ns, topic=spec.topic
            )
            link.keep(keep)
            faults += found
            offsets.append(offset)
        _order(path, spec.topic, link)
        _check_values(path, spec.topic, link)
        if not link.static:
            faults += _jumps(spec.topic, link, jump_tolerance_m)
    t = moving[-1].t
    inside = np.ones(len(t), bool)
    for link in moving[:-1]:
        inside &= (t >= link.t[0]) & (t <= link.t[-1])
    if not inside.all():
        warnings.append(
            f"{spec.topic}: {int((~inside).sum())} of {len(t)} {moving[-1].name} poses lie outside "
            f"the time range of {', '.join(link.name for link in moving[:-1])} and were dropped"
        )
        t = t[inside]
    if len(t) < 2:
        raise LogError(
            path,
            spec.topic,
            f"only {len(t)} usable pose(s) of {spec.vehicle_frame!r} in "
            f"{spec.world_frame!r}; need at least 2",
        )
    trans, quat = np.zeros((len(t), 3)), np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1))
    for link in chain:
        lt, lq = link.at(t)
        trans, quat = trans + _rotate(quat, lt), _qmul(quat, lq)
    yaw, pitch, roll = _attitude(quat)
    return EgoTrack(
        t,
        np.stack([trans[:, 0], trans[:, 1], yaw], axis=1),
        np.stack([trans[:, 2], roll, pitch], axis=1),
        tuple(faults),
        {f"{spec.topic}: {link.name}": link.t for link in moving[:-1]},
        tuple(offsets),
    )
