"""``relay serve``: the command line of :class:`relay.server.Relay`.

The configuration file (``--config``, or the defaults) with the flags over it becomes
the relay's :class:`~relay.server.ServeSettings` (:func:`resolve_args`); the relay then
runs until SIGTERM or SIGINT (SIGHUP reloads the file). The exit status is in the
parser's epilog.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys
from typing import Any

from relay.config import (
    DEFAULT_SOURCE,
    DEFAULT_WS,
    Settings,
    apply_overrides,
    load_settings,
    parse_hostport,
    source_url,
)
from relay.errors import ConfigError
from relay.lifecycle import EXIT_USAGE
from relay.logs import configure_logging
from relay.loopwatch import new_loop
from relay.security import AccessPolicy, ssl_context_for
from relay.server import Relay, ServeSettings, TcpListen


def settings_from_config(config: Settings) -> ServeSettings:
    """The ServeSettings of a resolved configuration: the source URL with its export
    settings, the listeners with their TLS contexts, the access policy with its tokens.

    Raises ``relay.config.ConfigError`` (by path) for what cannot be used."""
    ws_host, ws_port = parse_hostport(config.websocket.listen)
    tcp = []
    for i, listener in enumerate(config.tcp):
        host, port = parse_hostport(listener.listen)
        ctx = ssl_context_for(listener.tls, where=f"$.tcp[{i}].tls")
        tcp.append(TcpListen(host, port, listener.profile, ctx))
    return ServeSettings(
        source=source_url(config.source),
        ws_host=ws_host,
        ws_port=ws_port,
        tcp=tuple(tcp),
        ring_frames=config.ring.capacity,
        policy=AccessPolicy.from_settings(config),
        ws_ssl=ssl_context_for(config.websocket.tls, where="$.websocket.tls"),
        nats=config.nats,
        grace_period=config.shutdown.grace_period,
        stats_interval=config.logging.stats_interval,
        max_variants=config.limits.max_variants,
        render_budget_ms=config.limits.render_budget_ms,
        catch_up_ms=config.limits.catch_up_ms,
        outputs=tuple(output.url for output in config.outputs),
        foxglove=parse_hostport(config.foxglove.listen) if config.foxglove.listen else None,
        foxglove_options=config.foxglove.options,
    )


def resolve_args(args: argparse.Namespace) -> tuple[Settings, ServeSettings]:
    """The configuration file (``--config``, or the defaults) with the flags over it,
    and the ServeSettings it maps to. Raises ConfigError."""
    config = load_settings(getattr(args, "config", None))
    config = apply_overrides(
        config,
        source=args.source,
        ws=args.ws,
        tcp=args.tcp,
        token_file=args.token_file,
        log_level=getattr(args, "log_level", None),
        log_format=getattr(args, "log_format", None),
        nats_publish=getattr(args, "nats_publish", None),
        nats_name=getattr(args, "nats_name", None) or None,
        outputs=getattr(args, "out", None),
        foxglove=getattr(args, "foxglove", None),
    )
    settings = settings_from_config(config)
    changes: dict[str, Any] = {}
    if args.ring_frames is not None:
        if args.ring_frames < 2:
            raise ConfigError("--ring-frames: at least 2")
        changes["ring_frames"] = args.ring_frames
    if args.stale_after is not None:
        if args.stale_after <= 0:
            raise ConfigError("--stale-after: a number of seconds above 0")
        changes["stale_after"] = args.stale_after
    if args.stall_after is not None:
        if args.stall_after <= 0:
            raise ConfigError("--stall-after: a number of seconds above 0")
        changes["stall_after"] = args.stall_after
    if changes:
        settings = dataclasses.replace(settings, **changes)
    return config, settings


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add this command's options."""
    parser.description = (
        "Run the relay: ingest one Calc source and fan it out over WebSocket/HTTP and TCP. "
        "With no configuration it streams the built-in simulated performer on "
        f"{DEFAULT_WS} and prints the URLs to open. Flags override the --config file."
    )
    parser.epilog = (
        "Exit status: 0 after SIGTERM/SIGINT and a clean shutdown within the grace period "
        "(listeners stop accepting, WebSockets close with 1001, TCP subscribers and the "
        "source close); 1 after a crash (logged with its traceback), a port that cannot "
        "be bound, or a shutdown that ran out of time; 2 for a configuration or usage "
        "error; 130 (SIGINT) or 143 (SIGTERM) when a second signal forces the exit. "
        "Logs go to standard error, the URLs to standard output."
    )
    _input_and_listener_options(parser)
    _tuning_options(parser)
    _fan_out_options(parser)


