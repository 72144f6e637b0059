"""The HTTP routes on the WebSocket port (subscriber-api.md section 4).

``/healthz``, ``/metrics`` (Prometheus text), ``/api/status`` (JSON), ``/`` and
``/static/<file>`` (the dashboard). Independent of the WebSocket library: a route takes
a path (and the token the request carried) and gives back ``(status, content type,
body)``; ``websocket.py`` turns that into the handshake's HTTP response, after checking
the request's Host. The handshake's header helpers live here too: a header that may
appear once (:func:`single_header`) and the ``Authorization: Bearer`` token
(:func:`bearer`).

When the relay requires tokens, ``/api/status`` and ``/metrics`` require one too (the
``token`` query option or ``Authorization: Bearer``: Prometheus sends the latter with
``authorization: {credentials: ...}``): they name every subscriber's address and
options. ``/healthz`` and the dashboard's files do not: a health check carries no
secrets, and the dashboard asks for the token itself.
"""

from __future__ import annotations

import gc
import html
import http
import mimetypes
from collections.abc import Callable
from email.utils import formatdate
from pathlib import Path
from urllib.parse import parse_qsl, unquote

import orjson
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from websockets.datastructures import Headers
from websockets.http11 import Response

from relay.errors import Refusal
from relay.gcpolicy import watch
from relay.hub import Hub
from relay.loopwatch import BUSY
from relay.publish.metrics import (
    AccessCollector,
    GcCollector,
    HubCollector,
    LoopCollector,
    OutputCollector,
)

__all__ = [
    "DEFAULT_STATIC",
    "HTML",
    "JSON",
    "TEXT",
    "AccessCollector",
    "HttpRoutes",
    "OutputCollector",
    "Reply",
    "json_reply",
]
"""The collectors (relay.publish.metrics) are named here too, where they were defined
before."""

JSON = "application/json"
HTML = "text/html; charset=utf-8"
TEXT = "text/plain; charset=utf-8"
DEFAULT_STATIC = Path(__file__).resolve().parent.parent / "dashboard" / "static"
_TYPES = {
    ".html": HTML,
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": JSON,
    ".map": JSON,
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
    ".wasm": "application/wasm",
    ".txt": TEXT,
}
_FALLBACK_INDEX = b"""<!doctype html>
<html><head><meta charset="utf-8"><title>relay</title></head>
<body><h1>relay</h1>
<p>The dashboard is not installed. See <a href="/api/status">/api/status</a>,
<a href="/healthz">/healthz</a> and <a href="/metrics">/metrics</a>;
stream at <code>/stream</code>.</p></body></html>
"""

Reply = tuple[int, str, bytes]


def json_reply(status: int, body: object) -> Reply:
    return status, JSON, orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


class HttpRoutes:
    """Answers the relay's HTTP requests from the hub's state."""

    def __init__(
        self,
        hub: Hub,
        *,
        static_dir: Path | None = DEFAULT_STATIC,
        status_extra: Callable[[], dict[str, object]] | None = None,
        check_token: Callable[[str | None], None] | None = None,
    ) -> None:
        """``check_token``: raises Refusal when a token is required and missing or wrong
        (the policy's), for the routes that reveal the subscribers."""
        self.hub = hub
        self.check_token = check_token
        self.static_dir = static_dir.resolve() if static_dir is not None else None
        self.status_extra = status_extra
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(HubCollector(hub))
        self.registry.register(GcCollector(watch(), gc.get_freeze_count))
        self.registry.register(LoopCollector(BUSY))

    def handle(self, raw_path: str, token: str | None = None) -> Reply:
        """The reply to a GET of ``raw_path``; ``token``: from the request's
        ``Authorization: Bearer`` header (the ``token`` query option counts too)."""
        path, _, query = raw_path.partition("?")
        if path == "/healthz":
            return self.healthz()
        if path in ("/metrics", "/api/status"):
            refusal = self._refused(token or _query_token(query))
            if refusal is not None:
                return json_reply(refusal.status, refusal.as_dict())
            if path == "/metrics":
                return 200, CONTENT_TYPE_LATEST, generate_latest(self.registry)
            return self.api_status()
        if path in ("/", "/index.html"):
            return self.static("index.html", fallback=True)
        if path.startswith("/static/"):
            return self.static(unquote(path[len("/static/") :]))
        return 404, TEXT, f"not found: {html.escape(path)}\n".encode()

    def _refused(self, token: str | None) -> Refusal | None:
        if self.check_token is None:
            return None
        try:
            self.check_token(token)
        except Refusal as exc:
            return exc
        return None

    def healthz(self) -> Reply:
        hub = self.hub
        live = hub.state.value == "live"
        age = (hub.now() - hub.last_arrival) if hub.last_arrival else None
        body = {
            "status": "ok" if live else "unavailable",
            "source": hub.state.value,
            "detail": hub.state_detail,
            "rate_hz": hub.rate_hz(),
            "last_frame_age_s": age,
            "session": hub.session,
        }
        return json_reply(200 if live else 503, body)

    def api_status(self) -> Reply:
        status = self.hub.statistics().as_dict()
        if self.status_extra is not None:
            status.update(self.status_extra())
        return json_reply(200, status)

    def static(self, name: str, *, fallback: bool = False) -> Reply:
        root = self.static_dir
        if root is None or not root.is_dir():
            if fallback:
                return 200, HTML, _FALLBACK_INDEX
            return 404, TEXT, b"no dashboard files installed\n"
        if not name or "\x00" in name or "\\" in name or name.startswith("/"):
            return 404, TEXT, b"not found\n"
        if any(part in ("", ".", "..") for part in name.split("/")):
            return 404, TEXT, b"not found\n"
        target = (root / name).resolve()
        if not target.is_relative_to(root) or not target.is_file():
            if fallback:
                return 200, HTML, _FALLBACK_INDEX
            return 404, TEXT, b"not found\n"
        ctype = _TYPES.get(target.suffix.lower())
        if ctype is None:
            ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
        return 200, ctype, target.read_bytes()


def _query_token(query: str) -> str | None:
    for key, value in parse_qsl(query, keep_blank_values=True):
        if key == "token":
            return value or None
    return None


def response(status: int, content_type: str, body: bytes) -> Response:
    """An HTTP answer to a handshake (a refusal, or a route's reply); the connection closes."""
    headers = Headers(
        [
            ("Date", formatdate(usegmt=True)),
            ("Connection", "close"),
            ("Content-Length", str(len(body))),
            ("Content-Type", content_type),
            ("Cache-Control", "no-store"),
        ]
    )
    return Response(status, http.HTTPStatus(status).phrase, headers, body)


def single_header(headers: Headers, name: str) -> str | None:
    """A header that may appear once; Refusal(400) when a request repeats it (a second
    Host or Origin would let two checks read two different values)."""
    values = headers.get_all(name)
    if len(values) > 1:
        raise Refusal(400, f"more than one {name} header", "headers")
    return values[0] if values else None


def bearer(value: str | None) -> str | None:
    """The token of an ``Authorization: Bearer`` header."""
    if value and value[:7].lower() == "bearer ":
        return value[7:].strip() or None
    return None
