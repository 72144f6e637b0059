"""``Relay`` in the test's own event loop: start binds, serve runs, shutdown closes in
phases; crashes, ``stop()``, ports that cannot be bound, bad settings and ``async with``,
seen by real WebSocket and TCP clients on 127.0.0.1."""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import signal
import socket
import struct
import time
import urllib.request
from collections.abc import Callable
from typing import Any

import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from relay.server import Relay, ServeSettings, TcpListen
from relay.sources.base import IngestSink, Source

pytestmark = pytest.mark.timeout(60)

SIM = "sim://?bones=21&rate=120&motion=idle"
PHASES = [
    "stop accepting",
    "close WebSockets (1001)",
    "close TCP subscribers",
    "close the hub",
    "stop the source",
]
SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2)


def settings(**changes: Any) -> ServeSettings:
    base: dict[str, Any] = {"source": SIM, "ws_port": 0, "grace_period": 5.0}
    base.update(changes)
    return ServeSettings(**base)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def http_get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=5) as r:
        body: bytes = r.read()
        return body


def handlers() -> dict[signal.Signals, object]:
    return {sig: signal.getsignal(sig) for sig in SIGNALS}


def messages(caplog: pytest.LogCaptureFixture, logger: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == logger]


async def refused(port: int) -> bool:
    try:
        _reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except ConnectionRefusedError:
        return True
    writer.close()
    return False


async def ws_frames(relay: Relay, count: int, query: str = "bones=body") -> ClientConnection:
    """A WebSocket subscriber that has seen its hello and ``count`` frames."""
    ws = await connect(f"{relay.ws.url}?{query}", proxy=None, open_timeout=5)
    hello = json.loads(await asyncio.wait_for(ws.recv(), 5))
    assert hello["type"] == "hello"
    seen = 0
    while seen < count:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
        seen += msg["type"] == "frame"
    return ws


async def close_code(ws: ClientConnection) -> int | None:
    """Read until the relay closes the connection; the close code it sent."""
    try:
        while True:
            await ws.recv()
    except ConnectionClosed as exc:
        return exc.rcvd.code if exc.rcvd is not None else None


class Failing(Source):
    """A source that fails (or just ends) after a moment."""

    kind = "failing"

    def __init__(self, delay: float = 0.2, fail: bool = True) -> None:
        super().__init__("failing://")
        self.delay = delay
        self.fail = fail

    async def run(self, sink: IngestSink) -> None:
        await asyncio.sleep(self.delay)
        if self.fail:
            raise RuntimeError("the serial adapter caught fire")


# --- the phases, as the clients see them ------------------------------------------------


