"""Who may subscribe: access tokens, browser Origins, TLS, connection and size limits.

The publishers call one :class:`AccessPolicy` for every new client, before any data flows:

1. ``ticket = policy.admit(peer)`` as soon as a connection is accepted (limits on
   connections in total and per client address); ``ticket.release()`` when it ends;
2. ``policy.check_origin(origin)`` for a WebSocket handshake (browser Origin allowlist);
3. ``policy.check_token(token)`` with the ``token`` option or the ``Authorization: Bearer``
   value (tokens compared in constant time);
4. ``policy.max_message_bytes``, ``policy.max_hello_bytes`` and ``policy.hello_timeout``
   bound what a client may send and how long it may take to send its hello.

Each check raises :class:`Refusal` with the HTTP status to answer (401 bad or missing
token, 403 Origin not allowed, 503 too many connections) and a reason for the client. A
refusal is counted (``statistics()``) and costs the other clients nothing: the checks are
synchronous, take no lock and do no I/O.

``AccessPolicy()`` with no arguments admits everyone except browser pages from other
machines; :meth:`AccessPolicy.from_settings` builds the configured one.
"""

from __future__ import annotations

import hmac
import logging
import os
import re
import ssl
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

if TYPE_CHECKING:
    from relay.config import Settings, TLSSettings

log = logging.getLogger(__name__)

DEFAULT_ORIGINS: tuple[str, ...] = (
    "http://localhost:*",
    "http://127.0.0.1:*",
    "http://[::1]:*",
    "https://localhost:*",
    "https://127.0.0.1:*",
    "https://[::1]:*",
)


class Refusal(Exception):
    """A client refused before any data flows; ``status`` is the HTTP status to answer
    (401 bad or missing token, 403 Origin not allowed, 503 too many connections)."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason

    def as_dict(self) -> dict[str, object]:
        """The JSON error object a refused client gets (the TCP line, the HTTP body),
        shaped like the publishers' other error objects."""
        return {"type": "error", "status": self.status, "message": self.reason}

    def http_body(self) -> bytes:
        """The body of the HTTP error response."""
        return f"{self.status} {_PHRASES.get(self.status, 'Refused')}: {self.reason}\n".encode()


_PHRASES = {401: "Unauthorized", 403: "Forbidden", 429: "Too Many Requests", 503: "Unavailable"}


@dataclass
class Ticket:
    """A connection slot; ``release()`` it when the connection ends (idempotent)."""

    policy: AccessPolicy
    peer: str
    released: bool = False

    def release(self) -> None:
        if not self.released:
            self.released = True
            self.policy._release(self)


def _normalise_origin(origin: str) -> str:
    """``Scheme://host[:port]`` lower-cased, default ports made explicit."""
    origin = origin.strip().lower()
    parts = urlsplit(origin)
    if not parts.scheme or not parts.netloc:
        return origin  # "null" (file:// pages, sandboxed frames) and other opaque origins
    try:
        port = parts.port
    except ValueError:
        return origin
    if port is None:
        port = {"http": 80, "https": 443}.get(parts.scheme)
    host = parts.hostname or ""
    if ":" in host:
        host = f"[{host}]"
    return f"{parts.scheme}://{host}" + (f":{port}" if port is not None else "")


def _compile_pattern(pattern: str) -> re.Pattern[str]:
    """An allowed Origin: exact (normalised); ``:*`` any port; ``*`` in the host any
    sub-domain (``https://*.example.org``); ``*`` alone any origin."""
    pattern = pattern.strip().lower()
    if pattern == "*":
        return re.compile(r".*")
    port = ""
    if pattern.endswith(":*"):
        pattern, port = pattern[:-2], r":\d+"
    else:
        pattern = _normalise_origin(pattern)
    host_wildcard = r"[^/:\[\]]+"  # "https://*.example.org": one or more labels
    return re.compile(re.escape(pattern).replace(r"\*", host_wildcard) + port)


