"""Rerun's web viewer in headless Chromium, screenshotted over the DevTools protocol (tests)."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bridge.zenoh_link import free_local_port

#: The browser window [px]: the per-panel regions of `tests.support.viewer_layout` are for it.
WINDOW_PX = (1280, 800)


def rgb_of(png: bytes) -> np.ndarray:
    """The screenshot as an (H, W, 3) float array."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=float)


def colourful_fraction(png: bytes) -> float:
    """Share of clearly coloured pixels: the viewer's chrome and its loading screen are grey."""
    rgb = rgb_of(png)
    return float(np.mean(rgb.max(axis=2) - rgb.min(axis=2) > 60))


def screenshot_when_drawn(
    url: str,
    *,
    profile: Path,
    timeout_s: float,
    drawn: Callable[[bytes], bool] = lambda png: colourful_fraction(png) >= 0.02,
    settle_s: float = 0.0,
) -> bytes:
    """Open ``url`` in headless Chromium and poll screenshots (CDP) until ``drawn(png)``.

    Returns the last screenshot (drawn, or the one at the timeout); ``settle_s``
    more seconds are waited once it is drawn, for the rest of the data to arrive.
    """
    from websockets.sync import client as websockets  # a test dependency (pyproject)

    port = free_local_port()
    w, h = WINDOW_PX
    browser = subprocess.Popen(
        ["chromium", "--headless=new", "--no-sandbox", f"--remote-debugging-port={port}",
         f"--user-data-dir={profile}", f"--window-size={w},{h}", "--enable-unsafe-swiftshader",
         "--use-angle=swiftshader", "--hide-scrollbars", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list"))
                page = next(t for t in targets if t["type"] == "page")
                break
            except (OSError, StopIteration):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        with websockets.connect(page["webSocketDebuggerUrl"], max_size=None) as ws:
            ids = iter(range(1, 1_000_000))

            def call(method: str, **params) -> dict:
                my_id = next(ids)
                ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
                while (msg := json.loads(ws.recv()))["id" if "id" in msg else "method"] != my_id:
                    pass
                return msg["result"]

            def shot() -> bytes:
                return base64.b64decode(call("Page.captureScreenshot", format="png")["data"])

            call("Page.navigate", url=url)
            png = b""
            while time.monotonic() < deadline:
                time.sleep(1.0)
                png = shot()
                if drawn(png):
                    if settle_s > 0.0:
                        time.sleep(settle_s)
                        png = shot()
                    break
            return png
    finally:
        browser.terminate()
        browser.wait(10)


def screenshot_of_file(
    path: Path, *, profile: Path, timeout_s: float = 120.0, settle_s: float = 0.0
) -> bytes:
    """``rerun --serve-web PATH`` in Chromium; the screenshot once every panel of the file's
    blueprint draws (`tests.support.viewer_layout.empty_panels`), or the last one at the timeout.

    ``settle_s``: seconds more once drawn (a long recording goes on loading).
    """
    from tests.support.viewer_layout import empty_panels, panel_boxes

    web, grpc = free_local_port(), free_local_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "rerun", "--serve-web", "--web-viewer-port", str(web),
         "--port", str(grpc), str(path)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,  # the CLI runs Rerun's binary as a child: kill the group
    )  # fmt: skip

    def drawn(png: bytes) -> bool:
        rgb = rgb_of(png)
        return not empty_panels(rgb, panel_boxes(path, (rgb.shape[1], rgb.shape[0])))

    try:
        deadline = time.monotonic() + 30.0
        while True:  # the web server is up
            try:
                socket.create_connection(("127.0.0.1", web), timeout=1.0).close()
                break
            except OSError:
                if time.monotonic() > deadline or server.poll() is not None:
                    raise
                time.sleep(0.2)
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        return screenshot_when_drawn(
            url, profile=profile, timeout_s=timeout_s, drawn=drawn, settle_s=settle_s
        )
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGKILL)
        server.wait(10)
