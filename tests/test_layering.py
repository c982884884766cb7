"""The rooms' layering (README, "Layering"): ``app → drivers, sim, fusion``; ``sim → drivers``
only; ``drivers`` and ``fusion`` import neither each other nor anything above them.

Every module of the four rooms is parsed with ``ast`` (imports inside functions and under
``TYPE_CHECKING`` count: a lazy import is still a dependency), relative imports resolved.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
ROOMS = ("app", "drivers", "fusion", "sim")
FORBIDDEN: dict[str, frozenset[str]] = {
    "sim": frozenset({"app", "fusion"}),
    "fusion": frozenset({"drivers", "app", "sim"}),
    "drivers": frozenset({"app", "sim", "fusion"}),
    "app": frozenset(),
}


def _module_name(root: Path, path: Path) -> list[str]:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


@functools.cache
def imported_rooms(root: Path, path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every import in the module at ``path`` under ``root``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = _module_name(root, path)
    if path.name != "__init__.py":
        package = package[:-1]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against the module's own package
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                target = [*base, *(node.module.split(".") if node.module else [])]
                if target:
                    found.append((node.lineno, target[0]))
            elif node.module:
                found.append((node.lineno, node.module.split(".")[0]))
    return found


def violations(root: Path) -> list[str]:
    """``path:line: room imports other`` for every import the layering forbids under ``root``."""
    out = []
    for room in ROOMS:
        for path in sorted((root / room).rglob("*.py")):
            for line, top in imported_rooms(root, path):
                if top in FORBIDDEN[room]:
                    out.append(f"{path.relative_to(root)}:{line}: {room} imports {top}")
    return out


def test_no_room_imports_what_its_layer_forbids() -> None:
    assert violations(REPO) == []


def test_every_room_is_read() -> None:
    # A guard that reads nothing passes for ever: each room must hold modules and imports.
    for room in ROOMS:
        modules = list((REPO / room).rglob("*.py"))
        assert len(modules) >= 2, room
        assert any(imported_rooms(REPO, p) for p in modules), room


@pytest.mark.parametrize(
    ("room", "source", "bad"),
    [
        ("drivers", "from sim.controller import VirtualLink\n", "drivers imports sim"),
        ("drivers", "def f():\n    import app.cli\n", "drivers imports app"),
        ("fusion", "import drivers.types as t\n", "fusion imports drivers"),
        ("sim", "from fusion import polarization\n", "sim imports fusion"),
        ("sim", "from ..app import cli\n", "sim imports app"),
        ("drivers", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import fusion\n",
         "drivers imports fusion"),
    ],
)
def test_a_planted_violation_is_caught(tmp_path: Path, room: str, source: str, bad: str) -> None:
    for r in ROOMS:
        (tmp_path / r).mkdir()
        (tmp_path / r / "__init__.py").write_text("")
    (tmp_path / room / "ok.py").write_text("import numpy\nfrom . import ok\n")
    assert violations(tmp_path) == []
    (tmp_path / room / "planted.py").write_text(source)
    got = violations(tmp_path)
    assert len(got) == 1 and got[0].endswith(bad) and "planted.py" in got[0]
