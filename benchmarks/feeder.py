"""A 120 Hz Axis Neuron stand-in for the benchmarks: a TCP server streaming binary Calc frames.

Every connected client gets its own stream of 59-bone binary frames (3,848 bytes) on an
absolute schedule (no drift, no bursts after a late tick beyond catching up once). The
frame's 12 reserved header bytes (offset 50, calc-stream.md section 2) carry the send time
as a little-endian float64 (Unix seconds) followed by four zero bytes, so latency is
measurable for binary subscribers too: binary passthrough is byte-identical.

``python -m benchmarks.feeder --listen 127.0.0.1:0`` prints ``feeder tcp://HOST:PORT``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import socket
import struct
import sys
import time

import numpy as np

from relay.model import Frame
from relay.protocol.binary import encode_frame

STAMP_OFFSET = 50
"""Where the feeder's float64 send time sits in a binary frame (the reserved bytes)."""
STAMP = struct.Struct("<d")
FRAME_INDEX_OFFSET = 46


def make_frames(n_bones: int = 59, count: int = 120) -> list[bytearray]:
    """``count`` distinct, plausible frames (unit quaternions, finite values)."""
    out: list[bytearray] = []
    rng = np.random.default_rng(7)
    base = rng.normal(size=(n_bones, 16)).astype(np.float32) * 0.1
    for k in range(count):
        data = base.copy()
        phase = 2.0 * math.pi * k / count
        data[:, 0:3] += np.float32(0.2 * math.sin(phase))
        data[:, 1] += np.float32(0.9)
        angle = 0.5 * phase
        axis = np.array([0.0, 1.0, 0.0], dtype=np.float32)
        q = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis]).astype(np.float32)
        data[:, 6:10] = q
        data[:, 10:13] = np.float32(0.01)
        data[:, 12] = np.float32(1.0)
        frame = Frame(
            avatar=0,
            name="Avatar00",
            frame_index=k,
            data=np.ascontiguousarray(data, dtype=np.float32),
            contacts=(1.0, 0.0),
        )
        out.append(bytearray(encode_frame(frame)))
    return out


class Feeder:
    def __init__(self, rate: float, n_bones: int, burst: int = 1) -> None:
        self.rate = rate
        self.frames = make_frames(n_bones)
        self.sent = 0
        self.burst = burst
        """Frames per write: more than one makes every read of the relay hold several,
        as when it is behind its source (the smoke tests of joined writes)."""

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        period = 1.0 / self.rate
        start = time.monotonic()
        k = 0
        transport = writer.transport
        try:
            while not transport.is_closing():
                due = start + (k + self.burst - 1) * period
                delay = due - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                elif delay < -0.5:
                    # Far behind (the machine stalled): restart the grid, do not burst.
                    start = time.monotonic()
                    k = 0
                    continue
                out = b""
                for _ in range(self.burst):
                    buf = self.frames[k % len(self.frames)]
                    struct.pack_into("<I", buf, FRAME_INDEX_OFFSET, k & 0xFFFFFFFF)
                    STAMP.pack_into(buf, STAMP_OFFSET, time.time())
                    out += buf
                    k += 1
                if transport.get_write_buffer_size() < 1 << 20:
                    transport.write(out)
                self.sent += self.burst
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()


async def main_async(host: str, port: int, rate: float, bones: int, burst: int = 1) -> None:
    feeder = Feeder(rate, bones, burst)
    server = await asyncio.start_server(feeder.handle, host, port)
    bound = server.sockets[0].getsockname()
    print(f"feeder tcp://{bound[0]}:{bound[1]}", flush=True)
    async with server:
        await server.serve_forever()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.feeder")
    p.add_argument("--listen", default="127.0.0.1:0")
    p.add_argument("--rate", type=float, default=120.0)
    p.add_argument("--bones", type=int, default=59)
    p.add_argument("--burst", type=int, default=1, help="frames per write (default 1)")
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        help="niceness increment, e.g. -10: the feeder stands for Axis Neuron on its own "
        "machine, so keep its clock steady when the shared cores are busy (best effort)",
    )
    args = p.parse_args(argv)
    if not 1 <= args.burst <= 16:
        p.error("--burst must be 1..16")
    if args.nice:
        with contextlib.suppress(OSError):
            os.nice(args.nice)
    host, _, port = args.listen.rpartition(":")
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(main_async(host, int(port), args.rate, args.bones, args.burst))
    return 0


if __name__ == "__main__":
    sys.exit(main())
