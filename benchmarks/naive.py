"""The naive relay: how most people would write one, as a reference.

A ``websockets`` server; a task reads the source; for every frame it decodes the bytes
(``struct`` + ``numpy``), then for each subscriber in turn converts the frame to that
subscriber's coordinates with numpy, builds a dict of ``.tolist()`` arrays, encodes it
(``json.dumps``, or ``msgpack.packb``; binary re-packs the header and payload after a
conversion, passes the bytes through otherwise) and ``await ws.send()``. Nothing is shared
between subscribers; a slow one holds up the loop. ``websockets``' defaults are kept
(permessage-deflate is offered; the benchmark's client does not ask for it, so it is off
on every connection, as it is for the relay and the wire limit).

Same URL grammar as the relay (``/stream?format=json|msgpack|binary&coords=...``), a hello
first, then frames with ``t`` (arrival, Unix seconds) and ``dropped`` (always 0: it never
skips, it falls behind).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import struct
import sys
import time
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, urlsplit

import msgpack
import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

HEADER = struct.Struct("<H4BII32sI12sH")
NAMES = ("position", "velocity", "quaternion", "acceleration", "gyro")
SLICES = (slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 16))

# Axis changes a user would write by hand (coordinates.md section 4): target = R @ native,
# native Global = (north, east, down)... approximated here by the usual BVH-style swaps;
# the cost, not the exact mapping, is what this reference is for.
AXES = {
    "native": None,
    "unity": np.array([[-1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32),
    "ros": np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=np.float32),
    "bvh": np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32) * 100,
}


@dataclass
class Client:
    ws: ServerConnection
    fmt: str
    coords: str


clients: list[Client] = []


def convert(body: np.ndarray, coords: str) -> np.ndarray:
    r = AXES.get(coords)
    if r is None:
        return body
    out = body.copy()
    rot = r / np.abs(r).max()
    for sl in (slice(0, 3), slice(3, 6), slice(10, 13), slice(13, 16)):
        out[:, sl] = body[:, sl] @ r.T if sl.start < 6 else body[:, sl] @ rot.T
    det = float(np.linalg.det(rot))
    out[:, 7:10] = (body[:, 7:10] @ rot.T) * det
    return out


def render(
    c: Client,
    raw: bytes,
    head: tuple[Any, ...],
    body: np.ndarray,
    *,
    contacts: list[float],
    t: float,
) -> bytes | str:
    if c.fmt == "binary":
        if c.coords == "native":
            return raw
        conv = convert(body, c.coords)
        flat = conv.reshape(-1)
        payload = np.concatenate([flat[: 21 * 16], contacts, flat[21 * 16 :]]).astype("<f4")
        return raw[:64] + payload.tobytes()
    conv = convert(body, c.coords)
    msg: dict[str, object] = {
        "type": "frame",
        "seq": head[8],
        "frame": head[8],
        "avatar": head[6],
        "name": head[7].rstrip(b"\0").decode(),
        "t": t,
        "dropped": 0,
        "source": "live",
    }
    for name, sl in zip(NAMES, SLICES, strict=True):
        msg[name] = conv[:, sl].tolist()
    msg["contact"] = contacts
    if c.fmt == "msgpack":
        return msgpack.packb(msg)
    return json.dumps(msg)


async def handler(ws: ServerConnection) -> None:
    assert ws.request is not None
    q = parse_qs(urlsplit(ws.request.path).query)
    c = Client(ws, q.get("format", ["json"])[0], q.get("coords", ["native"])[0])
    await ws.send(json.dumps({"type": "hello", "relay": "naive", "format": c.fmt}))
    clients.append(c)
    try:
        await ws.wait_closed()
    finally:
        clients.remove(c)


async def ingest(source: str) -> None:
    u = urlsplit(source)
    reader, _ = await asyncio.open_connection(u.hostname, u.port)
    while True:
        raw = await reader.readexactly(64 + 4 * 946)
        t = time.time()
        head = HEADER.unpack_from(raw)
        floats = np.frombuffer(raw, dtype="<f4", offset=64)
        contacts = floats[21 * 16 : 21 * 16 + 2].tolist()
        body = np.concatenate([floats[: 21 * 16], floats[21 * 16 + 2 :]]).reshape(59, 16)
        for c in list(clients):
            with contextlib.suppress(ConnectionClosed):
                await c.ws.send(render(c, raw, head, body, contacts=contacts, t=t))


async def main_async(source: str, ws: str) -> None:
    host, _, port = ws.rpartition(":")
    async with serve(handler, host, int(port), backlog=4096) as server:
        for sock in server.sockets:
            print(f"websocket ws://{host}:{sock.getsockname()[1]}/stream", flush=True)
        await ingest(source)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.naive")
    p.add_argument("--source", required=True)
    p.add_argument("--ws", default="127.0.0.1:0")
    args = p.parse_args(argv)
    from benchmarks.loadgen import raise_nofile

    raise_nofile()
    with contextlib.suppress(KeyboardInterrupt, asyncio.IncompleteReadError, ConnectionError):
        asyncio.run(main_async(args.source, args.ws))
    return 0


if __name__ == "__main__":
    sys.exit(main())
