"""The event loop's busy stretches (relay.loopwatch): what ``relay serve`` reports in
``/metrics`` as ``relay_loop_busy_seconds``."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Coroutine
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest

from relay.loopwatch import BUCKETS, Busy, WatchedSelector
from relay.publish.metrics import LoopCollector


def run_on_watched_loop(busy: Busy, main: Coroutine[Any, Any, None]) -> None:
    with asyncio.Runner(
        loop_factory=lambda: asyncio.SelectorEventLoop(WatchedSelector(busy))
    ) as r:
        r.run(main)


def test_a_callback_that_holds_the_loop_is_one_long_stretch() -> None:
    busy = Busy()

    async def main() -> None:
        for _ in range(20):
            await asyncio.sleep(0.001)  # short stretches
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        loop.call_soon(lambda: (time.sleep(0.03), done.set_result(None)))
        await done
        for _ in range(5):
            await asyncio.sleep(0.001)

    run_on_watched_loop(busy, main())
    assert busy.watched
    assert 0.03 <= busy.longest < 0.5
    cumulative = dict(busy.cumulative())
    assert cumulative["0.02"] < cumulative["0.05"]  # the 30 ms one, in its bucket
    assert cumulative["+Inf"] == busy.count() >= 25
    assert busy.total >= 0.03


def test_an_idle_loop_is_not_busy() -> None:
    busy = Busy()

    async def main() -> None:
        await asyncio.sleep(0.2)  # waiting in the selector is not busy

    run_on_watched_loop(busy, main())
    assert busy.longest < 0.1
    assert busy.total < 0.1


def test_reset_leaves_out_the_stretch_running_then() -> None:
    busy = Busy()
    busy.record(0.2)
    busy.reset()
    busy.record(0.15)  # the stretch reset ran in: start-up's, left out
    busy.record(0.004)
    assert busy.longest == 0.004
    assert busy.count() == 1
    assert dict(busy.cumulative())["0.005"] == 1


def test_prometheus_text_of_the_histogram() -> None:
    busy = Busy()
    busy.watched = True
    for seconds in (0.0005, 0.003, 0.012, 2.0):
        busy.record(seconds)
    registry = CollectorRegistry(auto_describe=False)
    registry.register(LoopCollector(busy))
    text = generate_latest(registry).decode()
    assert 'relay_loop_busy_seconds_bucket{le="0.001"} 1.0' in text
    assert 'relay_loop_busy_seconds_bucket{le="0.005"} 2.0' in text
    assert 'relay_loop_busy_seconds_bucket{le="0.02"} 3.0' in text
    assert f'relay_loop_busy_seconds_bucket{{le="{BUCKETS[-1]!r}"}} 3.0' in text
    assert 'relay_loop_busy_seconds_bucket{le="+Inf"} 4.0' in text
    assert "relay_loop_busy_seconds_count 4.0" in text
    assert "relay_loop_busy_max_seconds 2.0" in text


def test_a_loop_not_watched_exports_nothing() -> None:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(LoopCollector(Busy()))
    assert b"relay_loop" not in generate_latest(registry)
