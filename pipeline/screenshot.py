"""`python -m pipeline.screenshot [--root DIR] [-o PNG]`: a picture of the MLflow run-comparison view of
the study's models (docs/mlflow_compare.png): `mlflow ui` on a free loopback port over the study's
sqlite store, the compare page of one run per catalog model with the parallel-coordinates plot of
AXES, taken by Debian's headless Chromium (`apt-get install chromium`) driven over its DevTools
protocol. Both servers are always stopped; every wait is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import importlib.util
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

from pipeline.processes import spawn, stop
from stages.lib.catalog import CATALOG
from stages.lib.mlflow_scores import EVAL_ONLY_STAGE, model_run_id
from stages.lib.tracking import DB_FILE, Tracker, experiment_name
from truckvla.config import load_params

START_S = 120  # bound on each server's start and on the page's first render
CAPTURE_S = 300
# The parallel-coordinates axes: the model, its selected checkpoint's validation, its test scores.
AXES = ("model", "selected/val_ade_6.4s", "test/k1/ade_6.4s/mean", "test/k16/min_ade_6.4s/mean")


def store(root: Path) -> str:
    return f"sqlite:///{(root / DB_FILE).resolve()}"


def model_runs(root: Path) -> tuple[str, list[str]]:
    """(experiment id, the run of every catalog model): training runs, then the newest eval-only ones."""
    profile = load_params(root / "params.yaml").profile
    tracker = Tracker(profile, uri=store(root), experiment=experiment_name(profile))
    runs = []
    for m in CATALOG:
        run_id = model_run_id(m, root)
        if run_id is None:
            found = tracker.runs(f"tags.model = '{m.name}' and tags.stage = '{EVAL_ONLY_STAGE}'")
            if not found:
                raise SystemExit(f"error: no run of {m.name}: run the eval stage (dvc repro eval)")
            run_id = found[0].info.run_id
        runs.append(run_id)
    return tracker.experiment_id, runs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(url: str, process: subprocess.Popen, what: str) -> bytes:
    deadline = time.monotonic() + START_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"error: {what} exited with {process.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                return response.read()
        except OSError:
            time.sleep(0.5)
    raise SystemExit(f"error: {what} did not answer within {START_S} s")


class _Page:
    """One Chromium tab over the DevTools protocol."""

    def __init__(self, ws):
        self.ws, self.n = ws, 0

    async def call(self, method: str, **params):
        self.n += 1
        await self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            message = json.loads(await self.ws.recv())
            if message.get("id") == self.n:
                return message.get("result", {})

    async def js(self, expression: str):
        return (await self.call("Runtime.evaluate", expression=expression, returnByValue=True)
                ).get("result", {}).get("value")

    async def key(self, key: str, code: int) -> None:
        for kind in ("keyDown", "keyUp"):
            await self.call("Input.dispatchKeyEvent", type=kind, key=key, code=key,
                            windowsVirtualKeyCode=code)

    async def choose(self, input_index: int, values: tuple[str, ...]) -> None:
        """Pick `values` in the compare page's parameter (0) or metric (1) selector."""
        for value in values:
            await self.js(f"document.querySelectorAll('input')[{input_index}].focus()")
            await self.call("Input.insertText", text=value)
            await asyncio.sleep(0.7)
            await self.key("Enter", 13)
            await asyncio.sleep(0.5)
        await self.key("Escape", 27)


async def _capture(ws_url: str, url: str) -> bytes:
    import websockets

    async with websockets.connect(ws_url, max_size=1 << 28) as ws:
        page = _Page(ws)
        await page.call("Page.navigate", url=url)
        deadline = time.monotonic() + START_S
        while not await page.js("[...document.querySelectorAll('button')].some(b => b.innerText.trim() === "
                                "'Clear All')"):
            if time.monotonic() > deadline:
                raise SystemExit(f"error: the compare page did not render within {START_S} s")
            await asyncio.sleep(0.5)
        await page.js("[...document.querySelectorAll('button')].find(b => b.innerText.trim() === 'Clear All')"
                      ".click()")
        await asyncio.sleep(0.5)
        await page.choose(0, AXES[:1])
        await page.choose(1, AXES[1:])
        # The assistant panel closed; only the plot and the run names stay open.
        await page.js("""(() => {
            for (const b of document.querySelectorAll('button'))
                if (b.getAttribute('aria-label') === 'Close') b.click();
            for (const h of document.querySelectorAll('.du-bois-light-collapse-header'))
                if (['Parameters', 'Metrics', 'Artifacts', 'Tags'].some(
                        t => h.innerText.trim().startsWith(t))) h.click();
            document.activeElement.blur();
        })()""")
        await asyncio.sleep(2)
        return base64.b64decode((await page.call("Page.captureScreenshot", format="png"))["data"])


def screenshot(root: Path, out: Path, size: tuple[int, int] = (1500, 1000)) -> Path:
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("error: no chromium on PATH: apt-get install -y chromium")
    if importlib.util.find_spec("websockets") is None:
        raise SystemExit("error: the screenshot needs the websockets package: "
                         "pip install 'truckvla[screenshot]'")
    experiment, runs = model_runs(root)
    port, devtools = _free_port(), _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        ui = spawn([str(Path(sys.executable).parent / "mlflow"), "ui", "--workers", "1",
                    "--backend-store-uri", store(root), "--host", "127.0.0.1", "--port", str(port)], cwd=tmp,
                   env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
        browser = None
        try:
            _wait(f"http://127.0.0.1:{port}/health", ui, "mlflow ui")
            browser = spawn([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                             f"--user-data-dir={tmp}/chromium", f"--window-size={size[0]},{size[1]}",
                             f"--remote-debugging-port={devtools}", "about:blank"], cwd=tmp)
            targets = json.loads(_wait(f"http://127.0.0.1:{devtools}/json/list", browser, "chromium"))
            ws_url = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
            page = {"runs": json.dumps(runs), "experiments": json.dumps([experiment])}
            query = urllib.parse.urlencode(page, quote_via=urllib.parse.quote)
            png = asyncio.run(asyncio.wait_for(
                _capture(ws_url, f"http://127.0.0.1:{port}/#/compare-runs?{query}"), CAPTURE_S))
        finally:
            if browser is not None:
                stop(browser)
            stop(ui)
    out.write_bytes(png)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.screenshot", description=__doc__.split("\n")[0])
    parser.add_argument("--root", default=".", help="the study's repository (default: the current directory)")
    parser.add_argument("-o", "--output", default="docs/mlflow_compare.png")
    args = parser.parse_args(argv)
    print(f"wrote {screenshot(Path(args.root).resolve(), Path(args.output))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
