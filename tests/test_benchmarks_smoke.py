"""The benchmark harness still produces figures (not how fast anything is).

Tiny N and 1 s windows: the feeder, each target as its own process (the relay, the
naive relay, the wire-limit senders in Python and C), the load generator, the CPU and
memory readings, the capacity summary and ``python -m benchmarks``'s table and JSON.

The two load generators (``benchmarks/loadgen.c`` and ``benchmarks/loadgen.py``) must agree
on the same target, and the C one must refuse bad input rather than hang. Without a C
compiler those tests are skipped, except under ``CI=true`` (CI installs gcc).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from benchmarks import fanout
from benchmarks.__main__ import summarize

ROOT = Path(__file__).resolve().parent.parent
MIX = ("format=json&coords=native", "format=msgpack&coords=native", "format=binary")
needs_cc = pytest.mark.skipif(
    shutil.which("cc") is None and os.environ.get("CI") != "true", reason="no C compiler"
)
"""The C load generator's tests: skipped without ``cc``, but never under CI=true."""


@pytest.fixture(scope="module")
def feeder() -> Iterator[fanout.Feeder]:
    fanout.prepare()
    f = fanout.start_feeder()
    try:
        yield f
    finally:
        fanout.stop(f.proc)


def check_figures(p: fanout.Point) -> None:
    r = p.result
    assert "error" not in r, r.get("error")
    assert r["connected"] == p.n
    assert r["messages"] > 0
    # Every frame of a 1 s window at 120 Hz reaches a tiny N on an idle-enough machine;
    # the bound is loose on purpose: this is not a speed test.
    assert r["delivered"] is not None and r["delivered"] > 0.5
    for key in ("p50_ms", "p99_ms", "p999_ms"):
        assert isinstance(r[key], float) and r[key] >= 0.0
    assert r["p50_ms"] <= r["p99_ms"] <= r["p999_ms"]
    assert r["target_cpu_s"] >= 0.0 and r["target_us_per_msg"] is not None
    # the kernel's part of it (stime), never more than the whole
    assert 0.0 <= r["target_sys_s"] <= r["target_cpu_s"] + 0.001  # rounding
    assert r["target_sys_us_per_msg"] <= r["target_us_per_msg"] + 0.01
    assert r["vmhwm_mb"] > 0.0
    assert r["loadgen_cpu_s"] > 0.0
    # the whole machine's busy time covers the target's and the load generator's (the
    # readings are taken a moment apart: a little slack); softirq is part of it
    assert r["machine_cpu_s"] >= 0.8 * (r["target_cpu_s"] + r["loadgen_cpu_s"]) - 0.05
    assert 0.0 <= r["softirq_s"] <= r["machine_cpu_s"]
    assert r["machine_us_per_msg"] >= r["softirq_us_per_msg"] >= 0.0
    fmts = {v["variant"] for v in r["variants"] if v["subscribers"]}
    assert fmts == set(p.variants)
    for v in r["variants"]:
        assert v["no_stamp"] == 0, v  # every message carried a stamp the loadgen could read


def measure(
    target: fanout.Target,
    feeder: fanout.Feeder,
    transport: str,
    variants: tuple[str, ...],
    n: int = 3,
    *,
    window: float = 1.0,
    loadgen: str | None = None,
) -> fanout.Point:
    p = fanout.Point("smoke", target.name, transport, variants, n)
    fanout.measure(target, feeder, p, warmup=0.3, window=window, grace=0.3, loadgen=loadgen)
    return p


@pytest.fixture(scope="module")
def loadgen_c() -> Path:
    exe = fanout.build_loadgen_c()
    assert exe is not None, "benchmarks/loadgen.c did not compile"
    return exe


