"""Small helpers for tests: event waits with a bound (no sleeps "to give time")."""

from __future__ import annotations

import time
from collections.abc import Callable

from conftest import free_tcp_port


def wait_until(cond: Callable[[], bool], timeout_s: float = 5.0, poll_s: float = 0.005) -> None:
    """Return as soon as cond() is true; fail after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout_s:g} s")
        time.sleep(poll_s)


def port_base() -> int:
    """Seven consecutive free loopback ports (checked one by one)."""
    for _ in range(50):
        base = free_tcp_port()
        if base + 7 < 65536 and all(free_loopback_port(base + i) for i in range(7)):
            return base
    raise RuntimeError("no 7 consecutive free ports")


def free_loopback_port(port: int) -> bool:
    import socket

    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True
