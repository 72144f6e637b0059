"""One scenario, start to end: its processes, the honest window, the attack, the figures.

A round of a scenario is:

1. its source in a process of its own (``relay simulate``, 59 bones, 120 Hz, or a hostile
   upstream), ``relay serve`` in another, connected to it;
2. the honest subscribers in a third (:mod:`benchmarks.attacks.honest`), then their
   window opens and the attack runs in this process (bounded in time);
3. the window closes; the relay's slots are read once the attackers have gone (held
   after = what is still held when only the benchmark's own status request is there);
4. refusals (``/api/status`` ``access.refused`` and the hub's ``variants_refused``, and
   ``/metrics`` ``relay_refused_total``) as differences over the round, the relay's RSS
   at the start of the window and its peak, tracebacks in its log, its exit status
   after SIGTERM.

Rounds repeat all of it with fresh processes; the row holds medians (tracebacks and held
slots: the sum and the worst) and every round's own figures.
"""

from __future__ import annotations

import asyncio
import os
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.attacks import wire
from benchmarks.attacks.procs import (
    HonestProc,
    Probe,
    RelayProc,
    RssSampler,
    Simulator,
    Upstream,
    loop_busy_in_metrics,
    raise_nofile,
    refused_in_metrics,
    runqueue_wait_s,
)
from benchmarks.attacks.verdicts import Check, delivery_checks, judge, merge

__all__ = [
    "HONEST_QUERY",
    "Check",
    "Ctx",
    "Scenario",
    "delivery_checks",
    "run_scenario",
    "spread",
]

HONEST_QUERY = "coords=unity&bones=body&fields=position,quaternion"
"""The honest subscribers' one contract: 21 bones in Unity's frame, ~1.8 KB JSON a frame."""
TOKEN = "the-right-token-0123456789abcdef"


@dataclass
class Ctx:
    """What an attack gets: the relay, a probe, its sizes, and where its figures go."""

    quick: bool
    window: float
    relay: RelayProc
    probe: Probe
    honest_n: int
    token: str | None = None
    figures: dict[str, Any] = field(default_factory=dict)
    upstream: Upstream | None = None
    honest_summary: dict[str, Any] = field(default_factory=dict)

    @property
    def port(self) -> int:
        return self.relay.port

    def size(self, full: int, quick: int) -> int:
        return quick if self.quick else full

    async def status(self) -> dict[str, Any]:
        return await asyncio.to_thread(self.probe.status)

    async def new_client_ms(self, within: float = 5.0) -> float | None:
        """Milliseconds from connect to a new client's hello (None: no 101 in time)."""
        t0 = time.monotonic()
        extra = f"Authorization: Bearer {self.token}\r\n" if self.token else ""
        try:
            sock = await wire.raw_connect(self.port, wire.PROBE_ADDRESS, within=within)
        except (OSError, TimeoutError):
            return None
        try:
            await wire.send(sock, wire.handshake("/stream?bones=Hips", extra=extra))
            head, rest = await wire.read_head(sock, within)
            if wire.status_of(head) != 101:
                return None
            buf = bytearray(rest)
            loop = asyncio.get_running_loop()
            async with asyncio.timeout(within):
                while not (frames := wire.parse_frames(buf)):
                    chunk = await loop.sock_recv(sock, 65536)
                    if not chunk:
                        return None
                    buf += chunk
            if b'"hello"' not in frames[0][2]:
                return None
        except (OSError, TimeoutError):
            return None
        finally:
            sock.close()
        return 1000.0 * (time.monotonic() - t0)

    async def probe_handshakes(self, until: float, every: float = 0.1) -> dict[str, Any]:
        """New clients one after another (each ``every`` s) until ``until`` (monotonic):
        how many were answered 101 with their hello, and how long each took."""
        times: list[float] = []
        failed = 0
        while time.monotonic() < until:
            t0 = time.monotonic()
            ms = await self.new_client_ms()
            if ms is None:
                failed += 1
            else:
                times.append(ms)
            await asyncio.sleep(max(0.0, every - (time.monotonic() - t0)))
        return {"handshakes": len(times) + failed, "answered_101": len(times), **spread(times)}


