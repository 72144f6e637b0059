"""The relay as one object: :class:`Relay` builds and binds, runs, and shuts down in phases.

.. code-block:: python

    relay = Relay(settings)      # ServeSettings; config= and load= for SIGHUP
    await relay.start()          # the hub, the source, the publishers, NATS; every
                                 # listener bound (OSError, ValueError: nothing runs)
    code = await relay.serve()   # the supervised tasks until a stop is asked, then
                                 # the phased shutdown; the exit status

``async with Relay(settings) as relay:`` starts it and serves it in a task of its own
until the block ends (tests, benchmarks); ``relay serve`` runs :meth:`Relay.run`, which
also turns a failed start into its exit status. The supervised tasks, each named:

- ``source``: ``source.run(hub)``; the source calls the hub synchronously per frame; an
  input that ends leaves the ring served;
- ``ws``: the WebSocket/HTTP publisher; ``tcp-PORT``: each TCP listener (one that ends
  stops the relay);
- ``hub-watch``: every ``tick_interval``, ``hub.tick(now, lag=...)``, told how late the
  tick is: the stale check and the stall watchdog; and the refusal log's summary;
- ``nats-publish`` when NATS publishing is configured; ``statistics`` every
  ``stats_interval`` seconds.

A stop is asked by SIGTERM or SIGINT, by a task that crashes (exit status 1) or by
:meth:`Relay.stop`. SIGHUP re-reads the configuration (:class:`relay.reload.Reloader`),
SIGUSR1 logs the statistics line, SIGUSR2 turns debug logging on and off. The shutdown
runs in phases within the grace period (relay.lifecycle): stop accepting; close the
WebSockets with 1001; close the TCP subscribers; close the hub; stop the source, the
helpers and NATS. The URLs to open are printed on standard output at start, one line per
listener, with the real port when port 0 was asked.

The parts themselves and :class:`ServeSettings` are ``relay.wiring``'s (the names are
exported here too); the start-up summary and the statistics line are below.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, TextIO, cast

from relay.config import DEFAULT_SOURCE, Settings
from relay.errors import SubscriptionError
from relay.gcpolicy import settle
from relay.hub import Hub
from relay.lifecycle import EXIT_FAILURE, EXIT_OK, EXIT_USAGE, Lifecycle, Phase, periodic
from relay.loopwatch import BUSY
from relay.publish.tcp import TcpPublisher
from relay.publish.websocket import WebSocketPublisher
from relay.reload import Reloader, toggle_debug
from relay.sources.base import Source
from relay.wiring import (
    Parts,
    ServeSettings,
    TcpListen,
    build,
    make_source,
    run_nats,
    run_source,
    watch,
)

__all__ = [
    "Relay",
    "ServeSettings",
    "TcpListen",
    "make_source",
    "startup_summary",
    "statistics_line",
]

logger = logging.getLogger(__name__)


@dataclass
class _Tasks:
    """What :meth:`Relay.serve` runs: the source, the listeners, the helpers."""

    source: list[asyncio.Task[Any]] = field(default_factory=list)
    serving: list[asyncio.Task[Any]] = field(default_factory=list)
    helpers: list[asyncio.Task[Any]] = field(default_factory=list)


class Relay:
    """The source, the hub and the publishers, with one lifecycle (see the module).

    ``config`` (the resolved configuration) and ``load`` (reads it again) make SIGHUP
    reload it; ``source`` replaces the one ``settings.source`` names; ``out`` receives
    the URL lines (default standard output); ``handle_signals=False`` leaves the
    process's signals alone (a relay inside another program)."""

    def __init__(
        self,
        settings: ServeSettings | None = None,
        *,
        config: Settings | None = None,
        load: Callable[[], Settings] | None = None,
        source: Source | None = None,
        out: TextIO | None = None,
        handle_signals: bool = True,
    ) -> None:
        self.settings = settings if settings is not None else ServeSettings()
        self.config = config
        self.life = Lifecycle(self.settings.grace_period)
        self._load = load
        self._given_source = source
        self._out = out
        self._handle_signals = handle_signals
        self._parts: Parts | None = None
        self._tasks: _Tasks | None = None
        self._exit_code: int | None = None
        self._shutdown_lock = asyncio.Lock()
        self._stopped = asyncio.Event()
        self._background: asyncio.Task[int] | None = None
        self._previous: dict[str, float] = {}
        """The statistics line's totals at its last print (periodic and SIGUSR1)."""

    # --- what it is made of ---

    def _built(self) -> Parts:
        if self._parts is None:
            raise RuntimeError("the relay is not started (await relay.start() first)")
        return self._parts

    @property
    def hub(self) -> Hub:
        return self._built().hub

    @property
    def source(self) -> Source:
        return self._built().source

    @property
    def ws(self) -> WebSocketPublisher:
        return self._built().ws

    @property
    def tcp(self) -> list[TcpPublisher]:
        return self._built().tcp

    @property
    def nats(self) -> Any:
        """The NATS publisher, or None."""
        return self._built().nats

    @property
    def exit_code(self) -> int | None:
        """The exit status once the relay has shut down (None before)."""
        return self._exit_code

    def urls(self) -> list[str]:
        """One line per listener, as printed at start."""
        return self._built().urls()

    # --- the lifecycle ---

    async def start(self) -> None:
        """Build the hub, the source and the publishers and bind every listener; print
        the URLs and log the start-up summary. Nothing runs yet.

        Raises OSError when a port cannot be bound, SubscriptionError for a bad
        fixed-profile TCP listener, ValueError for a bad source URL; what was bound is
        closed again and the signals are left as they were."""
        if self._parts is not None or self._exit_code is not None:
            raise RuntimeError("the relay was started already")
        if self._handle_signals:
            self.life.install_signal_handlers()
        try:
            self._parts = await build(self.settings, self._given_source)
        except BaseException:
            if self._handle_signals:
                self.life.restore_signal_handlers()
            raise
        self._announce()

    async def serve(self) -> int:
        """Run the supervised tasks until a stop is asked (a signal, a crash,
        :meth:`stop`), then shut down; the exit status (relay.lifecycle). Starts the
        relay first when :meth:`start` was not called; cancelled, it shuts down before
        the cancellation goes on."""
        if self._parts is None:
            await self.start()
        if self._tasks is not None or self._exit_code is not None:
            raise RuntimeError("the relay was served already")
        parts = self._built()
        self._tasks = self._spawn(parts)
        if self._handle_signals:
            self._install_actions(parts)
        try:
            await self.life.wait_stop()
        except asyncio.CancelledError:  # the caller gave up: still leave nothing running
            await self.shutdown()
            raise
        return await self.shutdown()

    def stop(self) -> None:
        """Ask for the shutdown (:meth:`serve` then runs it and returns)."""
        self.life.request_stop("stop requested")

    async def shutdown(self) -> int:
        """Run the shutdown phases within the grace period (once: a second call waits
        for the first and returns the same status); the exit status."""
        self.life.request_stop("shutdown requested")
        async with self._shutdown_lock:
            if self._exit_code is None:
                self._exit_code = await self._shut_down()
                self._stopped.set()
        return self._exit_code

    async def wait_stopped(self) -> int:
        """Wait until the relay has shut down, for whatever reason; the exit status."""
        await self._stopped.wait()
        assert self._exit_code is not None
        return self._exit_code

    async def run(self) -> int:
        """What ``relay serve`` runs: start, serve, shut down; the exit status. A start
        that fails is logged: status 1 for a port that cannot be bound, 2 for a bad
        listener profile or source URL."""
        try:
            await self.start()
        except OSError as exc:
            logger.error("cannot start: %s", exc)
            return EXIT_FAILURE
        except (SubscriptionError, ValueError) as exc:
            logger.error("cannot start: %s", exc)
            return EXIT_USAGE
        settle()  # what start-up made is never traversed by a collection again
        BUSY.reset()  # the loop's busy stretches from here on, start-up's left out
        return await self.serve()

    async def __aenter__(self) -> Relay:
        await self.start()
        self._background = asyncio.create_task(self.serve(), name="relay")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.stop()
            if self._background is not None:
                await self._background
        finally:
            if self._handle_signals:
                self.life.restore_signal_handlers()

    # --- the parts of the lifecycle ---

    def _announce(self) -> None:
        stream = self._out if self._out is not None else sys.stdout
        for line in self.urls():
            print(f"relay: {line}", file=stream, flush=True)
        if self.hub.source_kind == "sim" and self.settings.source == DEFAULT_SOURCE:
            print(
                "relay: streaming the built-in simulated performer (no source configured); "
                "open the dashboard URL above",
                file=stream,
                flush=True,
            )
        logger.info("%s", startup_summary(self, self.config))
        for spec, listener in zip(self.settings.tcp, self.tcp, strict=True):
            if spec.options is not None and self.ws.policy.requires_token:
                logger.warning(
                    "TCP fixed-profile listener %s has no handshake to present a token: "
                    "with tokens required it refuses every client",
                    listener.url,
                )

    def _spawn(self, parts: Parts) -> _Tasks:
        life = self.life
        tasks = _Tasks()
        tasks.source.append(asyncio.create_task(run_source(parts), name="source"))
        life.watch(tasks.source[0], essential=False)  # an ended input leaves the ring served
        tasks.serving.append(asyncio.create_task(parts.ws.serve_forever(), name="ws"))
        if parts.foxglove is not None:
            foxglove = parts.foxglove.serve_forever()
            tasks.serving.append(asyncio.create_task(foxglove, name="foxglove"))
        for listener in parts.tcp:
            name = f"tcp-{listener.port}"
            tasks.serving.append(asyncio.create_task(listener.serve_forever(), name=name))
        for task in tasks.serving:
            life.watch(task)
        ticks = watch(parts.hub, self.settings.tick_interval, parts.ws.policy)
        tasks.helpers.append(asyncio.create_task(ticks, name="hub-watch"))
        if parts.nats is not None:
            tasks.helpers.append(asyncio.create_task(run_nats(parts.nats), name="nats-publish"))
        stats = periodic(self.settings.stats_interval, self._log_statistics)
        tasks.helpers.append(asyncio.create_task(stats, name="statistics"))
        for task in tasks.helpers:
            life.watch(task, essential=False)
        return tasks

    def _log_statistics(self, prefix: str = "") -> None:
        logger.info("%s%s", prefix, statistics_line(self, self._previous))

    def _install_actions(self, parts: Parts) -> None:
        """SIGHUP, SIGUSR1 and SIGUSR2 get their actions."""
        life = self.life
        if self._load is not None and self.config is not None:
            reloader = Reloader(parts.hub, parts.ws.policy, self._load, self.config)
            life.on_signal(signal.SIGHUP, lambda: reloader.reload(life))
        else:
            life.on_signal(
                signal.SIGHUP, lambda: logger.info("SIGHUP: no configuration file to reload")
            )
        life.on_signal(signal.SIGUSR1, lambda: self._log_statistics("SIGUSR1: "))
        life.on_signal(signal.SIGUSR2, toggle_debug)

    async def _shut_down(self) -> int:
        parts = self._parts
        if parts is None:
            return EXIT_OK  # never started: nothing to stop
        tasks = self._tasks if self._tasks is not None else _Tasks()

        async def stop_accepting() -> None:
            for publisher in parts.publishers():
                publisher.stop_accepting()
            for listener in parts.tcp:
                listener.stop_accepting()

        async def close_websockets() -> None:
            await asyncio.gather(*(publisher.close() for publisher in parts.publishers()))

        async def close_tcp() -> None:
            await asyncio.gather(*(listener.close() for listener in parts.tcp))

        async def close_hub() -> None:
            parts.hub.close_all()
            for output in parts.outputs:  # a recorder flushes its file: not on the loop
                await asyncio.to_thread(output.close)
            if tasks.serving:
                await asyncio.wait(tasks.serving)

        async def stop_source() -> None:
            await _end_tasks([*tasks.source, *tasks.helpers])
            if parts.nats is not None:
                await parts.nats.close()

        clean = await self.life.shutdown(
            [
                Phase("stop accepting", stop_accepting),
                Phase("close WebSockets (1001)", close_websockets),
                Phase("close TCP subscribers", close_tcp),
                Phase("close the hub", close_hub),
                Phase("stop the source", stop_source),
            ],
            leftovers=[*tasks.source, *tasks.serving, *tasks.helpers],
        )
        life = self.life
        code = life.exit_code
        if life.crashed:
            logger.error("relay stopped after a failure (exit %d)", code)
        else:
            logger.log(
                logging.INFO if clean else logging.WARNING,
                "relay stopped%s%s (exit %d)",
                f" on {life.signal.name}" if life.signal is not None else "",
                "" if clean else ", not cleanly",
                code,
            )
        return code


