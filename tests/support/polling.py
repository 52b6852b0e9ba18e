"""Bounded polling for tests: wait for a condition with a wall-clock limit."""

from __future__ import annotations

import time
from collections.abc import Callable


def poll(predicate: Callable[[], bool], timeout_s: float) -> bool:
    """True as soon as ``predicate()`` holds; False once ``timeout_s`` [s] of wall time pass."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.002)
    return True
