"""The access policy on its own: tokens, Origins, limits, TLS contexts (no relay needed)."""

from __future__ import annotations

import asyncio
import ssl
from pathlib import Path

import pytest

from relay.config import ConfigError, parse_toml
from relay.security import (
    AccessPolicy,
    Refusal,
    load_tokens,
    read_token_file,
    server_ssl_context,
    validate,
)

# --- tokens ---------------------------------------------------------------------------


def test_no_tokens_configured_admits_anyone() -> None:
    policy = AccessPolicy()
    assert not policy.requires_token
    policy.check_token(None)
    policy.check_token("anything")


@pytest.mark.parametrize("good", ["alpha-123", "béta-456"])
def test_a_configured_token_is_accepted(good: str) -> None:
    policy = AccessPolicy(tokens=["alpha-123", "béta-456"])
    assert policy.requires_token
    policy.check_token(good)


@pytest.mark.parametrize(
    ("token", "reason"),
    [
        (None, "required"),
        ("", "required"),
        ("alpha", "not valid"),  # a prefix
        ("alpha-1234", "not valid"),  # longer
        ("ALPHA-123", "not valid"),  # case matters
        ("alpha-123 ", "not valid"),
        ("béta-45", "not valid"),
    ],
)
def test_a_wrong_or_missing_token_is_refused_with_401(token: str | None, reason: str) -> None:
    policy = AccessPolicy(tokens=["alpha-123", "béta-456"])
    with pytest.raises(Refusal) as info:
        policy.check_token(token)
    assert info.value.status == 401
    assert reason in info.value.reason
    assert policy.statistics()["refused"]  # counted


def test_refusal_renders_for_both_transports() -> None:
    r = Refusal(401, "the access token is not valid")
    assert r.as_dict() == {"type": "error", "status": 401, "message": r.reason}
    assert r.http_body().startswith(b"401 Unauthorized: the access token is not valid")


def test_token_file(tmp_path: Path) -> None:
    p = tmp_path / "tokens"
    p.write_text("# studio tokens\n\n  first-token  \nsecond\n# old: third\n")
    assert read_token_file(p) == ["first-token", "second"]


def test_empty_or_missing_token_file_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "tokens"
    p.write_text("# nothing yet\n\n")
    with pytest.raises(ConfigError, match="holds no tokens"):
        read_token_file(p)
    with pytest.raises(ConfigError, match=r"\$\.security\.token_file: cannot read"):
        read_token_file(tmp_path / "absent")


def test_tokens_from_every_source_add_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "tokens"
    p.write_text("from-file\n")
    monkeypatch.setenv("RELAY_TEST_TOKENS", "env-1, env-2 env-3")
    tokens = load_tokens(tokens=["listed"], token_file=str(p), token_env="RELAY_TEST_TOKENS")
    assert tokens == ["listed", "from-file", "env-1", "env-2", "env-3"]


def test_configured_env_var_unset_or_empty_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RELAY_TEST_TOKENS", raising=False)
    with pytest.raises(ConfigError, match="RELAY_TEST_TOKENS is not set"):
        load_tokens(token_env="RELAY_TEST_TOKENS")
    monkeypatch.setenv("RELAY_TEST_TOKENS", " , ")
    with pytest.raises(ConfigError, match="holds no tokens"):
        load_tokens(token_env="RELAY_TEST_TOKENS")


def test_policy_from_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "tokens"
    p.write_text("file-token\n")
    monkeypatch.setenv("RELAY_TEST_TOKENS", "env-token")
    s = parse_toml(
        f"""
        [security]
        tokens = ["listed-token"]
        token_file = "{p}"
        token_env = "RELAY_TEST_TOKENS"
        allowed_origins = ["https://studio.example.org"]
        require_origin = true
        [limits]
        max_connections = 7
        max_connections_per_address = 3
        max_message_bytes = 1000
        max_hello_bytes = 200
        hello_timeout = 1.5
        """
    )
    policy = AccessPolicy.from_settings(s)
    for t in ("listed-token", "file-token", "env-token"):
        policy.check_token(t)
    with pytest.raises(Refusal):
        policy.check_token("other")
    policy.check_origin("https://studio.example.org")
    with pytest.raises(Refusal):
        policy.check_origin(None)
    assert (policy.max_connections, policy.max_connections_per_address) == (7, 3)
    assert (policy.max_message_bytes, policy.max_hello_bytes, policy.hello_timeout) == (
        1000,
        200,
        1.5,
    )


