"""The logs' topics as the stages read them: ingest.topics (score and closed_loop read the test logs)."""

from __future__ import annotations

from stages.common import StageError
from truckvla.config import Params
from truckvla.logs.topics import TopicMap


def topic_map(p: Params) -> TopicMap:
    """The logs' topics as ingest reads them (ingest.topics), with the scene on its default topic."""
    t = p.ingest.topics
    try:
        return TopicMap(cameras=dict(t.cameras), pose=t.pose, metadata=t.metadata)
    except ValueError as e:
        raise StageError(f"ingest.topics.{e}") from None
