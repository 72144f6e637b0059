"""Variants: their ids, what rendering them costs, and the render cache on ring entries.

A *variant* (format, contract, bones, fields) is what decides a frame message's bytes;
every frame is converted once per contract and rendered once per variant, and each
framing frames it once, all cached in the ring entry's :class:`~relay.ring.RenderCache`
under ids that are never reused (a stale cache key never matches). The first subscriber
that needs a variant pays; everyone else gets the same ``bytes`` object.

The render cost of each variant is measured as it renders, in the CPU time of the
rendering thread (``time.thread_time``): wall time would count the moments the process
was descheduled, so that a busy machine would refuse variants whatever they cost; new
variants are admitted
while there are fewer than ``max_variants`` and the variants served cost less than
``render_budget`` per frame (:meth:`Variants.reserve`): every variant is rendered for
every frame whoever subscribed it, so this bounds what a flood of distinct subscriptions
can add to each frame.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections import Counter
from collections.abc import Callable

from relay import formats
from relay.coords import Contract, Converted, Converter, Export
from relay.errors import Refusal
from relay.hub.state import Group
from relay.hub.stats import VariantStatistics
from relay.ring import Entry
from relay.skeleton import SkeletonVariant, get_skeleton
from relay.subscription import Subscription, Variant

RENDER_BUDGET = 0.006
"""Seconds of rendering per frame the variants may cost together before a new variant
is refused."""
CONVERTED = ("json", "msgpack", "osc")
"""Formats rendered from the frame in the variant's contract (the others: from the
frame as the source sent it)."""
OLD_RENDER_BYTES = 32 << 20
"""Bytes of catch-up renders kept for entries outside the cache window (:meth:`keep_old`)."""


class Reservation:
    """Room for a new subscriber's variant, taken when its handshake is accepted, so
    that handshakes in flight together cannot overshoot the limits; given back when it
    subscribes (its group then counts) or its connection ends (idempotent)."""

    __slots__ = ("released", "variant", "variants")

    def __init__(self, variants: Variants, variant: Variant) -> None:
        self.variants = variants
        self.variant = variant
        self.released = False

    def release(self) -> None:
        if not self.released:
            self.released = True
            self.variants._unreserve(self.variant)


class Variants:
    """Ids, converters, costs and admission of variants; the cached renders."""

    def __init__(
        self,
        *,
        export: Export,
        skeleton: SkeletonVariant,
        cache_frames: int = 32,
        max_variants: int = 32,
        render_budget: float = RENDER_BUDGET,
        perf: Callable[[], float] = time.thread_time,
    ) -> None:
        """``perf``: the clock render costs are measured with (seconds; the thread's CPU
        time unless a test gives its own)."""
        self.export = export
        self.skeleton = skeleton
        self.cache_frames = cache_frames
        self.max_variants = max_variants
        self.render_budget = render_budget
        self._perf = perf
        self._ids = itertools.count(1)
        self._variant_ids: dict[Variant, int] = {}
        self._contract_ids: dict[Contract, int] = {}
        self._converters: dict[tuple[int, int], Converter] = {}
        self._reserved: Counter[Variant] = Counter()
        self._encoders: dict[int, formats.Encoder] = {}
        """The renderer of each variant served, by variant id (made once: it may hold
        templates and converters)."""
        self._cost: dict[int, float] = {}
        """Seconds one render of a variant takes (a running average), by variant id."""
        self._old: list[tuple[int, Entry]] = []
        """(ring position, entry) of the entries whose catch-up renders are kept, a heap:
        the oldest position first, whichever joiner rendered it (a joiner that walks
        from further back keeps older entries after newer ones)."""
        self.old_bytes = 0
        """Bytes held by the renders of the entries in ``_old``."""
        self.encodes: Counter[str] = Counter()
        """Payload renderings by format (one per entry and variant)."""
        self.conversions = 0
        self.refused = 0

    # -- ids ------------------------------------------------------------------------------

    def _id_of(self, table: dict[Variant, int] | dict[Contract, int], key: object) -> int:
        found = table.get(key)  # type: ignore[call-overload]
        if found is None:
            found = next(self._ids)
            table[key] = found  # type: ignore[index]
        return int(found)

    def vid(self, variant: Variant) -> int:
        """The id of ``variant`` (a new one when it was not served)."""
        vid = self._id_of(self._variant_ids, variant)
        self._id_of(self._contract_ids, variant[1])
        return vid

    def forget(self, group: Group, groups: list[Group]) -> None:
        """``group`` ended: drop the ids, costs and converters nobody uses any more
        (memory stays bounded by the subscribers there are, not by those there were)."""
        if not any(g.vid == group.vid for g in groups):
            self._variant_ids.pop(group.variant, None)
            self._cost.pop(group.vid, None)
            self._encoders.pop(group.vid, None)
        contract = group.variant[1]
        if not any(g.variant[1] == contract for g in groups):
            cid = self._contract_ids.pop(contract, None)
            for key in [k for k in self._converters if k[0] == cid]:
                del self._converters[key]

    @property
    def count(self) -> int:
        return len(self._variant_ids)

    def set_source(self, export: Export, skeleton: SkeletonVariant) -> None:
        """The source's export or skeleton changed (an ``auto`` source found its stream):
        converters and renderers made for the old ones are dropped."""
        if export == self.export and skeleton == self.skeleton:
            return
        self.export = export
        self.skeleton = skeleton
        self._converters.clear()
        self._encoders.clear()

    def describe_bvh(
        self, variant: Variant, stream: dict[str, object] | None
    ) -> dict[str, object] | None:
        """A BVH variant's output as its hello tells it."""
        encoder = self._encoders.get(self._variant_ids.get(variant, -1))
        if encoder is None:
            encoder = formats.encoder(variant, export=self.export, skeleton=self.skeleton)
        describe = getattr(encoder, "describe", None)
        return describe(stream) if describe is not None else None

    # -- admission -----------------------------------------------------------------------

    def reserve(self, sub: Subscription) -> Reservation:
        """Room for ``sub``'s variant, or Refusal(503) when it would be one more than
        ``max_variants``, or the variants served already cost the render budget (a
        variant already served always has room)."""
        variant = sub.variant
        if variant not in self._variant_ids and variant not in self._reserved:
            served = len(self._variant_ids.keys() | self._reserved.keys())
            if served >= self.max_variants:
                self._refuse(
                    f"too many distinct variants (limit {self.max_variants}, "
                    "[limits] max_variants)"
                )
            load = self.load()
            if load >= self.render_budget:
                self._refuse(
                    f"the variants served cost {1000 * load:.1f} ms of rendering per "
                    f"frame, the render budget ([limits] render_budget_ms = "
                    f"{1000 * self.render_budget:g})"
                )
        self._reserved[variant] += 1
        return Reservation(self, variant)

    def _refuse(self, why: str) -> None:
        self.refused += 1
        raise Refusal(
            503,
            f"{why}: subscribe with the same format, contract, bones and fields as a "
            "subscriber already served, or try again later",
            "variants",
        )

    def _unreserve(self, variant: Variant) -> None:
        left = self._reserved[variant] - 1
        if left > 0:
            self._reserved[variant] = left
        else:
            del self._reserved[variant]

    def load(self) -> float:
        """Seconds of rendering per frame: the variants served, and the ones reserved and
        not rendered yet at the average of the others (a burst of handshakes cannot slip
        in before the first of them is measured)."""
        costs = self._cost
        load = sum(costs.values())
        unmeasured = sum(1 for v in self._reserved if self._variant_ids.get(v) not in costs)
        if unmeasured:
            average = load / len(costs) if costs else 0.0001
            load += unmeasured * average
        return load

    def cost(self, vid: int) -> float:
        """Seconds one render of the variant takes (0 until measured)."""
        return self._cost.get(vid, 0.0)

    def describe(self, groups: list[Group]) -> tuple[VariantStatistics, ...]:
        """Each variant served: what it is, its subscribers, what one render costs."""
        by_vid: dict[int, list[Group]] = {}
        for group in groups:
            by_vid.setdefault(group.vid, []).append(group)
        out = []
        for vid, members in by_vid.items():
            fmt, contract, bones, fields, _rendering = members[0].variant
            cost = self._cost.get(vid)
            out.append(
                VariantStatistics(
                    id=vid,
                    format=fmt,
                    coords=contract.coords,
                    bones=None if bones is None else len(bones),
                    fields=tuple(fields),
                    subscribers=sum(len(g) for g in members),
                    render_us=None if cost is None else round(cost * 1e6, 1),
                )
            )
        return tuple(out)

    # -- rendering (cached per entry) ----------------------------------------------------

    def converted(self, entry: Entry, contract: Contract) -> Converted:
        cid = self._id_of(self._contract_ids, contract)
        conv = entry.cache.converted.get(cid)
        if conv is None:
            n = entry.frame.n_bones
            converter = self._converters.get((cid, n))
            if converter is None:
                skeleton = get_skeleton(self.skeleton, n if n in (21, 59) else 59)
                converter = Converter(contract, self.export, skeleton)
                self._converters[(cid, n)] = converter
            conv = converter.convert(entry.frame.data)
            self.conversions += 0 if converter.is_identity else 1
            entry.cache.converted[cid] = conv
        return conv

    def payload(self, entry: Entry, group: Group, state: str) -> formats.Payload:
        key = (group.vid, state)
        payload = entry.cache.payloads.get(key)
        if payload is None:
            variant = group.variant
            fmt = variant[0]
            started = self._perf()
            converted = self.converted(entry, variant[1]) if fmt in CONVERTED else None
            encoder = self._encoders.get(group.vid)
            if encoder is None:
                encoder = self._encoders[group.vid] = formats.encoder(
                    variant, export=self.export, skeleton=self.skeleton
                )
            payload = encoder.render(
                seq=entry.seq,
                frame=entry.frame,
                raw=entry.raw,
                wire=entry.wire,
                t=entry.t,
                state=state,
                converted=converted,
            )
            self.encodes[fmt] += 1
            entry.cache.payloads[key] = payload
            cost = self._perf() - started
            known = self._cost.get(group.vid)
            self._cost[group.vid] = cost if known is None else known + 0.2 * (cost - known)
        return payload

    def framed(self, entry: Entry, group: Group, state: str, dropped: int = 0) -> bytes:
        """The frame message of ``group``'s variant for ``entry``, framed for its
        transport; with ``dropped`` (a per-subscriber value) built from the shared
        payload, not cached."""
        if dropped:
            payload = self.payload(entry, group, state)
            return group.framing.frame(payload.with_dropped(dropped), payload.text, group.fmt)
        key = (group.vid, group.framing.key, state)
        data = entry.cache.framed.get(key)
        if data is None:
            payload = self.payload(entry, group, state)
            data = entry.cache.framed[key] = group.framing.frame(
                payload.data, payload.text, group.fmt
            )
        return data

    def keep_old(self, entry: Entry) -> None:
        """An entry older than the cache window was rendered for a catch-up: its bytes
        stay for the subscribers catching up after it (joiners of one contract walk the
        same stretch of the ring, one after the other), but only up to
        ``OLD_RENDER_BYTES`` in all, the oldest let go first, so that a flood of
        prerolls cannot fill memory with renders of the whole ring."""
        cache = entry.cache
        if not cache.kept:
            cache.kept = True
            heapq.heappush(self._old, (entry.position, entry))
        renders = cache.renders()
        if renders == cache.kept_renders:
            return  # another joiner walking renders already counted
        cache.kept_renders = renders
        size = cache.size()
        self.old_bytes += size - cache.kept_bytes
        cache.kept_bytes = size
        while self.old_bytes > OLD_RENDER_BYTES and len(self._old) > 1:
            self._let_go_oldest()

    def let_go_old(self, first_position: int) -> None:
        """The kept renders of entries the ring no longer holds: nobody can walk them
        again (called for every frame published; most often there are none)."""
        old = self._old
        while old and old[0][0] < first_position:
            self._let_go_oldest()

    def _let_go_oldest(self) -> None:
        gone = heapq.heappop(self._old)[1].cache
        self.old_bytes -= gone.kept_bytes
        gone.clear()
