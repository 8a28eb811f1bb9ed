"""Console test fixtures: a console app over a rig backend, and helpers to wait on conditions."""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path

import pytest
from textual.pilot import Pilot

from app.protocols import Square, Staircase, Triangle
from app.tui.app import ConsoleApp
from app.tui.backend import ConsoleBackend

from .fakes import FakeEngine, FakeSession

PROTOCOLS = {"staircase": Staircase, "square": Square, "triangle": Triangle}


@pytest.fixture
def backend(tmp_path: Path) -> Iterator[ConsoleBackend]:
    session = FakeSession()
    engine = FakeEngine(session, tmp_path)
    b = ConsoleBackend(session, engine, sim=True, label="fake rig", out_dir=tmp_path)
    yield b
    b.emergency_stop(run_active=True)
    b.close()


@pytest.fixture
def make_app(backend: ConsoleBackend) -> Callable[[], ConsoleApp]:
    def make() -> ConsoleApp:
        return ConsoleApp(backend, protocols=dict(PROTOCOLS), poll_hz=10.0)

    return make


async def wait_for(pilot: Pilot[object], cond: Callable[[], bool], timeout_s: float = 20.0,
                   what: str = "condition") -> None:
    """Let the app run until cond() holds; fail after timeout_s (a bound, not a delay)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await pilot.pause(0.05)


def run_async(fn: Callable[..., Awaitable[None]]) -> Callable[..., None]:
    """Run an async test with asyncio.run (no async plugin needed); fixtures pass through."""

    @functools.wraps(fn)
    def wrapper(*args: object, **kwargs: object) -> None:
        asyncio.run(fn(*args, **kwargs))  # type: ignore[arg-type]

    return wrapper
