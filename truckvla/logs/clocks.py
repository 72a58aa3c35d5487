"""Clock checks of one log: each topic's (or TF link's) header stamps against the recorder's log_time.

A message's offset is its header stamp minus its log_time (receive time): about minus the transport
latency, steady within a topic up to the transport's jitter. Two faults are measured against
`tolerance_s` (params `ingest.clock_tolerance_s`):

- a step within a topic (`clock_steps`): messages whose offset leaves the topic's median by more than
  the tolerance, i.e. stamps that go backwards (or jump ahead) against the receive order. They are
  dropped, and the time they claim and the time they were received become a `Fault`: windows that
  need that stretch of that topic are rejected, the rest of the log is used;
- a topic whose clock disagrees with the log's (`offset_faults`): its median offset differs from the
  log's (the median over its topics, one value per topic) by more than the tolerance (one camera
  whose stamps run 0.5 s ahead
  would pair its frames with poses 0.5 s off). Reported per topic with the measured offset; a
  rejection of the log under `ingest.strict`.

Only the `header` time source has two clocks to compare; under `log_time` there is nothing to check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_FIX = (
    "fix the recorder's or sensor's clock, or set ingest.topics.pose.time_source to 'log_time' if only "
    "the header stamps are wrong"
)


@dataclass(frozen=True)
class Fault:
    """A stretch of one topic the windows must not use: [start, end] ns on the log's clock."""

    start_ns: int
    end_ns: int
    reason: str
    camera: str | None = None  # None: the pose track (a window's whole span); else that camera's frames


@dataclass(frozen=True)
class Offset:
    """One series' clock: the median of header stamp - log_time over its messages."""

    name: str
    median_s: float
    n: int
    topic: str = ""  # the series' topic (several TF links share one)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where mask is True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def clock_steps(
    name: str,
    log_ns: np.ndarray,
    stamp_ns: np.ndarray,
    tolerance_s: float,
    origin_ns: int,
    camera: str | None = None,
    topic: str | None = None,
) -> tuple[np.ndarray, list[Fault], Offset]:
    """(keep mask, faults, offset) of one series given in receive order (log_ns ascending);
    origin_ns: the log's first log_time, for saying where in the log a fault is."""
    log_ns, stamp_ns = np.asarray(log_ns, np.int64), np.asarray(stamp_ns, np.int64)
    offset = (stamp_ns - log_ns).astype(float) / 1e9
    med = float(np.median(offset)) if len(offset) else 0.0
    off = np.abs(offset - med) > tolerance_s
    faults = []
    for a, b in _runs(off):
        step = float(np.median(offset[a:b]) - med)
        claimed = stamp_ns[a:b]
        received = log_ns[a:b] + int(round(med * 1e9))  # where they belong on the topic's clock
        start = int(min(claimed.min(), received.min()))
        end = int(max(claimed.max(), received.max()))
        direction = "step back" if step < 0 else "jump ahead"
        faults.append(
            Fault(
                start,
                end,
                f"{name}: header stamps {direction} {abs(step):.2f} s against log_time for {b - a} "
                f"message(s) (received {(log_ns[a] - origin_ns) / 1e9:.2f} .. "
                f"{(log_ns[b - 1] - origin_ns) / 1e9:.2f} s into the log; clock_tolerance_s "
                f"{tolerance_s}); the windows that need them are rejected: {_FIX}",
                camera,
            )
        )
    return ~off, faults, Offset(name, med, int((~off).sum()), topic or name)


def offset_faults(offsets: list[Offset], tolerance_s: float) -> list[str]:
    """One message per series whose clock differs from the log's: the median over its topics of each
    topic's offset (a topic's TF links: the median of theirs)."""
    per_topic: dict[str, list[float]] = {}
    for o in offsets:
        per_topic.setdefault(o.topic, []).append(o.median_s)
    if len(per_topic) < 2:
        return []
    ref = float(np.median([np.median(v) for v in per_topic.values()]))
    out = []
    for o in offsets:
        d = o.median_s - ref
        if abs(d) > tolerance_s:
            out.append(
                f"{o.name}: header stamps run {abs(d):.2f} s {'ahead of' if d > 0 else 'behind'} the "
                f"log's other topics (header - log_time {o.median_s:+.3f} s, median over {o.n} "
                f"messages; the log's median {ref:+.3f} s; clock_tolerance_s {tolerance_s}): its "
                f"messages are placed {abs(d):.2f} s off in time; {_FIX}"
            )
    return out
