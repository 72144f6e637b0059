"""Real ``nats-server`` processes on 127.0.0.1 and in-process relays around them."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from websockets.asyncio.client import connect

from relay.hub import Hub
from relay.publish.nats import NatsConnection, NatsPublisher
from relay.publish.websocket import WebSocketPublisher
from relay.ring import Ring
from relay.sources.base import Source
from relay.sources.factory import source_from_url


def nats_server_binary() -> str:
    """The nats-server binary; skip where it is missing, but fail in CI."""
    found = shutil.which("nats-server") or "/usr/sbin/nats-server"
    if not os.path.exists(found):
        if os.environ.get("CI"):
            pytest.fail("nats-server is not installed (CI installs the Debian package)")
        pytest.skip("nats-server is not installed")
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class NatsServer:
    """One nats-server process this test started (and only this test ends)."""

    binary: str
    port: int
    log: Path
    cluster_port: int | None = None
    routes: tuple[int, ...] = ()
    name: str = "n"
    extra: tuple[str, ...] = ()
    """More nats-server arguments (``--auth TOKEN``, ``--tls ...``)."""
    proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"nats://127.0.0.1:{self.port}"

    def start(self, timeout: float = 10.0) -> NatsServer:
        args = [self.binary, "-a", "127.0.0.1", "-p", str(self.port), "-n", self.name]
        args += self.extra
        if self.cluster_port is not None:
            args += ["--cluster_name", "relaytest"]
            args += ["--cluster", f"nats://127.0.0.1:{self.cluster_port}"]
            if self.routes:
                args += ["--routes", ",".join(f"nats://127.0.0.1:{p}" for p in self.routes)]
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"nats-server exited: {self.log.read_text()[-2000:]}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return self
            except OSError:
                time.sleep(0.05)
        raise AssertionError(f"nats-server did not listen on {self.port}")

    def kill(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)

    def routed(self) -> bool:
        return "Route connection created" in self.log.read_text(errors="replace")


class NatsServers:
    """Starts servers on free ports; kills exactly those at the end of the test."""

    def __init__(self, binary: str, tmp: Path) -> None:
        self.binary = binary
        self.tmp = tmp
        self.started: list[NatsServer] = []

    def server(
        self, port: int | None = None, *, start: bool = True, extra: tuple[str, ...] = ()
    ) -> NatsServer:
        n = len(self.started)
        log = self.tmp / f"nats{n}.log"
        s = NatsServer(self.binary, port or free_port(), log, name=f"n{n}", extra=extra)
        self.started.append(s)
        return s.start() if start else s

    def cluster(self, size: int = 2) -> list[NatsServer]:
        cports = [free_port() for _ in range(size)]
        nodes = []
        for i in range(size):
            n = len(self.started)
            s = NatsServer(
                self.binary,
                free_port(),
                self.tmp / f"nats{n}.log",
                cluster_port=cports[i],
                routes=tuple(p for j, p in enumerate(cports) if j != i),
                name=f"c{i}",
            )
            self.started.append(s)
            nodes.append(s.start())
        return nodes

    def close(self) -> None:
        for s in self.started:
            s.kill()


@dataclass
class Relay:
    """A relay assembled in-process the way ``relay serve`` wires it: source -> hub ->
    WebSocket publisher, optionally a NATS publisher, and the periodic hub checks."""

    hub: Hub
    source: Source
    ws: WebSocketPublisher
    nats: NatsPublisher | None = None
    tasks: list[asyncio.Task[Any]] = field(default_factory=list)

    @property
    def url(self) -> str:
        return self.ws.url


async def _tick(hub: Hub) -> None:
    while True:
        await asyncio.sleep(0.05)
        hub.tick(time.time())


@contextlib.asynccontextmanager
async def relay(
    source_url: str,
    *,
    nats: NatsConnection | None = None,
    name: str = "studio",
    queue_size: int = 256,
    setup: Callable[[Hub], None] | None = None,
) -> AsyncIterator[Relay]:
    source = source_from_url(source_url)
    hub = Hub(Ring(1024), clock=time.time)
    hub.attach_source(source)
    if setup is not None:
        setup(hub)
    ws = WebSocketPublisher(hub, "127.0.0.1", 0, static_dir=None, ping_interval=None)
    await ws.start()
    r = Relay(hub, source, ws)
    if nats is not None:
        r.nats = NatsPublisher(hub, nats, name=name, queue_size=queue_size)
        r.nats.attach()
        r.tasks.append(asyncio.create_task(r.nats.run(), name="nats-publisher"))
    r.tasks.append(asyncio.create_task(source.run(hub), name="source"))
    r.tasks.append(asyncio.create_task(_tick(hub), name="tick"))
    try:
        yield r
    finally:
        for t in r.tasks:
            t.cancel()
        for t in r.tasks:
            with contextlib.suppress(BaseException):
                await t
        await ws.close()


def connection(*urls: str, **kwargs: Any) -> NatsConnection:
    kwargs.setdefault("reconnect_wait", 0.2)
    kwargs.setdefault("connect_timeout", 1.0)
    return NatsConnection(servers=tuple(urls), **kwargs)


def subscribe(url: str) -> Any:
    """A WebSocket subscriber that reads everything (so that it closes at once)."""
    return connect(url, proxy=None, max_queue=None, close_timeout=1.0)


async def wait_for(predicate: Callable[[], bool], within: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + within
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {within} s waiting for {what}")
        await asyncio.sleep(0.02)


@contextlib.contextmanager
def relay_in_thread(
    source_url: str, *, nats: NatsConnection, name: str
) -> Iterator[dict[str, Any]]:
    """An ingest relay on its own event loop in a thread, so that a test can make the
    edge (on the test's loop) slow without slowing the ingest relay down; yields its
    NATS publisher's statistics, updated until the relay stops."""
    stats: dict[str, Any] = {}
    ready = threading.Event()
    stop: list[Callable[[], None]] = []

    async def main() -> None:
        done = asyncio.Event()
        loop = asyncio.get_running_loop()
        stop.append(lambda: loop.call_soon_threadsafe(done.set))
        async with relay(source_url, nats=nats, name=name) as r:
            assert r.nats is not None
            ready.set()
            while not done.is_set():
                stats.update(r.nats.statistics())
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(done.wait(), 0.05)
            stats.update(r.nats.statistics())

    thread = threading.Thread(target=asyncio.run, args=(main(),), name="ingest-relay")
    thread.start()
    try:
        if not ready.wait(15):
            raise AssertionError("the ingest relay thread did not start")
        yield stats
    finally:
        if stop:
            stop[0]()
        thread.join(15)
