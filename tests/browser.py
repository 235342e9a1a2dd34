"""A headless Chromium driven over the DevTools protocol (a websocket on 127.0.0.1), for the view's tests.

Debian's `chromium` package; where it is missing the tests that need it skip and say so, except where
GACQD_REQUIRE_BROWSER is set (CI, whose `.ci/run` installs it), where they fail.
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request

import pytest
from processes import kill_tree

BINARIES = ("chromium", "chromium-browser")


def find_chromium() -> str:
    """The Chromium binary, or a skip (a failure under GACQD_REQUIRE_BROWSER) that says why."""
    for name in BINARIES:
        path = shutil.which(name)
        if path:
            return path
    reason = ("headless Chromium is missing: install Debian's package (apt-get install chromium) to run the view's "
              "browser tests")
    if os.environ.get("GACQD_REQUIRE_BROWSER"):
        pytest.fail(reason + " (GACQD_REQUIRE_BROWSER is set: CI installs it in .ci/run)")
    pytest.skip(reason)


class Browser:
    """One headless Chromium with one page: `open(url)`, `evaluate(js)`, `wait_for(js)`, `screenshot(path)`."""

    def __init__(self, width: int = 1400, height: int = 1600):
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="gacqd-chromium-")
        self.proc = subprocess.Popen(
            [find_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-extensions",
             "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
             f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        port = self._devtools_port()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as reply:
            page = next(t for t in json.load(reply) if t["type"] == "page")
        self._exit = contextlib.ExitStack()
        self.socket = self._exit.enter_context(connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10))
        self.ids = itertools.count(1)
        self.call("Page.enable")
        self.call("Runtime.enable")
        self.console: list[str] = []  # the page's console errors and uncaught exceptions

    def _devtools_port(self, timeout: float = 30) -> int:
        active = os.path.join(self.profile, "DevToolsActivePort")  # Chromium writes its port here
        deadline = time.monotonic() + timeout
        while not os.path.exists(active) or not open(active).read().strip():
            assert self.proc.poll() is None, f"chromium exited: {self.proc.stderr.read()[-2000:]}"
            assert time.monotonic() < deadline, "chromium did not open its DevTools port"
            time.sleep(0.05)
        return int(open(active).read().split()[0])

    def call(self, method: str, **params) -> dict:
        """One DevTools command; the events that arrive before its answer are kept where they matter."""
        request = next(self.ids)
        self.socket.send(json.dumps({"id": request, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == request:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            params = message.get("params", {})
            if message.get("method") == "Runtime.exceptionThrown":
                self.console.append(params["exceptionDetails"].get("exception", {}).get("description", ""))
            elif message.get("method") == "Runtime.consoleAPICalled" and params["type"] == "error":
                self.console.append(" ".join(str(a.get("value", a.get("description"))) for a in params["args"]))

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page (promises awaited)."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 60):
        """Wait until a JavaScript expression is truthy; returns its value."""
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            assert time.monotonic() < deadline, f"the page never had {expression} (console: {self.console})"
            time.sleep(0.1)

    def screenshot(self, path: str) -> None:
        data = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)["data"]
        with open(path, "wb") as f:
            f.write(base64.b64decode(data))

    def close(self) -> None:
        self._exit.close()
        kill_tree(self.proc)
        shutil.rmtree(self.profile, ignore_errors=True)
