"""Helpers of the orchestration tests: shell commands, repository copies, servers on loopback ports."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

from pipeline.processes import spawn, stop  # noqa: F401  (the servers the tests start)

REPO = Path(__file__).resolve().parents[1]
SMOKE_EXPERIMENT = "truckvla-smoke"  # stages.lib.tracking.experiment_name("smoke"): the smoke study's runs


def sh(args, cwd, check=True, **kw) -> subprocess.CompletedProcess:
    from pipeline.dvc import dvc_env

    return subprocess.run(args, cwd=cwd, env=dvc_env(), capture_output=True, text=True, check=check, **kw)


def dvc(*args, cwd) -> subprocess.CompletedProcess:
    return sh([sys.executable, "-m", "dvc", *args], cwd)


def repo_copy(root: Path, profile: str = "smoke") -> Path:
    """The committed and untracked-but-not-ignored files, as a clean clone has them, on `profile`."""
    files = sh(["git", "ls-files", "-co", "--exclude-standard", "-z"], REPO).stdout.split("\0")
    for name in filter(None, files):
        if (REPO / name).is_file():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_bytes((REPO / name).read_bytes())
    from pipeline.flows import set_profile

    set_profile(root, profile)
    (root / "data/retrain").mkdir(parents=True, exist_ok=True)  # data/retrain.dvc: no accepted logs yet
    sh(["git", "init", "-q"], root)
    sh(["git", "add", "-A"], root)
    sh(["git", "-c", "user.email=ci@truckvla", "-c", "user.name=ci", "commit", "-qm", "clone"], root)
    return root


def study_store(root: Path) -> str:
    """The tracking URI of a study's own MLflow store, <root>/mlflow.db."""
    return f"sqlite:///{Path(root).resolve()}/mlflow.db"


def study_runs(root: Path, *stages: str) -> list:
    """The runs of the study at `root` (its own store, experiment SMOKE_EXPERIMENT) tagged with one of
    `stages`, and the client that read them."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=study_store(root))
    experiment = client.get_experiment_by_name(SMOKE_EXPERIMENT)
    runs = client.search_runs([experiment.experiment_id], max_results=5000)
    return [r for r in runs if r.data.tags.get("stage") in stages], client


def get_json(endpoint: str, timeout_s: float = 30, **query) -> dict:
    """GET a REST endpoint with `query` as its query string; the JSON answer."""
    import json
    import urllib.parse
    import urllib.request

    with urllib.request.urlopen(f"{endpoint}?{urllib.parse.urlencode(query)}", timeout=timeout_s) as response:
        return json.loads(response.read())


def post_json(endpoint: str, body: dict, timeout_s: float = 30) -> dict:
    """POST `body` as JSON to a REST endpoint; the JSON answer."""
    import json
    import urllib.request

    request = urllib.request.Request(endpoint, data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=timeout_s) as response:
        return json.loads(response.read())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_http(url: str, timeout_s: float, process: subprocess.Popen | None = None) -> None:
    import urllib.request

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"{process.args} exited with {process.returncode} before {url} answered")
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"{url} did not answer within {timeout_s} s")
