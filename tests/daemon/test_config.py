"""Typed configuration: shipped examples, errors by path, flags over the file, check-config."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from relay.config import (
    ConfigError,
    Settings,
    apply_overrides,
    load_settings,
    parse_hostport,
    parse_toml,
    source_url,
    to_toml,
)

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "config").glob("*.toml"))


def test_there_are_shipped_configurations() -> None:
    names = {p.name for p in SHIPPED}
    assert {"relay.toml", "docker.toml"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_configuration_parses(path: Path) -> None:
    settings = load_settings(path)
    assert isinstance(settings, Settings)
    # and survives the printed form
    assert parse_toml(to_toml(settings)).websocket == settings.websocket


def test_relay_toml_shows_every_option() -> None:
    """The commented example names every key of every table."""
    text = (ROOT / "config" / "relay.toml").read_text()

    def keys(cls: type[msgspec.Struct]) -> set[str]:
        out = set()
        for f in msgspec.structs.fields(cls):
            out.add(f.name)
            sub = f.type
            for cand in (sub, *getattr(sub, "__args__", ())):
                if isinstance(cand, type) and issubclass(cand, msgspec.Struct):
                    out |= keys(cand)
        return out

    from relay.config import TCPListenerSettings

    missing = {k for k in keys(Settings) | keys(TCPListenerSettings) if k not in text}
    assert not missing


def test_relay_toml_equals_the_defaults_where_it_does_not_add_listeners() -> None:
    s = load_settings(ROOT / "config" / "relay.toml")
    d = Settings()
    for table in ("source", "ring", "websocket", "security", "limits", "logging", "shutdown"):
        assert getattr(s, table) == getattr(d, table), table


def test_docker_config_binds_every_interface() -> None:
    s = load_settings(ROOT / "config" / "docker.toml")
    assert s.websocket.listen.startswith("0.0.0.0:")
    assert all(t.listen.startswith("0.0.0.0:") for t in s.tcp)


def test_defaults_bind_loopback() -> None:
    s = Settings()
    assert parse_hostport(s.websocket.listen) == ("127.0.0.1", 7300)
    assert s.tcp == ()
    assert s.source.url.startswith("sim://")


def test_settings_are_frozen() -> None:
    s = Settings()
    with pytest.raises(AttributeError):
        s.ring = None  # type: ignore[misc,assignment]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("surprise = 1", "$.surprise: unknown key (allowed: source, ring,"),
        ("[source]\nuri = 'tcp://x:1'", "$.source.uri: unknown key (allowed: url,"),
        ("[source.export]\norient = 'x'", "$.source.export.orient: unknown key"),
        ("[[tcp]]\nlisten = '127.0.0.1:1'\nformat = 'binary'", "$.tcp[0].format: unknown key"),
        ("[limits]\nmax_conn = 3", "$.limits.max_conn: unknown key (allowed: max_connections"),
        ("[websocket.tls]\ncert = 'a'\nkey = 'b'\npassword = 'c'", "$.websocket.tls.password"),
    ],
)
def test_unknown_keys_fail_with_their_path(text: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_toml(text)
    assert message in str(info.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[source]\nurl = 3", "$.source.url: Expected `str`, got `int`"),
        ("[ring]\ncapacity = 'big'", "$.ring.capacity: Expected `int`, got `str`"),
        ("[ring]\ncapacity = 1", "$.ring.capacity: Expected `int` >= 2"),
        ("[limits]\nhello_timeout = 0", "$.limits.hello_timeout: Expected `float` > 0"),
        ("[limits]\nmax_connections = 0", "$.limits.max_connections: Expected `int` >= 1"),
        ("[security]\ntokens = 'abc'", "$.security.tokens: Expected `array`, got `str`"),
        ("[security]\ntokens = ['']", "$.security.tokens[0]: Expected `str` of length >= 1"),
        ("[security]\nrequire_origin = 'yes'", "$.security.require_origin: Expected `bool`"),
        ("[security]\ntoken_env = 'NO SPACES'", "$.security.token_env: Expected `str` matching"),
        ("[logging]\nlevel = 'loud'", "$.logging.level: Invalid enum value 'loud'; expected one"),
        ("[logging]\nformat = 'xml'", "'text', 'json'"),
        ("[source.export]\ngyro = 'bone'", "$.source.export.gyro: Invalid enum value 'bone'"),
        ("[websocket]\nlisten = 'localhost'", "$.websocket.listen: expected HOST:PORT"),
        ("[websocket]\nlisten = '1.2.3.4:70000'", "$.websocket.listen: port 70000 is out of"),
        ("[[tcp]]\nprofile = 'format=binary'", "$.tcp[0]: Object missing required field `listen`"),
        ("[[tcp]]\nlisten = '127.0.0.1:1'\nprofile = 'binary'", "$.tcp[0].profile: expected"),
        ("tcp = {listen = '127.0.0.1:1'}", "$.tcp: Expected `array`, got `object`"),
        (
            "[websocket.tls]\ncert = 'c.pem'",
            "$.websocket.tls: Object missing required field `key`",
        ),
        ("[source]\nurl = 'localhost:7003'", "$.source.url: expected a source URL"),
        ("[shutdown]\ngrace_period = -1", "$.shutdown.grace_period: Expected `float` > 0"),
    ],
)
def test_wrong_values_fail_with_their_path(text: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_toml(text)
    assert message in str(info.value)


def test_invalid_toml_is_reported_with_the_file_name(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[source\nurl = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_settings(p)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_settings(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("127.0.0.1:7300", ("127.0.0.1", 7300)),
        ("0.0.0.0:0", ("0.0.0.0", 0)),
        ("[::1]:7300", ("::1", 7300)),
        ("localhost:80", ("localhost", 80)),
        (":7300", ("127.0.0.1", 7300)),
    ],
)
def test_hostport(value: str, expected: tuple[str, int]) -> None:
    assert parse_hostport(value) == expected


@pytest.mark.parametrize("value", ["7300", "host", "host:", "host:port", "::1:7300", "h:99999"])
def test_bad_hostport(value: str) -> None:
    with pytest.raises(ValueError, match=r"expected HOST:PORT|out of range"):
        parse_hostport(value)


def test_flags_override_the_file() -> None:
    base = parse_toml(
        """
        [source]
        url = "tcp://127.0.0.1:7003"
        format = "binary"
        [websocket]
        listen = "127.0.0.1:7300"
        [[tcp]]
        listen = "127.0.0.1:7303"
        profile = "format=binary"
        [logging]
        level = "warning"
        format = "json"
        """
    )
    s = apply_overrides(
        base,
        source="sim://?rate=60",
        ws="127.0.0.1:0",
        tcp=["127.0.0.1:0?format=json&coords=unity", "127.0.0.1:0"],
        token_file="/tmp/tokens",
        log_level="debug",
    )
    assert s.source.url == "sim://?rate=60"
    assert s.source.format == "binary"  # untouched by the flag
    assert s.websocket.listen == "127.0.0.1:0"
    assert [(t.listen, t.profile) for t in s.tcp] == [
        ("127.0.0.1:0", "format=json&coords=unity"),
        ("127.0.0.1:0", None),
    ]
    assert s.security.token_file == "/tmp/tokens"
    assert (s.logging.level, s.logging.format) == ("debug", "json")
    # no flags: the file's settings as they were
    assert apply_overrides(base) == base


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"ws": "nowhere"}, "--ws nowhere: expected HOST:PORT"),
        ({"tcp": ["127.0.0.1"]}, "--tcp 127.0.0.1: listen: expected HOST:PORT"),
        ({"source": "nowhere"}, "expected a source URL"),
        ({"log_level": "loud"}, "$.logging.level"),
    ],
)
def test_bad_flags_fail_like_bad_files(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        apply_overrides(Settings(), **kwargs)  # type: ignore[arg-type]
    assert message in str(info.value)


def test_source_table_settings_become_url_options() -> None:
    s = parse_toml(
        """
        [source]
        url = "tcp://127.0.0.1:7003?timeout=3"
        format = "binary"
        skeleton = "axis-studio"
        [source.export]
        orientation = "bone-local"
        gravity = "down"
        """
    )
    assert source_url(s.source) == (
        "tcp://127.0.0.1:7003?timeout=3&format=binary&skeleton=axis-studio"
        "&orientation=bone-local&gravity=down"
    )
    assert source_url(Settings().source) == Settings().source.url  # defaults add nothing
    same = parse_toml("[source]\nurl = 'udp://127.0.0.1:7004?format=text'\nformat = 'text'")
    assert source_url(same.source) == "udp://127.0.0.1:7004?format=text"


def test_printed_settings_redact_tokens() -> None:
    s = parse_toml("[security]\ntokens = ['s3cret-token']")
    text = to_toml(s)
    assert "s3cret-token" not in text
    assert "<redacted>" in text


# --- relay check-config, as a user runs it ---------------------------------------------


def _check_config(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "relay", "check-config", *args],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def test_check_config_valid_prints_resolved_settings() -> None:
    r = _check_config(str(ROOT / "config" / "relay.toml"))
    assert r.returncode == 0, r.stderr
    printed = parse_toml(r.stdout)  # the printed form is itself a valid configuration
    assert printed == load_settings(ROOT / "config" / "relay.toml")
    assert "valid" in r.stderr


def test_check_config_json(tmp_path: Path) -> None:
    p = tmp_path / "r.toml"
    p.write_text("[ring]\ncapacity = 64\n")
    r = _check_config(str(p), "--json")
    assert r.returncode == 0, r.stderr
    data = msgspec.json.decode(r.stdout)
    assert data["ring"]["capacity"] == 64
    assert data["websocket"]["listen"] == "127.0.0.1:7300"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[source]\nurl = 3\n", "$.source.url: Expected `str`, got `int`"),
        ("[limits]\nmax_conections = 3\n", "$.limits.max_conections: unknown key"),
        ("[security]\ntoken_file = '/nonexistent/tokens'\n", "$.security.token_file: cannot read"),
        (
            "[websocket.tls]\ncert = '/nonexistent/c.pem'\nkey = '/nonexistent/k.pem'\n",
            "$.websocket.tls.cert: cannot read /nonexistent/c.pem",
        ),
        ("not toml at all [", "not valid TOML"),
        ("[source]\nurl = 'tcp://127.0.0.1:7003?colour=red'\n", "$.source.url: colour='red'"),
        (
            "[source]\nurl = 'tcp://127.0.0.1:7003?format=text'\nformat = 'binary'\n",
            "$.source.format: 'binary' contradicts format='text' in $.source.url",
        ),
    ],
)
def test_check_config_invalid_exits_2_with_the_path(
    tmp_path: Path, text: str, message: str
) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    r = _check_config(str(p))
    assert r.returncode == 2
    assert message in r.stderr
    assert r.stdout == ""


def test_check_config_missing_file_exits_2(tmp_path: Path) -> None:
    r = _check_config(str(tmp_path / "absent.toml"))
    assert r.returncode == 2
    assert "cannot read" in r.stderr


def test_check_config_without_file_is_a_usage_error() -> None:
    r = _check_config()
    assert r.returncode == 2
    assert "FILE" in r.stderr
