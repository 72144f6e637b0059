"""The dashboard in a real headless browser against a real ``relay serve`` (issue 7).

One relay subprocess and one chromium per module (fixtures in conftest.py). The tests
read what the page drew through its read-only hook ``window.relayDashboard`` and check it
against the stream the test receives over its own ``websockets`` client.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from urllib.parse import parse_qs, urlsplit

import pytest
from playwright.sync_api import expect
from websockets.sync.client import connect

from tests.dashboard.conftest import ARTIFACTS, Dashboard

pytestmark = pytest.mark.browser

VIEW_CONTRACT = "coords=gltf&fields=position,contact"
# The view's background, and the pixel distance from it that counts as "something drawn".
BACKGROUND = (0x10, 0x15, 0x1D)


# Directions in a right-handed frame (gltf's: X left, Y up, Z forward).
_DIRECTIONS = {
    "left": (1, 0, 0),
    "right": (-1, 0, 0),
    "up": (0, 1, 0),
    "down": (0, -1, 0),
    "forward": (0, 0, 1),
    "back": (0, 0, -1),
}


def _handedness(axes: list[str]) -> str:
    x, y, z = (_DIRECTIONS[a] for a in axes)
    cross = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
    return "right" if sum(c * w for c, w in zip(cross, z, strict=True)) > 0 else "left"


def _receive_frames(
    url: str,
    until: Callable[[list[dict]], bool],
    timeout_s: float = 10.0,
    on_open: Callable[[], None] | None = None,
) -> tuple[dict, list[dict]]:
    """Hello and frames from the relay until ``until(frames)`` holds; ``on_open`` runs
    once the hello is in (so what it looks at happened after this client subscribed)."""
    frames: list[dict] = []
    # max_queue=None: with a bounded queue the client stops reading when it is full, and
    # closing then waits out close_timeout for a close frame stuck behind the frames.
    with connect(url, open_timeout=5, close_timeout=1, max_size=None, max_queue=None) as ws:
        hello = json.loads(ws.recv(timeout=5))
        if on_open is not None:
            on_open()
        deadline = time.monotonic() + timeout_s
        while not until(frames):
            assert time.monotonic() < deadline, f"no matching frame in {timeout_s} s"
            msg = json.loads(ws.recv(timeout=5))
            if msg.get("type") == "frame":
                frames.append(msg)
    return hello, frames


def test_page_loads_with_no_console_errors(dashboard: Dashboard) -> None:
    page = dashboard.page
    page.wait_for_timeout(1500)  # let the status poll and the picker run once or more
    assert dashboard.console_errors == []
    assert dashboard.hook("d.webgl") is True, "WebGL did not start: the 3D view is missing"
    # Everything came from the relay itself: no CDN, no font service.
    origin = dashboard.relay.http
    ws_origin = dashboard.relay.ws
    foreign = [u for u in dashboard.requests if not u.startswith((origin, ws_origin, "data:"))]
    assert foreign == []
    loaded = {urlsplit(u).path for u in dashboard.requests}
    assert "/static/vendor/three/three.module.min.js" in loaded
    assert "/static/vendor/three/OrbitControls.js" in loaded
    # The stream's source shows at a glance.
    assert page.locator("#state").inner_text().strip().lower() == "live"
    assert page.locator("#source-kind").inner_text().strip() not in ("", "-")
    assert page.locator("#conn").get_attribute("data-conn") == "open"


def test_frame_counter_rates_and_latency(dashboard: Dashboard) -> None:
    page = dashboard.page
    first = int(page.locator("#frames").inner_text())
    hooked = dashboard.hook("d.framesReceived")
    page.wait_for_timeout(1200)
    second = int(page.locator("#frames").inner_text())
    assert second > first
    assert dashboard.hook("d.framesReceived") > hooked
    # Rate in from seq over the relay's t: the simulated performer's 120 Hz.
    rate_in = dashboard.hook("d.rateIn(0)")
    assert rate_in is not None and 100 < rate_in < 140, rate_in
    assert "Hz" in page.locator("#rate-in").inner_text()
    # Rate out: messages received per second: two avatars at the view's rate each.
    view_rate = dashboard.hook("d.hello.subscription.rate")
    expected = 2 * view_rate
    rate_out = dashboard.hook("d.rateOut")
    assert 0.5 * expected < rate_out < 1.3 * expected, (rate_out, view_rate)
    # Latency through the ping/pong clock offset: on one machine, small and not negative
    # beyond clock-estimate noise (half a ping's round trip, which a loaded machine
    # stretches to tens of milliseconds).
    # A page held up as it starts (headless chromium draws in software: long tasks of
    # 50-400 ms for its first 3 s here) handles frames and pongs late at first: until then
    # its readings are the page's own lag, so they are taken once they have settled.
    dashboard.wait_for("Math.abs(d.clockOffset) < 0.05", timeout_s=10)  # same clock
    settled = "d.latency !== null && d.latency < 0.5 && d.latency"
    latency = dashboard.wait_for(settled, timeout_s=10)
    assert -0.05 < latency < 0.5, latency
    assert page.locator("#latency").inner_text().endswith("ms")
    assert int(page.locator("#drops").inner_text()) == dashboard.hook("d.drops") >= 0


def test_skeleton_matches_the_stream(dashboard: Dashboard) -> None:
    """The three.js joints of every avatar sit at the positions of the frame they show."""
    # Sequential with a short preroll: every frame from just before this client joined,
    # so whatever the page draws after the join is among them.
    url = f"{dashboard.relay.ws}/stream?{VIEW_CONTRACT}&policy=sequential&preroll=60"
    avatars = dashboard.wait_for("d.avatars().length >= 2 && d.avatars()", timeout_s=5)
    drawn: dict[int, dict] = {}
    seen: set[tuple[int, int]] = set()

    def snapshot() -> None:
        dashboard.wait_for(f"d.drawn(0) && d.drawn(0).t > {time.time()}", timeout_s=5)
        drawn.update({a: dashboard.hook(f"d.drawn({a})") for a in avatars})

    def have_all(frames: list[dict]) -> bool:
        if frames:
            seen.add((frames[-1]["avatar"], frames[-1]["seq"]))
        return all((a, d["seq"]) in seen for a, d in drawn.items())

    hello, frames = _receive_frames(url, have_all, on_open=snapshot)
    assert hello["session"] == drawn[avatars[0]]["session"]
    bones = hello["skeleton"]["bones"]
    by_key = {(f["avatar"], f["seq"]): f for f in frames}
    for a, d in drawn.items():
        frame = by_key[(a, d["seq"])]
        assert d["bones"] == bones
        assert len(d["positions"]) == len(frame["position"]) == len(bones)
        worst = max(
            abs(p - q)
            for drawn_p, stream_p in zip(d["positions"], frame["position"], strict=True)
            for p, q in zip(drawn_p, stream_p, strict=True)
        )
        assert worst < 1e-4, (a, worst)
        assert all(d["visible"])
        # Foot contacts: contact = [contactL, contactR]; the foot joint turns green.
        assert d["contacts"] == {
            "LeftFoot": bool(frame["contact"][0]),
            "RightFoot": bool(frame["contact"][1]),
        }
        for foot, on in d["contacts"].items():
            assert (d["footColours"][foot] == 0x2FE07A) == on
    # Two avatars are two figures, not one drawn twice.
    a0, a1 = (drawn[a]["positions"][0] for a in avatars[:2])
    assert math.dist(a0, a1) > 0.05


def test_joints_are_drawn_where_the_camera_projects_them(dashboard: Dashboard) -> None:
    """Pause the view, then read the canvas pixels under the projected body joints."""
    page = dashboard.page
    # Centre the first avatar (follow would keep panning to the middle of both), freeze.
    page.uncheck("#follow")
    page.click("#reset-camera")
    page.click("#pause")
    try:
        dashboard.wait_for("d.paused")
        page.wait_for_timeout(200)  # at least one rendered frame while paused
        result = page.evaluate(
            """() => {
            const d = window.relayDashboard;
            const gl = document.querySelector('#view canvas');
            const c = document.createElement('canvas');
            c.width = gl.width; c.height = gl.height;
            const ctx = c.getContext('2d');
            ctx.drawImage(gl, 0, 0);
            const rect = gl.getBoundingClientRect();
            const sx = gl.width / rect.width, sy = gl.height / rect.height;
            const screen = d.jointScreenPositions(0);
            const out = [];
            for (let i = 0; i < 21; i++) {
                const p = screen[i];
                const x = Math.round((p.x - rect.left) * sx);
                const y = Math.round((p.y - rect.top) * sy);
                const px = ctx.getImageData(x - 1, y - 1, 3, 3).data;
                let best = 0;
                for (let k = 0; k < px.length; k += 4) {
                    best = Math.max(best, Math.abs(px[k] - 0x10) + Math.abs(px[k+1] - 0x15)
                                          + Math.abs(px[k+2] - 0x1d));
                }
                out.push({onScreen: p.onScreen, diff: best});
            }
            return out;
        }"""
        )
    finally:
        page.click("#pause")
        page.check("#follow")
    assert all(j["onScreen"] for j in result), result
    drawn = [j for j in result if j["diff"] > 60]
    assert len(drawn) >= 18, result  # a joint may hide behind another one


def test_status_table_lists_the_subscribers(dashboard: Dashboard) -> None:
    page = dashboard.page
    polls = dashboard.hook("d.statusPolls")
    dashboard.wait_for(f"d.statusPolls > {polls}", timeout_s=5)
    # The page's own two subscriptions (view and picker) at least.
    count = int(page.locator("#subscribers").get_attribute("data-count") or 0)
    assert count >= 2
    text = page.locator("#subscribers").inner_text()
    assert "gltf" in text  # the view's contract is among the listed options
    assert page.locator("#status-error").is_hidden()
    # a relay without push outputs: no outputs section (tests/dashboard/test_dashboard_outputs.py)
    assert dashboard.hook("d.status.outputs") == []
    assert page.locator("#outputs-panel").is_hidden()
    assert page.locator("#outputs").get_attribute("data-count") == "0"


def _echoed(dashboard: Dashboard, coords: str) -> dict:
    return dashboard.wait_for(
        f"d.contract && d.pickerFrame && d.pickerUrl.includes('{coords}') && d.contract",
        timeout_s=10,
    )


def test_contract_picker_unity(dashboard: Dashboard) -> None:
    page = dashboard.page
    page.select_option("#preset", "unity")
    sub = _echoed(dashboard, "coords=unity")
    assert sub["coords"] == "unity"
    assert sub["handedness"] == "left" == _handedness(sub["axes"])
    assert sub["axes"] == ["right", "up", "forward"]
    assert page.locator("#contract-handedness").inner_text() == "left"
    assert page.locator("#contract-axes").inner_text() == "X right, Y up, Z forward"
    # The view draws the chosen frame's axes, labelled.
    axes = dashboard.hook("d.axes")
    assert [a["word"] for a in axes["axes"]] == ["right", "up", "forward"]
    expect(page.locator("#view-legend")).to_contain_text("X right", timeout=2000)
    # What an integrator's own program gets at the URL shown equals what the page echoed.
    shown = page.locator("#picker-url").inner_text()
    assert shown.startswith(dashboard.relay.ws)
    hello, frames = _receive_frames(shown, lambda fs: len(fs) >= 1)
    # (``rate`` echoes the source's measured rate at subscription time: it may differ.)
    same = {k: v for k, v in hello["subscription"].items() if k != "rate"}
    assert same == {k: v for k, v in sub.items() if k != "rate"}
    assert set(frames[0]) >= {"position", "velocity", "quaternion", "contact"}
    assert len(frames[0]["position"]) == 1  # one bone: the chosen one
    # The page shows that bone's numbers as they arrive.
    values = page.locator("#bone-values td[data-field='position']").first.inner_text()
    assert values.startswith("[") and values.count(",") == 2


def test_contract_picker_options_and_custom_axes(dashboard: Dashboard) -> None:
    page = dashboard.page
    page.select_option("#preset", "bvh")
    sub = _echoed(dashboard, "coords=bvh")
    assert sub["units"] == "cm" and sub["axes"] == ["left", "up", "forward"]
    page.select_option("#units", "mm")
    page.select_option("#quat", "xyzw")
    page.select_option("#rotations", "local")
    page.select_option("#bone", "LeftHand")
    sub = _echoed(dashboard, "units=mm")
    assert (sub["units"], sub["quat"], sub["rotations"]) == ("mm", "xyzw", "local")
    assert sub["bones"] == ["LeftHand"]
    query = parse_qs(urlsplit(dashboard.hook("d.pickerUrl")).query)
    assert query["bones"] == ["LeftHand"] and query["quat"] == ["xyzw"]
    # Fields: drop velocity and quaternion; the frames carry only what was asked.
    page.uncheck("#fields input[value='velocity']")
    page.uncheck("#fields input[value='quaternion']")
    sub = _echoed(dashboard, "fields=position")
    assert set(sub["fields"]) == {"position", "contact"}
    frame = dashboard.wait_for("d.pickerFrame && !('velocity' in d.pickerFrame) && d.pickerFrame")
    assert "quaternion" not in frame and "position" in frame
    # Custom axes: an impossible choice is refused on the page, nothing is subscribed.
    page.select_option("#preset", "custom")
    sub = _echoed(dashboard, "axes=right")  # the custom default: unity's axes
    assert sub["axes"] == ["right", "up", "forward"] and sub["handedness"] == "left"
    url_before = dashboard.hook("d.pickerUrl")
    page.select_option("#axis-x", "up")
    page.select_option("#axis-y", "up")
    assert page.locator("#picker-error").is_visible()
    assert "perpendicular" in page.locator("#picker-error").inner_text()
    assert dashboard.hook("d.pickerUrl") == url_before
    page.select_option("#axis-x", "back")
    page.select_option("#axis-y", "up")
    page.select_option("#axis-z", "left")
    sub = _echoed(dashboard, "axes=back")
    assert sub["axes"] == ["back", "up", "left"]
    assert sub["handedness"] == _handedness(sub["axes"]) == "right"  # back x up = left
    assert page.locator("#picker-error").is_hidden()
    # Back to unity for the screenshot and the restart test.
    page.check("#fields input[value='velocity']")
    page.check("#fields input[value='quaternion']")
    page.select_option("#units", "")
    page.select_option("#quat", "wxyz")
    page.select_option("#rotations", "global")
    page.select_option("#bone", "Hips")
    page.select_option("#preset", "unity")
    _echoed(dashboard, "coords=unity")


def test_screenshot(dashboard: Dashboard) -> None:
    page = dashboard.page
    page.select_option("#plot-bone", "LeftFoot")
    page.select_option("#plot-component", "1")
    dashboard.wait_for("d.plotPoints > 100", timeout_s=5)
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / "dashboard.png"
    size = page.viewport_size
    page.set_viewport_size({"width": 1400, "height": 1180})  # the subscriber table too
    try:
        dashboard.wait_for("d.statusPolls > 0")
        page.wait_for_timeout(400)  # a redraw at the new size
        page.screenshot(path=str(path))
    finally:
        page.set_viewport_size(size)
    assert path.stat().st_size > 20_000  # a real picture, not an empty page


def test_recovers_after_the_relay_restarts(dashboard: Dashboard) -> None:
    page = dashboard.page
    relay = dashboard.relay
    port = relay.port
    assert port is not None
    old_session = dashboard.hook("d.hello.session")
    dashboard.restarting = True  # failed connection attempts are expected from here on
    try:
        assert relay.stop() is not None
        dashboard.wait_for("d.state === 'reconnecting'", timeout_s=5)
        assert page.locator("#banner").is_visible()
        assert "reconnecting" in page.locator("#banner").inner_text()
        assert page.locator("#state").inner_text().strip().lower() == "reconnecting"
        frozen = dashboard.hook("d.framesReceived")
        page.wait_for_timeout(1500)  # a few retries against nothing
        assert dashboard.hook("d.framesReceived") == frozen
        relay.start(port)
        started = time.monotonic()
        dashboard.wait_for(f"d.state === 'live' && d.framesReceived > {frozen + 60}", timeout_s=10)
        assert time.monotonic() - started < 5.0  # backoff is capped at 2 s
    finally:
        dashboard.restarting = False
    assert dashboard.hook("d.hello.session") != old_session
    assert page.locator("#banner").is_hidden()
    assert page.locator("#state").inner_text().strip().lower() == "live"
    history = [h["state"] for h in dashboard.hook("d.stateHistory")]
    i = len(history) - 1 - history[::-1].index("reconnecting")
    assert "live" in history[i:]
    # The picker resubscribed too, with the contract it had.
    frames = dashboard.hook("d.pickerFrames")
    sub = dashboard.wait_for(f"d.pickerFrames > {frames} && d.contract", timeout_s=5)
    assert sub["coords"] == "unity"
    # And the drawing follows the new relay's stream.
    seq = dashboard.wait_for("d.drawn(0) && d.drawn(0).seq", timeout_s=5)
    dashboard.wait_for(f"d.drawn(0).seq > {seq}", timeout_s=5)