# --- Origins --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "origin",
    [
        "http://localhost:8000",
        "http://127.0.0.1:7300",
        "http://[::1]:5173",
        "https://localhost:8443",
        "HTTP://LOCALHOST:8000",
        "http://localhost",  # port 80
    ],
)
def test_default_allows_pages_from_this_machine(origin: str) -> None:
    AccessPolicy().check_origin(origin)


@pytest.mark.parametrize(
    "origin",
    [
        "https://evil.example.com",
        "http://localhost.evil.example.com:8000",
        "http://127.0.0.1.nip.io:7300",
        "null",
        "file://",
        "http://192.168.1.20:7300",
    ],
)
def test_default_refuses_other_pages_with_403(origin: str) -> None:
    policy = AccessPolicy()
    with pytest.raises(Refusal) as info:
        policy.check_origin(origin)
    assert info.value.status == 403
    assert origin in info.value.reason
    assert policy.statistics()["refused"] == {"origin": 1}


def test_no_origin_is_a_program_allowed_unless_strict() -> None:
    AccessPolicy().check_origin(None)
    AccessPolicy().check_origin("")
    with pytest.raises(Refusal) as info:
        AccessPolicy(require_origin=True).check_origin(None)
    assert info.value.status == 403


def test_configured_allowlist() -> None:
    policy = AccessPolicy(allowed_origins=["https://studio.example.org", "http://10.0.0.5:*"])
    policy.check_origin("https://studio.example.org")
    policy.check_origin("https://studio.example.org:443")  # same origin, explicit port
    policy.check_origin("http://10.0.0.5:9000")
    for bad in (
        "http://studio.example.org",
        "https://studio.example.org:8443",
        "http://localhost:1",
    ):
        with pytest.raises(Refusal):
            policy.check_origin(bad)


def test_wildcard_subdomains() -> None:
    policy = AccessPolicy(allowed_origins=["https://*.example.org"])
    policy.check_origin("https://studio.example.org")
    policy.check_origin("https://a.b.example.org")
    for bad in ("https://example.org", "https://evil.org", "https://x.example.org.evil.org"):
        with pytest.raises(Refusal):
            policy.check_origin(bad)


def test_star_allows_any_origin() -> None:
    policy = AccessPolicy(allowed_origins=["*"])
    policy.check_origin("https://anything.example")
    policy.check_origin("null")


def test_the_relays_own_pages_are_same_origin() -> None:
    policy = AccessPolicy(allowed_origins=[])
    policy.check_origin("http://relay.local:7300", host="relay.local:7300")
    policy.check_origin("https://relay.local", host="relay.local")
    with pytest.raises(Refusal):
        policy.check_origin("http://relay.local:7300", host="relay.local:7301")
    with pytest.raises(Refusal):
        policy.check_origin("http://relay.local:7300")


# --- limits ---------------------------------------------------------------------------


def test_per_address_limit_and_release() -> None:
    policy = AccessPolicy(max_connections=100, max_connections_per_address=3)
    tickets = [policy.admit("10.0.0.1") for _ in range(3)]
    with pytest.raises(Refusal) as info:
        policy.admit("10.0.0.1")
    assert info.value.status == 503
    assert "10.0.0.1" in info.value.reason and "3 per address" in info.value.reason
    other = policy.admit("10.0.0.2")  # another address is not affected
    tickets[0].release()
    tickets[0].release()  # idempotent: frees one slot, not two
    again = policy.admit("10.0.0.1")
    with pytest.raises(Refusal):
        policy.admit("10.0.0.1")
    stats = policy.statistics()
    assert stats["connections"] == 4
    assert stats["refused"] == {"per_address": 2}
    for t in [*tickets, other, again]:
        t.release()
    assert policy.statistics()["connections"] == 0
    assert policy.statistics()["addresses"] == 0