async def _end_tasks(tasks: Sequence[asyncio.Task[Any]]) -> None:
    for task in tasks:
        task.cancel()
    if tasks:
        await asyncio.wait(tasks)


# --- what the log says of a running relay -----------------------------------------------


def startup_summary(relay: Relay, config: Settings | None = None) -> str:
    """The one INFO line at start: version, source, listeners, security, limits."""
    from relay import __version__
    from relay.fanout import BACKEND as FANOUT_BACKEND
    from relay.fanout import MODE as FANOUT_MODE

    policy = relay.ws.policy
    listeners = [relay.ws.url, *(f"{t.url} ({t.kind})" for t in relay.tcp)]
    tls = sum(1 for x in (relay.settings.ws_ssl, *(t.ssl for t in relay.settings.tcp)) if x)
    parts = [
        f"relay {__version__} started",
        f"session {relay.hub.session}",
        f"source {relay.source.url} ({relay.hub.source_kind})",
        "listening on " + ", ".join(listeners),
        "tokens required" if policy.requires_token else "no tokens",
        f"{tls} TLS listener(s)",
        f"limits {policy.max_connections} connections, "
        f"{policy.max_connections_per_address} per address",
        f"grace {relay.settings.grace_period:g} s",
        f"fan-out {FANOUT_MODE}" + (f" ({FANOUT_BACKEND})" if FANOUT_MODE == "C" else ""),
    ]
    if config is not None:
        parts.append(f"log {config.logging.level}/{config.logging.format}")
    return "; ".join(parts)


