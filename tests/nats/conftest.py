from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from .natsproc import NatsServers, nats_server_binary


@pytest.fixture
def nats_servers(tmp_path: Path) -> Iterator[NatsServers]:
    servers = NatsServers(nats_server_binary(), tmp_path)
    try:
        yield servers
    finally:
        servers.close()
