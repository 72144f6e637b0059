"""Security end to end against a running relay: tokens on both transports, Origins, TLS,
connection limits under a flood, hello timeout and size."""

from __future__ import annotations

import asyncio
import json
import ssl
import sys
from pathlib import Path

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from .relayproc import ROOT, running_relay, write_config

pytestmark = pytest.mark.timeout(90)

TOKENS = ("first-token-0123", "second-token-4567")


async def ws_refusal(url: str, **kwargs: object) -> tuple[int, str]:
    with pytest.raises(InvalidStatus) as info:
        async with connect(url, proxy=None, open_timeout=10, **kwargs):  # type: ignore[arg-type]
            pass
    resp = info.value.response
    return resp.status_code, (resp.body or b"").decode()


async def first_frame(url: str, **kwargs: object) -> dict[str, object]:
    async with connect(url, proxy=None, open_timeout=10, **kwargs) as ws:  # type: ignore[arg-type]
        hello = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert hello["type"] == "hello"
        while True:
            msg: dict[str, object] = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["type"] == "frame":
                return msg


async def tcp_first_line(port: int, hello: bytes | None, **kwargs: object) -> dict[str, object]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port, **kwargs)  # type: ignore[arg-type]
    try:
        if hello is not None:
            writer.write(hello)
        line = await asyncio.wait_for(reader.readline(), 15)
        assert line, "closed without a line"
        value: dict[str, object] = json.loads(line)
        return value
    finally:
        writer.close()


@pytest.fixture
def token_file(tmp_path: Path) -> Path:
    p = tmp_path / "tokens"
    p.write_text("# relay tokens\n" + "\n".join(TOKENS) + "\n")
    return p


async def test_tokens_on_both_transports(tmp_path: Path, token_file: Path) -> None:
    cfg = write_config(
        tmp_path / "relay.toml",
        f'[[tcp]]\nlisten = "127.0.0.1:0"\n[security]\ntoken_file = "{token_file}"\n',
    )
    async with running_relay("--config", str(cfg), "--ws", "127.0.0.1:0", expect_tcp=1) as relay:
        stream = f"{relay.ws}/stream"
        # WebSocket: missing, wrong, right (option and Bearer)
        status, body = await ws_refusal(stream)
        assert status == 401 and "token" in body
        status, body = await ws_refusal(f"{stream}?token=wrong")
        assert status == 401 and "not valid" in body
        status, _ = await ws_refusal(stream, additional_headers={"Authorization": "Bearer nope"})
        assert status == 401
        assert (await first_frame(f"{stream}?token={TOKENS[0]}"))["type"] == "frame"
        headers = {"Authorization": f"Bearer {TOKENS[1]}"}
        assert (await first_frame(stream, additional_headers=headers))["type"] == "frame"
        # TCP: one JSON error line, then the connection closes
        port = relay.tcp_port(0)
        err = await tcp_first_line(port, b"format=json\n")
        assert err["type"] == "error" and err["status"] == 401
        err = await tcp_first_line(port, b"format=json&token=wrong\n")
        assert err["type"] == "error" and err["status"] == 401
        hello = await tcp_first_line(port, f"format=json&token={TOKENS[1]}\n".encode())
        assert hello["type"] == "hello"
        # the --token-file flag works the same way, and the refusals are counted
        relay.signal()
        assert await relay.wait() == 0
    assert "Traceback" not in relay.log


async def test_token_file_flag_and_tap(tmp_path: Path, token_file: Path) -> None:
    async with running_relay("--ws", "127.0.0.1:0", "--token-file", str(token_file)) as relay:
        stream = f"{relay.ws}/stream"
        status, _ = await ws_refusal(stream)
        assert status == 401

        async def tap(*args: str) -> tuple[int, str, str]:
            p = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                "relay",
                "tap",
                stream,
                *args,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                cwd=ROOT,
            )
            out, err = await asyncio.wait_for(p.communicate(), 30)
            assert p.returncode is not None
            return p.returncode, out.decode(), err.decode()

        code, _out, err = await tap("--count", "1")
        assert code == 1 and "HTTP 401" in err
        code, out, err = await tap("--count", "2", "--token", TOKENS[0])
        assert code == 0, err
        assert len(out.splitlines()) == 2
        relay.signal()
        assert await relay.wait() == 0


async def test_disallowed_origin_is_refused_with_403(tmp_path: Path) -> None:
    cfg = write_config(
        tmp_path / "relay.toml",
        '[security]\nallowed_origins = ["https://studio.example.org", "http://localhost:*"]\n',
    )
    async with running_relay("--config", str(cfg), "--ws", "127.0.0.1:0") as relay:
        stream = f"{relay.ws}/stream"
        status, body = await ws_refusal(stream, origin="https://evil.example.com")
        assert status == 403 and "evil.example.com" in body
        assert (await first_frame(stream, origin="https://studio.example.org"))["type"] == "frame"
        assert (await first_frame(stream, origin="http://localhost:5173"))["type"] == "frame"
        assert (await first_frame(stream))["type"] == "frame"  # no Origin: a program
        relay.signal()
        assert await relay.wait() == 0


