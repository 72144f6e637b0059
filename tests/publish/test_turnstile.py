"""The handshake turnstile: a few at a time, in the order they came, nobody lost."""

from __future__ import annotations

import asyncio
import itertools
import time

import pytest

from relay.publish.turnstile import Turnstile


async def test_a_burst_goes_through_a_few_per_turn_in_order() -> None:
    gate = Turnstile(per_turn=4, interval=0.05)
    through: list[tuple[int, float]] = []

    async def caller(i: int) -> None:
        await gate.wait()
        through.append((i, time.monotonic()))

    t0 = time.monotonic()
    await asyncio.gather(*(caller(i) for i in range(20)))
    assert [i for i, _ in through] == list(range(20))  # first come, first through
    # callers let through together pass within microseconds, turns are 50 ms apart
    groups = [[through[0]]]
    for prev, cur in itertools.pairwise(through):
        if cur[1] - prev[1] > 0.025:
            groups.append([])
        groups[-1].append(cur)
    assert len(groups) >= 5 and max(len(g) for g in groups) <= 4
    assert through[-1][1] - t0 >= 4 * 0.05
    assert gate.waited == 16 and gate.queued == 0


async def test_callers_spread_out_in_time_pass_at_once() -> None:
    gate = Turnstile(per_turn=2, interval=0.2)
    for _ in range(4):
        t = time.monotonic()
        await gate.wait()
        assert time.monotonic() - t < 0.1  # not a turn's wait
        await asyncio.sleep(0.25)  # longer than a turn: each starts a turn of its own
    assert gate.waited == 0


async def test_a_caller_that_gives_up_takes_no_room() -> None:
    gate = Turnstile(per_turn=1, interval=0.2)
    await gate.wait()  # takes this turn's room
    gone = asyncio.create_task(gate.wait())
    await asyncio.sleep(0)
    gone.cancel()
    t = time.monotonic()
    await gate.wait()  # the next turn is this caller's, not the cancelled one's
    assert time.monotonic() - t < 0.35  # one turn, not two
    with pytest.raises(asyncio.CancelledError):
        await gone


async def test_close_lets_every_waiting_caller_go_on() -> None:
    gate = Turnstile(per_turn=1, interval=10.0)
    await gate.wait()
    waiting = [asyncio.create_task(gate.wait()) for _ in range(5)]
    await asyncio.sleep(0.01)
    assert gate.queued == 5 and not any(t.done() for t in waiting)
    gate.close()
    await asyncio.wait_for(asyncio.gather(*waiting), 1.0)


@pytest.mark.parametrize(("per_turn", "interval"), [(0, 0.01), (1, 0.0), (2, -1.0)])
def test_bad_settings_are_refused(per_turn: int, interval: float) -> None:
    with pytest.raises(ValueError, match="turnstile"):
        Turnstile(per_turn, interval)