class AccessPolicy:
    """The checks every publisher applies to a new client."""

    max_message_bytes: int = 64 * 1024
    """Largest message a client may send (WebSocket frames)."""
    max_hello_bytes: int = 4096
    """Longest hello line a negotiated TCP client may send."""
    hello_timeout: float = 5.0
    """Seconds a negotiated TCP client has to send its options line."""

    def __init__(
        self,
        *,
        tokens: Iterable[str] = (),
        allowed_origins: Iterable[str] = DEFAULT_ORIGINS,
        require_origin: bool = False,
        max_connections: int = 1000,
        max_connections_per_address: int = 100,
        max_message_bytes: int = 64 * 1024,
        max_hello_bytes: int = 4096,
        hello_timeout: float = 5.0,
    ) -> None:
        self._tokens = tuple(t.encode("utf-8") for t in tokens)
        self._origins = tuple(_compile_pattern(o) for o in allowed_origins)
        self.require_origin = require_origin
        self.max_connections = max_connections
        self.max_connections_per_address = max_connections_per_address
        self.max_message_bytes = max_message_bytes
        self.max_hello_bytes = max_hello_bytes
        self.hello_timeout = hello_timeout
        self._open = 0
        self._per_peer: Counter[str] = Counter()
        self._refused: Counter[str] = Counter()
        self._admitted = 0

    @classmethod
    def from_settings(cls, settings: Settings) -> AccessPolicy:
        """The configured policy; tokens read from the list, file and environment now.

        Raises ``relay.config.ConfigError`` when a configured token source is unusable."""
        sec, lim = settings.security, settings.limits
        return cls(
            tokens=load_tokens(
                tokens=sec.tokens, token_file=sec.token_file, token_env=sec.token_env
            ),
            allowed_origins=sec.allowed_origins,
            require_origin=sec.require_origin,
            max_connections=lim.max_connections,
            max_connections_per_address=lim.max_connections_per_address,
            max_message_bytes=lim.max_message_bytes,
            max_hello_bytes=lim.max_hello_bytes,
            hello_timeout=lim.hello_timeout,
        )

    @property
    def requires_token(self) -> bool:
        return bool(self._tokens)

    # --- the checks ---

    def admit(self, peer: str) -> Ticket:
        """A slot for a new connection from ``peer`` (an IP address); raises Refusal(503)."""
        if self._open >= self.max_connections:
            self._refused["connections"] += 1
            raise Refusal(503, f"too many connections (limit {self.max_connections})")
        if self._per_peer[peer] >= self.max_connections_per_address:
            self._refused["per_address"] += 1
            raise Refusal(
                503,
                f"too many connections from {peer} "
                f"(limit {self.max_connections_per_address} per address)",
            )
        self._open += 1
        self._per_peer[peer] += 1
        self._admitted += 1
        return Ticket(self, peer)

    def check_token(self, token: str | None) -> None:
        """Raises Refusal(401) when a token is required and ``token`` is not one.

        Every configured token is compared, in constant time, whatever matches first."""
        if not self._tokens:
            return
        if not token:
            self._refused["token_missing"] += 1
            raise Refusal(
                401, "an access token is required (token option or Authorization: Bearer)"
            )
        given = token.encode("utf-8")
        ok = False
        for candidate in self._tokens:
            ok |= hmac.compare_digest(given, candidate)
        if not ok:
            self._refused["token_wrong"] += 1
            raise Refusal(401, "the access token is not valid")

    def check_origin(self, origin: str | None, host: str | None = None) -> None:
        """Raises Refusal(403) when ``origin`` (a browser's Origin header) is not allowed.

        No Origin means a non-browser client: allowed unless ``require_origin``. A page
        served by the relay itself (Origin matching the request's ``host``, when given)
        is always allowed."""
        if origin is None or origin == "":
            if self.require_origin:
                self._refused["origin_missing"] += 1
                raise Refusal(403, "an Origin header is required")
            return
        if self.origin_allowed(origin, host):
            return
        self._refused["origin"] += 1
        raise Refusal(403, f"Origin {origin!r} is not allowed")

    def origin_allowed(self, origin: str, host: str | None = None) -> bool:
        norm = _normalise_origin(origin)
        if host and urlsplit(norm).netloc == _normalise_host(host, urlsplit(norm).scheme):
            return True
        return any(p.fullmatch(norm) for p in self._origins)

    def refuse(self, kind: str) -> None:
        """Count a refusal the publisher decided itself (e.g. ``hello_timeout``,
        ``message_size``, ``hello_size``), so that ``statistics()`` shows it."""
        self._refused[kind] += 1

    def statistics(self) -> dict[str, object]:
        return {
            "connections": self._open,
            "admitted": self._admitted,
            "addresses": len(self._per_peer),
            "max_connections": self.max_connections,
            "max_connections_per_address": self.max_connections_per_address,
            "tokens_required": self.requires_token,
            "refused": dict(self._refused),
        }

    def _release(self, ticket: Ticket) -> None:
        """Return the slot of a finished connection."""
        self._open -= 1
        left = self._per_peer[ticket.peer] - 1
        if left > 0:
            self._per_peer[ticket.peer] = left
        else:
            del self._per_peer[ticket.peer]


