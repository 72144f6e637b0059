"""``relay serve`` end to end as a daemon: no configuration, a config file with flags over
it, logging, ``/healthz``, ``relay tap`` against it, exit codes, and SIGTERM under load."""

from __future__ import annotations

import asyncio
import json
import signal
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from .relayproc import ROOT, running_relay, write_config

pytestmark = pytest.mark.timeout(90)


def http_get(url: str, timeout: float = 5.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


async def get(url: str) -> tuple[int, bytes]:
    return await asyncio.to_thread(http_get, url)


async def wait_healthy(base: str, within: float = 20.0) -> dict[str, object]:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + within
    while True:
        status, body = await get(f"{base}/healthz")
        if status == 200:
            value: dict[str, object] = json.loads(body)
            return value
        if loop.time() > deadline:
            raise AssertionError(f"/healthz stayed {status}: {body!r}")
        await asyncio.sleep(0.1)


async def test_no_configuration_serves_the_simulated_performer() -> None:
    async with running_relay("--ws", "127.0.0.1:0") as relay:
        assert relay.ws.startswith("ws://127.0.0.1:")
        health = await wait_healthy(relay.http)
        assert health
        async with connect(f"{relay.ws}/stream?bones=body", proxy=None) as ws:
            hello = json.loads(await ws.recv())
            assert hello["type"] == "hello"
            frames = []
            while len(frames) < 5:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if msg["type"] == "frame":
                    frames.append(msg)
            assert len(frames[0]["position"]) == 21
            assert [f["seq"] for f in frames] == sorted(f["seq"] for f in frames)
        relay.signal(signal.SIGTERM)
        assert await relay.wait() == 0
    # start-up summary: one INFO line naming the source and the listeners
    summary = [line for line in relay.stderr if "relay" in line and "sim://" in line]
    assert summary, relay.log


def metric(text: str, name: str) -> float:
    """The value of one sample in a Prometheus text exposition."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    raise AssertionError(f"{name} not in /metrics")


async def test_the_daemon_shows_its_collector_pauses_and_its_loops_busy_stretches() -> None:
    async with running_relay("--ws", "127.0.0.1:0") as relay:
        await wait_healthy(relay.http)
        async with connect(f"{relay.ws}/stream?bones=body", proxy=None) as ws:
            for _ in range(60):  # half a second of frames: young collections happen
                await asyncio.wait_for(ws.recv(), 10)
        status, body = await get(f"{relay.http}/metrics")
        assert status == 200
        text = body.decode()
        # the modules, classes and configuration of start-up: never traversed again
        assert metric(text, "relay_gc_frozen_objects") > 10_000
        assert metric(text, 'relay_gc_collections_total{generation="0"}') >= 1
        longest = metric(text, 'relay_gc_pause_max_seconds{generation="0"}')
        assert 0 < longest < 0.5
        total = metric(text, 'relay_gc_pause_seconds_total{generation="0"}')
        assert total >= longest
        # the daemon's loop is watched: its busy stretches, start-up's left out
        stretches = metric(text, "relay_loop_busy_seconds_count")
        assert stretches >= 60  # at least a look at the sockets per frame
        assert metric(text, 'relay_loop_busy_seconds_bucket{le="+Inf"}') == stretches
        assert 0 < metric(text, "relay_loop_busy_max_seconds") < 2.0
        assert metric(text, "relay_loop_busy_seconds_sum") > 0
        relay.signal(signal.SIGTERM)
        assert await relay.wait() == 0


async def test_relay_tap_prints_frames_from_the_relay() -> None:
    async with running_relay("--ws", "127.0.0.1:0") as relay:
        await wait_healthy(relay.http)
        p = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "relay",
            "tap",
            f"{relay.ws}/stream",
            "bones=body",
            "--count",
            "5",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
            cwd=ROOT,
        )
        out, err = await asyncio.wait_for(p.communicate(), 30)
        assert p.returncode == 0, err
        lines = out.decode().splitlines()
        assert len(lines) == 5 and all(line.startswith("frame seq=") for line in lines)
        assert "position[21]" in lines[0]
        relay.signal()
        assert await relay.wait() == 0


async def test_config_file_with_flags_over_it_and_json_logs(tmp_path: Path) -> None:
    cfg = write_config(
        tmp_path / "relay.toml",
        """
        [websocket]
        listen = "127.0.0.1:1"      # overridden by --ws
        [[tcp]]
        listen = "127.0.0.1:0"
        profile = "format=json&bones=body"
        [logging]
        level = "warning"           # overridden by --log-level
        format = "text"             # overridden by --log-format
        stats_interval = 0.3
        """.replace("        ", ""),
    )
    async with running_relay(
        "--config",
        str(cfg),
        "--ws",
        "127.0.0.1:0",
        "--log-level",
        "info",
        "--log-format",
        "json",
        expect_tcp=1,
    ) as relay:
        await wait_healthy(relay.http)
        reader, writer = await asyncio.open_connection("127.0.0.1", relay.tcp_port(0))
        lines = [json.loads(await asyncio.wait_for(reader.readline(), 10)) for _ in range(5)]
        assert any(m.get("type") == "frame" and len(m["position"]) == 21 for m in lines)
        writer.close()
        await asyncio.sleep(1.0)  # a few statistics intervals
        relay.signal()
        assert await relay.wait() == 0
    records = [json.loads(line) for line in relay.stderr if line.startswith("{")]
    assert records and len(records) == len([x for x in relay.stderr if x.strip()]), relay.log
    assert {r["level"] for r in records} <= {"INFO", "WARNING", "ERROR", "DEBUG"}
    assert not [r for r in records if r["level"] == "DEBUG"]
    stats = [r for r in records if "statistics" in r["msg"]]
    assert len(stats) >= 2
    # nothing per frame: a second of 120 Hz streaming logs far fewer lines than frames
    assert len(records) < 40


async def test_bad_configuration_exits_2(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "bad.toml", "[limits]\nmax_conections = 5\n")
    p = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "relay",
        "serve",
        "--config",
        str(cfg),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    _out, err = await asyncio.wait_for(p.communicate(), 30)
    assert p.returncode == 2
    assert b"$.limits.max_conections: unknown key" in err


async def test_port_in_use_is_a_runtime_failure_exit_1() -> None:
    blocker = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = blocker.sockets[0].getsockname()[1]
    async with blocker:
        p = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "relay",
            "serve",
            "--ws",
            f"127.0.0.1:{port}",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        _out, err = await asyncio.wait_for(p.communicate(), 30)
    assert p.returncode == 1
    assert str(port).encode() in err


async def test_sigterm_under_load_closes_everyone_in_order_and_exits_0(tmp_path: Path) -> None:
    cfg = write_config(
        tmp_path / "relay.toml",
        """
        [[tcp]]
        listen = "127.0.0.1:0"
        profile = "format=binary"
        [[tcp]]
        listen = "127.0.0.1:0"
        [shutdown]
        grace_period = 5.0
        """.replace("        ", ""),
    )
    async with running_relay("--config", str(cfg), "--ws", "127.0.0.1:0", expect_tcp=2) as relay:
        await wait_healthy(relay.http)
        clients = []
        for i in range(12):
            fmt = ("json", "msgpack", "binary")[i % 3]
            ws = await connect(f"{relay.ws}/stream?format={fmt}", proxy=None, max_size=None)
            clients.append(ws)
        tcp = []
        for i in range(6):
            r, w = await asyncio.open_connection("127.0.0.1", relay.tcp_port(i % 2))
            if i % 2:
                w.write(b"format=json&bones=body\n")
            tcp.append((r, w))
        # everyone is receiving
        for ws in clients:
            await asyncio.wait_for(ws.recv(), 10)
            await asyncio.wait_for(ws.recv(), 10)
        for r, _w in tcp:
            assert await asyncio.wait_for(r.read(100), 10)

        async def drain_ws(ws: object) -> int | None:
            try:
                while True:
                    await ws.recv()  # type: ignore[attr-defined]
            except ConnectionClosed as exc:
                return exc.rcvd.code if exc.rcvd else None

        async def drain_tcp(r: asyncio.StreamReader) -> bool:
            while await r.read(65536):
                pass
            return True

        ws_tasks = [asyncio.create_task(drain_ws(ws)) for ws in clients]
        tcp_tasks = [asyncio.create_task(drain_tcp(r)) for r, _ in tcp]
        t0 = time.monotonic()
        relay.signal(signal.SIGTERM)
        code = await relay.wait(within=30)
        elapsed = time.monotonic() - t0
        codes = await asyncio.wait_for(asyncio.gather(*ws_tasks), 10)
        ended = await asyncio.wait_for(asyncio.gather(*tcp_tasks), 10)
        for _r, w in tcp:
            w.close()
    assert code == 0, relay.log
    assert elapsed < 5.0, f"took {elapsed:.2f} s"
    assert codes == [1001] * len(clients)
    assert all(ended)
    assert "SIGTERM" in relay.log
    assert "Traceback" not in relay.log


async def test_a_crashing_source_is_logged_with_its_traceback_and_exits_1(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """In-process: the relay's supervision, with a source that fails after a moment."""
    import io

    from relay.server import Relay, ServeSettings
    from relay.sources.base import IngestSink, Source

    class Exploding(Source):
        kind = "exploding"

        async def run(self, sink: IngestSink) -> None:
            await asyncio.sleep(0.2)
            raise RuntimeError("the serial adapter caught fire")

    out = io.StringIO()
    settings = ServeSettings(ws_port=0, grace_period=3.0)
    relay = Relay(settings, out=out, source=Exploding("exploding://"))
    code = await asyncio.wait_for(relay.run(), 20)
    assert code == 1
    assert "relay: websocket  ws://127.0.0.1:" in out.getvalue()
    crash = [r for r in caplog.records if "task source crashed" in r.getMessage()]
    assert crash and crash[0].exc_info is not None
    assert "the serial adapter caught fire" in crash[0].getMessage()
    assert any("relay stopped after a failure (exit 1)" in r.getMessage() for r in caplog.records)
