"""The logs' topics as the stages read them: `ingest.topics` (ingest reads the logs by it; score and
closed_loop read the test logs, with the scene on its default topic)."""

from __future__ import annotations

from stages.lib.common import StageError
from truckvla.config import IngestConfig
from truckvla.logs.topics import TopicMap


def topic_map(cfg: IngestConfig, *, scene: bool = True) -> TopicMap:
    """The topic map of `ingest.topics` (without the scene topic for scene=False); StageError naming the
    key when it is wrong (e.g. an unknown camera name)."""
    t = cfg.topics
    try:
        if scene:
            return TopicMap(cameras=dict(t.cameras), pose=t.pose, metadata=t.metadata)
        return TopicMap(cameras=dict(t.cameras), pose=t.pose, metadata=t.metadata, scene=None)
    except ValueError as e:
        raise StageError(f"ingest.topics.{e}") from None
