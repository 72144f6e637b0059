"""The wire's limit: a sender that does nothing but write pre-encoded frames.

It connects to the feeder like the relay does, and for every frame received it stamps
``t`` (arrival, Unix seconds) into a pre-encoded message of the same shape and size as the
relay's (see :func:`templates`), frames it for WebSocket once per format, and writes the
same bytes with ``transport.write`` to every connection whose write buffer is under its
bound (one over it misses the frame). No decoding, no conversion, no per-subscriber
encoding. Binary subscribers get the feeder's bytes as they came (the feeder's send time
is in the reserved header bytes).

Subscribers connect with the relay's URL grammar (``ws://HOST:PORT/stream?format=...``;
only ``format`` is read) and get a small JSON hello first. TCP: ``--tcp HOST:PORT?format=F``
is a fixed-profile listener, ``--tcp HOST:PORT`` a negotiated one (first line = options,
answered by one hello line).

``wirelimit.c`` is the same program in C (epoll, non-blocking writes); :func:`build_c`
compiles it with ``cc -O2`` when a compiler is present.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import functools
import hashlib
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import msgpack
import numpy as np
import orjson

FRAME_BYTES = 64 + 4 * 946
WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
T_PLACEHOLDER = 1234567890.123456
BUFFER_BOUND = 256 * 1024
"""Per-connection write-buffer bound: above it a connection misses the frame."""
HELLO = b'{"type":"hello","relay":"wirelimit"}'


def templates() -> dict[str, tuple[bytes, int, str, int]]:
    """Per format: a message shaped like the relay's, the offset of ``t`` in it, its
    kind (``json``: 17 ASCII digits ``%.6f``; ``msgpack``: a big-endian float64), and the
    offset of ``seq`` (``json``: 7 digits, 1000000 + frame % 9000000; ``msgpack``: a
    big-endian u32 after ``0xce``)."""
    from benchmarks.feeder import make_frames

    # The feeder's own first frame, so the sizes match what the relay renders from it.
    floats = np.frombuffer(bytes(make_frames(59, 1)[0]), dtype="<f4", offset=64)
    data = np.concatenate([floats[: 21 * 16], floats[21 * 16 + 2 :]]).reshape(59, 16)
    msg: dict[str, object] = {
        "type": "frame",
        "seq": 1234567,
        "frame": 1234567,
        "avatar": 0,
        "name": "Avatar00",
        "t": T_PLACEHOLDER,
        "dropped": 0,
        "source": "live",
        "position": np.ascontiguousarray(data[:, 0:3]),
        "velocity": np.ascontiguousarray(data[:, 3:6]),
        "quaternion": np.ascontiguousarray(data[:, 6:10]),
        "acceleration": np.ascontiguousarray(data[:, 10:13]),
        "gyro": np.ascontiguousarray(data[:, 13:16]),
        "contact": [1, 0],
    }
    js = orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)
    placeholder = b'"t":1234567890.123456'
    jt = js.find(placeholder) + 4
    assert jt >= 4
    js_seq = js.find(b'"seq":1234567') + 6
    assert js_seq >= 6
    mp_msg = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in msg.items()}
    mp = msgpack.packb(mp_msg, use_single_float=True)
    # use_single_float also shrinks t; write it back as a float64 (what a relay must do)
    i = mp.find(b"\xa1t\xca")
    mp = mp[: i + 2] + b"\xcb" + struct.pack(">d", T_PLACEHOLDER) + mp[i + 7 :]
    mp_seq = mp.find(b"\xa3seq\xce") + 5
    assert mp_seq >= 5
    return {"json": (js, jt, "json", js_seq), "msgpack": (mp, i + 3, "msgpack", mp_seq)}


def ws_header(length: int, opcode: int) -> bytes:
    if length < 126:
        return bytes((0x80 | opcode, length))
    if length < 65536:
        return bytes((0x80 | opcode, 126)) + length.to_bytes(2, "big")
    return bytes((0x80 | opcode, 127)) + length.to_bytes(8, "big")


def accept_key(key: bytes) -> bytes:
    return base64.b64encode(hashlib.sha1(key.strip() + WS_GUID).digest())


class Sender:
    def __init__(self) -> None:
        self.subs: dict[tuple[str, bool], list[asyncio.Transport]] = {
            (fmt, ws): [] for fmt in ("json", "msgpack", "binary") for ws in (True, False)
        }
        self.tpl = templates()
        self.sent = 0
        self.skipped = 0
        self.seq = 0

    def publish(self, raw: bytes, t: float) -> None:
        self.seq += 1
        seq = self.seq
        for (fmt, ws), subs in self.subs.items():
            if not subs:
                continue
            if fmt == "binary":
                payload = raw
            else:
                tpl, off, kind, soff = self.tpl[fmt]
                if kind == "json":
                    stamp = b"%.6f" % t
                    sq = b"%d" % (1000000 + seq % 9000000)
                else:
                    stamp = struct.pack(">d", t)
                    sq = struct.pack(">I", seq)
                buf = bytearray(tpl)
                buf[off : off + len(stamp)] = stamp
                buf[soff : soff + len(sq)] = sq
                payload = bytes(buf)
            if ws:
                msg = ws_header(len(payload), 1 if fmt == "json" else 2) + payload
            else:
                msg = payload + b"\n" if fmt == "json" else payload
            for tr in subs:
                if tr.get_write_buffer_size() < BUFFER_BOUND:
                    tr.write(msg)
                    self.sent += 1
                else:
                    self.skipped += 1


class SubProto(asyncio.Protocol):
    """A subscriber connection: handshake (WebSocket or negotiated TCP), then sending."""

    def __init__(self, sender: Sender, kind: str, fixed: str | None) -> None:
        self.sender = sender
        self.kind = kind
        self.fixed = fixed
        self.buf = b""
        self.fmt: str | None = None
        self.key = ("json", True)
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        sock = transport.get_extra_info("socket")
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.kind == "tcp" and self.fixed:
            self.start(self.fixed, ws=False)

    def start(self, fmt: str, ws: bool) -> None:
        assert self.transport is not None
        if fmt not in ("json", "msgpack", "binary"):
            fmt = "json"
        self.fmt = fmt
        self.key = (fmt, ws)
        self.sender.subs[self.key].append(self.transport)

    def data_received(self, data: bytes) -> None:
        assert self.transport is not None
        if self.fmt is not None:
            return  # client frames (pongs) are ignored; we never ping
        self.buf += data
        if self.kind == "ws":
            end = self.buf.find(b"\r\n\r\n")
            if end < 0:
                return
            head = self.buf[:end].decode("latin-1").split("\r\n")
            target = head[0].split(" ")[1]
            key = b""
            for line in head[1:]:
                name, _, value = line.partition(":")
                if name.strip().lower() == "sec-websocket-key":
                    key = value.strip().encode()
            q = parse_qs(urlsplit(target).query)
            self.transport.write(
                b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                b"Connection: Upgrade\r\nSec-WebSocket-Accept: " + accept_key(key) + b"\r\n\r\n"
            )
            self.transport.write(ws_header(len(HELLO), 1) + HELLO)
            self.start(q.get("format", ["json"])[0], ws=True)
        else:
            end = self.buf.find(b"\n")
            if end < 0:
                return
            q = parse_qs(self.buf[:end].decode("latin-1").strip())
            self.transport.write(HELLO + b"\n")
            self.start(q.get("format", ["json"])[0], ws=False)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.fmt is not None and self.transport is not None:
            subs = self.sender.subs[self.key]
            if self.transport in subs:
                subs.remove(self.transport)


async def ingest(sender: Sender, feeder: str) -> None:
    u = urlsplit(feeder)
    reader, _ = await asyncio.open_connection(u.hostname, u.port)
    while True:
        raw = await reader.readexactly(FRAME_BYTES)
        sender.publish(raw, time.time())


def split_listen(spec: str) -> tuple[str, int, str | None]:
    hostport, _, query = spec.partition("?")
    host, _, port = hostport.rpartition(":")
    fixed = parse_qs(query).get("format", [None])[0] if query else None
    return host, int(port), fixed


async def main_async(args: argparse.Namespace) -> None:
    loop = asyncio.get_running_loop()
    sender = Sender()
    servers = []
    if args.ws:
        host, port, _ = split_listen(args.ws)
        srv = await loop.create_server(
            lambda: SubProto(sender, "ws", None), host, port, backlog=4096
        )
        servers.append(srv)
        p = srv.sockets[0].getsockname()[1]
        print(f"websocket ws://{host}:{p}/stream", flush=True)
    for spec in args.tcp or []:
        host, port, fixed = split_listen(spec)
        srv = await loop.create_server(
            functools.partial(SubProto, sender, "tcp", fixed), host, port, backlog=4096
        )
        servers.append(srv)
        p = srv.sockets[0].getsockname()[1]
        print(f"tcp tcp://{host}:{p}", flush=True)
    await ingest(sender, args.source)


def build_c(out_dir: Path, name: str = "wirelimit", libs: tuple[str, ...] = ()) -> Path | None:
    """Compile ``benchmarks/NAME.c`` with ``cc -O2`` into ``out_dir/NAME-c``, once: the
    binary is kept while it is newer than its source. None without a compiler or when it
    does not compile (the compiler's errors go to stderr)."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    src = Path(__file__).with_name(f"{name}.c")
    out_dir.mkdir(parents=True, exist_ok=True)
    exe = out_dir / f"{name}-c"
    # its sources: the program and the headers of this tree it includes
    header = Path(__file__).resolve().parent.parent / "relay" / "_uring.h"
    sources = [src, *([header] if header.exists() else [])]
    if exe.exists() and all(exe.stat().st_mtime >= p.stat().st_mtime for p in sources):
        return exe
    # Compiled aside and renamed: a concurrent run never executes a half-written binary.
    tmp = out_dir / f".{name}-c.{os.getpid()}"
    res = subprocess.run(
        [cc, "-O2", "-o", str(tmp), str(src), *libs], capture_output=True, text=True, check=False
    )
    if res.returncode != 0:
        print(f"{name}.c did not compile:\n{res.stderr}", file=sys.stderr)
        tmp.unlink(missing_ok=True)
        return None
    os.replace(tmp, exe)
    return exe


def write_templates(out_dir: Path) -> dict[str, tuple[Path, int, int]]:
    """The templates as files for the C program: format -> (path, offset of ``t``,
    offset of ``seq``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    out: dict[str, tuple[Path, int, int]] = {}
    for fmt, (body, off, _, soff) in templates().items():
        path = out_dir / f"template.{fmt}"
        path.write_bytes(body)
        out[fmt] = (path, off, soff)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.wirelimit")
    p.add_argument("--source", required=True, help="the feeder: tcp://HOST:PORT")
    p.add_argument("--ws", help="HOST:PORT for WebSocket subscribers")
    p.add_argument("--tcp", action="append", help="HOST:PORT[?format=F], may repeat")
    args = p.parse_args(argv)
    from benchmarks.loadgen import raise_nofile

    raise_nofile()
    with contextlib.suppress(KeyboardInterrupt, asyncio.IncompleteReadError, ConnectionError):
        asyncio.run(main_async(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
