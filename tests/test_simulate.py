"""``relay simulate`` run as a real subprocess: an Axis Neuron Calc port on 127.0.0.1.

Frames are decoded with the project's codec; rates are measured from arrival times and
frame counts over more than 3 s."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import re
import sys
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest

from relay.cli import build_parser
from relay.model import Tokens
from relay.protocol.binary import BinaryDecoder
from relay.protocol.events import BytesDiscarded, FrameReceived
from relay.protocol.text import TextDecoder

STARTUP = 30.0


@contextlib.asynccontextmanager
async def simulate(*args: str) -> AsyncIterator[tuple[asyncio.subprocess.Process, int]]:
    """Start ``relay simulate ARGS``; yield the process and the port of its first line."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "relay",
        "simulate",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), STARTUP)).decode()
        assert line.startswith(("listening on tcp://127.0.0.1:", "sending udp to 127.0.0.1:")), (
            line
        )
        yield proc, int(line.rsplit(":", 1)[1])
    finally:
        if proc.returncode is None:
            proc.terminate()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(proc.wait(), 10)
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


def _decoder(fmt: str) -> Any:
    return TextDecoder() if fmt == "text" else BinaryDecoder()


async def receive(
    port: int, fmt: str = "binary", seconds: float = 60.0
) -> tuple[list[tuple[Any, float]], Any]:
    """Frames with their arrival times, until EOF or ``seconds``; and the decoder."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    decoder = _decoder(fmt)
    out: list[tuple[Any, float]] = []
    deadline = time.monotonic() + seconds
    try:
        while (left := deadline - time.monotonic()) > 0:
            try:
                chunk = await asyncio.wait_for(reader.read(65536), left)
            except TimeoutError:
                break
            now = time.monotonic()
            if not chunk:
                break
            decoder.receive_data(chunk)
            for ev in decoder.events_received():
                assert not isinstance(ev, BytesDiscarded), ev
                if isinstance(ev, FrameReceived):
                    out.append((ev.frame, now))
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError):
            await writer.wait_closed()
    return out, decoder


def measured_rate(frames: list[tuple[Any, float]], avatar: int = 0) -> tuple[float, float]:
    """(frames per second, seconds measured): frames counted against their arrival times,
    as the least-squares slope, so one late wake-up at either end of a busy machine does
    not decide it; the plain count over the span must agree within 3%."""
    mine = [(f, t) for f, t in frames if f.avatar == avatar]
    span = mine[-1][1] - mine[0][1]
    slope = np.polyfit(np.arange(len(mine)), [t for _, t in mine], 1)[0]
    rate = 1 / slope
    assert abs((len(mine) - 1) / span / rate - 1) < 0.03
    return rate, span


@pytest.mark.parametrize(
    ("fmt", "tokens", "contacts", "bones", "avatars"),
    [
        ("binary", "88ff", "after-body", 59, 1),
        ("binary", "ddff", "end", 59, 3),
        ("binary", "88ff", "end", 21, 2),
        ("binary", "ddff", "after-body", 21, 1),
        ("text", "88ff", "after-body", 59, 2),
        ("text", "ddff", "end", 21, 1),
    ],
)
async def test_frames_decode_in_every_option(
    fmt: str, tokens: str, contacts: str, bones: int, avatars: int
) -> None:
    args = ["--listen", "127.0.0.1:0", "--format", fmt, "--tokens", tokens]
    args += ["--contacts", contacts, "--bones", str(bones), "--avatars", str(avatars)]
    async with simulate(*args, "--rate", "60", "--duration", "1.5") as (proc, port):
        frames, decoder = await receive(port, fmt)
        assert await proc.wait() == 0
    assert len(frames) >= 30 * avatars
    names = [f.name for f, _ in frames]
    expected = [f"Avatar{i:02d}" for i in range(avatars)]
    # interleaved: every tick sends each avatar in turn, all with the tick's frame index
    first = names.index("Avatar00")
    whole = (len(names) - first) // avatars * avatars
    assert names[first : first + whole] == expected * (whole // avatars)
    for i in range(first, first + whole, avatars):
        assert len({frames[j][0].frame_index for j in range(i, i + avatars)}) == 1
    for frame, _ in frames:
        assert frame.n_bones == bones
        q = np.linalg.norm(frame.data[:, 6:10], axis=1)
        assert np.abs(q - 1).max() < 1e-5
        if fmt == "binary":
            assert frame.tokens == (Tokens.CALC if tokens == "88ff" else Tokens.GUIDE)
    if fmt == "binary" and bones == 59:
        assert decoder.contact_placement == contacts


async def test_rate_is_within_one_percent_over_seconds() -> None:
    async with simulate("--listen", "127.0.0.1:0", "--rate", "120", "--duration", "4.5") as (
        proc,
        port,
    ):
        frames, _ = await receive(port)
        assert await proc.wait() == 0
    rate, span = measured_rate(frames)
    assert span >= 3.0
    assert abs(rate / 120 - 1) < 0.01, rate
    idx = [f.frame_index for f, _ in frames]
    assert idx == list(range(idx[0], idx[0] + len(idx)))


async def test_a_client_that_leaves_or_stalls_does_not_disturb_another() -> None:
    async with simulate("--listen", "127.0.0.1:0", "--rate", "120", "--avatars", "2") as (
        proc,
        port,
    ):
        # a client that never reads, and one that leaves abruptly after half a second
        _stall_reader, stall = await asyncio.open_connection("127.0.0.1", port)
        leaver_reader, leaver = await asyncio.open_connection("127.0.0.1", port)
        steady = asyncio.create_task(receive(port, seconds=4.0))
        await asyncio.sleep(0.5)
        assert len(await leaver_reader.read(65536)) > 0
        leaver.transport.abort()
        frames, _ = await steady
        stall.transport.abort()
        assert proc.returncode is None
    rate, span = measured_rate(frames, avatar=1)
    assert span >= 3.0 and abs(rate / 120 - 1) < 0.01, rate
    idx = [f.frame_index for f, _ in frames if f.avatar == 0]
    assert idx == list(range(idx[0], idx[0] + len(idx)))  # nothing missed


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[bytes] = []

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.got.append(data)


@pytest.mark.parametrize("fmt", ["binary", "text"])
async def test_udp_datagrams_split_like_axis_neuron_on_macos(fmt: str) -> None:
    decoder = _decoder(fmt)
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(_Datagrams, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    try:
        args = ["--udp", f"127.0.0.1:{port}", "--max-datagram", "1024", "--format", fmt]
        # 30 Hz for 1.5 s fits in a default socket buffer even if this process stalls
        args += ["--bones", "59" if fmt == "binary" else "21"]
        async with simulate(*args, "--rate", "30", "--duration", "1.5") as (proc, _):
            assert await proc.wait() == 0
        await asyncio.sleep(0.1)
    finally:
        transport.close()
    sizes = [len(d) for d in proto.got]
    # like Axis Neuron on macOS: 1024 bytes, then the rest of the frame
    assert sizes[0::2] == [1024] * (len(sizes) // 2 + len(sizes) % 2)
    if fmt == "binary":
        assert set(sizes[1::2]) == {64 + 4 * 946 - 1024}
    for d in proto.got:
        decoder.receive_data(d)
    frames = [e.frame for e in decoder.events_received() if isinstance(e, FrameReceived)]
    assert len(frames) >= 40
    assert len(proto.got) == 2 * len(frames)  # each frame took two datagrams
    idx = [f.frame_index for f in frames]
    assert idx == list(range(idx[0], idx[0] + len(idx)))


async def test_udp_and_tcp_together() -> None:
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(_Datagrams, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    try:
        args = ["--listen", "127.0.0.1:0", "--udp", f"127.0.0.1:{port}", "--bones", "21"]
        async with simulate(*args, "--rate", "60", "--duration", "1.5") as (proc, tcp_port):
            frames, _ = await receive(tcp_port)
            assert await proc.wait() == 0
    finally:
        transport.close()
    assert len(frames) >= 60 and len(proto.got) >= 60
    assert all(len(d) == 64 + 4 * 338 for d in proto.got)


@pytest.mark.parametrize(
    ("args", "word"),
    [
        (["--rate", "0"], "--rate"),
        (["--rate", "fast"], "--rate"),
        (["--bones", "22"], "--bones"),
        (["--avatars", "0"], "--avatars"),
        (["--listen", "nowhere"], "--listen"),
        (["--udp", "127.0.0.1:0"], "--udp"),
        (["--max-datagram", "0"], "--max-datagram"),
        (["--format", "json"], "--format"),
        (["--tokens", "eeff"], "--tokens"),
    ],
)
def test_bad_options_are_refused(
    args: list[str], word: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["simulate", *args])
    assert exc.value.code == 2
    assert word in capsys.readouterr().err


async def test_a_bad_option_exits_2_from_the_command_line() -> None:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "relay",
        "simulate",
        "--rate",
        "0",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), STARTUP)
    assert proc.returncode == 2 and b"--rate" in err and out == b""


async def test_a_port_in_use_is_an_error_not_a_traceback() -> None:
    server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "relay",
            "simulate",
            "--listen",
            f"127.0.0.1:{port}",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        _, err = await asyncio.wait_for(proc.communicate(), STARTUP)
    finally:
        server.close()
    assert proc.returncode == 1
    assert b"Traceback" not in err and b"relay simulate:" in err


async def test_a_slow_client_misses_whole_frames_and_the_others_none() -> None:
    # 500 Hz x 8 avatars (15 MB/s) fills a client's socket and write buffers in well
    # under a second when it stops reading
    args = ["--listen", "127.0.0.1:0", "--rate", "500", "--avatars", "8", "--bones", "59"]
    async with simulate(*args, "--duration", "3") as (proc, port):
        slow_reader, slow = await asyncio.open_connection("127.0.0.1", port)
        steady = asyncio.create_task(receive(port))
        await asyncio.sleep(2.0)
        decoder = BinaryDecoder()
        while chunk := await asyncio.wait_for(slow_reader.read(1 << 20), 10):
            decoder.receive_data(chunk)
        slow.close()
        frames, _ = await steady
        assert await proc.wait() == 0
        assert proc.stderr is not None
        summary = (await proc.stderr.read()).decode()
    events = decoder.events_received()
    assert not [e for e in events if isinstance(e, BytesDiscarded)]  # frame boundaries
    slow_idx = [
        e.frame.frame_index for e in events if isinstance(e, FrameReceived) and e.frame.avatar == 0
    ]
    gaps = sum(1 for a, b in itertools.pairwise(slow_idx) if b != a + 1)
    assert slow_idx and gaps > 0, "the slow client missed no frames"
    idx = [f.frame_index for f, _ in frames if f.avatar == 3]
    assert idx == list(range(idx[0], idx[0] + len(idx)))
    missed = re.search(r"\b(\d+) frames missed", summary)
    assert missed and int(missed.group(1)) > 0, summary
