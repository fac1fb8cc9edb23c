"""Headless Chromium driven over the Chrome DevTools protocol (a websocket; no selenium).

Debian's ``chromium`` runs with the flags that work on closed machines (``--headless
--no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking
--disable-component-update --disable-sync``) and an empty user data dir.  When chromium is
missing, :func:`chromium_path` runs ``scripts/ensure_chromium.sh`` (which installs Debian's
packages as root) and fails the test with the script's reason if that does not help: these
tests are never skipped.
"""

from __future__ import annotations

import base64
import contextlib
import json
import shutil
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[2]
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--window-size=1400,1200",
]


def chromium_path() -> str:
    """The chromium binary, installed by ``scripts/ensure_chromium.sh`` if needed."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found:
        return found
    run = subprocess.run(
        ["bash", str(ROOT / "scripts" / "ensure_chromium.sh")],
        capture_output=True,
        text=True,
        timeout=900,
    )
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if not found:
        pytest.fail(
            "the browser tests need Debian's chromium, and scripts/ensure_chromium.sh could not "
            f"install it (exit {run.returncode}):\n{run.stderr.strip()}",
            pytrace=False,
        )
    return found


class Page:
    """One browser tab: CDP calls, JavaScript evaluation, screenshots."""

    def __init__(self, ws_url: str) -> None:
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(connect(ws_url, max_size=64 * 2**20, open_timeout=20))
        self._id = 0
        self.console: list[str] = []
        """Console messages and uncaught exceptions seen so far."""
        self.call("Runtime.enable")
        self.call("Page.enable")

    def call(
        self, method: str, params: dict[str, Any] | None = None, timeout_s: float = 30.0
    ) -> dict[str, Any]:
        """Send one CDP command and return its result (events meanwhile are recorded)."""
        self._id += 1
        my = self._id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params or {}}))
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"CDP {method} got no answer in {timeout_s} s")
            msg = json.loads(self.ws.recv(timeout=left))
            if msg.get("id") == my:
                if "error" in msg:
                    raise RuntimeError(f"CDP {method}: {msg['error']}")
                return msg.get("result", {})
            self._event(msg)

    def _event(self, msg: dict[str, Any]) -> None:
        method = msg.get("method")
        if method == "Runtime.consoleAPICalled":
            args = msg["params"].get("args", [])
            self.console.append(" ".join(str(a.get("value", a.get("description"))) for a in args))
        elif method == "Runtime.exceptionThrown":
            d = msg["params"]["exceptionDetails"]
            self.console.append("EXCEPTION " + str(d.get("exception", {}).get("description", d)))

    def js(self, expression: str, timeout_s: float = 30.0) -> Any:
        """Evaluate JavaScript (promises awaited) and return its JSON value."""
        r = self.call(
            "Runtime.evaluate",
            {
                "expression": expression,
                "returnByValue": True,
                "awaitPromise": True,
            },
            timeout_s,
        )
        if "exceptionDetails" in r:
            raise RuntimeError(f"JavaScript failed: {r['exceptionDetails']}\n{expression}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 20.0, what: str = "") -> Any:
        """Poll a JavaScript expression until it is truthy; returns its value."""
        deadline = time.monotonic() + timeout_s
        value = None
        while time.monotonic() < deadline:
            value = self.js(expression)
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(
            f"timed out after {timeout_s} s waiting for {what or expression} (last value "
            f"{value!r}); console: {self.console[-10:]}"
        )

    def navigate(self, url: str) -> None:
        """Load a URL and wait for its load event."""
        self.call("Page.navigate", {"url": url})
        self.wait_for("document.readyState === 'complete'", what=f"{url} to load")

    def screenshot(self, path: Path) -> Path:
        """Save a PNG screenshot of the page."""
        data = self.call("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True})
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data["data"]))
        return path

    def close(self) -> None:
        """Close the websocket."""
        with contextlib.suppress(Exception):
            self._stack.close()


@contextlib.contextmanager
def chromium(user_data_dir: Path) -> Iterator[Page]:
    """A headless Chromium with one blank tab; always terminated at the end."""
    binary = chromium_path()
    user_data_dir.mkdir(parents=True, exist_ok=True)
    (user_data_dir / "DevToolsActivePort").unlink(missing_ok=True)  # a stale one misleads
    log = user_data_dir.parent / "chromium.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [
                binary,
                *FLAGS,
                f"--user-data-dir={user_data_dir}",
                "--remote-debugging-port=0",
                "--remote-allow-origins=*",
                "about:blank",
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    page = None
    try:
        port_file = user_data_dir / "DevToolsActivePort"
        deadline = time.monotonic() + 30.0
        while not (port_file.exists() and port_file.read_text().strip()):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(
                    f"chromium did not start (exit {proc.poll()}):\n"
                    f"{log.read_text(errors='replace')[-3000:]}",
                    pytrace=False,
                )
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            targets = json.loads(r.read())
        tab = next(t for t in targets if t.get("type") == "page")
        page = Page(tab["webSocketDebuggerUrl"])
        yield page
    finally:
        if page is not None:
            page.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
