"""``relay serve --nats-publish`` and ``relay serve --source nats://``: two real relay
processes chained over a real nats-server, as a user runs them."""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import signal
import sys
import urllib.request
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from .natsproc import NatsServers, subscribe
from .test_chain import collect, frames

pytestmark = [pytest.mark.nats, pytest.mark.timeout(90)]

ROOT = Path(__file__).resolve().parents[2]
_WS = re.compile(r"\b(ws://[^\s/]+)/stream\b")


@contextlib.asynccontextmanager
async def serve(*args: str) -> AsyncIterator[tuple[str, asyncio.subprocess.Process]]:
    """``relay serve --ws 127.0.0.1:0 ARGS``; yields its ws://HOST:PORT and the process."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "relay",
        "serve",
        "--ws",
        "127.0.0.1:0",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.DEVNULL,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        url = ""
        while not url:
            line = await asyncio.wait_for(proc.stdout.readline(), 30)
            assert line, f"relay serve {args} exited {await proc.wait()}"
            if m := _WS.search(line.decode()):
                url = m[1]
        yield url, proc
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


def get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=5) as r:  # 127.0.0.1 only
        body: bytes = r.read()
        return body


async def test_two_relay_processes_chained_over_nats(nats_servers: NatsServers) -> None:
    server = nats_servers.server()
    sim = "sim://?bones=59&rate=120&avatars=1"
    async with (
        serve("--source", sim, "--nats-publish", server.url, "--nats-name", "cli") as (a, pa),
        serve("--source", f"{server.url}/relay.cli") as (b, pb),
    ):
        async with (
            subscribe(a + "/stream?policy=sequential") as wa,
            subscribe(b + "/stream?policy=sequential") as wb,
        ):
            await wa.recv()
            hello = json.loads(await wb.recv())
            # the edge may still be connecting: wait for its first frames
            for _ in range(200):
                msg = json.loads(await asyncio.wait_for(wb.recv(), 20))
                if msg["type"] == "frame":
                    break
            got = await asyncio.gather(collect(wa, 240), collect(wb, 240))
        assert hello["source"]["kind"] == "nats"
        fa, fb = frames(got[0]), frames(got[1])
        common = set(fa) & set(fb)
        assert len(common) > 100, (len(fa), len(fb))
        for key in common:
            x, y = fa[key], fb[key]
            assert (y["t"], y["frame"], y["position"], y["quaternion"], y["gyro"]) == (
                x["t"],
                x["frame"],
                x["position"],
                x["quaternion"],
                x["gyro"],
            )
        status_a: dict[str, Any] = json.loads(
            await asyncio.to_thread(get, a.replace("ws", "http", 1) + "/api/status")
        )
        status_b: dict[str, Any] = json.loads(
            await asyncio.to_thread(get, b.replace("ws", "http", 1) + "/api/status")
        )
        metrics_a = (
            await asyncio.to_thread(get, a.replace("ws", "http", 1) + "/metrics")
        ).decode()
        metrics_b = (
            await asyncio.to_thread(get, b.replace("ws", "http", 1) + "/metrics")
        ).decode()
        assert status_a["nats"]["connected"] is True and status_a["nats"]["published"] > 100
        assert status_a["nats"]["subjects"] == "relay.cli.<avatar>.calc, relay.cli.status"
        assert status_b["source"]["kind"] == "nats" and status_b["source"]["received"] > 100
        assert status_b["source"]["ingest"]["relay"] == "cli"
        published = re.search(r"^relay_nats_published_total (\S+)$", metrics_a, re.M)
        received = re.search(r"^relay_nats_received_total (\S+)$", metrics_b, re.M)
        assert published and float(published[1]) > 100
        assert received and float(received[1]) > 100
        assert "relay_nats_publish_connected 1.0" in metrics_a
        for proc in (pa, pb):
            proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(pa.wait(), 20) == 0
        assert await asyncio.wait_for(pb.wait(), 20) == 0


async def test_bad_nats_flags_are_refused() -> None:
    for args, why in [
        (["--nats-publish", "127.0.0.1:4222"], b"nats://HOST:PORT"),
        (["--nats-publish", "nats://127.0.0.1:4222", "--nats-name", "a.b"], b"name"),
        (["--source", "nats://127.0.0.1:4222/studio"], b"PREFIX.NAME"),
    ]:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "relay", "serve", "--ws", "127.0.0.1:0", *args,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
        )  # fmt: skip
        _out, err = await asyncio.wait_for(proc.communicate(), 30)
        assert proc.returncode in (1, 2), (args, err)
        assert why in err, (args, err)


async def test_the_config_files_nats_section(nats_servers: NatsServers, tmp_path: Path) -> None:
    import nats

    server = nats_servers.server()
    config = tmp_path / "relay.toml"
    config.write_text(
        '[source]\nurl = "sim://?bones=21&rate=60"\n'
        f'[nats]\nservers = ["{server.url}"]\nname = "cfg"\nprefix = "site.relay"\n'
    )
    nc = await nats.connect(server.url)
    try:
        sub = await nc.subscribe("site.relay.cfg.>")
        async with serve("--config", str(config)) as (url, _proc):
            subjects = set()
            while len(subjects) < 2:
                msg = await sub.next_msg(timeout=20)
                subjects.add(msg.subject)
            status = json.loads(
                await asyncio.to_thread(get, url.replace("ws", "http", 1) + "/api/status")
            )
    finally:
        await nc.close()
    assert subjects == {"site.relay.cfg.0.calc", "site.relay.cfg.status"}
    assert status["nats"]["subjects"] == "site.relay.cfg.<avatar>.calc, site.relay.cfg.status"