def spread(ms: list[float], prefix: str = "handshake") -> dict[str, float | None]:
    """p50, p99 and max of a list of milliseconds."""
    values = sorted(ms)

    def at(q: float) -> float | None:
        return round(values[min(len(values) - 1, int(q * len(values)))], 1) if values else None

    return {
        f"{prefix}_p50_ms": at(0.5),
        f"{prefix}_p99_ms": at(0.99),
        f"{prefix}_max_ms": round(values[-1], 1) if values else None,
    }


Attack = Callable[[Ctx], Awaitable[None]]


@dataclass(frozen=True)
class Scenario:
    name: str
    what: str
    attack: Attack
    checks: tuple[Check, ...] = ()
    relay_args: tuple[str, ...] = ()
    config: str | None = None
    """TOML for ``--config`` (written to the round's directory)."""
    tokens: bool = False
    """Run the relay with ``--token-file`` (the honest subscribers present the token)."""
    upstream: str | None = None
    """A hostile upstream kind (benchmarks.attacks.upstream) instead of the simulator."""
    honest_query: str = HONEST_QUERY
    warm: float = 0.0
    """Seconds of streaming before the honest subscribers join (to fill the ring)."""
    rounds: int = 1
    """Rounds in a full run (medians over them)."""
    post: Callable[[Ctx, dict[str, Any]], None] | None = None
    """Called with the round's row once the honest summary and the upstream's are in."""


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    keys = set(after) | set(before)
    out = {k: int(after.get(k, 0)) - int(before.get(k, 0)) for k in sorted(keys)}
    return {k: v for k, v in out.items() if v}


def _refused(status: dict[str, Any]) -> dict[str, int]:
    access = status.get("access") or {}
    refused = {str(k): int(v) for k, v in (access.get("refused") or {}).items()}
    refused["variants"] = int(status.get("variants_refused") or 0)
    return refused


def _ingest(after: dict[str, Any], before: dict[str, Any]) -> dict[str, int]:
    """What the relay did not send live over the round: frames superseded in one read
    (it was behind), shed by the hub, dropped for subscribers that could not take them."""

    def get(s: dict[str, Any], *path: str) -> int:
        value: Any = s
        for p in path:
            value = value.get(p) if isinstance(value, dict) else None
        return int(value or 0)

    return {
        "frames_in": get(after, "source", "frames_in") - get(before, "source", "frames_in"),
        "superseded": get(after, "source", "superseded") - get(before, "source", "superseded"),
        "shed": get(after, "frames_shed") - get(before, "frames_shed"),
        "dropped": get(after, "frames_dropped") - get(before, "frames_dropped"),
    }


async def _wait_free(probe: Probe, within: float) -> dict[str, Any]:
    """Wait until no subscribed connection, no waiting one but the status request's own
    and no hub subscriber is held, or ``within`` s; the last status read."""
    deadline = time.monotonic() + within
    while True:
        status = await asyncio.to_thread(probe.status)
        access = status.get("access") or {}
        free = access.get("connections", 0) == 0 and access.get("pending", 0) <= 1
        if (free and not status.get("subscribers")) or time.monotonic() > deadline:
            return status
        await asyncio.sleep(0.2)


def _wait_live(probe: Probe, within: float = 15.0) -> None:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if probe.status().get("source", {}).get("state") == "live":
            return
        time.sleep(0.1)
    raise RuntimeError("the relay's source never became live")


def _relay_args(sc: Scenario, workdir: Path) -> tuple[list[str], str | None]:
    """``relay serve``'s arguments for ``sc`` (its configuration and token files written
    to ``workdir``) and the token the honest subscribers present."""
    args = list(sc.relay_args)
    if sc.config is not None:
        cfg = workdir / "relay.toml"
        cfg.write_text(sc.config)
        args = ["--config", str(cfg), *args]
    if not sc.tokens:
        return args, None
    tokens = workdir / "tokens"
    tokens.write_text(f"# the benchmark's token\n{TOKEN}\n")
    return [*args, "--token-file", str(tokens)], TOKEN