async def test_tls_end_to_end(tmp_path: Path, tls_files: tuple[Path, Path]) -> None:
    cert, key = tls_files
    cfg = write_config(
        tmp_path / "relay.toml",
        f"""
[websocket.tls]
cert = "{cert}"
key = "{key}"
[[tcp]]
listen = "127.0.0.1:0"
[tcp.tls]
cert = "{cert}"
key = "{key}"
""",
    )
    async with running_relay("--config", str(cfg), "--ws", "127.0.0.1:0", expect_tcp=1) as relay:
        assert relay.ws.startswith("wss://")
        assert relay.tcp[0].startswith("tcps://")  # the URL relay tap takes for TLS TCP
        client = ssl.create_default_context(cafile=str(cert))
        frame = await first_frame(f"{relay.ws}/stream?bones=body", ssl=client)
        assert frame["type"] == "frame"
        hello = await tcp_first_line(relay.tcp_port(0), b"format=json\n", ssl=client)
        assert hello["type"] == "hello"
        # a plain-text client gets nothing useful, and an untrusting one fails the handshake
        with pytest.raises(ssl.SSLCertVerificationError):
            await connect(f"{relay.ws}/stream", proxy=None, ssl=ssl.create_default_context())
        plain = relay.ws.replace("wss://", "ws://")
        with pytest.raises(Exception):  # noqa: B017, PT011 - any handshake failure will do
            await connect(f"{plain}/stream", proxy=None, open_timeout=5)

        # health over https
        def get() -> int:
            import urllib.request

            with urllib.request.urlopen(f"{relay.http}/healthz", context=client, timeout=5) as r:
                return int(r.status)

        assert await asyncio.to_thread(get) in (200, 503)
        relay.signal()
        assert await relay.wait() == 0


async def test_connection_flood_from_one_address(tmp_path: Path) -> None:
    cfg = write_config(
        tmp_path / "relay.toml",
        """
[[tcp]]
listen = "127.0.0.1:0"
[limits]
max_connections = 500
max_connections_per_address = 20
""",
    )
    async with running_relay("--config", str(cfg), "--ws", "127.0.0.1:0", expect_tcp=1) as relay:
        # a low rate, so that clients that do not read cannot fill their buffers
        stream = f"{relay.ws}/stream?bones=Hips&rate=10"
        keep = [await connect(stream, proxy=None, close_timeout=2) for _ in range(10)]
        for ws in keep:
            assert json.loads(await asyncio.wait_for(ws.recv(), 10))["type"] == "hello"

        async def attempt_ws() -> str:
            try:
                ws = await connect(stream, proxy=None, open_timeout=20, close_timeout=2)
            except InvalidStatus as exc:
                return f"refused {exc.response.status_code}"
            extra.append(ws)
            return "open"

        async def attempt_tcp() -> str:
            r, w = await asyncio.open_connection("127.0.0.1", relay.tcp_port(0))
            w.write(b"format=json&bones=Hips&rate=10\n")
            line = json.loads(await asyncio.wait_for(r.readline(), 20))
            tcp_conns.append((r, w))
            if line["type"] == "error":
                return f"refused {line['status']}"
            return "open"

        extra: list[object] = []
        tcp_conns: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        results = await asyncio.gather(
            *(attempt_ws() for _ in range(100)), *(attempt_tcp() for _ in range(100))
        )
        assert results.count("open") == 10  # 10 kept + 10 more = the per-address limit
        assert results.count("refused 503") == 190
        # the established ones keep receiving frames
        for ws in keep:
            seqs = []
            while len(seqs) < 3:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if msg["type"] == "frame":
                    seqs.append(msg["seq"])
        # closing frees the slots
        await asyncio.gather(*(ws.close() for ws in extra))  # type: ignore[attr-defined]
        for _r, w in tcp_conns:
            w.close()
        await asyncio.sleep(0.5)
        assert (await first_frame(stream))["type"] == "frame"
        await asyncio.gather(*(ws.close() for ws in keep))
        relay.signal()
        assert await relay.wait() == 0


async def test_hello_timeout_and_hello_size(tmp_path: Path) -> None:
    cfg = write_config(
        tmp_path / "relay.toml",
        """
[[tcp]]
listen = "127.0.0.1:0"
[limits]
hello_timeout = 0.5
max_hello_bytes = 256
""",
    )
    async with running_relay("--config", str(cfg), "--ws", "127.0.0.1:0", expect_tcp=1) as relay:
        port = relay.tcp_port(0)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        err = await tcp_first_line(port, None)  # says nothing
        assert loop.time() - t0 < 5
        assert err["type"] == "error"
        err = await tcp_first_line(port, b"format=json&bones=" + b"Hips," * 200 + b"\n")
        assert err["type"] == "error"
        hello = await tcp_first_line(port, b"format=json\n")
        assert hello["type"] == "hello"
        relay.signal()
        assert await relay.wait() == 0
