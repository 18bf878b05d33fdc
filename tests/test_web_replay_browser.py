"""`skycell replay RUN.mcap --web` opened in a real headless Chromium (issue 20).

Chromium (Debian's package; .ci/run installs it) is driven over the DevTools protocol on a pipe
(--remote-debugging-pipe: JSON messages ended by NUL on fds 3 and 4, no websocket library
needed). After enough real seconds for the WASM viewer to load and draw the data (a
`--screenshot` with a virtual time budget catches only the loading screen), the page's
screenshot must be the viewer with the run in it, not a blank or loading page: judged by its
pixels. Skips, saying why, where Chromium is not installed.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = [
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="web replay test: Chromium is not installed (apt-get install chromium)",
    ),  # fmt: skip
    pytest.mark.slow,
]
SKYCELL = [sys.executable, "-m", "skycell.tools.cli"]
WAIT_S = 35.0  # real seconds for the WASM bundle, the data and the first frames


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DevTools:
    """The DevTools protocol over Chromium's --remote-debugging-pipe."""

    def __init__(self, user_dir: Path, width: int = 1600, height: int = 1000):
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()

        def fds() -> None:  # the child's fd 3 reads our messages, fd 4 writes its answers
            os.dup2(to_chrome_r, 3)
            os.dup2(from_chrome_w, 4)

        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--disable-background-networking", "--disable-component-update",
             "--disable-sync", "--disable-quic", "--no-first-run", "--disable-extensions",
             f"--user-data-dir={user_dir}", f"--window-size={width},{height}",
             "--remote-debugging-pipe", "about:blank"],
            preexec_fn=fds, close_fds=False, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._id = 0

    def call(self, method: str, session: str | None = None, timeout: float = 60, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                answer = json.loads(raw)
                if answer.get("id") == self._id:
                    assert "error" not in answer, (method, answer["error"])
                    return answer["result"]
            chunk = os.read(self._r, 1 << 20)
            assert chunk, f"Chromium closed the pipe during {method}"
            self._buf += chunk
        raise TimeoutError(method)

    def close(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(self.proc.pid, signal.SIGKILL)
        os.close(self._w)
        os.close(self._r)


def _pixels(png: bytes) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]


def page_stats(img: np.ndarray) -> dict[str, float]:
    """How much of the picture is not its dominant colour, how much is coloured
    (saturation above 0.25: users, UAVs, plot lines), and how many distinct colours."""
    q = (img * 31).astype(np.int32)
    codes = q[..., 0] * 1024 + q[..., 1] * 32 + q[..., 2]
    values, counts = np.unique(codes, return_counts=True)
    sat = img.max(axis=-1) - img.min(axis=-1)
    return {
        "not_dominant": 1.0 - counts.max() / codes.size,
        "coloured": float((sat > 0.25).mean()),
        "colours": float(len(values)),
    }


def test_blank_and_loading_pages_fail_the_pixel_check():
    """The check below can fail: a blank page and a flat page with a small spinner do."""
    blank = np.full((200, 300, 3), 0.1)
    spinner = blank.copy()
    spinner[90:110, 140:160] = [0.2, 0.5, 0.9]
    for img in (blank, spinner):
        st = page_stats(img)
        assert not (st["not_dominant"] > 0.1 and st["coloured"] > 0.002 and st["colours"] > 50)


def test_web_replay_shows_the_run_in_headless_chromium(tmp_path):
    run = tmp_path / "run.mcap"
    r = subprocess.run(
        [*SKYCELL, "up", "--transport", "local", "--agents", "4", "--steps", "120",
         "--log", str(run), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    port = _free_port()
    server = subprocess.Popen(
        [*SKYCELL, "replay", str(run), "--web", "--web-port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    browser = None
    try:
        url = None
        t_end = time.monotonic() + 120
        while url is None and time.monotonic() < t_end:
            line = server.stdout.readline()
            assert line or server.poll() is None, "replay --web ended before serving"
            if line.startswith("web viewer: "):
                url = line.split(": ", 1)[1].strip()
        assert url and url.startswith(f"http://127.0.0.1:{port}/"), url
        while "sent " not in (line := server.stdout.readline()):  # all of the run is served
            assert line, "replay --web ended before sending the run"
        browser = DevTools(tmp_path / "chromium")
        target = browser.call("Target.createTarget", url=url)["targetId"]
        session = browser.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        browser.call("Page.enable", session)
        time.sleep(WAIT_S)
        shot = browser.call("Page.captureScreenshot", session, format="png")
        png = base64.b64decode(shot["data"])
        (tmp_path / "web.png").write_bytes(png)
        img = _pixels(png)
        assert img.shape[0] >= 800 and img.shape[1] >= 1500, img.shape
        st = page_stats(img)
        # the full viewer: panels, the 3D view with users coloured by serving UAV, plots
        assert st["not_dominant"] > 0.1, st
        assert st["coloured"] > 0.002, st
        assert st["colours"] > 50, st
        # and the colour is in the 3D view (left, between the bars), not only the UI's accents
        h, w = img.shape[:2]
        view = page_stats(img[int(0.08 * h) : int(0.75 * h), : int(0.55 * w)])
        assert view["coloured"] > 0.003, view
        title = browser.call("Runtime.evaluate", session, expression="document.title")
        assert "rerun" in json.dumps(title).lower(), title
    finally:
        if browser is not None:
            browser.close()
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
