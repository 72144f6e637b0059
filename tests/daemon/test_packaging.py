"""Packaging: the Dockerfile and the systemd unit, parsed and checked (Docker and systemd
cannot run here)."""

from __future__ import annotations

import ast
import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest

from relay.config import load_settings, parse_hostport

ROOT = Path(__file__).resolve().parents[2]


def dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuations joined and comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        stripped = line.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        full = pending + stripped
        pending = ""
        instr, _, args = full.partition(" ")
        out.append((instr.upper(), args.strip()))
    assert not pending, "a continuation line runs off the end"
    return out


def _one(instructions: list[tuple[str, str]], name: str) -> str:
    found = [a for i, a in instructions if i == name]
    assert len(found) == 1, f"{name}: {found}"
    return found[0]


def _exec_form(args: str) -> list[str]:
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value)
    return value


def test_base_image_and_non_root_user() -> None:
    ins = dockerfile()
    assert ins[0] == ("FROM", "python:3.11-slim")
    users = [a for i, a in ins if i == "USER"]
    assert users and users[-1] not in ("root", "0")
    # the user is created before it is used, and nothing runs as root after it
    user_index = max(k for k, (i, _) in enumerate(ins) if i == "USER")
    assert any(i == "RUN" and "useradd" in a for i, a in ins[:user_index])
    assert not any(i == "RUN" for i, _ in ins[user_index:])


def test_installs_the_package_with_pip() -> None:
    ins = dockerfile()
    runs = [a for i, a in ins if i == "RUN"]
    assert any(re.search(r"\bpip install \.(\s|$|&)", r) for r in runs)
    copies = [a for i, a in ins if i == "COPY"]
    # what pip install . needs: pyproject.toml, the README it names, setup.py (the C
    # fan-out), the package; and a compiler while it builds, checked to have been used
    assert any("pyproject.toml" in c and "README.md" in c and "setup.py" in c for c in copies)
    build = next(r for r in runs if re.search(r"\bpip install \.", r))
    assert "gcc" in build and "f.MODE == 'C'" in build
    assert any(c.split()[0] == "relay" for c in copies)


def test_entrypoint_exec_form_so_the_relay_is_pid_1() -> None:
    ins = dockerfile()
    entry = _exec_form(_one(ins, "ENTRYPOINT"))
    cmd = _exec_form(_one(ins, "CMD"))
    argv = entry + cmd
    assert argv[0] == "relay"
    assert argv[1:] == ["serve", "--config", "/etc/relay/relay.toml"]
    assert "sh" not in argv[0] and "-c" not in argv
    assert _one(ins, "STOPSIGNAL") == "SIGTERM"


def test_config_is_mounted_at_etc_relay_and_binds_every_interface() -> None:
    ins = dockerfile()
    copies = [a.split() for i, a in ins if i == "COPY"]
    src = next(c[0] for c in copies if c[-1] == "/etc/relay/relay.toml")
    settings = load_settings(ROOT / src)
    host, port = parse_hostport(settings.websocket.listen)
    assert host == "0.0.0.0"
    exposed = {int(p.split("/")[0]) for p in _one(ins, "EXPOSE").split()}
    listen_ports = {port} | {parse_hostport(t.listen)[1] for t in settings.tcp}
    assert listen_ports <= exposed
    # docker stop waits 10 s by default before SIGKILL
    assert settings.shutdown.grace_period < 10


def test_healthcheck_uses_python_urllib_on_healthz() -> None:
    ins = dockerfile()
    hc = _one(ins, "HEALTHCHECK")
    opts, _, rest = hc.partition("CMD ")
    assert "--interval=" in opts and "--timeout=" in opts
    argv = _exec_form(rest)
    assert argv[:2] == ["python", "-c"]
    code = argv[2]
    ast.parse(code)  # the check is valid Python
    assert "urllib" in code and "/healthz" in code and "curl" not in hc
    settings = load_settings(ROOT / "config" / "docker.toml")
    assert f":{parse_hostport(settings.websocket.listen)[1]}/healthz" in code


def test_dockerignore_keeps_the_context_small_but_complete() -> None:
    lines = {
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    assert {".git", ".venv", "tests"} <= lines
    for needed in ("relay", "config", "pyproject.toml", "setup.py", "README.md"):
        assert needed not in lines


def test_the_project_builds_from_what_the_dockerfile_copies() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["scripts"]["relay"] == "relay.cli:main"
    assert project["readme"] == "README.md"


def unit() -> dict[str, dict[str, list[str]]]:
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in (ROOT / "config" / "relay.service").read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        assert current is not None, line
        key, sep, value = line.partition("=")
        assert sep, line
        current.setdefault(key, []).append(value)
    return sections


def test_systemd_unit() -> None:
    u = unit()
    svc = u["Service"]
    assert svc["Type"] == ["simple"]
    argv = shlex.split(svc["ExecStart"][0])
    assert argv[0].endswith("/relay") and argv[0].startswith("/")
    assert argv[1:] == ["serve", "--config", "/etc/relay/relay.toml"]
    assert svc["KillSignal"] == ["SIGTERM"]
    assert svc["Restart"] == ["on-failure"]
    assert svc.get("DynamicUser") == ["yes"] or "User" in svc
    grace = load_settings(ROOT / "config" / "relay.toml").shutdown.grace_period
    assert float(svc["TimeoutStopSec"][0]) > grace
    for hardening in ("NoNewPrivileges", "ProtectSystem", "ProtectHome", "PrivateTmp"):
        assert hardening in svc
    assert u["Install"]["WantedBy"] == ["multi-user.target"]
    assert "network-online.target" in u["Unit"]["After"][0]


@pytest.mark.parametrize("path", ["Dockerfile", ".dockerignore", "config/relay.service"])
def test_packaging_files_exist(path: str) -> None:
    assert (ROOT / path).is_file()
