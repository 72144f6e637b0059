"""The core stays pure: no I/O, clock or asyncio in the codec, contracts, ring and hub
helpers (architecture.md, principle 1)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent / "relay"
PURE = [
    "model.py",
    "skeleton.py",
    "coords.py",
    "quaternion.py",
    "protocol",
    "formats.py",
    "subscription.py",
    "ring.py",
    "motion",
]
FORBIDDEN = {"asyncio", "socket", "serial", "websockets", "selectors", "nats", "time"}


def _modules() -> list[Path]:
    out: list[Path] = []
    for name in PURE:
        path = ROOT / name
        if path.is_dir():
            out.extend(sorted(path.rglob("*.py")))
        elif path.exists():
            out.append(path)
    return out


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_pure_modules_exist() -> None:
    assert len(_modules()) >= 4


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_pure_module_does_no_io(path: Path) -> None:
    bad = _imports(path) & FORBIDDEN
    assert not bad, f"{path.name} imports {sorted(bad)}"
