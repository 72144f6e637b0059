"""``relay serve`` as a user runs it: a subprocess, its URLs read from standard output."""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import sys
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_WS = re.compile(r"\b(wss?://[^\s/]+)/stream\b")
_HTTP = re.compile(r"\b(https?://[^\s/]+)/")
_TCP = re.compile(r"\b(tcps?://[^\s?]+)(\?\S*)?")


@dataclass
class Relay:
    proc: asyncio.subprocess.Process
    stdout: list[str] = field(default_factory=list)
    stderr: list[str] = field(default_factory=list)
    ws: str = ""
    """``ws://127.0.0.1:PORT`` (or wss://), without the path."""
    http: str = ""
    tcp: list[str] = field(default_factory=list)
    """``tcp://127.0.0.1:PORT`` (or tcps://) per TCP listener, in order."""
    _tasks: list[asyncio.Task[None]] = field(default_factory=list)

    @property
    def port(self) -> int:
        return int(self.ws.rsplit(":", 1)[1])

    def tcp_port(self, i: int = 0) -> int:
        return int(self.tcp[i].rsplit(":", 1)[1])

    async def wait(self, within: float = 30.0) -> int:
        code = await asyncio.wait_for(self.proc.wait(), within)
        for t in self._tasks:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(t, 5)
        return code

    def signal(self, sig: signal.Signals = signal.SIGTERM) -> None:
        self.proc.send_signal(sig)

    @property
    def log(self) -> str:
        return "\n".join(self.stderr)


async def _pump(stream: asyncio.StreamReader, sink: list[str]) -> None:
    while line := await stream.readline():
        sink.append(line.decode("utf-8", "replace").rstrip("\n"))


async def start_relay(
    *args: str,
    expect_tcp: int = 0,
    env: dict[str, str] | None = None,
    within: float = 30.0,
) -> Relay:
    """Start ``relay serve ARGS`` and wait until it printed its URLs."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "relay",
        "serve",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )
    assert proc.stdout is not None and proc.stderr is not None
    relay = Relay(proc)
    relay._tasks.append(asyncio.create_task(_pump(proc.stderr, relay.stderr)))
    loop = asyncio.get_running_loop()
    deadline = loop.time() + within
    while not relay.ws or len(relay.tcp) < expect_tcp:
        remaining = deadline - loop.time()
        if remaining <= 0:
            raise AssertionError(f"no URLs printed; stdout={relay.stdout} stderr={relay.log}")
        try:
            line = await asyncio.wait_for(proc.stdout.readline(), remaining)
        except TimeoutError:
            continue
        if not line:
            await proc.wait()
            raise AssertionError(
                f"relay exited {proc.returncode} before printing its URLs:\n{relay.log}"
            )
        text = line.decode().rstrip("\n")
        relay.stdout.append(text)
        if (m := _WS.search(text)) and not relay.ws:
            relay.ws = m[1]
            relay.http = relay.ws.replace("ws", "http", 1)
        for m in _TCP.finditer(text):
            relay.tcp.append(m[1])
    relay._tasks.append(asyncio.create_task(_pump(proc.stdout, relay.stdout)))
    return relay


@contextlib.asynccontextmanager
async def running_relay(*args: str, **kwargs: object) -> AsyncIterator[Relay]:
    relay = await start_relay(*args, **kwargs)  # type: ignore[arg-type]
    try:
        yield relay
    finally:
        if relay.proc.returncode is None:
            relay.proc.kill()
            await relay.proc.wait()


def write_config(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def listen_args(argv: Sequence[str] = ()) -> list[str]:
    return ["--ws", "127.0.0.1:0", *argv]