def test_wirelimit_py_websocket(feeder: fanout.Feeder) -> None:
    t = fanout.Target("wirelimit-py", fanout.wirelimit_py_command)
    ws = measure(t, feeder, "ws", MIX)
    check_figures(ws)
    sizes = {v["variant"]: v["mean_bytes"] for v in ws.result["variants"]}
    assert sizes["format=binary"] == 64 + 4 * 946
    summary = summarize([ws], {})
    assert summary["capacity"]["smoke"]["wirelimit-py"] in (0, 3)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_wirelimit_c_tcp(feeder: fanout.Feeder) -> None:
    t = fanout.wirelimit_c_target()
    assert t is not None, "wirelimit.c did not compile"
    check_figures(measure(t, feeder, "tcp", ("format=json", "format=binary")))


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_wirelimit_c_with_io_uring_websocket(feeder: fanout.Feeder) -> None:
    """The C limit's io_uring mode (the relay's relay/_uring.h) delivers the same
    messages (skipped where the relay itself could not open a ring)."""
    t = fanout.wirelimit_c_target()
    assert t is not None, "wirelimit.c did not compile"
    from relay.fanout import BACKEND

    if BACKEND != "io_uring":
        pytest.skip(f"io_uring is not in use here: {BACKEND}")
    p = measure(fanout.uring(t), feeder, "ws", MIX)
    check_figures(p)
    sizes = {v["variant"]: v["mean_bytes"] for v in p.result["variants"]}
    assert sizes["format=binary"] == 64 + 4 * 946


def test_naive(feeder: fanout.Feeder) -> None:
    t = fanout.Target("naive", fanout.naive_command, transports=("ws",))
    check_figures(measure(t, feeder, "ws", ("format=json&coords=unity", "format=binary"), n=2))


def test_relay(feeder: fanout.Feeder) -> None:
    why = fanout.relay_available()
    if why is not None:
        pytest.skip(why)
    t = fanout.Target("relay", fanout.relay_command)
    p = measure(t, feeder, "ws", MIX)
    check_figures(p)
    assert p.result["target_alive"]


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_three_frames_per_read_reach_every_subscriber_of_the_relay_and_the_joining_limit() -> None:
    """A feeder writing three frames at once: every read of the relay (Hub.batch) and of
    the joining C limit holds several, and each subscriber still gets every frame as a
    message of its own, stamped."""
    limit = fanout.wirelimit_c_target()
    assert limit is not None, "wirelimit.c did not compile"
    bursty = fanout.start_feeder(burst=3)
    try:
        for t in (fanout.Target("relay", fanout.relay_command), fanout.joined(limit)):
            p = measure(t, bursty, "ws", MIX, window=1.5)
            check_figures(p)
            assert p.result["delivered"] >= 0.999, (t.name, p.result["delivered"])
    finally:
        fanout.stop(bursty.proc)


def test_command_line_writes_table_and_json(tmp_path: Path) -> None:
    out = tmp_path / "figures.json"
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--quick", "--only", "ws-mix12", "--targets",
         "wirelimit-py", "--ns", "2", "--window", "1", "--warmup", "0.3", "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "| ws-mix12 | wirelimit-py | 2 |" in res.stdout
    data = json.loads(out.read_text())
    assert data["machine"]["nproc"]
    (point,) = data["points"]
    assert point["target"] == "wirelimit-py" and point["n"] == 2
    # which load generator measured: in the point and in the notes
    lg = {"c": "C (benchmarks/loadgen.c", "py": "Python (benchmarks/loadgen.py"}
    assert f"- load generator: {lg[point['loadgen']]}" in res.stdout
    if shutil.which("cc") is not None:
        assert point["loadgen"] == "c"
    assert point["messages"] > 0 and point["p99_ms"] is not None
    assert data["summary"]["capacity"]["ws-mix12"]["wirelimit-py"] in (0, 2)


def relay_target() -> fanout.Target:
    why = fanout.relay_available()
    if why is not None:
        pytest.skip(why)
    return fanout.Target("relay", fanout.relay_command)


