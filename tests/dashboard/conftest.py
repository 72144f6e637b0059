"""Fixtures for the dashboard tests: one real ``relay serve`` and one headless chromium per
module.

The relay runs as a subprocess on the built-in simulated performer with ``--ws
127.0.0.1:0``; its start-up lines name the listener's URL, from which the port is read.
The browser is Debian's chromium driven by playwright (never ``playwright install``). When
chromium is missing the tests skip, except under CI (``CI`` set), where they fail.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
# Two avatars, so the view is checked for more than one figure.
SIM_SOURCE = "sim://?bones=59&rate=120&avatars=2"
ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"
URL_LINE = re.compile(r"(?:https?|wss?)://127\.0\.0\.1:(\d+)")
START_TIMEOUT_S = 20.0


def require_chromium() -> str:
    """The chromium path; skips (fails under CI) when there is none."""
    path = CHROMIUM if os.access(CHROMIUM, os.X_OK) else shutil.which("chromium")
    if path is None:
        message = f"chromium not found at {CHROMIUM} (apt-get install chromium)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return path


class RelayProcess:
    """``relay serve`` in a subprocess; restartable on the same port."""

    def __init__(self, *extra: str, source: str = SIM_SOURCE) -> None:
        self.extra = list(extra)
        self.source = source
        self.proc: subprocess.Popen[str] | None = None
        self.port: int | None = None
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()

    def running(self) -> Iterator[RelayProcess]:
        """Start, yield, stop: the body of a module fixture."""
        self.start()
        try:
            yield self
        finally:
            self.stop()

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self, port: int = 0) -> None:
        assert self.proc is None
        cmd = [
            sys.executable,
            "-m",
            "relay",
            "serve",
            "--ws",
            f"127.0.0.1:{port}",
            "--source",
            self.source,
            *self.extra,
        ]
        self._queue = queue.Queue()
        self.proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        threading.Thread(target=self._pump, args=(self.proc, self._queue), daemon=True).start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            try:
                line = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                break
            m = URL_LINE.search(line)
            if m and int(m.group(1)) != 0 and (port == 0 or int(m.group(1)) == port):
                self.port = int(m.group(1))
                return
        output = "".join(self.lines[-40:])
        self.stop()
        raise RuntimeError(f"relay serve did not print its URL in time:\n{output}")

    def _pump(self, proc: subprocess.Popen[str], q: queue.Queue[str | None]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.lines.append(line)
            q.put(line)
        q.put(None)

    def stop(self) -> int | None:
        """SIGTERM, wait, SIGKILL if needed; the exit code."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        return proc.returncode


@dataclass
class Dashboard:
    """The browser page on the relay's dashboard, with what its console said."""

    page: Any
    relay: RelayProcess
    console_errors: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)
    restarting: bool = False

    def hook(self, expression: str) -> Any:
        """Evaluate an expression on ``window.relayDashboard`` (as ``d``)."""
        return self.page.evaluate(
            f"() => {{ const d = window.relayDashboard; return {expression}; }}"
        )

    def wait_for(self, expression: str, timeout_s: float = 10.0) -> Any:
        """Wait until the expression (on ``d``) is truthy in the page; its value."""
        handle = self.page.wait_for_function(
            f"() => {{ const d = window.relayDashboard; return d && ({expression}); }}",
            timeout=timeout_s * 1000,
            polling=50,
        )
        return handle.json_value()


def open_dashboard(browser: Any, relay: RelayProcess, width: int, height: int) -> Dashboard:
    """A new browser context and page for ``relay``; uncaught page errors are recorded
    (``console_errors``). Close it with ``dash.page.context.close()``."""
    context = browser.new_context(viewport={"width": width, "height": height})
    page = context.new_page()
    dash = Dashboard(page=page, relay=relay)
    page.on("pageerror", lambda err: dash.console_errors.append(f"uncaught: {err}"))
    return dash


@pytest.fixture(scope="module")
def relay() -> Iterator[RelayProcess]:
    yield from RelayProcess().running()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    path = require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def dashboard(browser: Any, relay: RelayProcess) -> Iterator[Dashboard]:
    dash = open_dashboard(browser, relay, 1400, 860)
    page = dash.page

    def on_console(msg: Any) -> None:
        if msg.type == "error" and not dash.restarting:
            dash.console_errors.append(msg.text)

    page.on("console", on_console)
    page.on("request", lambda req: dash.requests.append(req.url))
    page.goto(f"{relay.http}/", wait_until="load")
    dash.wait_for("d.state === 'live' && d.framesReceived > 0", timeout_s=20)
    try:
        yield dash
    finally:
        page.context.close()
