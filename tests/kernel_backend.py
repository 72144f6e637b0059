"""Tests that run the C fan-out with each way it passes its sends to the kernel."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import pytest

BACKENDS = ["io_uring", "send"]


@contextlib.contextmanager
def using(name: str) -> Iterator[str]:
    """``relay._fanout`` set to backend ``name`` inside, the previous one after; the
    test is skipped where that backend is not available (io_uring refused)."""
    from relay import _fanout

    before = _fanout.backend()
    try:
        _fanout.set_backend(name)
    except OSError as exc:
        pytest.skip(f"io_uring is not available here: {exc}")
    assert _fanout.backend() == name
    try:
        yield name
    finally:
        _fanout.set_backend(before)
