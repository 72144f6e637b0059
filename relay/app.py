"""``relay serve``: the source, the hub and the publishers, wired together.

``serve(settings)`` is the whole relay as one coroutine, built from a small frozen
:class:`ServeSettings`; ``start(settings)`` builds and binds everything and hands back a
:class:`RunningRelay` (for tests, and for a caller that adds its own lifecycle:
configuration file, signals, ordered shutdown). Every task runs under one
``asyncio.TaskGroup`` and has a name:

- ``source``: ``source.run(hub)``; the source calls the hub synchronously per frame;
- ``ws``: the WebSocket/HTTP publisher; ``tcp-PORT``: each TCP listener;
- ``hub-watch``: every ``tick_interval``, ``hub.tick(now)``: the stale check and the
  stall watchdog.

The URLs to open are printed on standard output at start, one line per listener, with
the real port when port 0 was asked.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib
import logging
import ssl
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from relay.hub import Hub
from relay.publish.http import DEFAULT_STATIC
from relay.publish.tcp import DEFAULT_WRITE_LIMIT, TcpPublisher
from relay.publish.websocket import WebSocketPublisher
from relay.ring import Ring
from relay.security import AccessPolicy
from relay.sources.base import Source, SourceState
from relay.subscription import SubscriptionError

logger = logging.getLogger(__name__)

DEFAULT_SOURCE = "sim://?bones=59&rate=120&motion=walk&avatars=1"
DEFAULT_WS = "127.0.0.1:7300"


@dataclass(frozen=True)
class TcpListen:
    """One TCP listener: ``options`` (a query string) for a fixed profile, None for a
    negotiated one."""

    host: str = "127.0.0.1"
    port: int = 7303
    options: str | None = None
    ssl: ssl.SSLContext | None = None


@dataclass(frozen=True)
class ServeSettings:
    """What ``relay serve`` needs; the configuration file maps onto it."""

    source: str = DEFAULT_SOURCE
    ws_host: str = "127.0.0.1"
    ws_port: int = 7300
    tcp: tuple[TcpListen, ...] = ()
    ring_frames: int = 1024
    ring_seconds: float | None = None
    stale_after: float | None = None
    """Seconds without frames before the source is ``stale`` (None: 0.5 s or 6 frame
    intervals, whichever is longer)."""
    stall_after: float = 2.0
    """Seconds a subscriber may stay unwritable before it is closed (1013 / abort)."""
    write_limit: int = DEFAULT_WRITE_LIMIT
    send_buffer: int | None = None
    policy: AccessPolicy | None = None
    ws_ssl: ssl.SSLContext | None = None
    static_dir: Path | None = DEFAULT_STATIC
    tick_interval: float = 0.05
    ping_interval: float | None = 20.0
    nats: Any = None
    """``relay.config.NatsSettings``: publish every frame on NATS when it has servers."""


@dataclass
class RunningRelay:
    """Everything ``start`` built, bound and ready to run."""

    settings: ServeSettings
    hub: Hub
    source: Source
    ws: WebSocketPublisher
    tcp: list[TcpPublisher] = field(default_factory=list)
    nats: Any = None
    """The ``relay.publish.nats.NatsPublisher`` when NATS publishing is configured."""

    def urls(self) -> list[str]:
        """One line per listener, as printed at start."""
        lines = [f"dashboard  {self.ws.http_url}", f"websocket  {self.ws.url}"]
        for listener in self.tcp:
            lines.append(f"tcp        {listener.url}  ({listener.kind})")
        return lines

    def status_extra(self) -> dict[str, object]:
        listeners: list[dict[str, object]] = [
            {"url": self.ws.url, "kind": "websocket", "connections": self.ws.connections}
        ]
        listeners.extend(listener.statistics() for listener in self.tcp)
        out: dict[str, object] = {"listeners": listeners}
        stats = getattr(self.ws.policy, "statistics", None)
        if stats is not None:
            out["access"] = stats()
        if self.nats is not None:
            out["nats"] = self.nats.statistics()
        return out


def make_source(url: str) -> Source:
    """The source for ``url``, from ``relay.sources.factory`` (imported on first use)."""
    try:
        factory = importlib.import_module("relay.sources.factory")
    except ModuleNotFoundError as exc:
        if exc.name != "relay.sources.factory":
            raise
        raise SystemExit(
            f"relay serve: cannot open source {url!r}: relay.sources.factory is not "
            "installed yet (the sources issue provides source_from_url)"
        ) from None
    source: Source = factory.source_from_url(url)
    return source


async def start(settings: ServeSettings, *, source: Source | None = None) -> RunningRelay:
    """Build the hub and the publishers and bind every listener (nothing runs yet).

    Raises SubscriptionError for a bad fixed-profile TCP listener, OSError when a port
    cannot be bound, ValueError for a bad source URL."""
    if source is None:
        source = make_source(settings.source)
    hub = Hub(
        Ring(max_frames=settings.ring_frames, max_seconds=settings.ring_seconds),
        stale_after=settings.stale_after,
        stall_after=settings.stall_after,
        clock=time.time,
    )
    hub.attach_source(source)
    policy = settings.policy or AccessPolicy()
    relay: RunningRelay | None = None

    def status_extra() -> dict[str, object]:
        return relay.status_extra() if relay is not None else {}

    ws = WebSocketPublisher(
        hub,
        settings.ws_host,
        settings.ws_port,
        policy=policy,
        ssl=settings.ws_ssl,
        static_dir=settings.static_dir,
        write_limit=settings.write_limit,
        send_buffer=settings.send_buffer,
        ping_interval=settings.ping_interval,
        status_extra=status_extra,
    )
    listeners = [
        TcpPublisher(
            hub,
            spec.host,
            spec.port,
            options=spec.options,
            policy=policy,
            ssl=spec.ssl,
            write_limit=settings.write_limit,
            send_buffer=settings.send_buffer,
        )
        for spec in settings.tcp
    ]
    await ws.start()
    try:
        for listener in listeners:
            await listener.start()
    except BaseException:
        await ws.close()
        for listener in listeners:
            await listener.close()
        raise
    relay = RunningRelay(settings, hub, source, ws, listeners)
    _wire_nats(relay)
    return relay


def _wire_nats(relay: RunningRelay) -> None:
    """The NATS publisher (issue 8) when configured, and NATS counters in /metrics."""
    from relay.publish.nats import NatsCollector, publisher_from_settings

    nats_settings = relay.settings.nats
    if nats_settings is not None and nats_settings.servers:
        relay.nats = publisher_from_settings(relay.hub, nats_settings)
        relay.nats.attach()
        logger.info(
            "publishing on NATS %s: %s", relay.nats.link.conn.describe(), relay.nats.subjects
        )
    source_stats = relay.source.statistics if relay.hub.source_kind == "nats" else None
    publisher_stats = relay.nats.statistics if relay.nats is not None else None
    if source_stats is not None or publisher_stats is not None:
        collector = NatsCollector(publisher=publisher_stats, source=source_stats)
        relay.ws.routes.registry.register(collector)


async def _run_nats(relay: RunningRelay) -> None:
    """The NATS publisher; a failure is logged and it starts again: NATS never stops
    the relay serving its own subscribers."""
    while True:
        try:
            await relay.nats.run()
        except Exception:
            logger.exception("NATS publisher failed; starting it again in 1 s")
        await asyncio.sleep(1.0)


async def _run_source(relay: RunningRelay) -> None:
    hub = relay.hub
    try:
        await relay.source.run(hub)
    except asyncio.CancelledError:
        raise
    except Exception as exc:
        hub.set_source_state(SourceState.ENDED, f"source failed: {exc}")
        raise
    if hub.state is not SourceState.ENDED:
        hub.set_source_state(SourceState.ENDED, "input ended")
    logger.info("source %s ended; still serving what the ring holds", relay.source.url)


async def _watch(hub: Hub, interval: float) -> None:
    while True:
        await asyncio.sleep(interval)
        hub.tick(time.time())


async def run_relay(relay: RunningRelay) -> None:
    """Run a started relay until cancelled; closes every subscriber on the way out."""
    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(_run_source(relay), name="source")
            tg.create_task(relay.ws.serve_forever(), name="ws")
            for listener in relay.tcp:
                tg.create_task(listener.serve_forever(), name=f"tcp-{listener.port}")
            tg.create_task(_watch(relay.hub, relay.settings.tick_interval), name="hub-watch")
            if relay.nats is not None:
                tg.create_task(_run_nats(relay), name="nats-publish")
    finally:
        relay.hub.close_all()
        await relay.ws.close()
        for listener in relay.tcp:
            await listener.close()


async def serve(
    settings: ServeSettings,
    *,
    source: Source | None = None,
    out: TextIO | None = None,
    ready: Callable[[RunningRelay], None] | None = None,
) -> None:
    """The relay: start everything, print the URLs, run until cancelled."""
    relay = await start(settings, source=source)
    stream = out if out is not None else sys.stdout
    for line in relay.urls():
        print(f"relay: {line}", file=stream, flush=True)
    logger.info(
        "relay serving source %s (%s) to %d listener(s)",
        relay.source.url,
        relay.hub.source_kind,
        1 + len(relay.tcp),
    )
    if ready is not None:
        ready(relay)
    await run_relay(relay)


# -- command line ----------------------------------------------------------------------


def _hostport(value: str, flag: str) -> tuple[str, int]:
    from relay.config import parse_hostport

    try:
        return parse_hostport(value)
    except ValueError as exc:
        raise SystemExit(f"relay serve: {flag} {value}: {exc}") from None


def settings_from_args(args: argparse.Namespace) -> ServeSettings:
    """The ServeSettings of the command line (SystemExit with a message when bad)."""
    ws_host, ws_port = _hostport(args.ws, "--ws")
    tcp: list[TcpListen] = []
    for value in args.tcp or ():
        listen, sep, options = value.partition("?")
        host, port = _hostport(listen, "--tcp")
        tcp.append(TcpListen(host, port, options if sep else None))
    policy = AccessPolicy()
    if args.token_file:
        from relay.security import read_token_file

        try:
            tokens = read_token_file(args.token_file)
            policy = AccessPolicy(tokens=tokens)
        except TypeError:  # pragma: no cover - an access policy without tokens
            raise SystemExit("relay serve: --token-file is not supported yet") from None
        except Exception as exc:
            raise SystemExit(f"relay serve: --token-file: {exc}") from None
    if args.ring_frames < 2:
        raise SystemExit("relay serve: --ring-frames: at least 2")
    if args.stale_after is not None and args.stale_after <= 0:
        raise SystemExit("relay serve: --stale-after: a number of seconds above 0")
    return ServeSettings(
        source=args.source,
        ws_host=ws_host,
        ws_port=ws_port,
        tcp=tuple(tcp),
        ring_frames=args.ring_frames,
        stale_after=args.stale_after,
        stall_after=args.stall_after,
        policy=policy,
        nats=_nats_from_args(args),
    )


def _nats_from_args(args: argparse.Namespace) -> Any:
    """``--nats-publish URL`` (repeatable) and ``--nats-name``: the ``[nats]`` settings."""
    urls = getattr(args, "nats_publish", None)
    if not urls:
        return None
    import msgspec

    from relay.config import NatsSettings

    given = {"servers": list(urls), "name": getattr(args, "nats_name", "") or ""}
    try:
        return msgspec.convert(given, NatsSettings)
    except (msgspec.ValidationError, ValueError) as exc:
        raise SystemExit(f"relay serve: --nats-publish/--nats-name: {exc}") from None


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add this command's options."""
    parser.add_argument(
        "--source", default=DEFAULT_SOURCE, metavar="URL", help=f"default {DEFAULT_SOURCE}"
    )
    parser.add_argument(
        "--ws", default=DEFAULT_WS, metavar="HOST:PORT", help="WebSocket and HTTP listener"
    )
    parser.add_argument(
        "--tcp",
        action="append",
        metavar="HOST:PORT[?OPTIONS]",
        help="TCP listener (repeatable): with ?OPTIONS a fixed profile "
        "(?format=binary: a drop-in Axis Neuron Calc port), without them negotiated",
    )
    parser.add_argument(
        "--token-file", metavar="FILE", help="access tokens, one per line: required of everyone"
    )
    parser.add_argument("--ring-frames", type=int, default=1024, metavar="N")
    parser.add_argument(
        "--stale-after", type=float, default=None, metavar="SECONDS", help="default ~0.5 s"
    )
    parser.add_argument("--stall-after", type=float, default=2.0, metavar="SECONDS")
    parser.add_argument("--log-level", default="info")
    parser.add_argument(
        "--nats-publish",
        action="append",
        metavar="nats://HOST:PORT",
        help="publish every frame on NATS for edge relays (repeatable, or "
        "nats://h1:4222,h2:4222 for a cluster); subjects relay.NAME.AVATAR.calc and "
        "relay.NAME.status",
    )
    parser.add_argument(
        "--nats-name",
        default="",
        metavar="NAME",
        help="this relay's subject token for --nats-publish (default: the host name)",
    )


def run(args: argparse.Namespace) -> int:
    """Run the command; the exit code."""
    from relay.logs import configure_logging

    configure_logging(getattr(args, "log_level", "info"))
    try:
        settings = settings_from_args(args)
        asyncio.run(_main(settings))
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        return 0
    except SubscriptionError as exc:
        print(f"relay serve: --tcp: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"relay serve: {exc}", file=sys.stderr)
        return 1
    return 0


async def _main(settings: ServeSettings) -> None:
    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, task.cancel if task else (lambda: None))
    with contextlib.suppress(asyncio.CancelledError):
        await serve(settings)


def main(argv: Sequence[str] | None = None) -> int:  # pragma: no cover - relay.cli is the entry
    parser = argparse.ArgumentParser(prog="relay serve")
    configure_parser(parser)
    return run(parser.parse_args(argv))