def _normalise_host(host: str, scheme: str) -> str:
    host = host.strip().lower()
    if ":" not in host.rsplit("]", 1)[-1]:
        default = {"http": 80, "https": 443}.get(scheme)
        if default is not None:
            host = f"{host}:{default}"
    return host


# --- tokens ---------------------------------------------------------------------------


def _config_error(message: str) -> Exception:
    from relay.config import ConfigError

    return ConfigError(message)


def read_token_file(path: str | Path) -> list[str]:
    """One token per line; blank lines and lines starting with ``#`` are skipped."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise _config_error(
            f"$.security.token_file: cannot read {path}: {exc.strerror or exc}"
        ) from None
    tokens = [line.strip() for line in text.splitlines()]
    tokens = [t for t in tokens if t and not t.startswith("#")]
    if not tokens:
        raise _config_error(f"$.security.token_file: {path} holds no tokens")
    return tokens


def load_tokens(
    *, tokens: Iterable[str] = (), token_file: str | None = None, token_env: str | None = None
) -> list[str]:
    """Every configured token: the list, the file, and the environment variable (its value
    split on commas and white space). A configured file or variable that is missing or
    empty is an error: the relay never runs open when it was told to require tokens."""
    out = [t for t in tokens if t]
    if token_file is not None:
        out.extend(read_token_file(token_file))
    if token_env is not None:
        value = os.environ.get(token_env)
        if value is None:
            raise _config_error(
                f"$.security.token_env: environment variable {token_env} is not set"
            )
        env_tokens = value.replace(",", " ").split()
        if not env_tokens:
            raise _config_error(
                f"$.security.token_env: environment variable {token_env} holds no tokens"
            )
        out.extend(env_tokens)
    return out


# --- TLS ------------------------------------------------------------------------------


def server_ssl_context(cert: str | Path, key: str | Path, *, where: str = "tls") -> ssl.SSLContext:
    """A server-side TLS context (TLS 1.2 or newer) from a PEM certificate chain and key."""
    for name, path in (("cert", cert), ("key", key)):
        try:
            with open(path, "rb"):
                pass
        except OSError as exc:
            raise _config_error(
                f"{where}.{name}: cannot read {path}: {exc.strerror or exc}"
            ) from None
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(certfile=str(cert), keyfile=str(key))
    except (ssl.SSLError, OSError) as exc:
        raise _config_error(
            f"{where}: cannot load the certificate {cert} with the key {key} "
            f"(PEM files, the key matching the certificate): {exc}"
        ) from None
    return ctx


def ssl_context_for(tls: TLSSettings | None, *, where: str) -> ssl.SSLContext | None:
    """The context for a listener's ``tls`` table, or None for plain TCP."""
    if tls is None:
        return None
    return server_ssl_context(tls.cert, tls.key, where=where)


def validate(settings: Settings) -> str:
    """Resolve what start-up resolves (tokens, TLS files) and summarise it; raises
    ``relay.config.ConfigError``. Used by ``relay check-config``."""
    policy = AccessPolicy.from_settings(settings)
    tls = 0
    if ssl_context_for(settings.websocket.tls, where="$.websocket.tls") is not None:
        tls += 1
    for i, listener in enumerate(settings.tcp):
        if ssl_context_for(listener.tls, where=f"$.tcp[{i}].tls") is not None:
            tls += 1
    n = len(policy._tokens)
    tokens = f"{n} access token{'s' if n != 1 else ''} accepted" if n else "no token required"
    return f"{tokens}, {tls} TLS listener{'s' if tls != 1 else ''}"