@needs_cc
@pytest.mark.parametrize(
    ("target_name", "transport", "variants"),
    [
        ("relay", "ws", MIX),
        ("wirelimit-py", "tcp", fanout.TCP_IDENTICAL),  # the fixed binary listener
        ("wirelimit-py", "tcp", ("format=json", "format=binary")),  # negotiated
    ],
)
def test_c_and_python_loadgens_agree(
    feeder: fanout.Feeder,
    loadgen_c: Path,
    target_name: str,
    transport: str,
    variants: tuple[str, ...],
) -> None:
    if target_name == "relay":
        target = relay_target()
    else:
        target = fanout.Target("wirelimit-py", fanout.wirelimit_py_command)
    window = 1.5
    points = {lg: measure(target, feeder, transport, variants, n=4, window=window,
                          loadgen=lg) for lg in ("c", "py")}  # fmt: skip
    for lg, p in points.items():
        r = p.result
        assert r.get("loadgen") == lg, r
        check_figures(p)
        assert r["delivered"] > 0.9 and r["worst_subscriber_delivered"] > 0.9, (lg, r)
        assert r["connect_failures"] == 0 and r["closed_by_server"] == 0, (lg, r)
        assert 0.0 <= r["p50_ms"] <= r["p99_ms"] <= r["p999_ms"] <= r["max_ms"] < 1000.0
        assert r["p50_ms"] < 100.0, (lg, r)  # a frame at 120 Hz is 8.3 ms apart
        assert r["messages"] == sum(
            round(v["delivered"] * v["subscribers"] * r["frames_in_window"][fmt_of(v)])
            for v in r["variants"]
        )
        for fmt, frames in r["frames_in_window"].items():
            assert 0.8 * 120 * window <= frames <= 120 * window + 2, (lg, fmt, frames)
    c, py = points["c"].result, points["py"].result
    assert c["frames_in_window"].keys() == py["frames_in_window"].keys()
    for fmt, frames in c["frames_in_window"].items():
        assert abs(frames - py["frames_in_window"][fmt]) <= max(3, 0.05 * frames), (c, py)
    assert c.keys() == py.keys()
    for vc, vp in zip(c["variants"], py["variants"], strict=True):
        assert vc.keys() == vp.keys()
        assert vc["variant"] == vp["variant"] and vc["subscribers"] == vp["subscribers"]
        # the same messages from the same target: the same sizes (JSON's floats vary a little)
        assert abs(vc["mean_bytes"] - vp["mean_bytes"]) <= 0.02 * vp["mean_bytes"], (vc, vp)


def fmt_of(variant: dict[str, Any]) -> str:
    for part in str(variant["variant"]).split("&"):
        key, _, value = part.partition("=")
        if key == "format":
            return value
    return "json"


@needs_cc
def test_c_loadgen_probe_names_the_refused_option(feeder: fanout.Feeder, loadgen_c: Path) -> None:
    target = relay_target()
    variants = ("format=json&coords=native", "format=cbor", "format=binary&coords=mars")
    for transport in ("ws", "tcp"):
        c = fanout.probe(target, feeder, transport, variants, loadgen="c")
        py = fanout.probe(target, feeder, transport, variants, loadgen="py")
        assert list(c) == list(py) == list(variants)
        assert c["format=json&coords=native"] == py["format=json&coords=native"] == "ok"
        for bad, option, value in (("format=cbor", "format", "cbor"),
                                   ("format=binary&coords=mars", "coords", "mars")):  # fmt: skip
            why = c[bad]
            assert why.startswith("ConnectionError: "), why
            if transport == "ws":
                # the Python one gives the status line; the C one adds the 400's body
                assert py[bad] == "ConnectionError: HTTP/1.1 400 Bad Request"
                assert why.startswith(py[bad] + ": "), why
            else:  # negotiated TCP: the relay's error line instead of the hello
                assert why == py[bad]
            body = json.loads(why.split(": ", 2 if transport == "ws" else 1)[-1])
            assert body["option"] == option and body["value"] == value, body


def run_c(exe: Path, *args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(exe), *args], capture_output=True, text=True, timeout=timeout, check=False
    )


