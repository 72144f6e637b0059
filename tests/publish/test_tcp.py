"""TCP publishing: fixed-profile and negotiated listeners, on real sockets."""

from __future__ import annotations

import asyncio
import socket
import struct

import msgpack
import numpy as np
import orjson
import pytest

from relay.publish.tcp import TcpPublisher
from relay.security import AccessPolicy
from relay.subscription import SubscriptionError
from tests.publish.helpers import Relay, running_relay, until


async def _open(relay: Relay, i: int = 0) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    return await asyncio.open_connection("127.0.0.1", relay.tcp[i].port, limit=1 << 22)


async def _binary_frames(reader: asyncio.StreamReader, n: int) -> list[bytes]:
    out = []
    async with asyncio.timeout(10):
        for _ in range(n):
            header = await reader.readexactly(64)
            (count,) = struct.unpack_from("<I", header, 6)
            out.append(header + await reader.readexactly(4 * count))
    return out


async def _lines(reader: asyncio.StreamReader, n: int) -> list[dict[str, object]]:
    out = []
    async with asyncio.timeout(10):
        while len(out) < n:
            msg = orjson.loads(await reader.readline())
            if msg["type"] == "frame":
                out.append(msg)
    return out


async def test_fixed_binary_listener_is_a_drop_in_calc_port() -> None:
    async with running_relay(tcp=("format=binary",)) as relay:
        reader, writer = await _open(relay)
        frames = await _binary_frames(reader, 30)
        writer.close()
    indices = [struct.unpack_from("<I", f, 46)[0] for f in frames]
    assert indices == list(range(indices[0], indices[0] + 30))
    for index, data in zip(indices, frames, strict=True):
        assert data == relay.source.sent[(0, index)][1]


async def test_fixed_json_listener_streams_lines_without_a_handshake() -> None:
    async with running_relay(tcp=("format=json&bones=Hips&fields=position",)) as relay:
        reader, writer = await _open(relay)
        first = orjson.loads(await asyncio.wait_for(reader.readline(), 5))
        msgs = [first, *await _lines(reader, 5)]
        writer.close()
    assert first["type"] == "frame"  # no hello on a fixed-profile listener
    for msg in msgs:
        frame, _ = relay.source.sent[(0, msg["frame"])]  # type: ignore[index]
        assert np.array_equal(np.asarray(msg["position"], np.float32), frame.data[[0], 0:3])


async def test_negotiated_query_string() -> None:
    async with running_relay(tcp=(None,)) as relay:
        reader, writer = await _open(relay)
        writer.write(b"format=json&coords=ros&bones=LeftHand&fields=position,quaternion\n")
        hello = orjson.loads(await asyncio.wait_for(reader.readline(), 5))
        msgs = await _lines(reader, 6)
        writer.close()
    assert hello["type"] == "hello"
    assert hello["subscription"]["coords"] == "ros"
    assert hello["subscription"]["bones"] == ["LeftHand"]
    for msg in msgs:
        frame, _ = relay.source.sent[(0, msg["frame"])]  # type: ignore[index]
        p = frame.data[14, 0:3].astype(np.float64)
        q = frame.data[14, 6:10].astype(np.float64)
        # ros: forward (north), left (-east), up (-down); right-handed
        np.testing.assert_allclose(msg["position"], [[p[0], -p[1], -p[2]]], rtol=1e-6)
        np.testing.assert_allclose(msg["quaternion"], [[q[0], q[1], -q[2], -q[3]]], rtol=1e-6)


async def test_negotiated_json_object_and_msgpack_stream() -> None:
    async with running_relay(tcp=(None,)) as relay:
        reader, writer = await _open(relay)
        request = {"format": "msgpack", "bones": ["Hips", "Head"], "fields": ["velocity"]}
        writer.write(orjson.dumps(request) + b"\n")
        hello = orjson.loads(await asyncio.wait_for(reader.readline(), 5))
        unpacker = msgpack.Unpacker()
        msgs: list[dict[str, object]] = []
        async with asyncio.timeout(10):
            while len(msgs) < 5:
                unpacker.feed(await reader.read(65536))
                msgs.extend(m for m in unpacker if m["type"] == "frame")
        writer.close()
    assert hello["subscription"]["format"] == "msgpack"
    for msg in msgs:
        assert list(msg)[8:] == ["velocity"]
        frame, _ = relay.source.sent[(0, msg["frame"])]  # type: ignore[index]
        got = np.asarray(msg["velocity"], np.float32)
        assert np.array_equal(got, frame.data[[0, 15], 3:6])


@pytest.mark.parametrize(
    ("line", "option"),
    [
        (b"format=binary&bones=Hips\n", "bones"),
        (b"rate=0\n", "rate"),
        (b"colour=red\n", "colour"),
        (b'{"format": "xml"}\n', "format"),
        (b'{"policy": 5}\n', "policy"),
        (b"{not json\n", "hello"),
        (b"[1, 2]\n", "[1, 2]"),
        (b"\xff\xfe\n", "hello"),
    ],
)
async def test_negotiated_bad_line_gets_one_error_line(line: bytes, option: str) -> None:
    async with running_relay(tcp=(None,)) as relay:
        reader, writer = await _open(relay)
        writer.write(line)
        data = await asyncio.wait_for(reader.read(), 5)  # then the relay closes
        writer.close()
        assert relay.hub.subscribers() == []
    (error_line,) = data.splitlines()
    error = orjson.loads(error_line)
    assert error["type"] == "error"
    assert error["option"] == option


