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
from tests import kernel_backend

try:
    from relay._fanout import send_all as _built
except ImportError:  # no compiler at install: every test but the CI check is skipped
    _built = None
send_all: Callable[..., list[tuple[int, int]]] = _built  # type: ignore[assignment]
needs_module = pytest.mark.skipif(_built is None, reason="relay._fanout is not built here")


@pytest.fixture(params=kernel_backend.BACKENDS, autouse=True)
def backend(request: pytest.FixtureRequest) -> Iterator[str]:
    """Every test of send_all runs with each way it passes sends to the kernel."""
    if _built is None:
        yield str(request.param)
        return
    with kernel_backend.using(request.param) as name:
        yield name


def _run(code: str, env: dict[str, str]) -> str:
    """``code`` in a fresh interpreter with ``env``: its standard output."""
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    return done.stdout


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
    assert _run(code, env).split() == ["off", f"({relay.fanout.ENV_SWITCH}=0)", "True"]
    env[relay.fanout.ENV_SWITCH] = "1"
    assert _run(code, env).split() == ["C", "False"]


def test_ci_builds_the_module() -> None:
    """``.ci/run`` installs a compiler and sets RELAY_REQUIRE_C_FANOUT=1: there the
    install must have built the module (elsewhere the Python path is a valid install)."""
    if os.environ.get("RELAY_REQUIRE_C_FANOUT") != "1":
        pytest.skip("RELAY_REQUIRE_C_FANOUT is not set")
    assert relay.fanout.MODE == "C"


@needs_module
def test_more_sockets_than_one_batch_each_get_every_frame_in_order() -> None:
    """600 sockets: more than one io_uring batch (256) per call; each socket gets the
    frames of three calls whole and in order."""
    made = [socket.socketpair() for _ in range(600)]
    try:
        for a, b in made:
            a.setblocking(False)
            b.settimeout(5)
        fds = [a.fileno() for a, _ in made]
        frames = [os.urandom(1000 + 7 * k) for k in range(3)]
        for frame in frames:
            assert send_all(fds, frame) == []
        expected = b"".join(frames)
        for _, b in made:
            assert _recv_exactly(b, len(expected)) == expected
    finally:
        for a, b in made:
            a.close()
            b.close()


@needs_module
def test_threads_calling_at_once_each_deliver_whole_frames() -> None:
    """The GIL is released during the sends: two threads may call at once (one of them
    then sends without the ring); every frame of each still arrives whole and in order."""
    import threading

    groups = [[socket.socketpair() for _ in range(8)] for _ in range(2)]
    frames = [os.urandom(512) for _ in range(200)]
    errors: list[BaseException] = []

    def writer(group: list[tuple[socket.socket, socket.socket]]) -> None:
        try:
            fds = [a.fileno() for a, _ in group]
            for frame in frames:
                assert send_all(fds, frame) == []
        except BaseException as exc:  # reported below, in the test's thread
            errors.append(exc)

    try:
        for group in groups:
            for a, b in group:
                a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
                a.setblocking(False)
                b.settimeout(5)
        threads = [threading.Thread(target=writer, args=(g,)) for g in groups]
        for t in threads:
            t.start()
        expected = b"".join(frames)
        for group in groups:
            for _, b in group:
                assert _recv_exactly(b, len(expected)) == expected
        for t in threads:
            t.join(10)
        assert not errors
    finally:
        for group in groups:
            for a, b in group:
                a.close()
                b.close()


FORK_SCRIPT = """
import os, socket, sys
from relay import _fanout
_fanout.set_backend(sys.argv[1])
from relay._fanout import send_all
pairs = [socket.socketpair() for _ in range(4)]
fds = [a.fileno() for a, _ in pairs]
assert send_all(fds, b"parent-1") == []  # the parent's ring is open now
pid = os.fork()
if pid == 0:
    # the child's own ring (io_uring): it must still be its backend after the call
    ok = send_all(fds, b"child") == [] and _fanout.backend() == sys.argv[1]
    os._exit(0 if ok else 3)
assert os.waitpid(pid, 0)[1] == 0
assert send_all(fds, b"parent-2") == []
for _, b in pairs:
    b.settimeout(5)
    got = b""
    while len(got) < len(b"parent-1childparent-2"):
        got += b.recv(100)
    assert got == b"parent-1childparent-2", got
print("ok", _fanout.backend())
"""


@needs_module
def test_a_forked_child_writes_with_its_own_ring_and_the_parents_still_works(
    backend: str,
) -> None:
    done = subprocess.run(
        [sys.executable, "-c", FORK_SCRIPT, backend],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["ok", backend]


@needs_module
@pytest.mark.parametrize(
    ("name", "error"), [("epoll", ValueError), (5, TypeError), (None, TypeError)]
)
def test_an_unknown_backend_is_refused_and_the_current_one_stays(
    name: object, error: type, backend: str
) -> None:
    from relay import _fanout

    with pytest.raises(error):
        _fanout.set_backend(name)  # type: ignore[arg-type]
    assert _fanout.backend() == backend


@needs_module
def test_the_uring_switch_chooses_send_and_the_default_says_which() -> None:
    code = "import relay.fanout as f, relay._fanout as m; print(f.BACKEND, '|', m.backend())"
    env = {**os.environ, relay.fanout.URING_SWITCH: "0"}
    assert _run(code, env).split("|") == [f"send ({relay.fanout.URING_SWITCH}=0) ", " send\n"]
    del env[relay.fanout.URING_SWITCH]
    told, actual = (part.strip() for part in _run(code, env).split("|"))
    # io_uring where the kernel allows it; otherwise send, with the reason
    assert told == actual == "io_uring" or (
        actual == "send" and told.startswith("send (io_uring unavailable: ")
    )