QUICK = ("--warmup", "0", "--window", "0.2", "--grace", "0")


@needs_cc
def test_c_loadgen_refuses_bad_arguments(loadgen_c: Path) -> None:
    for args, says in [
        (("--url", "http://127.0.0.1:9/stream"), "unsupported scheme 'http'"),
        (("--url", "127.0.0.1:9"), "not ws://"),
        (("--url", "ws://127.0.0.1:99999/stream"), "port out of range"),
        (("--url", "ws://127.0.0.1:x/stream"), "invalid port"),
        (("--n", "3"), "required: --url"),
        (("--url", "ws://127.0.0.1:9/stream", "--n", "many"), "argument --n"),
        (("--url", "ws://127.0.0.1:9/stream", "--window", "-1"), "argument --window"),
        (("--url", "ws://127.0.0.1:9/stream", "--connect-concurrency", "0"), "concurrency"),
        (("--url", "ws://127.0.0.1:9/stream", "--frobnicate"), "unrecognized"),
        (("--url",), "expected one argument"),
    ]:
        t0 = time.monotonic()
        res = run_c(loadgen_c, *args, *QUICK)
        assert res.returncode == 2, (args, res)
        assert says in res.stderr and "usage:" in res.stderr, (args, res.stderr)
        assert res.stdout == "", (args, res.stdout)
        assert time.monotonic() - t0 < 5


@needs_cc
def test_c_loadgen_unreachable_port(loadgen_c: Path) -> None:
    port = fanout.free_port()  # nothing listens there
    url = f"ws://127.0.0.1:{port}/stream"
    t0 = time.monotonic()
    res = run_c(loadgen_c, "--url", url, "--n", "3", "--variant", "format=binary", *QUICK)
    assert time.monotonic() - t0 < 10  # 3 attempts 0.2 s apart, not a hang
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert lines[:3] == [lines[0], "window-start", "window-end"]
    assert lines[0].startswith("ready 0 in ")
    r = json.loads(lines[-1])
    assert r["connected"] == 0 and r["connect_failures"] == 3
    assert r["first_failure"].startswith("ConnectionRefusedError: [Errno 111]")
    assert r["delivered"] is None and r["p99_ms"] is None and r["messages"] == 0
    # the same result, key for key, as the Python load generator's
    py = subprocess.run(
        [sys.executable, "-m", "benchmarks.loadgen", "--url", url, "--n", "3",
         "--variant", "format=binary", *QUICK],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    expected = json.loads(py.stdout.strip().splitlines()[-1])
    for key in ("connect_s", "loadgen_cpu_s", "loadgen_cpu_incl_grace_s"):
        r.pop(key)
        expected.pop(key)
    assert r == expected
    probe = run_c(loadgen_c, "--probe", "--url", url, "--variant", "format=json")
    assert probe.returncode == 0
    why = json.loads(probe.stdout)["probe"]["format=json"]
    assert why.startswith("ConnectionRefusedError"), why


@pytest.fixture
def mute_server() -> Iterator[int]:
    """A port that accepts connections (the kernel's backlog) and never answers."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(64)
        yield s.getsockname()[1]


@needs_cc
def test_c_loadgen_server_that_never_answers(loadgen_c: Path, mute_server: int) -> None:
    t0 = time.monotonic()
    res = run_c(loadgen_c, "--url", f"ws://127.0.0.1:{mute_server}/stream", "--n", "2",
                "--stuck", "1", "--connect-timeout", "0.5", *QUICK)  # fmt: skip
    assert time.monotonic() - t0 < 5
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["connected"] == 0 and r["stuck"] == 0
    assert r["connect_failures"] == 1 and r["first_failure"] == "connect phase timed out"


@contextlib.contextmanager
def tcp_server(
    handle: Callable[[socket.socket, threading.Event], None],
) -> Iterator[int]:
    """A server on 127.0.0.1 calling ``handle(conn, done)`` in a thread per connection;
    its port. ``done`` is set when the test is over."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    srv.settimeout(0.1)
    done = threading.Event()

    def one(conn: socket.socket) -> None:
        with conn:
            handle(conn, done)

    def serve() -> None:
        while not done.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=one, args=(conn,), daemon=True).start()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        yield srv.getsockname()[1]
    finally:
        done.set()
        th.join(5)
        srv.close()


