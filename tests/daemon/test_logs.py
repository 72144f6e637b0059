"""Logging setup: text and JSON lines, levels, one handler however often it is called."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator

import pytest

from relay.logs import configure_logging, format_statistics


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


def test_json_lines_with_extra_fields_and_traceback() -> None:
    buf = io.StringIO()
    configure_logging("info", "json", stream=buf)
    log = logging.getLogger("relay.test")
    log.info("subscriber joined", extra={"peer": "127.0.0.1", "format": "json"})
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        log.exception("task crashed")
    log.debug("per frame detail")  # below the level
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2
    first, second = (json.loads(line) for line in lines)
    assert first["level"] == "INFO" and first["logger"] == "relay.test"
    assert first["msg"] == "subscriber joined"
    assert first["peer"] == "127.0.0.1" and first["format"] == "json"
    assert first["time"].endswith("Z") and isinstance(first["t"], float)
    assert second["level"] == "ERROR"
    assert "RuntimeError: boom" in second["exc"] and "Traceback" in second["exc"]


def test_text_format_and_level() -> None:
    buf = io.StringIO()
    configure_logging("warning", "text", stream=buf)
    log = logging.getLogger("relay.test")
    log.info("not shown")
    log.warning("source lost: %s", "tcp://127.0.0.1:7003")
    out = buf.getvalue()
    assert "not shown" not in out
    line = out.strip()
    assert line.endswith("WARNING relay.test: source lost: tcp://127.0.0.1:7003")
    assert line[:4].isdigit()


def test_configuring_again_replaces_the_handler() -> None:
    a, b = io.StringIO(), io.StringIO()
    configure_logging("info", "text", stream=a)
    configure_logging("debug", "json", stream=b)
    logging.getLogger("relay.test").debug("once")
    assert a.getvalue() == ""
    assert len(b.getvalue().splitlines()) == 1


def test_bad_level_is_refused() -> None:
    with pytest.raises(ValueError, match="log level"):
        configure_logging("loud")


def test_third_party_chatter_is_quiet_at_info() -> None:
    buf = io.StringIO()
    configure_logging("info", "text", stream=buf)
    logging.getLogger("websockets.server").info("connection open")
    logging.getLogger("websockets.server").warning("real trouble")
    assert "connection open" not in buf.getvalue()
    assert "real trouble" in buf.getvalue()


def test_format_statistics_flattens() -> None:
    line = format_statistics(
        {"frames_in": 120, "source": {"state": "live", "rate_hz": 119.98765}, "subs": [1, 2]}
    )
    assert line == "frames_in=120 source.state=live source.rate_hz=119.988 subs=2"
