"""The one error a log that cannot be used raises."""

from __future__ import annotations


class LogError(ValueError):
    """A log that cannot be used: `path`, the `topic` (or "metadata:<record>.<key>", "<file>") and why."""

    def __init__(self, path, topic: str | None, reason: str):
        self.path = str(path)
        self.topic = topic or "<file>"
        self.reason = reason
        super().__init__(f"{self.path}: {self.topic}: {reason}")

    def __reduce__(self):
        return (type(self), (self.path, self.topic, self.reason))