def _input_and_listener_options(parser: argparse.ArgumentParser) -> None:
    """The configuration file, the source, the listeners and their tokens."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="TOML configuration (see config/relay.toml; check it with relay check-config)",
    )
    parser.add_argument(
        "--source", default=None, metavar="URL", help=f"Calc source (default {DEFAULT_SOURCE})"
    )
    parser.add_argument(
        "--ws",
        default=None,
        metavar="HOST:PORT",
        help=f"WebSocket and HTTP listener (default {DEFAULT_WS}; port 0: any free port)",
    )
    parser.add_argument(
        "--tcp",
        action="append",
        metavar="HOST:PORT[?OPTIONS]",
        help="TCP listener (repeatable; replaces the file's): with ?OPTIONS a fixed profile "
        "(?format=binary: a drop-in Axis Neuron Calc port), without them negotiated",
    )
    parser.add_argument(
        "--token-file", metavar="FILE", help="access tokens, one per line: required of everyone"
    )


def _tuning_options(parser: argparse.ArgumentParser) -> None:
    """The ring, the timeouts and the logging."""
    parser.add_argument(
        "--ring-frames", type=int, default=None, metavar="N", help="frames kept (default 1024)"
    )
    parser.add_argument(
        "--stale-after", type=float, default=None, metavar="SECONDS", help="default ~0.5 s"
    )
    parser.add_argument(
        "--stall-after",
        type=float,
        default=None,
        metavar="SECONDS",
        help="close a subscriber unwritable this long (default 2)",
    )
    parser.add_argument(
        "--log-level",
        default=None,
        choices=("debug", "info", "warning", "error", "critical"),
        help="default info (or the file's [logging] level)",
    )
    parser.add_argument(
        "--log-format",
        default=None,
        choices=("text", "json"),
        help="text, or one JSON object per line (default text, or the file's)",
    )


def _fan_out_options(parser: argparse.ArgumentParser) -> None:
    """Where else the frames go: NATS, the Foxglove view, the push outputs."""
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
    parser.add_argument(
        "--foxglove",
        metavar="HOST:PORT",
        help="serve the Foxglove live view (foxglove.websocket.v1) there, e.g. 127.0.0.1:8765",
    )
    parser.add_argument(
        "--out",
        action="append",
        metavar="URL",
        help="a destination the relay sends to (repeatable; adds to the file's [[outputs]]): "
        "udp://HOST:PORT?format=binary (one frame per datagram), "
        "osc://HOST:PORT?preset=vmc|vrchat|bones|flat (OSC and the VMC protocol), "
        "mcap:///PATH.mcap (a live recording: /tf and the raw stream)",
    )


def run(args: argparse.Namespace) -> int:
    """Run the command; the exit code (see the parser's epilog)."""
    try:
        config, settings = resolve_args(args)
    except ConfigError as exc:
        print(f"relay serve: {exc}", file=sys.stderr)
        return EXIT_USAGE
    configure_logging(config.logging.level, config.logging.format)

    def load() -> Settings:
        return resolve_args(args)[0]

    # its selector counts how long the loop goes without reading its sockets (/metrics)
    with asyncio.Runner(loop_factory=new_loop) as runner:
        return runner.run(Relay(settings, config=config, load=load).run())