def ssh_banner(conn: socket.socket, done: threading.Event) -> None:
    conn.recv(4096)
    conn.sendall(b"SSH-2.0-OpenSSH_9.2\r\n\r\n")


@needs_cc
def test_c_loadgen_server_that_is_not_a_relay(loadgen_c: Path) -> None:
    """An answer that is not a 101 (WebSocket) or a hello line (TCP) is a failure."""
    with tcp_server(ssh_banner) as port:
        for url, extra in ((f"ws://127.0.0.1:{port}/stream", ()),
                           (f"tcp://127.0.0.1:{port}", ("--negotiate",))):  # fmt: skip
            res = run_c(loadgen_c, "--url", url, "--n", "2", *extra, *QUICK)
            assert res.returncode == 0, res.stderr
            r = json.loads(res.stdout.strip().splitlines()[-1])
            assert r["connected"] == 0 and r["connect_failures"] == 2, r
            assert r["first_failure"].startswith("ConnectionError: SSH-2.0-OpenSSH_9.2"), r


def test_loadgen_choice() -> None:
    name, cmd = fanout.loadgen_command("py")
    assert name == "py" and cmd[-2:] == ["-m", "benchmarks.loadgen"]
    with pytest.raises(ValueError, match="c or py"):
        fanout.loadgen_command("java")
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--only", "micro"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
        env={**os.environ, fanout.LOADGEN_ENV: "java"},
    )  # fmt: skip
    assert res.returncode == 2 and "RELAY_BENCH_LOADGEN" in res.stderr, res.stderr


def test_relay_costs_measure_one_send_and_two_frames_joined() -> None:
    """The costs table has the kernel's send of one frame and of two joined (what
    Hub.batch saves), each a positive time per call."""
    rows = {str(r["work"]): r["us"] for r in fanout.relay_costs(quick=True)}
    one = rows["send 9.5 KB once to each of many sockets (kernel, per send)"]
    two = rows["send two 9.5 KB frames joined to each (kernel, per send)"]
    assert isinstance(one, float) and isinstance(two, float)
    assert 0 < one < 1e4 and 0 < two < 1e4
    assert any(k.startswith("render json (unity)") for k in rows)


def gappy_stream(conn: socket.socket, done: threading.Event) -> None:
    """A negotiated-TCP 'relay' streaming JSON frames at 200 Hz that skips every fifth
    seq (as a relay behind its source does), saying so in the next frame's dropped."""
    conn.recv(4096)  # the options line
    conn.sendall(b'{"type":"hello"}\n')
    seq = 0
    while not done.is_set():
        seq += 1
        if seq % 5 == 4:
            continue
        dropped = 1 if seq % 5 == 0 else 0
        line = f'{{"type":"frame","seq":{seq},"t":{time.time()!r},"dropped":{dropped}}}\n'
        try:
            conn.sendall(line.encode())
        except OSError:
            return
        time.sleep(0.005)


@pytest.fixture
def gappy_server() -> Iterator[int]:
    with tcp_server(gappy_stream) as port:
        yield port


