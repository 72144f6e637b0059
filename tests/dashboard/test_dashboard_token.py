"""The dashboard against a relay that requires an access token (``--token-file``).

The page cannot read a refused WebSocket handshake; it asks the relay over HTTP, stops
retrying, says why and offers a token field. With a wrong token it is refused again;
with the right one it goes live, and never shows the token in the URL it offers.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.dashboard.conftest import Dashboard, RelayProcess, open_dashboard

pytestmark = pytest.mark.browser

TOKEN = "dashboard-test-token-0123456789"


@pytest.fixture(scope="module")
def token_relay(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RelayProcess]:
    path: Path = tmp_path_factory.mktemp("tokens") / "tokens.txt"
    path.write_text(f"{TOKEN}\n")
    yield from RelayProcess("--token-file", str(path)).running()


@pytest.fixture(scope="module")
def guarded(browser: Any, token_relay: RelayProcess) -> Iterator[Dashboard]:
    # Refused handshakes log console errors by design; uncaught exceptions are bugs.
    dash = open_dashboard(browser, token_relay, 1200, 760)
    dash.page.on("request", lambda req: dash.requests.append(req.url))
    try:
        yield dash
    finally:
        dash.page.context.close()


def test_without_a_token_the_page_says_so_and_stops(guarded: Dashboard) -> None:
    page = guarded.page
    page.goto(f"{guarded.relay.http}/")
    guarded.wait_for("d.connection === 'refused'", timeout_s=10)
    assert guarded.hook("d.refusal.status") == 401
    assert "token" in guarded.hook("d.refusal.message")
    assert page.locator("#state").inner_text().strip().lower() == "refused"
    assert page.locator("#banner").is_visible()
    assert page.locator("#token-input").is_visible()
    assert page.locator("#picker-error").is_visible()
    # It stopped: no more handshakes go out.
    sockets = sum(1 for u in guarded.requests if u.startswith("ws:"))
    page.wait_for_timeout(1500)  # retries would come every 0.5-2 s
    assert sum(1 for u in guarded.requests if u.startswith("ws:")) == sockets
    assert guarded.hook("d.framesReceived") == 0
    assert guarded.console_errors == []


def test_a_wrong_token_is_refused_again(guarded: Dashboard) -> None:
    page = guarded.page
    page.fill("#token-input", "not-the-token")
    with page.expect_navigation():
        page.press("#token-input", "Enter")
    assert "token=not-the-token" in page.url
    guarded.wait_for("d.connection === 'refused'", timeout_s=10)
    assert guarded.hook("d.refusal.status") in (401, 403)
    assert guarded.hook("d.framesReceived") == 0


def test_the_right_token_goes_live(guarded: Dashboard) -> None:
    page = guarded.page
    page.fill("#token-input", TOKEN)
    with page.expect_navigation():
        page.click("#token-form button")
    guarded.wait_for("d.state === 'live' && d.framesReceived > 10", timeout_s=15)
    assert page.locator("#banner").is_hidden()
    sub = guarded.wait_for("d.contract && d.pickerFrame && d.contract", timeout_s=10)
    assert sub["coords"] == "native"
    # The URL offered to integrators does not carry this page's secret.
    assert TOKEN not in page.locator("#picker-url").inner_text()
    assert guarded.hook("d.pickerUrl").count(TOKEN) == 1  # but the page's own socket does
    assert guarded.console_errors == []