def statistics_line(relay: Relay, previous: dict[str, float]) -> str:
    """The periodic statistics line: totals, and what changed since the last line
    (``previous`` holds the totals of that line and is updated)."""
    # the relay's one reader of the hub's statistics snapshot, as its dict
    stats = relay.hub.statistics().as_dict()
    src: Any = stats.get("source") or {}
    access = relay.ws.policy.statistics()
    refused: Any = access.get("refused") or {}
    now = {
        "frames_in": float(src.get("frames_in") or 0),
        "frames_sent": float(cast(Any, stats.get("frames_sent")) or 0),
        "frames_dropped": float(cast(Any, stats.get("frames_dropped")) or 0),
    }
    delta = {k: v - previous.get(k, 0.0) for k, v in now.items()}
    previous.update(now)
    rate = src.get("rate_hz")
    rate_text = f" {float(rate):.1f} Hz" if isinstance(rate, int | float) else ""
    subs: Any = stats.get("subscribers") or []
    discarded = sum(int(v) for v in (src.get("discarded_bytes") or {}).values())
    return (
        f"statistics: source {src.get('state')}{rate_text}; "
        f"frames in {int(now['frames_in'])} (+{int(delta['frames_in'])}), "
        f"sent +{int(delta['frames_sent'])}, dropped +{int(delta['frames_dropped'])}; "
        f"subscribers {len(subs)}, connections {access.get('connections')}, "
        f"refused {sum(int(v) for v in refused.values())}; "
        f"reconnects {src.get('reconnects', 0)}, discarded bytes {discarded}"
    )
