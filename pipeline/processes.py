"""Servers and browsers the pipeline starts on loopback: each in its own process group, so stopping
one also stops the workers it forked."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path


def spawn(args: list[str], log: Path | None = None, **kw) -> subprocess.Popen:
    """Start `args` in a new session, its output in `log` (discarded without one)."""
    if log is None:
        return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                stdin=subprocess.DEVNULL, start_new_session=True, **kw)
    with log.open("w") as out:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, **kw)


def stop(process: subprocess.Popen) -> None:
    """Stop a process we started and its process group: SIGTERM, then SIGKILL after 20 s."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=10)
