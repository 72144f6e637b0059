"""The processes of a scenario and what is read from them.

- :class:`Simulator`: ``relay simulate --listen 127.0.0.1:0`` (59 bones, 120 Hz);
- :class:`Upstream`: a hostile source (``python -m benchmarks.attacks.hostile KIND``);
- :class:`RelayProc`: ``relay serve --source tcp://127.0.0.1:P --ws 127.0.0.1:0 ...``;
- :class:`HonestProc`: the honest subscribers (``python -m benchmarks.attacks.honest``).

Each is a child process with its output in files of the scenario's directory, ended by
its own PID (SIGTERM, then SIGKILL after a grace). :class:`Probe` reads ``/api/status``
and ``/metrics`` from an address of its own (127.0.3.1), so that an attack from
127.0.0.1 never makes the benchmark's own requests wait in the attacker's queue.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from benchmarks.attacks import wire

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def raise_nofile() -> None:
    """Children inherit the limit: the relay holds thousands of sockets in a flood."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = hard if hard != resource.RLIM_INFINITY else 65536
    if soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))


class Child:
    """A child process writing to ``NAME.out`` and ``NAME.err`` in ``workdir``."""

    def __init__(
        self, name: str, argv: list[str], workdir: Path, *, stdin: bool = False, nice: int = 0
    ) -> None:
        self.name = name
        self.out_path = workdir / f"{name}.out"
        self.err_path = workdir / f"{name}.err"
        self._out: TextIO = self.out_path.open("w")
        self._err: TextIO = self.err_path.open("w")
        self.proc = subprocess.Popen(
            argv,
            cwd=ROOT,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=self._out,
            stderr=self._err,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        if nice:
            with contextlib.suppress(OSError):  # not allowed: it runs at the default
                os.setpriority(os.PRIO_PROCESS, self.proc.pid, nice)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_line(self, pattern: str, within: float = 30.0) -> re.Match[str]:
        """The first stdout line matching ``pattern`` (RuntimeError if the process ends
        or nothing matches in time)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + within
        while time.monotonic() < deadline:
            for line in self.stdout().splitlines():
                if m := rx.search(line):
                    return m
            if not self.alive():
                break
            time.sleep(0.05)
        raise RuntimeError(
            f"{self.name}: no line matching {pattern!r} (exit {self.proc.poll()}):\n"
            f"{self.stdout()[-2000:]}\n{self.stderr()[-3000:]}"
        )

    def stop(self, grace: float = 15.0) -> int | None:
        """SIGTERM, then SIGKILL after ``grace`` seconds; the exit status (None: it was
        killed)."""
        code = self.proc.poll()
        if code is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, signal.SIGTERM)
            try:
                code = self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
                code = None
        self._out.close()
        self._err.close()
        return code


NICE = {"value": -10}
"""The priority of the relay, its source and the honest subscribers (``--nice``), above
the attacker's and the machine's other work: on a shared 2-core machine a starved
simulator sends late and in bunches, a starved reader reads late, and a relay waiting for
a CPU the attacker holds is behind for a reason an attacker on another machine would not
give it. What the relay still waits for is in each row (``relay_cpu_wait_pct``)."""


class Simulator(Child):
    def __init__(self, workdir: Path) -> None:
        argv = [
            PY,
            "-m",
            "relay",
            "simulate",
            "--listen",
            "127.0.0.1:0",
            "--bones",
            "59",
            "--rate",
            "120",
        ]
        super().__init__("simulate", argv, workdir, nice=NICE["value"])
        self.url = self.wait_line(r"listening on (tcp://\S+)")[1]

    def summary(self) -> dict[str, Any]:
        """What it said at its end: ticks, frames missed by slow clients, ticks skipped."""
        m = re.search(r"(\d+) frames missed by slow clients, (\d+) ticks skipped", self.stderr())
        return {"missed": int(m[1]), "skipped": int(m[2])} if m else {}


class Upstream(Child):
    """A hostile Calc source; its summary (what it sent) is its last stdout line."""

    def __init__(self, kind: str, workdir: Path) -> None:
        argv = [PY, "-m", "benchmarks.attacks.hostile", kind]
        # the default priority: an upstream flooding at full speed must not take the
        # relay's CPU as a favoured process would
        super().__init__(f"upstream-{kind}", argv, workdir)
        self.url = self.wait_line(r"listening on (tcp://\S+)")[1]

    def summary(self) -> dict[str, Any]:
        lines = self.stdout().strip().splitlines()
        value: dict[str, Any] = json.loads(lines[-1]) if lines and lines[-1][:1] == "{" else {}
        return value


class RelayProc(Child):
    """``relay serve``; ``port`` is the WebSocket/HTTP port, ``tcp_port`` the first TCP
    listener's."""

    def __init__(self, source: str, workdir: Path, args: tuple[str, ...] = ()) -> None:
        argv = [PY, "-m", "relay", "serve", "--source", source, "--ws", "127.0.0.1:0", *args]
        super().__init__("relay", argv, workdir, nice=NICE["value"])
        self.port = int(self.wait_line(r"websocket\s+ws://127\.0\.0\.1:(\d+)/stream")[1])
        self.tcp_port: int | None = None
        self.config_path: Path | None = None
        if "--tcp" in args or any(a.endswith(".toml") for a in args):
            with contextlib.suppress(RuntimeError):
                self.tcp_port = int(self.wait_line(r"tcp\s+tcp://127\.0\.0\.1:(\d+)", 5)[1])

    def tracebacks(self) -> int:
        log = self.stderr()
        return log.count("Traceback (most recent call last)") + log.count(
            "unexpected internal error"
        )

    def log_lines(self, needle: str) -> list[str]:
        return [line for line in self.stderr().splitlines() if needle in line]

    def cpu_seconds(self) -> float:
        """User + system CPU time so far (from /proc)."""
        try:
            fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def runqueue_wait_s(pid: int) -> float:
    """Seconds the process's main thread (the relay's event loop) has waited for a CPU
    while runnable (schedstat): what other work on the machine took from it."""
    try:
        return int(Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()[1]) / 1e9
    except (OSError, ValueError, IndexError):
        return 0.0


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class RssSampler:
    """The peak RSS of a process, sampled every ``interval`` s in a thread of its own
    (the attack's event loop may be too busy to sample on time)."""

    def __init__(self, pid: int, interval: float = 0.05) -> None:
        self.pid = pid
        self.interval = interval
        self.start = rss_mb(pid) or 0.0
        self.peak = self.start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            value = rss_mb(self.pid)
            if value is not None and value > self.peak:
                self.peak = value

    def stop(self) -> tuple[float, float]:
        self._stop.set()
        self._thread.join(2)
        value = rss_mb(self.pid)
        if value is not None:
            self.peak = max(self.peak, value)
        return self.start, self.peak


class Probe:
    """HTTP reads of the relay's own figures, from the benchmark's status address."""

    def __init__(self, port: int, token: str | None = None) -> None:
        self.port = port
        self.token = token

    def get(
        self, path: str, *, host: str | None = None, token: str | None = None
    ) -> tuple[int, bytes]:
        conn = http.client.HTTPConnection(
            "127.0.0.1", self.port, timeout=10, source_address=(wire.STATUS_ADDRESS, 0)
        )
        headers = {"Host": host or f"127.0.0.1:{self.port}"}
        if token or self.token:
            headers["Authorization"] = f"Bearer {token or self.token}"
        try:
            conn.request("GET", path, headers=headers)
            resp = conn.getresponse()
            return resp.status, resp.read()
        finally:
            conn.close()

    def status(self, within: float = 10.0) -> dict[str, Any]:
        """``/api/status``; a 503 (the waiting pools full of an attack's connections) is
        asked again until ``within`` s have passed."""
        deadline = time.monotonic() + within
        while True:
            try:
                code, body = self.get("/api/status")
            except OSError as exc:
                code, body = 0, str(exc).encode()
            if code == 200:
                value: dict[str, Any] = json.loads(body)
                return value
            if time.monotonic() > deadline:
                raise RuntimeError(f"/api/status answered {code}: {body[:300]!r}")
            time.sleep(0.1)

    def metrics(self) -> str:
        code, body = self.get("/metrics")
        if code != 200:
            raise RuntimeError(f"/metrics answered {code}: {body[:300]!r}")
        return body.decode()


_REFUSED = re.compile(r'^relay_refused_total\{reason="([^"]+)"\} ([0-9.e+]+)$', re.M)


def refused_in_metrics(text: str) -> dict[str, int]:
    return {m[1]: int(float(m[2])) for m in _REFUSED.finditer(text)}


_LOOP_BUCKET = re.compile(r'^relay_loop_busy_seconds_bucket\{le="([^"]+)"\} ([0-9.e+-]+)$', re.M)


def loop_busy_in_metrics(text: str) -> dict[str, float]:
    """The relay's ``relay_loop_busy_seconds`` histogram: cumulative counts by ``le``,
    and ``sum`` (empty when the relay does not export it)."""
    out = {m[1]: float(m[2]) for m in _LOOP_BUCKET.finditer(text)}
    total = metric(text, "relay_loop_busy_seconds_sum")
    if total is not None:
        out["sum"] = total
    return out


def metric(text: str, name: str) -> float | None:
    m = re.search(rf"^{re.escape(name)} ([0-9.e+-]+)$", text, re.M)
    return float(m[1]) if m else None


class HonestProc(Child):
    """The honest subscribers' process; :meth:`mark` opens their window, :meth:`stop`
    closes it and returns their summary."""

    def __init__(
        self, port: int, query: str, n: int, workdir: Path, token: str | None = None
    ) -> None:
        argv = [
            PY,
            "-m",
            "benchmarks.attacks.honest",
            "--url",
            f"ws://127.0.0.1:{port}/stream?{query}",
            "--n",
            str(n),
        ]
        if token:
            argv += ["--token", token]
        super().__init__("honest", argv, workdir, stdin=True, nice=NICE["value"])
        m = self.wait_line(r"^ready (\d+) (\d+) (.*)$", within=60)
        self.connected = int(m[1])
        if self.connected != n:
            self.stop()
            raise RuntimeError(f"only {m[1]} of {n} honest subscribers connected: {m[3]}")

    def _say(self, word: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(word.encode() + b"\n")
        self.proc.stdin.flush()

    def mark(self) -> None:
        self._say("mark")

    def finish(self) -> dict[str, Any]:
        self._say("stop")
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(60)
        self.stop(2)
        for line in reversed(self.stdout().splitlines()):
            if line.startswith("{"):
                value: dict[str, Any] = json.loads(line)
                return value
        raise RuntimeError(f"the honest subscribers gave no summary:\n{self.stderr()[-3000:]}")