@dataclass
class Reading:
    """The relay's figures at one moment."""

    status: dict[str, Any]
    refused_metrics: dict[str, int]
    loop_busy: dict[str, float]
    """``relay_loop_busy_seconds``: cumulative counts by ``le``, and ``sum``."""
    cpu: float
    wait: float
    t: float
    load: float

    @classmethod
    def of(cls, relay: RelayProc, probe: Probe, status: dict[str, Any] | None = None) -> Reading:
        status = status if status is not None else probe.status()
        text = probe.metrics()
        return cls(
            status,
            refused_in_metrics(text),
            loop_busy_in_metrics(text),
            relay.cpu_seconds(),
            runqueue_wait_s(relay.pid),
            time.monotonic(),
            os.getloadavg()[0],
        )


def run_round(
    sc: Scenario, quick: bool, workdir: Path, window: float | None = None
) -> dict[str, Any]:
    raise_nofile()
    window = window or (3.0 if quick else 20.0)
    honest_n = 5 if quick else 100
    args, token = _relay_args(sc, workdir)
    source = Upstream(sc.upstream, workdir) if sc.upstream else Simulator(workdir)
    relay: RelayProc | None = None
    honest: HonestProc | None = None
    try:
        relay = RelayProc(source.url, workdir, tuple(args))
        if sc.config is not None:
            relay.config_path = workdir / "relay.toml"
        probe = Probe(relay.port, token)
        _wait_live(probe)
        time.sleep(sc.warm if not quick else min(sc.warm, 1.0))
        honest = HonestProc(relay.port, sc.honest_query, honest_n, workdir, token)
        upstream = source if isinstance(source, Upstream) else None
        ctx = Ctx(quick, window, relay, probe, honest_n, token, upstream=upstream)
        time.sleep(0.5)  # the honest ones in their stride before the window opens
        before = Reading.of(relay, probe)
        rss = RssSampler(relay.pid)
        honest.mark()
        asyncio.run(_bounded(sc.attack(ctx), window * 6 + 60))
        ctx.honest_summary = honest.finish()
        honest = None
        end = Reading.of(relay, probe, status={})
        rss_start, rss_peak = rss.stop()
        after = Reading.of(relay, probe, asyncio.run(_wait_free(probe, 15.0)))
        row = _row(ctx, before, end, after)
        row.update(rss_start_mb=round(rss_start, 1), rss_peak_mb=round(rss_peak, 1))
        row["relay_alive"] = relay.alive()
    finally:
        if honest is not None:
            honest.stop(2)
        code = relay.stop() if relay is not None else None
        source.stop(5)
    if isinstance(source, Simulator):
        row["simulator"] = source.summary()
    else:  # a hostile upstream keeps no schedule to measure from
        row["source_p99_ms"] = row["source_max_ms"] = None
    row["relay_exit"] = code
    row["tracebacks"] = relay.tracebacks()
    if code != 0 or row["tracebacks"]:
        row["relay_log_tail"] = relay.stderr()[-3000:]
    if sc.post is not None:
        sc.post(ctx, row)
    return row


def _row(ctx: Ctx, before: Reading, end: Reading, after: Reading) -> dict[str, Any]:
    """A round's figures: the honest window's (``before`` to ``end``), and what the relay
    counted and still held once the attackers had gone (``after``)."""
    summary = ctx.honest_summary
    seconds = max(end.t - before.t, 1e-9)
    access = after.status.get("access") or {}
    return {
        "honest": ctx.honest_n,
        "delivered_pct": _pct(summary.get("worst_delivered")),
        "mean_delivered_pct": _pct(summary.get("mean_delivered")),
        "p50_ms": summary.get("p50_ms"),
        "p99_ms": summary.get("p99_ms"),
        "p999_ms": summary.get("p999_ms"),
        "max_ms": summary.get("max_ms"),
        "source_p99_ms": summary.get("source_p99_ms"),
        "source_max_ms": summary.get("source_max_ms"),
        "honest_closed": summary.get("closed"),
        "honest_first_closed": summary.get("first_closed"),
        "honest_bad": summary.get("bad"),
        "source_hz_seen": _round(summary.get("source_hz_seen"), 1),
        "honest_missing_runs": missing_runs(summary),
        "window_s": round(seconds, 1),
        "relay_cpu_pct": round(100.0 * (end.cpu - before.cpu) / seconds, 1),
        "relay_cpu_wait_pct": round(100.0 * (end.wait - before.wait) / seconds, 1),
        **loop_held(before.loop_busy, end.loop_busy, seconds),
        "refused": _delta(_refused(after.status), _refused(before.status)),
        "refused_metrics": _delta(after.refused_metrics, before.refused_metrics),
        "held_after": {
            "connections": int(access.get("connections", 0)),
            "pending": max(0, int(access.get("pending", 0)) - 1),
            "subscribers": len(after.status.get("subscribers") or []),
        },
        "ingest": _ingest(after.status, before.status),
        "evicted": int(access.get("evicted", 0)) - int(before.status["access"].get("evicted", 0)),
        "stalled_closed": int(after.status.get("stalled_closed", 0))
        - int(before.status.get("stalled_closed", 0)),
        "load_avg": [round(before.load, 2), round(end.load, 2)],
        "figures": ctx.figures,
    }