@pytest.mark.parametrize("which", ["py", pytest.param("c", marks=needs_cc)])
def test_frames_nobody_got_count_as_missed(which: str, gappy_server: int) -> None:
    _, cmd = fanout.loadgen_command(which)
    res = subprocess.run(
        [*cmd, "--url", f"tcp://127.0.0.1:{gappy_server}", "--negotiate", "--n", "3",
         "--variant", "format=json", "--warmup", "0.3", "--window", "1.5", "--grace", "0.3"],
        capture_output=True, text=True, timeout=60, check=False, cwd=ROOT,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["connected"] == 3
    # one seq in five was never sent: 80% delivered, not 100%
    assert r["delivered"] == pytest.approx(0.8, abs=0.02), r
    assert r["dropped_in_band"] == pytest.approx(r["messages"] / 4, rel=0.05), r


def _point(p99: float | None, delivered: float = 1.0, error: str | None = None) -> fanout.Point:
    p = fanout.Point("ws-mix12", "relay", "ws", MIX, 1000)
    p.result = {"p99_ms": p99, "delivered": delivered, "connected": 1000}
    if error is not None:
        p.result = {"error": error}
    return p


def test_median_run_picks_the_middle_p99_and_keeps_every_run() -> None:
    runs = [_point(5.0), _point(40.0, 0.97), _point(9.5)]
    pick = fanout.median_run(runs)
    assert pick is runs[2]
    assert [r["p99_ms"] for r in pick.result["runs"]] == [5.0, 40.0, 9.5]  # in run order
    assert [r["ok"] for r in pick.result["runs"]] == [True, False, False]
    assert not pick.ok  # 9.5 ms is past one frame interval
    # a failed run counts as the worst; of an even count the lower middle one is taken
    failed = _point(None, error="relay did not start")
    pick = fanout.median_run([failed, _point(7.0), _point(3.0), _point(30.0)])
    assert pick.result["p99_ms"] == 7.0 and pick.ok
    assert pick.result["runs"][0] == {
        "p99_ms": None, "delivered": None, "target_us_per_msg": None, "ok": False,
        "error": "relay did not start",
    }  # fmt: skip
    single = _point(4.0)
    assert fanout.median_run([single]) is single and "runs" not in single.result


def test_escalate_together_repeats_in_turns(
    feeder: fanout.Feeder, capfd: pytest.CaptureFixture[str]
) -> None:
    a = fanout.Target("wirelimit-py", fanout.wirelimit_py_command)
    b = fanout.Target("naive", fanout.naive_command, transports=("ws",))
    points = fanout.escalate_together(
        [(a, (1, 2), 0), (b, (2,), 0)], feeder, "smoke", transport="ws",
        variants=("format=json&coords=native",), warmup=0.3, window=0.7,
        repeats=2, repeat_from=2,
    )  # fmt: skip
    assert [(p.target, p.n) for p in points] == [("wirelimit-py", 1), ("wirelimit-py", 2),
                                                 ("naive", 2)]  # fmt: skip
    assert "runs" not in points[0].result  # below repeat_from: one run
    for p in points[1:]:
        runs = p.result["runs"]
        assert len(runs) == 2 and p.result["p99_ms"] in [r["p99_ms"] for r in runs]
        check_figures(p)
    log = capfd.readouterr().err
    turns = [line.split()[1] for line in log.splitlines() if "N=2" in line and "/2)" in line]
    assert turns == ["wirelimit-py", "naive", "wirelimit-py", "naive"]


def test_summary_reports_both_soaks_and_the_repeated_slow_subscriber(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from benchmarks.__main__ import print_repeats

    relay_soak = fanout.Point("soak", "relay", "ws", MIX, 1000)
    relay_soak.result = {"p99_ms": 57.8, "delivered": 0.8538}
    limit_soak = fanout.Point("soak", "wirelimit-c", "ws", MIX, 1000)
    limit_soak.result = {"p99_ms": 9.1, "delivered": 1.0}
    base = fanout.median_run([_point(4.5), _point(5.0), _point(4.0)])
    slow_runs = [_point(6.2), _point(5.2), _point(4.9)]
    for p in (*slow_runs, base):
        p.scenario, p.n = "slow-subscriber", 500
    for p in slow_runs:
        p.stuck = 1
    slow = fanout.median_run(slow_runs)
    summary = summarize([base, slow, relay_soak, limit_soak], {})
    rows = {t["target"]: t for t in summary["targets"]}
    moved = rows["one never-reading subscriber beside 500: p99 moves < 1 ms"]
    assert moved["measured"] == "4.5 -> 5.2 ms (+0.70)" and moved["met"] is True
    soak = rows["soak (information): delivered and p99 over the whole run"]
    assert soak["measured"] == "relay 85.38%, p99 57.8 ms; wirelimit-c 100.00%, p99 9.1 ms"
    assert soak["met"] is None
    print_repeats([base, slow])
    out = capsys.readouterr().out
    assert "| slow-subscriber | relay | 500 | 4.50 / 5.00 / 4.00 |" in out
    assert "| slow-subscriber | relay | 500+1 stuck | 6.20 / 5.20 / 4.90 |" in out


def test_cpu_per_message_is_quoted_where_both_kept_up() -> None:
    def point(target: str, n: int, us: float, delivered: float) -> fanout.Point:
        p = fanout.Point("ws-mix12", target, "ws", MIX, n)
        p.result = {"p99_ms": 5.0, "delivered": delivered, "connected": n, "source_hz": 120.0,
                    "target_us_per_msg": us}  # fmt: skip
        return p

    points = [
        point("relay", 1000, 7.0, 1.0), point("wirelimit-c", 1000, 6.0, 1.0),
        # past capacity the relay skips frames: fewer messages for the same work
        point("relay", 1500, 6.4, 0.89), point("wirelimit-c", 1500, 6.4, 1.0),
    ]  # fmt: skip
    rows = [t for t in summarize(points, {})["targets"] if "CPU per message <=" in t["target"]]
    assert [(t["target"], t["measured"]) for t in rows] == [
        ("ws-mix12: relay CPU per message <= 1.5x the limit's (N=1000)", "7.0 vs 6.0 us = 1.17x")
    ]


def test_the_targets_compare_with_the_send_limit_and_quote_the_io_uring_one_apart() -> None:
    """The issue's wire limit writes with one send() per socket: the C limit with io_uring
    batches (and the joining one) are information, even where they hold more."""

    def point(target: str, n: int, p99: float, us: float, machine: float) -> fanout.Point:
        p = fanout.Point("ws-mix12", target, "ws", MIX, n)
        p.result = {"p99_ms": p99, "delivered": 1.0, "connected": n, "source_hz": 120.0,
                    "target_us_per_msg": us, "machine_us_per_msg": machine}  # fmt: skip
        return p

    points = [
        point("relay", 500, 6.0, 9.0, 17.0), point("wirelimit-c", 500, 5.5, 8.0, 16.0),
        point("wirelimit-c-uring", 500, 5.0, 7.0, 15.0),
        point("relay", 750, 20.0, 8.5, 16.0), point("wirelimit-c", 750, 30.0, 9.0, 17.0),
        point("wirelimit-c-uring", 750, 7.5, 7.5, 15.5),
    ]  # fmt: skip
    rows = {t["target"]: t for t in summarize(points, {})["targets"]}
    cap = rows["ws-mix12: relay capacity >= 90% of the wire limit's"]
    assert cap["measured"] == "relay 500 vs wirelimit-c 500" and cap["met"] is True
    info = [t for t in rows.values() if "io_uring" in t["target"]]
    assert [(t["measured"], t["met"]) for t in info] == [
        ("relay 500 vs wirelimit-c-uring 750", None),
        ("8.5 vs 7.5 us = 1.13x", None),
    ]
    cpu = rows["ws-mix12: relay CPU per message <= 1.5x the limit's (N=750)"]
    assert cpu["measured"] == "8.5 vs 9.0 us = 0.94x"
    machine = next(t for t in rows.values() if "whole machine" in t["target"])
    assert machine["measured"] == "16.0 vs 17.0 us = 0.94x" and machine["met"] is None


@pytest.mark.parametrize("value", ["0", "-2", "three"])
def test_command_line_refuses_bad_repeats(value: str) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--quick", "--repeats", value],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert res.returncode == 2
    assert "--repeats" in res.stderr and res.stdout == ""