async def test_start_binds_serve_runs_shutdown_closes_in_phases(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    caplog.set_level(logging.DEBUG, logger="relay.lifecycle")
    out = io.StringIO()
    relay = Relay(settings(tcp=(TcpListen("127.0.0.1", 0),)), out=out, handle_signals=False)
    await relay.start()
    ws_port, tcp_port = relay.ws.port, relay.tcp[0].port
    assert ws_port != 0 and tcp_port != 0
    assert out.getvalue().splitlines()[:3] == [
        f"relay: dashboard  http://127.0.0.1:{ws_port}/",
        f"relay: websocket  ws://127.0.0.1:{ws_port}/stream",
        f"relay: tcp        tcp://127.0.0.1:{tcp_port}  (negotiated)",
    ]

    # bound, but nothing runs before serve(): a subscriber gets its hello, no frame
    reader, writer = await asyncio.open_connection("127.0.0.1", tcp_port)
    writer.write(b"format=json&bones=body\n")
    assert json.loads(await asyncio.wait_for(reader.readline(), 5))["type"] == "hello"
    with pytest.raises(TimeoutError):
        await asyncio.wait_for(reader.readline(), 0.5)

    serving = asyncio.create_task(relay.serve())
    line = json.loads(await asyncio.wait_for(reader.readline(), 5))
    while line["type"] != "frame":  # the source's state comes first
        assert line["type"] == "status"
        line = json.loads(await asyncio.wait_for(reader.readline(), 5))
    assert len(line["position"]) == 21
    ws = await ws_frames(relay, 3)

    async def tcp_end() -> bytes:
        tail = b""
        while data := await reader.read(65536):
            tail = (tail + data)[-4096:]
        return tail

    watchers = asyncio.gather(close_code(ws), tcp_end())
    await asyncio.sleep(0.1)
    relay.stop()
    code = await asyncio.wait_for(serving, 15)
    ws_code, tail = await asyncio.wait_for(watchers, 5)
    writer.close()

    assert code == 0 and relay.exit_code == 0
    assert ws_code == 1001
    assert tail.endswith(b"\n")  # the TCP stream ends on a whole line
    # each phase ran, in order, and ended before the next began
    done = [m for m in messages(caplog, "relay.lifecycle") if m.endswith(" done")]
    assert done == [f"shutdown: {name} done" for name in PHASES]
    assert "relay stopped (exit 0)" in messages(caplog, "relay.server")
    assert await refused(ws_port) and await refused(tcp_port)
    names = {t.get_name() for t in asyncio.all_tasks()}
    assert not names & {"source", "ws", f"tcp-{tcp_port}", "hub-watch", "statistics"}


# --- why it stops -----------------------------------------------------------------------


def _break_hub_watch(relay: Relay) -> None:
    def tick(now: float, lag: float = 0.0) -> None:
        raise RuntimeError("the watchdog tripped over its own feet")

    relay.hub.tick = tick  # type: ignore[method-assign]


@pytest.mark.parametrize(
    ("task", "source", "breaker", "message"),
    [
        ("source", Failing(), None, "the serial adapter caught fire"),
        ("hub-watch", None, _break_hub_watch, "the watchdog tripped over its own feet"),
    ],
    ids=["source", "hub-watch"],
)
async def test_a_crash_in_a_task_ends_serve_with_exit_1(
    caplog: pytest.LogCaptureFixture,
    task: str,
    source: Source | None,
    breaker: Callable[[Relay], None] | None,
    message: str,
) -> None:
    relay = Relay(settings(), source=source, out=io.StringIO(), handle_signals=False)
    await relay.start()
    ws = await connect(f"{relay.ws.url}?bones=body", proxy=None, open_timeout=5)
    code_task = asyncio.create_task(close_code(ws))
    if breaker is not None:
        breaker(relay)
    code = await asyncio.wait_for(relay.serve(), 15)
    assert code == 1 and relay.exit_code == 1
    assert await asyncio.wait_for(code_task, 5) == 1001  # the subscriber still got its 1001
    crash = [r for r in caplog.records if f"task {task} crashed" in r.getMessage()]
    assert crash and crash[0].exc_info is not None and message in crash[0].getMessage()
    assert "relay stopped after a failure (exit 1)" in messages(caplog, "relay.server")
    assert "Traceback" not in "".join(messages(caplog, "relay.server"))


async def test_an_input_that_ends_leaves_the_relay_serving(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    relay = Relay(settings(), source=Failing(0.0, fail=False), out=io.StringIO())
    async with relay:
        await asyncio.sleep(0.3)
        ws = await connect(f"{relay.ws.url}?bones=body", proxy=None, open_timeout=5)
        hello = json.loads(await asyncio.wait_for(ws.recv(), 5))
        assert hello["source"]["state"] == "ended"
        code_task = asyncio.create_task(close_code(ws))
    assert relay.exit_code == 0
    assert await asyncio.wait_for(code_task, 5) == 1001
    assert any("still serving what the ring holds" in r.getMessage() for r in caplog.records)


async def test_stop_from_another_task(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    relay = Relay(settings(), out=io.StringIO(), handle_signals=False)
    await relay.start()
    serving = asyncio.create_task(relay.serve())

    async def subscriber_then_stop() -> int | None:
        ws = await ws_frames(relay, 5)
        code_task = asyncio.create_task(close_code(ws))
        relay.stop()
        return await code_task

    stopper = asyncio.create_task(subscriber_then_stop())
    assert await asyncio.wait_for(serving, 15) == 0
    assert await asyncio.wait_for(stopper, 5) == 1001
    assert await relay.wait_stopped() == 0
    assert await relay.shutdown() == 0  # once only: the same status again
    logged = messages(caplog, "relay.server")
    assert logged.count("relay stopped (exit 0)") == 1
    with pytest.raises(RuntimeError):
        await relay.serve()


async def test_shutdown_from_another_task_and_stop_before_serve() -> None:
    relay = Relay(settings(), out=io.StringIO(), handle_signals=False)
    await relay.start()
    serving = asyncio.create_task(relay.serve())
    ws = await ws_frames(relay, 2)
    code_task = asyncio.create_task(close_code(ws))
    assert await asyncio.wait_for(relay.shutdown(), 15) == 0
    assert await asyncio.wait_for(serving, 5) == 0
    assert await asyncio.wait_for(code_task, 5) == 1001

    early = Relay(settings(), out=io.StringIO(), handle_signals=False)
    early.stop()
    t0 = time.monotonic()
    assert await asyncio.wait_for(early.serve(), 15) == 0  # serve() starts it, then stops
    assert time.monotonic() - t0 < 5
    assert await refused(early.ws.port)


async def test_a_cancelled_serve_still_shuts_down() -> None:
    relay = Relay(settings(), out=io.StringIO(), handle_signals=False)
    await relay.start()
    serving = asyncio.create_task(relay.serve())
    ws = await ws_frames(relay, 2)
    code_task = asyncio.create_task(close_code(ws))
    serving.cancel()
    with pytest.raises(asyncio.CancelledError):
        await asyncio.wait_for(serving, 15)
    assert relay.exit_code == 0
    assert await asyncio.wait_for(code_task, 5) == 1001
    assert await refused(relay.ws.port)
    names = {t.get_name() for t in asyncio.all_tasks()}
    assert not names & {"source", "ws", "hub-watch", "statistics"}


# --- what a failed start leaves behind: nothing -----------------------------------------


async def test_a_port_that_cannot_be_bound_raises_before_anything_runs() -> None:
    blocker = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    busy = blocker.sockets[0].getsockname()[1]
    ws_port = free_port()
    before_signals = handlers()
    before_tasks = asyncio.all_tasks()
    out = io.StringIO()
    relay = Relay(settings(ws_port=ws_port, tcp=(TcpListen("127.0.0.1", busy),)), out=out)
    async with blocker:
        with pytest.raises(OSError, match="address already in use"):
            await relay.start()
        assert await refused(ws_port)  # the WebSocket port it had bound is closed again
        assert asyncio.all_tasks() == before_tasks
        assert handlers() == before_signals
        assert out.getvalue() == ""
        with pytest.raises(RuntimeError, match="not started"):
            _ = relay.hub
        assert await relay.shutdown() == 0  # nothing to shut down


@pytest.mark.parametrize(
    ("changes", "status", "logged"),
    [
        ({"tcp": "busy"}, 1, "address already in use"),
        ({"source": "tcp://127.0.0.1:7003?bogus=1"}, 2, "bogus='1': unknown option"),
        ({"source": "no scheme at all"}, 2, "cannot start"),
        ({"source": "sim://?bones=" + "9" * 400}, 2, "cannot start"),
        ({"tcp": (TcpListen("127.0.0.1", 0, "format=nope"),)}, 2, "format='nope'"),
        ({"tcp": (TcpListen("127.0.0.1", 0, "\x00\xff" * 50),)}, 2, "cannot start"),
    ],
    ids=[
        "bad-port",
        "source-option",
        "source-garbage",
        "source-absurd",
        "profile",
        "profile-junk",
    ],
)
async def test_run_turns_a_failed_start_into_its_exit_status(
    caplog: pytest.LogCaptureFixture, changes: dict[str, Any], status: int, logged: str
) -> None:
    blocker = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    if changes.get("tcp") == "busy":
        changes = {"tcp": (TcpListen("127.0.0.1", blocker.sockets[0].getsockname()[1]),)}
    ws_port = free_port()
    before_signals = handlers()
    out = io.StringIO()
    relay = Relay(settings(ws_port=ws_port, **changes), out=out)
    async with blocker:
        assert await asyncio.wait_for(relay.run(), 15) == status
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and logged in errors[0].getMessage()
    assert errors[0].exc_info is None  # a clear message, no traceback
    assert await refused(ws_port)
    assert handlers() == before_signals
    assert out.getvalue() == ""


# --- async with, and the process's signals ---------------------------------------------


async def test_async_with_serves_in_the_block_and_gives_the_signals_back() -> None:
    before = handlers()
    async with Relay(settings(), out=io.StringIO()) as relay:
        assert handlers() != before  # the relay handles them while it runs
        ws = await ws_frames(relay, 3)
        code_task = asyncio.create_task(close_code(ws))
        port = relay.ws.port
    assert relay.exit_code == 0
    assert await asyncio.wait_for(code_task, 5) == 1001
    assert handlers() == before
    assert await refused(port)


async def test_a_failing_block_still_shuts_the_relay_down() -> None:
    relay = Relay(settings(), out=io.StringIO(), handle_signals=False)
    ports: list[int] = []

    async def failing_block() -> None:
        async with relay:
            ports.append(relay.ws.port)
            raise ZeroDivisionError

    with pytest.raises(ZeroDivisionError):
        await failing_block()
    assert relay.exit_code == 0
    assert await refused(ports[0])


async def test_sigterm_stops_an_in_process_relay_and_a_second_one_is_not_armed_after(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    before = handlers()
    async with Relay(settings(), out=io.StringIO()) as relay:
        await ws_frames(relay, 2)
        assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
        os.kill(os.getpid(), signal.SIGTERM)
        assert await asyncio.wait_for(relay.wait_stopped(), 15) == 0
    assert "relay stopped on SIGTERM (exit 0)" in messages(caplog, "relay.server")
    # the forced exit a second SIGTERM would have taken is gone with the relay
    assert handlers() == before


# --- peers that do not cooperate --------------------------------------------------------


async def test_peers_that_never_read_do_not_hold_the_shutdown_past_the_grace_period() -> None:
    relay = Relay(
        settings(
            tcp=(TcpListen("127.0.0.1", 0, "format=json"),),
            grace_period=3.0,
            send_buffer=8192,
            write_limit=16384,
        ),
        out=io.StringIO(),
        handle_signals=False,
    )
    await relay.start()
    serving = asyncio.create_task(relay.serve())
    stuck: list[socket.socket] = []
    loop = asyncio.get_running_loop()
    for port, request in (
        (relay.tcp[0].port, b""),
        (
            relay.ws.port,
            b"GET /stream?format=json HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
            b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            b"Sec-WebSocket-Version: 13\r\n\r\n",
        ),
    ):
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.setblocking(False)
        await loop.sock_connect(sock, ("127.0.0.1", port))
        if request:
            await loop.sock_sendall(sock, request)
        stuck.append(sock)  # and never read from again
    half_open = socket.socket()  # a peer that connected and vanished without a word
    half_open.setblocking(False)
    await loop.sock_connect(half_open, ("127.0.0.1", relay.ws.port))
    half_open.close()
    await asyncio.sleep(0.5)  # the relay's buffers towards the stuck peers fill
    status = json.loads(await asyncio.to_thread(http_get, f"{relay.ws.http_url}api/status"))
    behind = {sub["transport"] for sub in status["subscribers"] if sub["lag_frames"] > 10}
    assert behind == {"tcp", "ws"}  # both stuck peers are falling behind
    t0 = time.monotonic()
    relay.stop()
    code = await asyncio.wait_for(serving, 15)
    elapsed = time.monotonic() - t0
    for sock in stuck:
        sock.close()
    assert code == 0
    assert elapsed < 3.0


@pytest.mark.parametrize("port", [-1, 65536, 10**9])
def test_ports_out_of_range_are_refused_by_the_settings(port: int) -> None:
    with pytest.raises(ValueError, match="0-65535"):
        TcpListen("127.0.0.1", port)
    with pytest.raises(ValueError, match="0-65535"):
        ServeSettings(ws_port=port)


async def test_a_relay_is_started_once() -> None:
    relay = Relay(settings(), out=io.StringIO(), handle_signals=False)
    async with relay:
        with pytest.raises(RuntimeError, match="started already"):
            await relay.start()
    with pytest.raises(RuntimeError, match="started already"):
        await relay.start()


def listen_queue(sock: socket.socket) -> int:
    """The kernel's queue of a listening socket (Linux ``TCP_INFO``: ``tcpi_sacked``
    holds a listener's backlog)."""
    with socket.fromfd(sock.fileno(), sock.family, sock.type) as dup:
        info = dup.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 104)
    backlog: int = struct.unpack_from("I", info, 28)[0]
    return backlog


async def test_a_burst_of_connections_waits_in_the_kernel_not_in_the_event_loop() -> None:
    from relay.publish.turnstile import LISTEN_QUEUE

    relay = Relay(
        settings(tcp=(TcpListen("127.0.0.1", 0),)), out=io.StringIO(), handle_signals=False
    )
    async with relay:
        servers = [relay.ws._server, relay.tcp[0]._server]
        sockets = [s for server in servers if server is not None for s in server.sockets]
        assert len(sockets) == 2
        # asyncio accepts a few per pass (the servers' backlog); the kernel holds the rest
        assert [listen_queue(s) for s in sockets] == [LISTEN_QUEUE, LISTEN_QUEUE]
        # 300 at once from three addresses, each within its pending bound: every one is
        # accepted and answered, none lost or turned away
        answered = await asyncio.to_thread(burst_then_ask, relay.ws.port, 100, PEERS)
        assert answered == 300


PEERS = ("127.0.0.1", "127.0.0.2", "127.0.0.3")


def burst_then_ask(port: int, each: int, peers: tuple[str, ...]) -> int:
    """Open ``each`` connections from every address in ``peers``, all before any asks,
    then ask ``/healthz`` on every one; how many got 200 (blocking: run it in a thread)."""
    conns = [
        socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(peer, 0))
        for _ in range(each)
        for peer in peers
    ]
    try:
        for c in conns:
            c.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        return sum(c.recv(100).startswith(b"HTTP/1.1 200") for c in conns)
    finally:
        for c in conns:
            c.close()


async def test_a_relay_left_at_once_after_its_start_exits_0_without_a_traceback(
    caplog: pytest.LogCaptureFixture,
) -> None:
    relay = Relay(
        settings(tcp=(TcpListen("127.0.0.1", 0),)), out=io.StringIO(), handle_signals=False
    )
    async with relay:
        pass  # the shutdown begins before the listeners' tasks first run
    assert relay.exit_code == 0
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records]