def loop_held(before: dict[str, float], end: dict[str, float], seconds: float) -> dict[str, Any]:
    """In the honest window: the share of time the relay's event loop was busy, and how
    often it went 5 and 10 ms without looking at its sockets (a frame sent then waits
    in the kernel for the rest of the stretch). None when the relay exports no figures."""
    if "+Inf" not in before or "+Inf" not in end:
        return {"loop_busy_pct": None, "loop_held_5ms": None, "loop_held_10ms": None}

    def over(le: str) -> int:
        return int((end["+Inf"] - end[le]) - (before["+Inf"] - before[le]))

    return {
        "loop_busy_pct": round(100.0 * (end["sum"] - before["sum"]) / seconds, 1),
        "loop_held_5ms": over("0.005"),
        "loop_held_10ms": over("0.01"),
    }


async def _bounded(attack: Awaitable[None], limit: float) -> None:
    async with asyncio.timeout(limit):
        await attack


def missing_runs(summary: dict[str, Any], limit: int = 8) -> list[list[int]]:
    """The worst subscriber's missing frames as [first index, count] runs (the first
    ``limit``), relative to the window's first frame."""
    subs = summary.get("subscribers") or []
    if not subs:
        return []
    worst = min(subs, key=lambda s: s["delivered"] if s["delivered"] is not None else 2.0)
    runs: list[list[int]] = []
    lo = int(summary.get("lo") or 0)
    for i in worst["missing"]:
        if runs and runs[-1][0] + runs[-1][1] == i - lo:
            runs[-1][1] += 1
        else:
            runs.append([i - lo, 1])
    return runs[:limit]


def _pct(x: object) -> float | None:
    return round(100.0 * x, 3) if isinstance(x, float | int) else None


def _round(x: object, digits: int) -> float | None:
    return round(float(x), digits) if isinstance(x, float | int) else None


def run_scenario(
    sc: Scenario, quick: bool, rounds: int | None = None, window: float | None = None
) -> dict[str, Any]:
    count = rounds or (1 if quick else sc.rounds)
    results = []
    for k in range(count):
        with tempfile.TemporaryDirectory(prefix=f"attacks-{sc.name}-") as tmp:
            t0 = time.monotonic()
            try:
                results.append(run_round(sc, quick, Path(tmp), window))
            except Exception as exc:
                log = Path(tmp) / "relay.err"
                return {
                    "scenario": sc.name,
                    "what": sc.what,
                    "error": f"{type(exc).__name__}: {exc}",
                    "relay_log_tail": log.read_text()[-2000:] if log.exists() else "",
                    "verdict": "FAIL",
                }
            r = results[-1]
            print(f"attacks: {sc.name} round {k + 1}/{count}: delivered {r['delivered_pct']}%, "
                  f"p99 {r['p99_ms']} ms, relay CPU {r['relay_cpu_pct']}% (waiting "
                  f"{r['relay_cpu_wait_pct']}%), {time.monotonic() - t0:.0f} s",
                  file=sys.stderr, flush=True)  # fmt: skip
    row = {"scenario": sc.name, "what": sc.what, **merge(results)}
    return judge(sc.checks, row)
