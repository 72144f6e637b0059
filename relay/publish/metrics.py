"""The relay's Prometheus metrics (subscriber-api.md section 4, ``/metrics``): collectors
that read a component's statistics at each scrape.

The hub's (:class:`HubCollector`, registered by relay.publish.http's routes, with the
garbage collector's, :class:`GcCollector`, and the event loop's, :class:`LoopCollector`),
the access policy's (:class:`AccessCollector`), the push outputs' (:class:`OutputCollector`) and
NATS's (:class:`NatsCollector`); each is registered on the HTTP routes' registry
(``routes.registry.register(...)``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
)

from relay.gcpolicy import Pauses
from relay.loopwatch import Busy

if TYPE_CHECKING:
    from relay.hub import Hub

_BAD_REASONS = frozenset({"garbage", "junk", "noise", "no-header", "no header"})


class GcCollector:
    """Prometheus metrics of the garbage collector's pauses (relay.gcpolicy): a
    collection holds the event loop, so a long one shows as frames that came late."""

    def __init__(self, pauses: Pauses, frozen: Callable[[], int]) -> None:
        self.pauses = pauses
        self.frozen = frozen

    def collect(self) -> Iterator[Any]:
        p = self.pauses
        count = CounterMetricFamily(
            "relay_gc_collections", "Garbage collections, by generation", labels=["generation"]
        )
        took = CounterMetricFamily(
            "relay_gc_pause_seconds",
            "Time the garbage collector held the event loop, by generation",
            labels=["generation"],
        )
        longest = GaugeMetricFamily(
            "relay_gc_pause_max_seconds",
            "The longest single collection since start, by generation",
            labels=["generation"],
        )
        for g in range(3):
            count.add_metric([str(g)], p.collections[g])
            took.add_metric([str(g)], p.seconds[g])
            longest.add_metric([str(g)], p.longest[g])
        yield from (count, took, longest)
        yield GaugeMetricFamily(
            "relay_gc_frozen_objects",
            "Objects of start-up moved out of the collector's reach (gc.freeze)",
            value=self.frozen(),
        )


class LoopCollector:
    """Prometheus metrics of the event loop's busy stretches (relay.loopwatch): how long
    a frame the source sent can wait in the kernel before the relay reads it. Nothing is
    exported when the loop is not watched (a relay run inside another program)."""

    def __init__(self, busy: Busy) -> None:
        self.busy = busy

    def collect(self) -> Iterator[Any]:
        b = self.busy
        if not b.watched:
            return
        yield HistogramMetricFamily(
            "relay_loop_busy_seconds",
            "Time the event loop ran between two looks at its sockets",
            buckets=b.cumulative(),
            sum_value=b.total,
        )
        yield GaugeMetricFamily(
            "relay_loop_busy_max_seconds",
            "The longest such stretch since start (start-up left out)",
            value=b.longest,
        )


class AccessCollector:
    """Prometheus metrics of the access policy: connections held, refusals by kind,
    client messages ignored beyond their budget."""

    def __init__(self, statistics: Callable[[], dict[str, Any]]) -> None:
        self.statistics = statistics

    def collect(self) -> Iterator[Any]:
        s = self.statistics()
        yield GaugeMetricFamily(
            "relay_connections", "Subscribed connections held now", value=s["connections"]
        )
        yield GaugeMetricFamily(
            "relay_connections_pending",
            "Connections that have not subscribed yet (handshakes, HTTP, TCP hellos)",
            value=s["pending"],
        )
        yield CounterMetricFamily(
            "relay_connections_evicted",
            "Idle waiting connections closed to make room for new ones",
            value=s["evicted"],
        )
        refused = CounterMetricFamily(
            "relay_refused", "Clients refused, by reason", labels=["reason"]
        )
        for reason, n in sorted(s["refused"].items()):
            refused.add_metric([reason], n)
        yield refused
        yield CounterMetricFamily(
            "relay_client_messages_ignored",
            "Client messages beyond their connection's budget, ignored unparsed "
            "(a client that keeps exceeding it is refused as message_rate)",
            value=s.get("messages_ignored", 0),
        )


class OutputCollector:
    """Prometheus metrics of the push outputs, by URL: sent, bytes, dropped, errors."""

    def __init__(self, statistics: Callable[[], list[Any]]) -> None:
        self.statistics = statistics

    def collect(self) -> Iterator[Any]:
        rows = self.statistics()
        families = {
            "sent": CounterMetricFamily(
                "relay_output_messages_sent", "Messages a push output sent", labels=["url"]
            ),
            "bytes": CounterMetricFamily(
                "relay_output_bytes_sent", "Bytes a push output sent", labels=["url"]
            ),
            "dropped": CounterMetricFamily(
                "relay_output_dropped", "Messages a push output dropped", labels=["url"]
            ),
            "errors": CounterMetricFamily(
                "relay_output_errors", "Send errors of a push output", labels=["url"]
            ),
        }
        for row in rows:
            for name, family in families.items():
                family.add_metric([row.url], getattr(row, name))
        yield from families.values()


class HubCollector:
    """Prometheus metrics computed from ``hub.statistics()`` at each scrape."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub

    def collect(self) -> Iterator[Any]:
        s: dict[str, Any] = self.hub.statistics().as_dict()
        yield from _source_metrics(s["source"])
        yield from _subscriber_metrics(s)
        yield from _write_metrics(s)
        yield _latency_metric(s["latency"])


