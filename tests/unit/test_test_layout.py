"""The test suite's own rules: tests live in a tier folder and import no other test module.

Shared helpers live in ``tests/support/`` and shared fixtures in a ``conftest.py``;
a test module importing another one (``from tests.system.test_sitl import Procs``)
runs that module's fixtures in two places and ties two tests' edits together.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parents[1]
TIERS = ("unit", "library", "system")


def _imported_modules(source: str, package: str) -> list[tuple[int, str]]:
    """(line, module) of every import in ``source``, a module of ``package``; relative
    imports made absolute, ``from a import b`` giving both ``a`` and ``a.b``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = parts[: len(parts) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            out += [(node.lineno, base)] + [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return out


def _package(path: Path) -> str:
    return ".".join(path.relative_to(TESTS.parent).parts[:-1])


def _is_test_module(name: str) -> bool:
    parts = name.split(".")
    return parts[0] == "tests" and any(p.startswith("test_") or p == "conftest" for p in parts)


def test_no_test_module_imports_another_test_module_or_a_conftest() -> None:
    offences = [
        f"{path.relative_to(TESTS.parent)}:{line}: imports {name}"
        for path in sorted(TESTS.rglob("*.py"))
        for line, name in _imported_modules(path.read_text(), _package(path))
        if _is_test_module(name)
    ]
    assert offences == [], "\n".join(offences)


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from tests.conftest import random_state", "tests.conftest"),
        ("from tests.system import test_sitl", "tests.system.test_sitl"),
        ("import tests.unit.test_model", "tests.unit.test_model"),
        ("from .test_plant_node import FakeAutopilot", "tests.system.test_plant_node"),
        ("from . import conftest", "tests.system.conftest"),
    ],
)
def test_the_scan_catches_each_form_of_a_test_module_import(source: str, expected: str) -> None:
    found = [name for _, name in _imported_modules(source, "tests.system") if _is_test_module(name)]
    assert expected in found


def test_a_support_module_is_no_test_module() -> None:
    assert not any(
        _is_test_module(name)
        for _, name in _imported_modules(
            "from tests.support.processes import Procs", "tests.system"
        )
    )


def test_every_test_module_lives_in_a_tier_folder() -> None:
    stray = [
        str(p.relative_to(TESTS))
        for p in TESTS.rglob("test_*.py")
        if p.relative_to(TESTS).parts[0] not in TIERS
    ]
    assert stray == []
