"""What every byte-stream source shares: options, the decoder, arrival stamps, backoff.

A byte-stream source (tcp, udp, serial, capture replay) reads chunks of bytes, stamps each
chunk with ``time.time()`` the moment it was read (before any decoding), and hands it to a
:class:`StreamFeeder`, which runs it through a sans-I/O decoder and passes the events to
the sink synchronously:

- ``FrameReceived`` -> ``sink.publish(frame, raw, t, wire)``, ``t`` the chunk's arrival
  stamp, ``wire`` the form of ``raw`` (``"binary"`` or ``"text"``);
- ``BvhFrameReceived`` (a BVH stream, bvh-stream.md) -> forward kinematics into the
  relay's model (:class:`~relay.motion.kinematics.Kinematics`, export ``BVH_EXPORT``), then
  ``sink.publish(model_frame, raw, t, wire)`` with ``wire`` ``"bvh"`` or ``"bvh-text"``
  and ``raw`` the exact BVH bytes;
- ``BytesDiscarded`` -> ``sink.bytes_discarded(count, reason)``;
- ``HeaderReceived`` (a string stream's channel header) is counted, nothing else.

The events of a read that holds more than one go to the sink inside ``sink.batch()`` when
it has one (the hub: their writes are joined, one per subscriber).

One feeder is one byte stream: a new TCP connection, a new serial session or a new UDP
sender gets a fresh one, so a stream always starts clean (calc-stream.md section 2,
re-synchronising).
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from relay.coords import Export
from relay.model import ContactPlacement
from relay.motion.kinematics import BVH_EXPORT, DEFAULT_ORDER, Kinematics
from relay.protocol.auto import AutoDecoder, StreamOption
from relay.protocol.binary import BinaryDecoder
from relay.protocol.bvh import BvhDecoder, BvhFrameReceived
from relay.protocol.bvhtext import BvhTextDecoder
from relay.protocol.events import BytesDiscarded, Event, FrameReceived, HeaderReceived
from relay.protocol.text import TextDecoder
from relay.skeleton import SkeletonVariant
from relay.sources.base import IngestSink, Source, Wire, batch_of
from relay.sources.bvhdiag import BvhDiagnostics, stream_fields

log = logging.getLogger(__name__)

WireFormat = Literal["binary", "text", "auto"]
ContactsOption = Literal["auto"] | ContactPlacement

ChunkListener = Callable[[bytes, float], None]
"""Called with every chunk as read and its arrival stamp, before decoding; ``b""`` marks
the start of a new byte stream (a reconnect): ``relay record`` writes it as a break."""


class Decoder(Protocol):
    """The sans-I/O decoder interface of ``relay.protocol`` (docs/internals.md)."""

    def receive_data(self, data: bytes) -> None: ...

    def receive_eof(self) -> None: ...

    def events_received(self) -> list[Any]: ...

    def stats(self) -> Any: ...


def make_decoder(
    fmt: WireFormat, contacts: ContactsOption, stream: StreamOption = "calc"
) -> Decoder:
    """A fresh decoder for one byte stream: ``fmt`` the form (binary, text, auto),
    ``stream`` which stream (calc, bvh, auto: told apart by the headers' counts)."""
    if stream == "bvh":
        if fmt == "binary":
            return BvhDecoder()
        if fmt == "text":
            return BvhTextDecoder()
        return AutoDecoder(stream="bvh")
    if stream == "calc":
        if fmt == "binary":
            return BinaryDecoder(contacts=contacts)
        if fmt == "text":
            return TextDecoder(contacts=contacts)
    return AutoDecoder(stream=stream, contacts=contacts)


def wire_of(raw: bytes) -> Wire:
    """The wire form of a decoded frame's bytes: binary frames open with ``FF 88`` or
    ``FF DD`` (calc-stream.md section 2), a string frame never with ``0xFF``."""
    return "binary" if raw[:1] == b"\xff" else "text"


SUPERSEDE_AFTER = 6
"""Frames of one avatar in one read from which, when the read before was as full, all
but the newest are not sent live (``Hub.publish``, ``live=False``): at 120 Hz the relay
has then been at least 40 ms behind its source twice in a row, and doing every frame's
work would keep it behind. One such read alone is a hiccup (a time slice lost to another
process, a garbage collection, a burst of handshakes): its frames all go out, a little
late, written together (``Hub.batch``), so that a moment's stall costs no frame."""
SUPERSEDE_AT_ONCE = 30
"""Frames of one avatar in one read that are superseded even after a read that was not
behind (at 120 Hz, a quarter of a second: not a hiccup)."""


@dataclass
class StreamCounters:
    """What a source counts, across all its streams (``statistics()``)."""

    bytes_in: int = 0
    chunks: int = 0
    frames: int = 0
    headers: int = 0
    discarded_runs: int = 0
    discarded_bytes: int = 0
    discarded_by_reason: dict[str, int] = field(default_factory=dict)
    last_arrival: float | None = None
    superseded: int = 0
    """Frames a newer one of the same avatar followed in the same read (not sent live)."""

    def as_dict(self) -> dict[str, object]:
        # names kept apart from the hub's own (bytes_in, discarded_bytes, detail), which
        # count frames' bytes and overwrite keys they share when merged into /api/status
        return {
            "bytes_read": self.bytes_in,
            "chunks": self.chunks,
            "frames": self.frames,
            "headers": self.headers,
            "discarded_runs_total": self.discarded_runs,
            "discarded_bytes_total": self.discarded_bytes,
            "discarded_by_reason": dict(self.discarded_by_reason),
            "last_arrival": self.last_arrival,
            "superseded": self.superseded,
        }


StreamListener = Callable[[str], None]
"""Called with ``"calc"`` or ``"bvh"`` when a byte stream's frames turn out to be of that
stream (its first frame, or one of the other stream later)."""


class StreamFeeder:
    """One byte stream: chunks in (with arrival stamps), sink calls out. Synchronous.

    ``kinematics`` turns BVH frames into the model (without it a BVH frame is a bug: the
    decoder only makes them when the source reads the BVH stream); ``diagnostics`` sees
    every BVH frame; ``on_stream`` hears which stream the frames are."""

    def __init__(
        self,
        sink: IngestSink,
        decoder: Decoder,
        counters: StreamCounters,
        listener: ChunkListener | None = None,
        *,
        kinematics: Kinematics | None = None,
        diagnostics: BvhDiagnostics | None = None,
        on_stream: StreamListener | None = None,
    ) -> None:
        self.sink = sink
        self.decoder = decoder
        self.counters = counters
        self.listener = listener
        self.kinematics = kinematics
        self.diagnostics = diagnostics
        self.on_stream = on_stream
        self._stream: str | None = None
        self._sheds = bool(getattr(sink, "sheds_superseded", False))
        self._behind = False
        """The last read held ``SUPERSEDE_AFTER`` frames of an avatar or more."""
        self._batch = batch_of(sink)
        self.frames = 0
        """Frames this stream delivered (with its uptime, whether the session was healthy:
        relay.sources.retry)."""

    def feed(self, data: bytes, t: float) -> None:
        """A chunk as read, ``t`` its arrival stamp (``time.time()`` right after the read)."""
        c = self.counters
        c.bytes_in += len(data)
        c.chunks += 1
        c.last_arrival = t
        if self.listener is not None:
            self.listener(data, t)
        self.decoder.receive_data(data)
        self._drain(t)

    def _superseding(self, events: list[Event]) -> dict[int, int] | None:
        """Per avatar, the position of its newest frame in ``events``, when one avatar has
        at least ``SUPERSEDE_AFTER`` frames in this read and in the one before (or
        ``SUPERSEDE_AT_ONCE`` in this one) and the sink can skip the older ones (the
        hub); else None (every frame is published live)."""
        if len(events) < SUPERSEDE_AFTER or not self._sheds:
            self._behind = False
            return None
        count: dict[int, int] = {}
        newest: dict[int, int] = {}
        for i, ev in enumerate(events):
            if isinstance(ev, FrameReceived | BvhFrameReceived):
                avatar = ev.frame.avatar
                count[avatar] = count.get(avatar, 0) + 1
                newest[avatar] = i
        most = max(count.values(), default=0)
        was_behind, self._behind = self._behind, most >= SUPERSEDE_AFTER
        if not self._behind or (not was_behind and most < SUPERSEDE_AT_ONCE):
            return None  # a hiccup: every frame goes out
        behind = {a: i for a, i in newest.items() if count[a] >= SUPERSEDE_AFTER}
        return behind or None

    def eof(self, t: float) -> None:
        """The stream ended (a partial frame left in the decoder is reported discarded)."""
        self.decoder.receive_eof()
        self._drain(t)

    def _drain(self, t: float) -> None:
        events = self.decoder.events_received()
        if len(events) > 1 and self._batch is not None:
            # Several frames in one read: the relay is behind its source, so they go out
            # together, one write per subscriber (Hub.batch; a read of one frame and a
            # discarded run holds just that frame, written as it is)
            with self._batch():
                self._publish(events, t)
        else:
            self._publish(events, t)

    def _publish(self, events: list[Any], t: float) -> None:
        c = self.counters
        sink = self.sink
        newest = self._superseding(events)
        for i, ev in enumerate(events):
            wire: Wire
            if isinstance(ev, FrameReceived):
                frame = ev.frame
                wire = wire_of(ev.raw)
                if self._stream != "calc":
                    self._turned("calc")
            elif isinstance(ev, BvhFrameReceived):
                wire = "bvh" if ev.raw[:1] == b"\xff" else "bvh-text"
                if self._stream != "bvh":
                    self._turned("bvh")
                kinematics = self.kinematics
                if kinematics is None:
                    raise RuntimeError("a BVH frame from a stream without kinematics")
                frame = kinematics.frame(ev.frame)
                if self.diagnostics is not None:
                    self.diagnostics.observe(ev.frame, frame, t)
            elif isinstance(ev, BytesDiscarded):
                c.discarded_runs += 1
                c.discarded_bytes += ev.count
                c.discarded_by_reason[ev.reason] = c.discarded_by_reason.get(ev.reason, 0) + 1
                sink.bytes_discarded(ev.count, ev.reason)
                continue
            else:
                if isinstance(ev, HeaderReceived):
                    c.headers += 1
                continue
            c.frames += 1
            self.frames += 1
            if newest is not None and newest.get(frame.avatar, i) != i:
                # a newer frame of this avatar came in the same read: the relay is
                # behind its source (Hub.publish, live=False)
                c.superseded += 1
                sink.publish(frame, ev.raw, t, wire, live=False)
                continue
            sink.publish(frame, ev.raw, t, wire)

    def _turned(self, stream: str) -> None:
        self._stream = stream
        if self.on_stream is not None:
            self.on_stream(stream)


class Backoff:
    """Jittered, capped exponential backoff: ``initial`` doubling (``factor``) up to
    ``maximum``, each delay scaled by a uniform factor in ``[1 - jitter, 1 + jitter]``."""

    def __init__(
        self,
        initial: float = 0.1,
        maximum: float = 5.0,
        *,
        factor: float = 2.0,
        jitter: float = 0.2,
        rng: random.Random | None = None,
    ) -> None:
        if not 0 < initial <= maximum:
            raise ValueError(f"backoff: need 0 < initial ({initial}) <= maximum ({maximum})")
        if factor < 1 or not 0 <= jitter < 1:
            raise ValueError(
                f"backoff: need factor >= 1 and 0 <= jitter < 1, got {factor}, {jitter}"
            )
        self.initial = initial
        self.maximum = maximum
        self.factor = factor
        self.jitter = jitter
        self._rng = rng or random.Random()
        self._next = initial
        self.attempt = 0
        """Delays handed out since the last reset."""

    def next_delay(self) -> float:
        """The delay before the next attempt; the one after is ``factor`` times longer."""
        base = self._next
        self._next = min(self.maximum, self._next * self.factor)
        self.attempt += 1
        return base * self._rng.uniform(1.0 - self.jitter, 1.0 + self.jitter)

    def reset(self) -> None:
        """After a healthy session (frames for a while, relay.sources.retry): start again
        from ``initial``."""
        self._next = self.initial
        self.attempt = 0


class StreamSource(Source):
    """A source that reads bytes and decodes them: declares its wire format, contact
    placement, skeleton and export (what nothing in a frame says, calc-stream.md 6), and
    which stream it reads (``stream``: calc, bvh, or auto, told apart by the headers) with
    the BVH stream's rotation order (``rotation``, bvh-stream.md section 3).

    The export is the configured one for Calc frames and ``BVH_EXPORT`` once the frames
    are BVH (``stream=bvh``, or detected): :attr:`export` says which is in force, and a
    sink with ``source_changed()`` (the hub) hears when detection changes it."""

    kind = "stream"

    def __init__(
        self,
        url: str,
        *,
        format: WireFormat = "auto",
        contacts: ContactsOption = "auto",
        export: Export | None = None,
        skeleton: SkeletonVariant = "axis-neuron",
        stream: StreamOption = "calc",
        rotation: str = DEFAULT_ORDER,
    ) -> None:
        self._configured = export or Export()
        self.detected: str | None = None if stream == "auto" else stream
        """``calc`` or ``bvh``: the stream this source's frames are (None: not yet)."""
        super().__init__(url, export=export, skeleton=skeleton)
        self.format: WireFormat = format
        self.contacts: ContactsOption = contacts
        self.stream: StreamOption = stream
        self.rotation = rotation
        self.kinematics: Kinematics | None = None
        self.bvh_diagnostics: BvhDiagnostics | None = None
        if stream != "calc":  # a bad rotation order or skeleton is refused now
            self.kinematics = Kinematics(rotation, skeleton)
            self.bvh_diagnostics = BvhDiagnostics(rotation, skeleton)
        self.counters = StreamCounters()
        self.chunk_listener: ChunkListener | None = None
        """Set by ``relay record`` to see every chunk before it is decoded."""
        self.connection = "idle"
        """This source's own view: idle, connecting, connected, reconnecting, listening,
        replaying, ended."""
        self.detail = ""
        self.reconnects = 0
        self.streams = 0
        self.sender: str | None = None
        """The address the current byte stream comes from (host:port), when known."""
        self._decoder: Decoder | None = None

    # -- what the source gives ------------------------------------------------------------

    @property
    def export(self) -> Export:
        """``BVH_EXPORT`` once the frames are BVH, else the configured export."""
        return BVH_EXPORT if self.detected == "bvh" else self._configured

    @export.setter
    def export(self, value: Export) -> None:
        self._configured = value

    def available_fields(self) -> tuple[str, ...] | None:
        """The fields this source really has (None: every field, a Calc stream)."""
        fields = stream_fields(self.detected)["fields"]
        return None if self.detected != "bvh" else tuple(fields)  # type: ignore[arg-type]

    def describe_stream(self) -> dict[str, object]:
        """The stream and its fields, for the hello (bvh-stream.md section 5)."""
        info = stream_fields(self.detected, configured=self.stream)
        if self.detected != "calc" and self.stream != "calc":
            info["rotation"] = self.rotation
        return info

    def _stream_seen(self, sink: IngestSink, stream: str) -> None:
        """A byte stream's frames are ``stream``: the export in force follows."""
        if stream == self.detected:
            return
        before = self.detected
        self.detected = stream
        log.log(
            logging.INFO if before is None else logging.WARNING,
            "%s source %s: the frames are the %s stream%s",
            self.kind,
            self.url,
            "BVH" if stream == "bvh" else "Calc",
            "" if before is None else " (they were the other stream before)",
        )
        changed = getattr(sink, "source_changed", None)
        if changed is not None:
            changed()

    # -- byte streams ---------------------------------------------------------------------

    def new_feeder(self, sink: IngestSink, *, restart: bool = True) -> StreamFeeder:
        """A fresh decoder for a new byte stream (each connection starts clean).

        ``restart``: the stream replaces the previous one (a reconnect), which the chunk
        listener hears as a break; a UDP source's further senders are not restarts."""
        decoder = make_decoder(self.format, self.contacts, self.stream)
        self._decoder = decoder
        self.streams += 1
        if self.chunk_listener is not None and restart and self.streams > 1:
            self.chunk_listener(b"", time.time())
        return StreamFeeder(
            sink,
            decoder,
            self.counters,
            self.chunk_listener,
            kinematics=self.kinematics,
            diagnostics=self.bvh_diagnostics,
            on_stream=lambda stream: self._stream_seen(sink, stream),
        )

    def decoder_stats(self) -> object:
        """The current stream's decoder counters (None before the first stream)."""
        if self._decoder is None:
            return None
        stats = self._decoder.stats()
        if hasattr(stats, "_asdict"):
            return dict(stats._asdict())
        if hasattr(stats, "__dataclass_fields__"):
            return {k: getattr(stats, k) for k in stats.__dataclass_fields__}
        return stats

    def statistics(self) -> dict[str, object]:
        e = self.export
        stats: dict[str, object] = {
            "kind": self.kind,
            "url": self.url,
            "connection": self.connection,
            "connection_detail": self.detail,
            "format": self.format,
            "contacts": self.contacts,
            "skeleton": self.skeleton,
            "export": {
                "orientation": e.orientation,
                "acceleration": e.acceleration,
                "gyro": e.gyro,
                "gravity": e.gravity,
            },
            "reconnects": self.reconnects,
            "streams": self.streams,
            **self.counters.as_dict(),
            "decoder": self.decoder_stats(),
            "stream": self.stream,
            "detected": self.detected,
            "sender": self.sender,
        }
        if self.bvh_diagnostics is not None and self.detected != "calc":
            stats["bvh"] = self.bvh_diagnostics.snapshot(
                decoder=stats["decoder"], discarded=self.counters.discarded_by_reason
            )
        return stats
