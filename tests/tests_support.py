"""Small helpers for tests: event waits with a bound (no sleeps "to give time")."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_until(cond: Callable[[], bool], timeout_s: float = 5.0, poll_s: float = 0.005) -> None:
    """Return as soon as cond() is true; fail after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout_s:g} s")
        time.sleep(poll_s)