def test_total_limit() -> None:
    policy = AccessPolicy(max_connections=5, max_connections_per_address=5)
    tickets = [policy.admit(f"10.0.0.{i}") for i in range(5)]
    with pytest.raises(Refusal) as info:
        policy.admit("10.0.0.99")
    assert info.value.status == 503
    assert "limit 5" in info.value.reason
    tickets.pop().release()
    policy.admit("10.0.0.99")


def test_a_flood_from_one_address_leaves_room_for_others() -> None:
    policy = AccessPolicy(max_connections=50, max_connections_per_address=20)
    admitted, refused = 0, 0
    for _ in range(200):
        try:
            policy.admit("192.0.2.1")
            admitted += 1
        except Refusal:
            refused += 1
    assert (admitted, refused) == (20, 180)
    policy.admit("192.0.2.2")


def test_token_comparison_time_does_not_depend_on_the_prefix() -> None:
    """Guard against an early-exit comparison: a right prefix must not take measurably
    longer to refuse than a wrong first byte (medians of many runs, generous margin)."""
    import statistics
    import time

    secret = "k" * 4096
    policy = AccessPolicy(tokens=[secret])

    def median(token: str) -> float:
        times = []
        for _ in range(300):
            t0 = time.perf_counter_ns()
            with pytest.raises(Refusal):
                policy.check_token(token)
            times.append(time.perf_counter_ns() - t0)
        return statistics.median(times)

    early = "x" + "k" * 4095
    late = "k" * 4095 + "x"
    a, b = median(early), median(late)
    assert b < a * 3 and a < b * 3


# --- TLS ------------------------------------------------------------------------------


def test_server_ssl_context(tls_files: tuple[Path, Path]) -> None:
    cert, key = tls_files
    ctx = server_ssl_context(cert, key)
    assert isinstance(ctx, ssl.SSLContext)
    assert ctx.minimum_version >= ssl.TLSVersion.TLSv1_2


async def test_tls_handshake_with_the_context(tls_files: tuple[Path, Path]) -> None:
    cert, key = tls_files
    server_ctx = server_ssl_context(cert, key)

    async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(await reader.readline())
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(echo, "127.0.0.1", 0, ssl=server_ctx)
    port = server.sockets[0].getsockname()[1]
    client_ctx = ssl.create_default_context(cafile=str(cert))
    async with server:
        reader, writer = await asyncio.open_connection("127.0.0.1", port, ssl=client_ctx)
        writer.write(b"over tls\n")
        assert await reader.readline() == b"over tls\n"
        writer.close()
        # a client that does not trust the certificate fails the handshake
        with pytest.raises(ssl.SSLCertVerificationError):
            await asyncio.open_connection("127.0.0.1", port, ssl=ssl.create_default_context())


def test_mismatched_or_bad_tls_files(tmp_path: Path, tls_files: tuple[Path, Path]) -> None:
    cert, _key = tls_files
    junk = tmp_path / "junk.pem"
    junk.write_text("not a key\n")
    with pytest.raises(ConfigError, match="cannot load the certificate"):
        server_ssl_context(cert, junk, where="$.tcp[0].tls")
    with pytest.raises(ConfigError, match=r"\$\.tcp\[0\]\.tls\.key: cannot read"):
        server_ssl_context(cert, tmp_path / "absent.pem", where="$.tcp[0].tls")


def test_validate_summarises(tls_files: tuple[Path, Path]) -> None:
    cert, key = tls_files
    s = parse_toml(
        f"""
        [websocket.tls]
        cert = "{cert}"
        key = "{key}"
        [[tcp]]
        listen = "127.0.0.1:0"
        [tcp.tls]
        cert = "{cert}"
        key = "{key}"
        [security]
        tokens = ["a", "b"]
        """
    )
    assert validate(s) == "2 access tokens accepted, 2 TLS listeners"