def _source_metrics(source: dict[str, Any]) -> Iterator[Any]:
    """What came in: frames, bytes, what the decoder discarded, the source's state."""
    yield CounterMetricFamily(
        "relay_frames_in", "Frames received from the source", value=source["frames_in"]
    )
    yield CounterMetricFamily(
        "relay_bytes_in", "Frame bytes received from the source", value=source["bytes_in"]
    )
    runs: dict[str, int] = source["discarded_runs"]
    yield CounterMetricFamily(
        "relay_resyncs", "Runs of bad bytes the decoder skipped", value=sum(runs.values())
    )
    yield CounterMetricFamily(
        "relay_bad_frames",
        "Discarded runs that looked like frames (truncated, bad count, implausible)",
        value=sum(n for reason, n in runs.items() if reason not in _BAD_REASONS),
    )
    discarded = CounterMetricFamily(
        "relay_discarded_bytes", "Bytes discarded by the decoder", labels=["reason"]
    )
    for reason, n in sorted(source["discarded_bytes"].items()):
        discarded.add_metric([reason], n)
    yield discarded
    yield GaugeMetricFamily(
        "relay_source_live", "1 while the source is live", value=source["state"] == "live"
    )
    state = GaugeMetricFamily("relay_source_state", "The source state", labels=["state"])
    for name in ("live", "stale", "reconnecting", "ended"):
        state.add_metric([name], 1.0 if source["state"] == name else 0.0)
    yield state
    yield GaugeMetricFamily(
        "relay_source_rate_hz", "Measured frame rate", value=source["rate_hz"] or 0.0
    )
    yield CounterMetricFamily(
        "relay_source_reconnects",
        "Times the source reconnected",
        value=float(source.get("reconnects") or 0),
    )


def _subscriber_metrics(s: dict[str, Any]) -> Iterator[Any]:
    """Who is subscribed, and what they were sent or missed."""
    by_format = GaugeMetricFamily("relay_subscribers", "Subscribers by format", labels=["format"])
    for fmt in ("json", "msgpack", "binary", "text"):
        by_format.add_metric([fmt], s["subscribers_by_format"].get(fmt, 0))
    yield by_format
    by_contract = GaugeMetricFamily(
        "relay_subscribers_by_contract", "Subscribers by coordinate preset", labels=["coords"]
    )
    for coords, n in sorted(s["subscribers_by_contract"].items()):
        by_contract.add_metric([coords], n)
    yield by_contract
    yield GaugeMetricFamily("relay_variants", "Distinct variants rendered", value=s["variants"])
    yield CounterMetricFamily(
        "relay_frames_sent", "Frame messages written to subscribers", value=s["frames_sent"]
    )
    yield CounterMetricFamily(
        "relay_frames_dropped",
        "Frame messages subscribers did not get (slowness, ring overrun)",
        value=s["frames_dropped"],
    )
    yield CounterMetricFamily(
        "relay_frames_shed",
        "Frames not sent live because a newer one came in the same read (relay behind)",
        value=s["frames_shed"],
    )


