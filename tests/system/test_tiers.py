"""The README's tier commands: ``pytest -m unit`` (``library``, ``system``) selects its folder.

Run as the README says, in a child pytest from the repository, on one small module of
each tier: each marker selects exactly its folder's tests (tests/conftest.py marks them
by folder), and a misspelt marker is an error (strict markers).
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.support.processes import REPO

MODULES = {
    "unit": "tests/unit/test_test_layout.py",
    "library": "tests/library/test_pose_outage.py",
    "system": "tests/system/test_sitl_root_cause.py",
}


def _collect(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("expression", ["unit", "library or system"])
def test_a_marker_selects_its_folders_tests_only(expression: str) -> None:
    done = _collect("-m", expression, *MODULES.values())
    assert done.returncode == 0, done.stdout + done.stderr
    folders = {line.split("/")[1] for line in done.stdout.splitlines() if "::" in line}
    assert folders == set(expression.split(" or ")), done.stdout


def test_a_misspelt_marker_is_an_error(tmp_path) -> None:
    probe = tmp_path / "test_probe.py"
    probe.write_text("import pytest\n\n\n@pytest.mark.unti\ndef test_typo():\n    pass\n")
    done = _collect("-c", str(REPO / "pyproject.toml"), "--rootdir", str(REPO), str(probe))
    assert done.returncode != 0 and "'unti' not found in `markers`" in done.stdout + done.stderr
