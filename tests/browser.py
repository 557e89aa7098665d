"""A headless Chromium driven through the Chrome DevTools protocol (no browser download:
the system's ``chromium``, which ``make test`` installs with apt-get).

    with Chromium(tmp_path) as browser:
        page = browser.open("http://127.0.0.1:8765/")
        page.evaluate("document.title")
        page.screenshot(tmp_path / "page.png")
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import signal
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

from websockets.sync.client import connect

#: The names the system's Chromium goes by.
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str:
    """The path of the system's Chromium.

    Raises:
        RuntimeError: none is installed (the message says how to install it).
    """
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    raise RuntimeError("chromium is not installed: the browser tests need it; install it with "
                       "`apt-get install -y chromium` (make test does)")


def session_pids(sid: int) -> list[int]:
    """Processes of session ``sid`` still alive (zombies excluded)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # fields[3]: the session id
            pids.append(int(stat.parent.name))
    return pids


class Page:
    """One tab: commands by name (``Page.navigate``, ``Runtime.evaluate``...) over its socket."""

    def __init__(self, ws_url: str):
        self.ws = connect(ws_url, max_size=64 << 20, open_timeout=30)
        self._id = 0

    def call(self, method: str, timeout: float = 30, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.time() + timeout
        while True:
            reply = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.time())))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page (JSON-serialisable)."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30, what: str = ""):
        """Poll ``expression`` until it is truthy; its value."""
        deadline = time.time() + timeout
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.time() > deadline:
                raise TimeoutError(f"waited {timeout} s for {what or expression}")
            time.sleep(0.2)

    def navigate(self, url: str) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'", what=f"{url} to load")

    def type_text(self, selector: str, text: str) -> None:
        """Focus ``selector``, replace its text by typing ``text``, as a person does."""
        self.evaluate(f"(() => {{ const e = document.querySelector({json.dumps(selector)}); "
                      "e.focus(); e.select(); return true; })()")
        self.call("Input.insertText", text=text)

    def press_enter(self) -> None:
        for kind in ("keyDown", "keyUp"):
            self.call("Input.dispatchKeyEvent", type=kind, key="Enter", code="Enter",
                      windowsVirtualKeyCode=13, nativeVirtualKeyCode=13,
                      **({"text": "\r"} if kind == "keyDown" else {}))

    def drag(self, start: tuple[float, float], end: tuple[float, float], steps: int = 5) -> None:
        """Drag the mouse from ``start`` to ``end`` (CSS pixels) with the left button."""
        self.call("Input.dispatchMouseEvent", type="mousePressed", x=start[0], y=start[1],
                  button="left", clickCount=1)
        for k in range(1, steps + 1):
            x = start[0] + (end[0] - start[0]) * k / steps
            y = start[1] + (end[1] - start[1]) * k / steps
            self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y, button="left",
                      buttons=1)
        self.call("Input.dispatchMouseEvent", type="mouseReleased", x=end[0], y=end[1],
                  button="left", clickCount=1)

    def screenshot(self, path: Path) -> Path:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        self.ws.close()


class Chromium:
    """A headless Chromium in its own session (every process it starts is stopped by
    :meth:`close`).

    Args:
        profile: an empty folder for its user data.
        size: the window in CSS pixels.
    """

    def __init__(self, profile: Path, size: tuple[int, int] = (1400, 860)):
        self.profile = Path(profile)
        self.size = size
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None
        self.log: list[str] = []

    def __enter__(self) -> "Chromium":
        self.proc = subprocess.Popen(
            [find_chromium(), "--headless=new", "--remote-debugging-port=0",
             f"--user-data-dir={self.profile}", "--no-sandbox", "--disable-gpu",
             "--disable-dev-shm-usage", "--no-first-run", "--no-default-browser-check",
             "--disable-extensions",
             f"--window-size={self.size[0]},{self.size[1]}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True, start_new_session=True)
        deadline = time.time() + 60
        for line in self.proc.stderr:
            self.log.append(line)
            found = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            if found:
                self.port = int(found.group(1))
                break
            if time.time() > deadline:
                break
        if self.port is None:
            self.close()
            raise RuntimeError("chromium did not open its DevTools port: " + "".join(self.log)[-2000:])
        threading.Thread(target=self._drain, daemon=True).start()
        return self

    def _drain(self) -> None:
        for line in self.proc.stderr:
            self.log.append(line)

    def open(self, url: str) -> Page:
        """A new tab showing ``url``, loaded."""
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=10) as r:
            tabs = [t for t in json.load(r) if t.get("type") == "page"]
        page = Page(tabs[0]["webSocketDebuggerUrl"])
        page.call("Emulation.setDeviceMetricsOverride", width=self.size[0], height=self.size[1],
                  deviceScaleFactor=1, mobile=False)
        page.navigate(url)
        return page

    def close(self) -> None:
        """Stop the browser and every process of its session."""
        if self.proc is None:
            return
        sid = self.proc.pid
        try:
            os.killpg(sid, signal.SIGTERM)
        except ProcessLookupError:  # the whole session has exited
            pass
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(sid, signal.SIGKILL)
            self.proc.wait()
        deadline = time.time() + 20
        while session_pids(sid) and time.time() < deadline:
            time.sleep(0.2)
        for pid in session_pids(sid):  # a straggler of its session
            os.kill(pid, signal.SIGKILL)

    def __exit__(self, *exc) -> None:
        self.close()