async def test_negotiated_line_too_long_is_refused() -> None:
    policy = AccessPolicy()
    async with running_relay(tcp=(None,), policy=policy) as relay:
        reader, writer = await _open(relay)
        limit = relay.tcp[0].hello_limit
        writer.write(b"bones=" + b"Hips," * (limit // 5 + 10))
        data = await asyncio.wait_for(reader.read(), 5)
        writer.close()
    error = orjson.loads(data)
    assert error["option"] == "hello" and str(limit) in error["message"]


async def test_negotiated_hello_timeout() -> None:
    try:
        policy = AccessPolicy(hello_timeout=0.2)  # type: ignore[call-arg]
    except TypeError:
        policy = AccessPolicy()
        policy.hello_timeout = 0.2
    async with running_relay(tcp=(None,), policy=policy) as relay:
        reader, writer = await _open(relay)
        data = await asyncio.wait_for(reader.read(), 5)
        writer.close()
    error = orjson.loads(data)
    assert error["type"] == "error" and "0.2" in error["message"]


async def test_fixed_profile_with_bad_options_fails_at_start() -> None:
    async with running_relay() as relay:
        with pytest.raises(SubscriptionError) as info:
            TcpPublisher(relay.hub, options="format=binary&coords=unity")
        assert info.value.option == "coords"


async def test_a_never_reading_tcp_subscriber_is_aborted_and_the_others_are_fine() -> None:
    async with running_relay(
        tcp=("format=binary", "format=json"), stall_after=0.8, tcp_write_limit=32 * 1024
    ) as relay:
        stuck = socket.socket()
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.connect(("127.0.0.1", relay.tcp[1].port))
        readers = [await _open(relay, 0) for _ in range(2)]
        counts = [0, 0]
        last = [0, 0]
        gaps = [0, 0]

        async def read(i: int, reader: asyncio.StreamReader) -> None:
            while True:
                (frame,) = await _binary_frames(reader, 1)
                (index,) = struct.unpack_from("<I", frame, 46)
                if last[i] and index != last[i] + 1:
                    gaps[i] += 1
                last[i] = index
                counts[i] += 1

        tasks = [asyncio.create_task(read(i, r)) for i, (r, _w) in enumerate(readers)]
        await until(lambda: relay.hub.stalled_closed > 0)
        await asyncio.sleep(0.3)
        for task in tasks:
            task.cancel()
        # its connection ends: what the kernel held, then EOF or a reset
        stuck.setblocking(False)
        loop = asyncio.get_running_loop()
        ended = False
        try:
            async with asyncio.timeout(5):
                while await loop.sock_recv(stuck, 1 << 20):
                    pass
            ended = True
        except ConnectionResetError:
            ended = True
        stuck.close()
        assert ended
    assert min(counts) > 100
    assert gaps == [0, 0]


class _LineSocket:
    """Lines from a raw socket, read only when asked (no reader running ahead)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buffer = b""

    async def line(self) -> bytes:
        loop = asyncio.get_running_loop()
        while b"\n" not in self.buffer:
            chunk = await loop.sock_recv(self.sock, 65536)
            if not chunk:
                raise EOFError
            self.buffer += chunk
        line, _, self.buffer = self.buffer.partition(b"\n")
        return line

    async def frames(self, n: int) -> list[dict[str, object]]:
        out = []
        async with asyncio.timeout(10):
            while len(out) < n:
                msg = orjson.loads(await self.line())
                if msg["type"] == "frame":
                    out.append(msg)
        return out


async def test_sequential_over_tcp_catches_up_after_a_pause() -> None:
    async with running_relay(
        tcp=(None,),
        ring_frames=512,
        stall_after=5.0,
        tcp_write_limit=16 * 1024,
        tcp_send_buffer=16 * 1024,
    ) as relay:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8192)
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        await loop.sock_connect(sock, ("127.0.0.1", relay.tcp[0].port))
        client = _LineSocket(sock)
        await loop.sock_sendall(sock, b"policy=sequential\n")
        await client.line()  # hello
        await client.frames(3)
        await asyncio.sleep(0.8)  # not reading: the relay must hold frames back
        (handle,) = relay.hub.subscribers()
        behind_seen = handle.episodes
        msgs = await client.frames(150)
        sock.close()
    assert behind_seen >= 1  # it really fell behind
    seqs = [m["seq"] for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + 150))
    assert all(m["dropped"] == 0 for m in msgs)


async def test_token_on_a_negotiated_listener() -> None:
    try:
        policy = AccessPolicy(tokens=["t0k"])  # type: ignore[call-arg]
    except TypeError:
        pytest.skip("the access policy does not take tokens yet")
    async with running_relay(tcp=(None,), policy=policy) as relay:
        reader, writer = await _open(relay)
        writer.write(b"format=json\n")
        error = orjson.loads(await asyncio.wait_for(reader.read(), 5))
        writer.close()
        assert error["status"] == 401
        reader, writer = await _open(relay)
        writer.write(b"format=json&token=t0k\n")
        hello = orjson.loads(await asyncio.wait_for(reader.readline(), 5))
        writer.close()
        assert hello["type"] == "hello"
