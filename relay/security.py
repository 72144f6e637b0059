"""Who may subscribe: access tokens, browser Origins, connection and size limits.

INTERFACE SEED: the publishers call these checks; the daemon issue (#6) fills in tokens
(constant-time comparison), Origin allowlists and limits. Until then everything is allowed.
"""

from __future__ import annotations

from dataclasses import dataclass


class Refusal(Exception):
    """A client refused before any data flows; ``status`` is the HTTP status to answer
    (401 bad or missing token, 403 Origin not allowed, 503 too many connections)."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


@dataclass
class Ticket:
    """A connection slot; ``release()`` it when the connection ends."""

    policy: AccessPolicy
    peer: str
    released: bool = False

    def release(self) -> None:
        if not self.released:
            self.released = True
            self.policy._release(self)


class AccessPolicy:
    """The checks every publisher applies to a new client."""

    max_message_bytes: int = 64 * 1024
    """Largest message a client may send (WebSocket frames, TCP hello lines)."""
    hello_timeout: float = 5.0
    """Seconds a negotiated TCP client has to send its options line."""

    def admit(self, peer: str) -> Ticket:
        """A slot for a new connection from ``peer`` (an IP address); raises Refusal."""
        return Ticket(self, peer)

    def check_token(self, token: str | None) -> None:
        """Raises Refusal(401) when a token is required and ``token`` is not one."""

    def check_origin(self, origin: str | None) -> None:
        """Raises Refusal(403) when ``origin`` (a browser's Origin header) is not allowed."""

    def _release(self, ticket: Ticket) -> None:
        """Return the slot of a finished connection."""
