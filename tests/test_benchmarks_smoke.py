"""The benchmark harness still produces figures (not how fast anything is).

Tiny N and 1 s windows: the feeder, each target as its own process (the relay, the
naive relay, the wire-limit senders in Python and C), the load generator, the CPU and
memory readings, the capacity summary and ``python -m benchmarks``'s table and JSON.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from benchmarks import fanout
from benchmarks.__main__ import summarize

ROOT = Path(__file__).resolve().parent.parent
MIX = ("format=json&coords=native", "format=msgpack&coords=native", "format=binary")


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
    assert r["vmhwm_mb"] > 0.0
    assert r["loadgen_cpu_s"] > 0.0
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
) -> fanout.Point:
    p = fanout.Point("smoke", target.name, transport, variants, n)
    fanout.measure(target, feeder, p, warmup=0.3, window=1.0, grace=0.3)
    return p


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
    assert point["messages"] > 0 and point["p99_ms"] is not None
    assert data["summary"]["capacity"]["ws-mix12"]["wirelimit-py"] in (0, 2)
