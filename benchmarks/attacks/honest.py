"""Honest subscribers in a process of their own: ``python -m benchmarks.attacks.honest``.

``--n`` WebSocket subscribers of one contract (``--query``), each from one of
``--addresses`` in turn, read every frame while an attack runs in another process. The
client is written from RFC 6455 on raw sockets (no websockets, none of the relay's
code): it checks the server's ``Sec-WebSocket-Accept``, answers pings, reads each
frame's index, stamp and source state from its head (every 50th message and every other
one parsed whole with orjson), and keeps, per subscriber, the source frame indices it
got (``frame``: the simulator's own counter, so delivery is counted against what the
source sent, whatever the relay counted) and each frame's latency (receipt time minus
the relay's ``t`` stamp, one clock).

100 subscribers at 120 Hz are 12,000 messages a second for one process: they are read
with one ``epoll`` loop and a ``recv`` per ready socket (an asyncio protocol per
subscriber cost four times the CPU, and its own lateness would count against the relay).

Commands on standard input, one a line: ``mark`` opens the window (frames from the
newest index seen now + 1 on), ``stop`` closes it (up to the newest index seen now;
frames of the window arriving in the next ``--grace`` seconds still count), then one
JSON line with the summary is printed and the process exits. Started, it prints
``ready OK FAILED FIRST-FAILURE`` once every subscriber has its hello or was refused.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import select
import socket
import sys
import time
from array import array
from typing import Any
from urllib.parse import urlsplit

import orjson

from benchmarks.attacks import wire

FRAME_HEAD = re.compile(
    rb'\{"type":"frame","seq":\d+,"frame":(\d+),"avatar":\d+,"name":"[^"]*",'
    rb'"t":([-0-9.eE+]+),"dropped":(\d+),"source":"(\w+)"'
)
"""The head of a frame message as the relay writes it (subscriber-api.md 2.2)."""
FULL_EVERY = 50
"""Every so many messages one is parsed whole (is it JSON, with a frame's keys)."""


class Window:
    """The window every subscriber shares: frame indices [lo, hi] once marked."""

    def __init__(self) -> None:
        self.newest = -1
        self.lo: int | None = None
        self.hi: int | None = None
        self.t_mark = 0.0
        self.t_stop = 0.0

    def counts(self, index: int) -> bool:
        lo, hi = self.lo, self.hi
        return lo is not None and index >= lo and (hi is None or index <= hi)


class Subscriber:
    def __init__(self, sock: socket.socket, window: Window) -> None:
        self.sock = sock
        self.window = window
        self.buf = b""
        self.hello = False
        self.frames = array("q")
        self.latencies = array("d")
        self.stamps = array("d")
        """The relay's ``t`` of each frame kept (its arrival at the relay)."""
        self.receipts = array("d")
        self.states: set[str] = set()
        self.status_messages = 0
        self.dropped = 0
        self.closed: str | None = None
        self.bad: str | None = None
        self.messages = 0

    def readable(self, now: float) -> bool:
        """Read what is there; False once the connection has ended."""
        try:
            data = self.sock.recv(1 << 18)
        except BlockingIOError:
            return True
        except OSError as exc:
            self.closed = self.closed or f"connection lost: {exc}"
            return False
        if not data:
            self.closed = self.closed or "connection closed"
            return False
        self.received(data, now)
        return self.closed is None

    def received(self, data: bytes, now: float) -> None:
        if self.buf:
            data = self.buf + data
            self.buf = b""
        # server frames (RFC 6455 5.2), never masked; one read usually holds whole ones
        pos, n = 0, len(data)
        while n - pos >= 2:
            b0, b1 = data[pos], data[pos + 1]
            size, head = b1 & 0x7F, 2
            if size == 126:
                if n - pos < 4:
                    break
                size, head = int.from_bytes(data[pos + 2 : pos + 4], "big"), 4
            elif size == 127:
                if n - pos < 10:
                    break
                size, head = int.from_bytes(data[pos + 2 : pos + 10], "big"), 10
            if b1 & 0x80:
                self.bad = self.bad or "a masked frame from the server"
                return
            end = pos + head + size
            if end > n:
                break
            if b0 == 0x81:  # a whole text message
                self._message(data, pos + head, end, now)
            else:
                self._control(b0, data[pos + head : end])
            pos = end
        if pos < n:
            self.buf = data[pos:]

    def _control(self, b0: int, payload: bytes) -> None:
        opcode = b0 & 0x0F
        if opcode == 0x9:
            self._send(wire.masked(0xA, payload))
        elif opcode == 0x8:
            self.closed = f"closed by the relay: {wire.close_code(payload)}"
            self._send(wire.masked(0x8, payload[:2]))
        elif opcode != 0xA:
            self.bad = self.bad or f"unexpected frame: first byte {b0:#x}"

    def _send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.send(data)

    def _message(self, data: bytes, start: int, end: int, now: float) -> None:
        """One text message: a frame read from its head, every ``FULL_EVERY``-th frame
        and every other message parsed whole."""
        self.messages += 1
        m = FRAME_HEAD.match(data, start, min(end, start + 400))
        if m is not None and self.messages % FULL_EVERY:
            self._frame(int(m[1]), float(m[2]), int(m[3]), m[4].decode(), now)
            return
        try:
            msg: Any = orjson.loads(data[start:end])
            kind = msg["type"]
            if kind == "frame":
                self._frame(int(msg["frame"]), float(msg["t"]), int(msg["dropped"]),
                            str(msg["source"]), now)  # fmt: skip
        except (orjson.JSONDecodeError, TypeError, KeyError, ValueError):
            self.bad = self.bad or f"not a relay message: {data[start : start + 80]!r}"
            return
        if kind == "hello":
            self.hello = True
        elif kind == "status":
            self.status_messages += 1
            self.states.add(str(msg.get("source")))

    def _frame(self, index: int, t: float, dropped: int, source: str, now: float) -> None:
        window = self.window
        window.newest = max(window.newest, index)
        self.states.add(source)
        if window.counts(index):
            self.frames.append(index)
            self.latencies.append(now - t)
            self.stamps.append(t)
            self.receipts.append(now)
            self.dropped += dropped

    def summary(self, lo: int, hi: int) -> dict[str, object]:
        got = {i for i in self.frames if lo <= i <= hi}
        expected = max(0, hi - lo + 1)
        missing = [i for i in range(lo, hi + 1) if i not in got] if expected else []
        return {
            "got": len(got),
            "expected": expected,
            "delivered": len(got) / expected if expected else None,
            "duplicates": len(self.frames) - len(got),
            "missing": missing[:2000],
            "missing_count": len(missing),
            "closed": self.closed,
            "bad": self.bad,
            "states": sorted(self.states),
            "status_messages": self.status_messages,
            "dropped_in_band": self.dropped,
        }


def open_subscriber(url: str, source: str, token: str | None, window: Window) -> Subscriber:
    """Connect from ``source``, upgrade, wait for the hello (blocking, 20 s at most);
    ConnectionError saying why when refused."""
    parts = urlsplit(url)
    port = parts.port or 80
    path = parts.path + (f"?{parts.query}" if parts.query else "")
    key = wire.new_key()
    extra = f"Authorization: Bearer {token}\r\n" if token else ""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.settimeout(20)
    try:
        sock.bind((source, 0))
        sock.connect(("127.0.0.1", port))
        sock.sendall(wire.handshake(path, host=f"127.0.0.1:{port}", extra=extra, key=key))
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError(f"closed during the handshake: {data[:80]!r}")
            data += chunk
        head, _, rest = data.partition(b"\r\n\r\n")
        if wire.status_of(head) != 101:
            raise ConnectionError("refused: " + head.split(b"\r\n")[0].decode("latin-1"))
        accept = wire.accept_of(key).encode()
        if not any(line.lower().startswith(b"sec-websocket-accept:") and
                   line.split(b":", 1)[1].strip() == accept
                   for line in head.split(b"\r\n")):  # fmt: skip
            raise ConnectionError("101 without the right Sec-WebSocket-Accept")
        sub = Subscriber(sock, window)
        sub.received(rest, time.time())
        while not sub.hello and sub.closed is None:
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed before its hello")
            sub.received(chunk, time.time())
        if not sub.hello:
            raise ConnectionError(sub.closed or "no hello")
    except BaseException:
        sock.close()
        raise
    sock.setblocking(False)
    return sub


def percentile(sorted_values: list[float], q: float) -> float | None:
    if not sorted_values:
        return None
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def _ms(x: float | None) -> float | None:
    return None if x is None else round(1000.0 * x, 3)


def from_schedule(subs: list[Subscriber], rate: float) -> list[float]:
    """Each frame's latency since the source sent it, sorted: receipt minus its place on
    the source's schedule (the simulator sends frame ``i`` at ``T0 + i / rate``, paced
    by absolute time). ``T0`` is the earliest the relay's arrival stamps allow, so these
    include what the relay's own ``t`` cannot show: the time a frame waited in the
    relay's socket while the relay was busy (they also include the source's own
    lateness, so they can only overstate)."""
    starts = [t - i / rate for s in subs for i, t in zip(s.frames, s.stamps, strict=True)]
    if not starts:
        return []
    t0 = min(starts)
    return sorted(
        now - (t0 + i / rate) for s in subs for i, now in zip(s.frames, s.receipts, strict=True)
    )


def summarise(subs: list[Subscriber], window: Window, rate: float) -> dict[str, object]:
    lo = window.lo if window.lo is not None else 0
    hi = window.hi if window.hi is not None else -1
    per = [s.summary(lo, hi) for s in subs]
    lat = sorted(x for s in subs for x in s.latencies)
    sched = from_schedule(subs, rate)
    delivered = [p["delivered"] for p in per if isinstance(p["delivered"], float)]
    seconds = window.t_stop - window.t_mark
    return {
        "n": len(subs),
        "lo": lo,
        "hi": hi,
        "window_s": seconds,
        "source_hz_seen": (hi - lo + 1) / seconds if seconds > 0 else None,
        "worst_delivered": min(delivered) if delivered else None,
        "mean_delivered": sum(delivered) / len(delivered) if delivered else None,
        "closed": sum(1 for s in subs if s.closed is not None),
        "first_closed": next((s.closed for s in subs if s.closed), None),
        "bad": next((s.bad for s in subs if s.bad), None),
        "latencies": len(lat),
        "p50_ms": _ms(percentile(lat, 0.50)),
        "p99_ms": _ms(percentile(lat, 0.99)),
        "p999_ms": _ms(percentile(lat, 0.999)),
        "max_ms": _ms(lat[-1] if lat else None),
        "source_p50_ms": _ms(percentile(sched, 0.50)),
        "source_p99_ms": _ms(percentile(sched, 0.99)),
        "source_max_ms": _ms(sched[-1] if sched else None),
        "subscribers": per,
    }


def serve(subs: list[Subscriber], window: Window, grace: float) -> None:
    """Read every subscriber until ``stop`` and ``grace`` s more."""
    ep = select.epoll()
    by_fd = {s.sock.fileno(): s for s in subs}
    for fd in by_fd:
        ep.register(fd, select.EPOLLIN)
    stdin = sys.stdin.fileno()
    ep.register(stdin, select.EPOLLIN)
    pending = b""
    end: float | None = None
    while end is None or time.monotonic() < end:
        events = ep.poll(0.2)
        now = time.time()
        for fd, _ in events:
            if fd == stdin:
                chunk = os.read(stdin, 4096)
                if not chunk:  # the benchmark went away: stop as if told
                    chunk = b"stop\n"
                pending += chunk
                while b"\n" in pending:
                    line, _, pending = pending.partition(b"\n")
                    if line.strip() == b"mark":
                        window.lo, window.t_mark = window.newest + 1, time.time()
                    elif line.strip() == b"stop" and end is None:
                        window.hi, window.t_stop = window.newest, time.time()
                        end = time.monotonic() + grace
                if end is not None:
                    ep.unregister(stdin)
            elif not by_fd[fd].readable(now):
                ep.unregister(fd)
    ep.close()


def main(args: argparse.Namespace) -> None:
    window = Window()
    addresses = args.addresses.split(",")
    subs: list[Subscriber] = []
    failures: list[str] = []
    for i in range(args.n):
        try:
            subs.append(open_subscriber(args.url, addresses[i % len(addresses)], args.token,
                                        window))  # fmt: skip
        except (OSError, ConnectionError) as exc:
            failures.append(f"{type(exc).__name__}: {exc}")
    print(f"ready {len(subs)} {len(failures)} {json.dumps(failures[:1])}", flush=True)
    serve(subs, window, args.grace)
    print(json.dumps(summarise(subs, window, args.rate)), flush=True)
    for sub in subs:
        with contextlib.suppress(OSError):
            sub.sock.send(wire.masked(0x8, (1000).to_bytes(2, "big")))
        sub.sock.close()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.attacks.honest")
    p.add_argument("--url", required=True, help="ws://127.0.0.1:PORT/stream?OPTIONS")
    p.add_argument("--n", type=int, default=10)
    p.add_argument("--addresses", default=",".join(wire.HONEST_ADDRESSES))
    p.add_argument("--token", default=None)
    p.add_argument("--grace", type=float, default=0.5)
    p.add_argument("--rate", type=float, default=120.0, help="the source's frame rate")
    return p.parse_args(argv)


if __name__ == "__main__":
    main(parse_args())
