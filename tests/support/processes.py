"""Processes a system test starts: spawned, read, and killed by PID / process group.

`Procs` starts ``python -m deploy.cli ...`` children in their own session from the
repository the test runs from, and kills them (and any PID a launcher reported) in
its `cleanup`; the ``procs`` fixture of `tests/system/conftest.py` calls it in a
finally. `Lines` reads a child's stderr in the background with bounded waits.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

#: The repository under test: children run ``deploy.cli`` from here.
REPO = Path(__file__).resolve().parents[2]
#: MAVProxy, a real ground station (a test dependency, pyproject): installed beside python.
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


def alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def kill_group(pid: int) -> None:
    """SIGKILL the process group ``pid`` leads, then ``pid`` itself (either may be gone)."""
    for kill in (os.killpg, os.kill):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            kill(pid, signal.SIGKILL)


def start_cli(*args: str, stdout=subprocess.DEVNULL) -> subprocess.Popen:
    """``python -m deploy.cli *args`` from `REPO` in its own session, stderr piped, unbuffered."""
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=stdout,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=True,
    )


def stop(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc``'s process group if it still runs, and reap it."""
    if proc.poll() is None:
        kill_group(proc.pid)
    proc.wait(5.0)


class Procs:
    """Processes started by a test, killed by PID / process group in a finally."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen] = []
        self.pids: list[int] = []  # grandchildren the launcher reported

    def start(self, *args: str, stdout: bool = False) -> subprocess.Popen:
        proc = start_cli(*args, stdout=subprocess.PIPE if stdout else subprocess.DEVNULL)
        self.started.append(proc)
        return proc

    def cleanup(self) -> None:
        for pid in self.pids:
            kill_group(pid)
        for proc in self.started:
            stop(proc)


class Lines:
    """A background reader of a process's stderr, with a bounded wait for a pattern."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc: subprocess.Popen) -> None:
        for raw in proc.stderr:
            with self._cond:
                self.lines.append(raw.decode(errors="replace").rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, pattern: str, timeout_s: float = 30.0, *, start: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        with self._cond:
            while True:
                for line in self.lines[start:]:
                    if m := rx.search(line):
                        return m
                remaining = deadline - time.monotonic()
                assert remaining > 0, f"no {pattern!r} within {timeout_s} s:\n" + "\n".join(
                    self.lines[-20:]
                )
                self._cond.wait(remaining)

    def text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)
