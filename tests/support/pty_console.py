"""A console program driven through a pseudo-terminal, as an operator types at it."""

from __future__ import annotations

import contextlib
import os
import pty
import re
import select
import signal
import subprocess
import time
from pathlib import Path


class PtyConsole:
    """Start ``cmd`` on a pty; `send` lines, `expect` patterns (bounded); keep the transcript.

    The transcript interleaves what was typed (``[typed] ...``) with what the
    program printed, as a session log reads.
    """

    def __init__(self, cmd: list[str], *, cwd: Path) -> None:
        master, slave = pty.openpty()
        self.proc = subprocess.Popen(
            cmd, cwd=cwd, stdin=slave, stdout=slave, stderr=slave,
            start_new_session=True, close_fds=True,
        )  # fmt: skip
        os.close(slave)
        self._fd = master
        self._out = ""
        self._mark = 0  # `expect` looks from here on
        self.transcript: list[str] = []

    def _pump(self, timeout_s: float) -> None:
        if not select.select([self._fd], [], [], timeout_s)[0]:
            return
        try:
            chunk = os.read(self._fd, 65536).decode(errors="replace")
        except OSError:  # the program ended and the pty closed
            time.sleep(timeout_s)
            return
        self._out += chunk
        self.transcript.append(chunk)

    def expect(self, pattern: str, timeout_s: float) -> re.Match:
        """Wait for ``pattern`` in the output after the last match; AssertionError on timeout."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            if m := rx.search(self._out, self._mark):
                self._mark = m.end()
                return m
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no {pattern!r} within {timeout_s} s:\n{self.text()[-3000:]}"
            self._pump(min(remaining, 0.2))

    def settle(self, seconds: float) -> None:
        """Read whatever arrives for ``seconds``."""
        deadline = time.monotonic() + seconds
        while (remaining := deadline - time.monotonic()) > 0:
            self._pump(min(remaining, 0.2))

    def send(self, line: str) -> None:
        """Type ``line`` and Enter."""
        self.transcript.append(f"[typed] {line}\n")
        os.write(self._fd, f"{line}\n".encode())

    def text(self) -> str:
        """Everything printed so far, with what was typed."""
        return "".join(self.transcript).replace("\r\n", "\n")

    def close(self) -> None:
        """Stop the program (SIGTERM, then SIGKILL, by its process group) and the pty."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5.0)
        with contextlib.suppress(OSError):
            os.close(self._fd)
