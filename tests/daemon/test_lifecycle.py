"""Lifecycle: supervision, phased shutdown within the grace period, signals (subprocess)."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from relay.lifecycle import Lifecycle, Phase, periodic


async def test_a_crashing_task_is_logged_with_its_traceback_and_stops(
    caplog: pytest.LogCaptureFixture,
) -> None:
    life = Lifecycle(grace_period=1.0)

    async def bad() -> None:
        await asyncio.sleep(0.01)
        raise ValueError("decoder exploded")

    life.watch(asyncio.create_task(bad(), name="source"))
    async with asyncio.timeout(5):
        await life.wait_stop()
    assert await life.shutdown([]) is True
    assert life.crashed == ["source"]
    assert life.exit_code == 1
    rec = next(r for r in caplog.records if "crashed" in r.getMessage())
    assert rec.levelname == "ERROR" and rec.exc_info is not None
    assert "decoder exploded" in rec.getMessage()


async def test_phases_run_in_order_and_a_stuck_one_is_cut_at_the_grace_period() -> None:
    life = Lifecycle(grace_period=0.5)
    order: list[str] = []

    async def step(name: str, delay: float) -> None:
        order.append(name)
        await asyncio.sleep(delay)

    never = asyncio.create_task(asyncio.sleep(3600), name="stuck-subscriber")
    life.watch(never, essential=False)
    t0 = time.monotonic()
    clean = await life.shutdown(
        [
            Phase("stop accepting", lambda: step("stop accepting", 0)),
            Phase("close subscribers", lambda: step("close subscribers", 10)),
            Phase("stop source", lambda: step("stop source", 0)),
        ]
    )
    elapsed = time.monotonic() - t0
    assert order == ["stop accepting", "close subscribers"]
    assert not clean and life.exit_code == 1
    assert "close subscribers" in life.unclean and "stop source" in life.unclean
    assert "stuck-subscriber" in life.unclean
    assert never.cancelled()
    assert 0.4 < elapsed < 2.5


async def test_clean_shutdown_exit_0_and_background_tasks_cancelled_quietly() -> None:
    life = Lifecycle(grace_period=2.0)
    ticks: list[int] = []
    bg = asyncio.create_task(periodic(0.01, lambda: ticks.append(1)), name="stats")
    life.watch_background(bg)
    worker = asyncio.create_task(asyncio.sleep(0.05), name="worker")
    life.watch(worker, essential=False)
    await asyncio.sleep(0.1)
    assert await life.shutdown([Phase("noop", lambda: asyncio.sleep(0))]) is True
    assert life.exit_code == 0
    assert bg.cancelled() and ticks


async def test_an_essential_task_that_ends_stops_the_relay() -> None:
    life = Lifecycle()
    life.watch(asyncio.create_task(asyncio.sleep(0), name="source"))
    async with asyncio.timeout(5):
        await life.wait_stop()
    assert life.exit_code == 0


SCRIPT = textwrap.dedent(
    """
    import asyncio, sys
    from relay.lifecycle import Lifecycle, Phase
    from relay.logs import configure_logging

    async def main():
        configure_logging("info", "text")
        life = Lifecycle(grace_period=float(sys.argv[1]))
        life.install_signal_handlers()
        print("ready", flush=True)
        await life.wait_stop()
        await life.shutdown([Phase("slow phase", lambda: asyncio.sleep(float(sys.argv[2])))])
        print("clean" if life.exit_code == 0 else "unclean", flush=True)
        return life.exit_code

    sys.exit(asyncio.run(main()))
    """
)


def _start(grace: float, phase: float) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, "-c", SCRIPT, str(grace), str(phase)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stdout is not None
    assert p.stdout.readline().strip() == "ready"
    return p


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_shuts_down_cleanly_with_exit_0(sig: signal.Signals) -> None:
    p = _start(5.0, 0.1)
    p.send_signal(sig)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert out.strip() == "clean"
    assert f"{sig.name} received: shutting down" in err


def test_a_second_signal_forces_the_exit() -> None:
    p = _start(30.0, 30.0)
    p.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert time.monotonic() - t0 < 5
    assert p.returncode == 128 + signal.SIGTERM
    assert "second SIGTERM during shutdown: forcing exit" in err
    assert "clean" not in out


def test_grace_period_overrun_exits_1() -> None:
    p = _start(0.3, 30.0)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 1
    assert out.strip() == "unclean"
    assert "slow phase did not finish within the grace period" in err