def _write_metrics(s: dict[str, Any]) -> Iterator[Any]:
    """How the frames were written: the C fan-out, joined writes, stalls, renders."""
    fanout = s["fanout"]
    yield CounterMetricFamily(
        "relay_direct_writes",
        "Frame messages written by the C fan-out straight to the socket",
        value=fanout["direct_writes"],
    )
    yield CounterMetricFamily(
        "relay_direct_handoffs",
        "Direct writes a socket took only part of; the rest queued in its transport",
        value=fanout["handoffs"],
    )
    yield CounterMetricFamily(
        "relay_batched_writes",
        "Writes that carried several frames of one read (relay behind its source)",
        value=fanout["batched_writes"],
    )
    yield CounterMetricFamily(
        "relay_subscribers_stalled",
        "Subscribers closed by the stall watchdog",
        value=s["stalled_closed"],
    )
    encodes = CounterMetricFamily(
        "relay_encodes",
        "Frame payloads rendered (once per frame and variant)",
        labels=["format"],
    )
    for fmt, n in sorted(s["encodes"].items()):
        encodes.add_metric([fmt], n)
    yield encodes
    yield CounterMetricFamily(
        "relay_render_errors",
        "Renders that failed (the variant's subscribers are closed with the reason)",
        value=s["encode_errors"],
    )


def _latency_metric(lat: dict[str, Any]) -> Any:
    """From arrival to written, as a Prometheus histogram (cumulative buckets)."""
    cumulative = 0
    buckets: list[tuple[str, float]] = []
    for bound, count in zip(lat["buckets"], lat["counts"], strict=False):
        cumulative += count
        buckets.append((repr(float(bound)), cumulative))
    cumulative += lat["counts"][-1]
    buckets.append(("+Inf", cumulative))
    return HistogramMetricFamily(
        "relay_publish_to_write_seconds",
        "From a frame's arrival to its bytes written to the subscribers' transports",
        buckets=buckets,
        sum_value=lat["sum"],
    )


class NatsCollector:
    """Prometheus metrics from a NATS publisher's and/or a NATS source's statistics;
    register it on the HTTP routes' registry (``routes.registry.register(...)``)."""

    def __init__(
        self,
        publisher: Callable[[], dict[str, Any]] | None = None,
        source: Callable[[], dict[str, Any]] | None = None,
    ) -> None:
        self.publisher = publisher
        self.source = source

    def collect(self) -> Iterator[Any]:
        if self.publisher is not None:
            s = self.publisher()
            yield CounterMetricFamily(
                "relay_nats_published", "Frames published on NATS", value=s["published"]
            )
            dropped = CounterMetricFamily(
                "relay_nats_publish_dropped",
                "Frames not published on NATS (buffer full, disconnected, ...)",
                labels=["reason"],
            )
            for reason, n in sorted(s["dropped_by_reason"].items()):
                dropped.add_metric([reason], n)
            yield dropped
            yield GaugeMetricFamily(
                "relay_nats_publish_connected",
                "1 while the NATS publisher is connected",
                value=1.0 if s["connected"] else 0.0,
            )
            yield CounterMetricFamily(
                "relay_nats_publish_reconnects",
                "Times the NATS publisher reconnected",
                value=s["reconnects"],
            )
        if self.source is not None:
            s = self.source()
            yield CounterMetricFamily(
                "relay_nats_received", "Relayed frames received from NATS", value=s["received"]
            )
            behind = CounterMetricFamily(
                "relay_nats_source_dropped",
                "Relayed frames dropped because this relay fell behind",
                labels=["reason"],
            )
            behind.add_metric(["slow-consumer"], s["slow_consumer_dropped"])
            behind.add_metric(["late"], s["late_dropped"])
            yield behind
            yield CounterMetricFamily(
                "relay_nats_bad_messages", "Messages on the subjects that were not relayed "
                "frames or statuses", value=s["bad_messages"],
            )  # fmt: skip
            yield GaugeMetricFamily(
                "relay_nats_source_connected",
                "1 while the NATS source is connected",
                value=1.0 if s["connected"] else 0.0,
            )
