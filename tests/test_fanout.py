"""The C fan-out's one call, ``relay._fanout.send_all``, on real sockets; the module's
switch and its presence where CI requires it (tests/publish/test_direct.py: the hub's
direct path with real clients)."""

from __future__ import annotations

import errno
import os
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator

import pytest

import relay.fanout

try:
    from relay._fanout import send_all as _built
except ImportError:  # no compiler at install: every test but the CI check is skipped
    _built = None
send_all: Callable[..., list[tuple[int, int]]] = _built  # type: ignore[assignment]
needs_module = pytest.mark.skipif(_built is None, reason="relay._fanout is not built here")


@pytest.fixture
def pairs() -> Iterator[list[tuple[socket.socket, socket.socket]]]:
    made: list[tuple[socket.socket, socket.socket]] = []
    for _ in range(4):
        a, b = socket.socketpair()
        a.setblocking(False)
        b.settimeout(5)
        made.append((a, b))
    yield made
    for a, b in made:
        a.close()
        b.close()


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        assert chunk, "peer closed early"
        out += chunk
    return bytes(out)


@needs_module
def test_every_socket_gets_the_same_bytes(
    pairs: list[tuple[socket.socket, socket.socket]],
) -> None:
    data = os.urandom(9500)
    assert send_all([a.fileno() for a, _ in pairs], data) == []
    for _, b in pairs:
        assert _recv_exactly(b, len(data)) == data
    # any buffer: bytearray, a memoryview slice (only its bytes), empty lists and data
    view = memoryview(data)[100:200]
    assert send_all([pairs[0][0].fileno()], bytearray(b"abc")) == []
    assert send_all((pairs[0][0].fileno(),), view) == []
    assert _recv_exactly(pairs[0][1], 103) == b"abc" + data[100:200]
    assert send_all([], data) == []
    assert send_all([pairs[0][0].fileno()], b"") == []


@needs_module
def test_a_full_socket_reports_what_it_took_and_the_others_get_everything() -> None:
    full_a, full_b = socket.socketpair()
    ok_a, ok_b = socket.socketpair()
    try:
        full_a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        full_a.setblocking(False)
        ok_a.setblocking(False)
        data = os.urandom(3000)
        fds = [full_a.fileno(), ok_a.fileno()]
        accepted = bytearray()
        result: list[tuple[int, int]] = []
        for _ in range(10_000):  # the full one's buffer fills; ok_b drains each time
            result = send_all(fds, data)
            assert _recv_exactly(ok_b, len(data)) == data
            if result:
                break
            accepted += data
        assert len(result) == 1
        index, taken = result[0]
        assert index == 0
        assert taken == -errno.EAGAIN or 0 <= taken < len(data)
        if taken > 0:
            accepted += data[:taken]
        full_b.settimeout(1)
        got = bytearray()
        while len(got) < len(accepted):
            got += full_b.recv(1 << 16)
        assert got == accepted  # what it reported is exactly what went out, in order
    finally:
        for s in (full_a, full_b, ok_a, ok_b):
            s.close()


@needs_module
def test_dead_and_invalid_descriptors_are_reported_by_errno() -> None:
    a, b = socket.socketpair()
    good_a, good_b = socket.socketpair()
    r, w = os.pipe()
    spare = socket.socket()
    closed_fd = spare.fileno()
    spare.close()
    try:
        a.setblocking(False)
        b.close()  # the peer vanished
        result = dict(send_all([a.fileno(), good_a.fileno(), closed_fd, r], b"frame"))
        assert result[0] in (-errno.EPIPE, -errno.ECONNRESET)
        assert 1 not in result  # the healthy socket in the same call is unaffected
        assert result[2] == -errno.EBADF
        assert result[3] in (-errno.ENOTSOCK, -errno.EBADF)
        good_b.settimeout(5)
        assert _recv_exactly(good_b, 5) == b"frame"
    finally:
        for s in (a, good_a, good_b):
            s.close()
        os.close(r)
        os.close(w)


@needs_module
@pytest.mark.parametrize(
    ("args", "error"),
    [
        ((5, b"x"), TypeError),
        (([1.5], b"x"), TypeError),
        ((["3"], b"x"), TypeError),
        (("ab", b"x"), TypeError),
        (([-1], b"x"), ValueError),
        (([2**40], b"x"), ValueError),
        (([2**70], b"x"), OverflowError),
        (([0], "text"), TypeError),
        (([0], None), TypeError),
        (([0],), TypeError),
        (([0], b"x", b"y"), TypeError),
    ],
)
def test_bad_arguments_raise(args: tuple[object, ...], error: type) -> None:
    with pytest.raises(error):
        send_all(*args)


@needs_module
def test_the_environment_switch_turns_it_off() -> None:
    code = "import relay.fanout as f; print(f.MODE, f.send_all is None)"
    env = {**os.environ, relay.fanout.ENV_SWITCH: "0"}
    off = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    assert off.stdout.split() == ["off", f"({relay.fanout.ENV_SWITCH}=0)", "True"]
    env[relay.fanout.ENV_SWITCH] = "1"
    on = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    assert on.stdout.split() == ["C", "False"]


def test_ci_builds_the_module() -> None:
    """``.ci/run`` installs a compiler and sets RELAY_REQUIRE_C_FANOUT=1: there the
    install must have built the module (elsewhere the Python path is a valid install)."""
    if os.environ.get("RELAY_REQUIRE_C_FANOUT") != "1":
        pytest.skip("RELAY_REQUIRE_C_FANOUT is not set")
    assert relay.fanout.MODE == "C"
