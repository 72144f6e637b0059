"""The nats:// source URL, the [nats] settings and --nats-publish: every way to get them
right and wrong (no server needed)."""

from __future__ import annotations

import pytest

from relay.config import ConfigError, apply_overrides, parse_toml, redacted, to_toml
from relay.coords import Export
from relay.publish.nats import NatsConnection, NatsPublisher, publisher_from_settings
from relay.sources.factory import source_from_url
from relay.sources.nats import DEFAULT_MAX_LAG, DEFAULT_PENDING, NatsSource


def test_one_server_every_avatar() -> None:
    s = source_from_url("nats://127.0.0.1:4222/relay.studio")
    assert isinstance(s, NatsSource) and s.kind == "nats"
    assert s.conn.servers == ("nats://127.0.0.1:4222",)
    assert (s.prefix, s.name, s.avatar, s.subject) == ("relay", "studio", None, "relay.studio.>")
    assert s.pending == DEFAULT_PENDING and s.max_lag == DEFAULT_MAX_LAG
    assert s.export == Export() and s.conn.tls is None and s.conn.token is None


@pytest.mark.parametrize("tail", ["*", ">"])
def test_wildcard_means_every_avatar(tail: str) -> None:
    s = source_from_url(f"nats://h:4222/relay.studio.{tail}")
    assert isinstance(s, NatsSource) and s.avatar is None and s.name == "studio"


def test_one_avatar_a_longer_prefix_and_failover_servers() -> None:
    s = source_from_url("nats://h1:4222,h2:4223/site.relay.hall.1?pending=8&max_lag=0")
    assert isinstance(s, NatsSource)
    assert s.conn.servers == ("nats://h1:4222", "nats://h2:4223")
    assert (s.prefix, s.name, s.avatar) == ("site.relay", "hall", 1)
    assert s.pending == 8 and s.max_lag == 0.0


def test_credentials_are_taken_and_hidden() -> None:
    s = source_from_url("nats://s3cret@h:4222/relay.a")
    assert isinstance(s, NatsSource) and s.conn.token == "s3cret" and "s3cret" not in s.url
    s = source_from_url("nats://bob:pa%40ss@h:4222/relay.a?creds=/etc/x.creds")
    assert isinstance(s, NatsSource)
    assert (s.conn.user, s.conn.password, s.conn.creds) == ("bob", "pa@ss", "/etc/x.creds")
    assert "pa" not in s.url.split("@")[0] and "pa%40ss" not in str(s.statistics())


def test_tls_and_export_options() -> None:
    s = source_from_url("nats://h:4222/relay.a?tls=1&orientation=bone-local&skeleton=axis-studio")
    assert isinstance(s, NatsSource)
    assert s.conn.servers == ("tls://h:4222",) and s.conn.tls is not None
    assert s.export.orientation == "bone-local" and s.skeleton == "axis-studio"


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("nats:///relay.a", "needs a NATS server"),
        ("nats://h:4222", "needs the ingest relay's subject"),
        ("nats://h:4222/studio", "expected PREFIX.NAME"),
        ("nats://h:4222/relay.st udio", "subject token"),
        ("nats://h:4222/relay..a", "subject token"),
        ("nats://h:99999/relay.a", "port="),
        ("nats://h:x/relay.a", "port="),
        ("nats://:4222/relay.a", "needs a host"),
        ("nats://h:4222/relay.a?pending=0", "pending="),
        ("nats://h:4222/relay.a?max_lag=-1", "max_lag="),
        ("nats://h:4222/relay.a?format=binary", "format="),
        ("nats://h:4222/relay.a?contacts=end", "contacts="),
        ("nats://h:4222/relay.a?surprise=1", "surprise="),
        ("nats://h:4222/relay.a?tls=maybe", "tls="),
        ("nats://h:4222/relay.a#frag", "fragment"),
    ],
)
def test_bad_urls_are_refused_by_name(url: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        source_from_url(url)


def test_nats_section_parses_and_rejects_by_path() -> None:
    s = parse_toml(
        '[nats]\nservers = ["nats://127.0.0.1:4222", "nats://a:1,b:2"]\nname = "studio"\n'
        'token = "t0k"\nqueue = 64\n[nats.tls]\nca = "/etc/ca.pem"\n'
    )
    assert s.nats.servers == ("nats://127.0.0.1:4222", "nats://a:1,b:2")
    assert s.nats.name == "studio" and s.nats.queue == 64
    assert s.nats.tls is not None and s.nats.tls.ca == "/etc/ca.pem"
    assert redacted(s)["nats"]["token"] == "<redacted>"
    assert "t0k" not in to_toml(s)
    assert parse_toml(to_toml(s)).nats.servers == s.nats.servers
    for text, path in [
        ('[nats]\nservers = ["127.0.0.1:4222"]\n', "$.nats.servers"),
        ('[nats]\nname = "a.b"\n', "$.nats.name"),
        ('[nats]\nprefix = "a..b"\n', "$.nats.prefix"),
        ("[nats]\nqueue = 0\n", "$.nats.queue"),
        ("[nats]\nsurprise = 1\n", "$.nats.surprise"),
        ("[nats.tls]\nca = 1\n", "$.nats.tls.ca"),
    ]:
        with pytest.raises(ConfigError, match=path.replace("$", r"\$")):
            parse_toml(text)


def test_nats_publish_flag_overrides_the_file() -> None:
    s = parse_toml('[nats]\nservers = ["nats://file:4222"]\nname = "x"\n')
    s = apply_overrides(s, nats_publish=["nats://flag:4222"])
    assert s.nats.servers == ("nats://flag:4222",) and s.nats.name == "x"
    with pytest.raises(ConfigError, match="servers"):
        apply_overrides(s, nats_publish=["flag:4222"])


def test_publisher_from_settings() -> None:
    from relay.hub import Hub

    s = parse_toml('[nats]\nservers = ["nats://a:1,b:2"]\nname = "studio"\nqueue = 8\n')
    pub = publisher_from_settings(Hub(), s.nats)
    assert isinstance(pub, NatsPublisher)
    assert pub.link.conn.servers == ("nats://a:1", "nats://b:2")
    assert pub.subjects == "relay.studio.<avatar>.calc, relay.studio.status"
    assert pub.queue_size == 8
    assert publisher_from_settings(Hub(), parse_toml("").nats) is None
    with pytest.raises(ValueError, match="name"):
        NatsPublisher(Hub(), NatsConnection(servers=("nats://a:1",)), name="a b")
    with pytest.raises(ValueError, match="servers"):
        NatsConnection(servers=())
