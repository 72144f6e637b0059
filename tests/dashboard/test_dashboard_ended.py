"""The dashboard on a source that ends: a ``.calc`` file replayed once.

The page shows ``live`` while frames flow, then ``ended`` when the relay says so (the relay
keeps serving), its counter stops, and a page opened afterwards says ``ended`` at once.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from relay.model import Frame
from relay.protocol.calcfile import write_calc
from tests.dashboard.conftest import Dashboard, RelayProcess, open_dashboard

pytestmark = pytest.mark.browser

SECONDS = 3.0
RATE = 120


def _calc_file(path: Path) -> Path:
    """A 21-bone figure standing on the floor, bobbing, for SECONDS at RATE."""
    frames = []
    for k in range(int(SECONDS * RATE)):
        data = np.zeros((21, 16), np.float32)
        data[:, 6] = 1.0  # identity orientations
        data[:, 2] = -0.08 * np.arange(21) - 0.02 * np.sin(k / 10)  # Z down: up the figure
        frames.append(
            Frame(avatar=0, name="Replay", frame_index=k, data=data, contacts=(1.0, k % 2))
        )
    write_calc(frames, path, frame_time=1 / RATE)
    return path


@pytest.fixture(scope="module")
def file_relay(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RelayProcess]:
    path = _calc_file(tmp_path_factory.mktemp("calc") / "once.calc")
    yield from RelayProcess(source=f"file://{path}").running()


@pytest.fixture(scope="module")
def replay(browser: Any, file_relay: RelayProcess) -> Iterator[Dashboard]:
    dash = open_dashboard(browser, file_relay, 1200, 760)
    page = dash.page
    page.on("console", lambda m: m.type == "error" and dash.console_errors.append(m.text))
    page.goto(f"{file_relay.http}/")
    try:
        yield dash
    finally:
        page.context.close()


def test_live_then_ended(replay: Dashboard) -> None:
    page = replay.page
    replay.wait_for("d.state === 'live' && d.framesReceived > 0", timeout_s=SECONDS)
    assert replay.hook("d.lastFrame.source") == "live"
    replay.wait_for("d.state === 'ended'", timeout_s=SECONDS + 5)
    assert page.locator("#state").inner_text().strip().lower() == "ended"
    assert page.locator("#conn").get_attribute("data-conn") == "open"  # the relay stays
    assert page.locator("#banner").is_hidden()
    frames = replay.hook("d.framesReceived")
    page.wait_for_timeout(600)
    assert replay.hook("d.framesReceived") == frames
    assert replay.hook("d.state") == "ended"
    history = [h["state"] for h in replay.hook("d.stateHistory")]
    assert history.index("live") < history.index("ended")
    assert replay.console_errors == []


def test_a_page_opened_after_the_end_says_ended(replay: Dashboard) -> None:
    page = replay.page
    page.reload()
    replay.wait_for("d.connection === 'open'", timeout_s=10)
    assert replay.hook("d.state") == "ended"
    assert replay.hook("d.sourceState") == "ended"
    assert "live" not in [h["state"] for h in replay.hook("d.stateHistory")]
    assert replay.hook("d.framesReceived") == 0
    assert replay.console_errors == []
