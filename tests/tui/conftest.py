"""Console test fixtures: a console app over a rig backend, and helpers to wait on conditions."""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel
from textual.content import Content
from textual.pilot import Pilot
from textual.widgets import Static

from app.protocols import Square, Staircase, Triangle
from app.tui.app import ConsoleApp
from app.tui.backend import ConsoleBackend
from app.tui.form import ProtocolForm

from .fakes import FakeEngine, FakeSession

PROTOCOLS: dict[str, type[BaseModel]] = {"staircase": Staircase, "square": Square,
                                         "triangle": Triangle}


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


async def wait_for(pilot: Pilot[Any], cond: Callable[[], bool], timeout_s: float = 20.0,
                   what: str = "condition") -> None:
    """Let the app run until cond() holds; fail after timeout_s (a bound, not a delay)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await pilot.pause(0.05)


def text_of(app: ConsoleApp, selector: str) -> str:
    """The plain text a Static shows (markup removed)."""
    return Content.from_markup(str(app.query_one(selector, Static).content)).plain


async def choose(app: ConsoleApp, pilot: Pilot[Any], kind: str, **values: str) -> ProtocolForm:
    """Pick a protocol in the run tab, wait for its form, and type the given field values."""
    app.query_one("#protocol-select").value = kind  # type: ignore[attr-defined]

    def ready() -> bool:
        f = app.form()
        return (f is not None and f.kind == kind and f.is_mounted
                and all(f.query(f"#in-{spec.name}") for spec in f.specs))

    await wait_for(pilot, ready, what=f"the {kind} form")
    form = app.form()
    assert form is not None
    for name, text in values.items():
        form.set_value(name, text)
    return form


def run_async(fn: Callable[..., Awaitable[None]]) -> Callable[..., None]:
    """Run an async test with asyncio.run (no async plugin needed); fixtures pass through."""

    @functools.wraps(fn)
    def wrapper(*args: object, **kwargs: object) -> None:
        asyncio.run(fn(*args, **kwargs))  # type: ignore[arg-type]

    return wrapper


@pytest.fixture
def sim_session() -> Iterator[object]:
    """The embedded simulated rig (its own process, random loopback ports, realtime pace),
    started for one test and stopped at its end (state never leaks between tests)."""
    from app.rig_session import open_rig

    # The watchdog's 0.3 s default is for the rig; this shared 2-core test machine can starve
    # a heartbeat thread that long under load, so the tests give it 2 s (the watchdog itself is
    # tested in tests/sim).
    session = open_rig(None, sim=True, pace="realtime", seed=1234,
                       overrides=["watchdog.timeout_s=2.0", "watchdog.safe_state_max_s=2.5"])
    try:
        yield session
    finally:
        session.close()


@pytest.fixture
def sim_backend(sim_session: object, tmp_path: Path) -> Iterator[ConsoleBackend]:
    """A console backend on a fresh embedded sim at Δy 0 mm, preload 10 N, no faults."""
    from app.engine import RunEngine

    s: object = sim_session
    ctl = s.sim_control  # type: ignore[attr-defined]
    ctl.inject_fault("clear")
    ctl.set_offset_mm(0.0)
    ctl.set_preload_n(10.0)
    amp = s.amplifier  # type: ignore[attr-defined]
    amp.reset_trip()
    amp.enable()
    s.read_preload()  # type: ignore[attr-defined]
    engine = RunEngine(s, tmp_path)  # type: ignore[arg-type]
    b = ConsoleBackend(s, engine, sim=True, label="embedded sim", out_dir=tmp_path)
    yield b
    b.emergency_stop(run_active=True)


@pytest.fixture
def make_sim_app(sim_backend: ConsoleBackend) -> Callable[[], ConsoleApp]:
    from app.config import load_experiment
    from app.tui.catalog import protocol_models

    def make() -> ConsoleApp:
        return ConsoleApp(sim_backend, protocols=protocol_models(),
                          campaign_loader=lambda p: load_experiment(p).protocol)

    return make
