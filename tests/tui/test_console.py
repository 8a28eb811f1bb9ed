"""Pilot tests of the operator console: run, abort, emergency stop, bad input, separation."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from textual.widgets import Input

from app.tui.app import ConsoleApp
from app.tui.screens import HelpScreen

from .conftest import choose as _choose
from .conftest import run_async, wait_for
from .conftest import text_of as _text

pytestmark = pytest.mark.timeout(60)


@run_async
async def test_staircase_runs_to_completion_and_shows_results(
        make_app: Callable[[], ConsoleApp]) -> None:
    app = make_app()
    async with app.run_test(size=(100, 30)) as pilot:
        await _choose(app, pilot, "staircase", v_max_v="40", step_v="10", dwell_s="0.02")
        await pilot.press("f5")
        await wait_for(pilot, lambda: bool(app.history), what="the run to finish")
        assert app.backend.engine.runs == 1
        entry = app.history[-1]
        assert entry.status == "complete"
        assert entry.protocol == "staircase"
        summary = _text(app, "#result-summary")
        assert "status complete" in summary
        assert entry.file in summary
        # The analysis of this 0→40 V staircase: max displacement shown with its value.
        assert "max displacement" in summary
        assert f"{entry.results['max_displacement_um']:.4g}" in summary
        assert app.query_one("#tabs").active == "tab-results"  # type: ignore[attr-defined]
        assert app.live.version > 0  # the live view received the blocks


@run_async
async def test_abort_square_mid_run(make_app: Callable[[], ConsoleApp]) -> None:
    app = make_app()
    async with app.run_test(size=(100, 30)) as pilot:
        await _choose(app, pilot, "square", frequency_hz="20", cycles="200")
        await pilot.press("f5")
        await wait_for(pilot, lambda: app.live.version > 3, what="live data")
        await pilot.press("f8")
        await wait_for(pilot, lambda: bool(app.history), what="the aborted run to end")
        entry = app.history[-1]
        assert entry.status == "aborted"
        assert "operator abort" in entry.abort_reason
        assert "aborted" in _text(app, "#result-summary")


@run_async
async def test_emergency_stop_mid_run_zeroes_the_amplifier(
        make_app: Callable[[], ConsoleApp]) -> None:
    app = make_app()
    amp = app.backend.session.amplifier
    async with app.run_test(size=(100, 30)) as pilot:
        form = await _choose(app, pilot, "square", frequency_hz="20", cycles="200")
        await pilot.press("f5")
        await wait_for(pilot, lambda: app.live.version > 3 and amp.state().output_v > 1.0,
                       what="the amplifier to be driven")
        # Focus a text field: the priority binding must still fire.
        app.action_tab("tab-run")
        await pilot.pause()
        form.query_one("#in-cycles").focus()
        await pilot.press("ctrl+e")
        await wait_for(pilot, lambda: not app.run_active, what="the run to stop")
        state = amp.state()
        assert state.output_v == 0.0
        assert not state.enabled
        assert app.history[-1].status == "aborted"
        assert "EMERGENCY STOP" in _text(app, "#sep-banner")
        assert app.query_one("#sep-banner").has_class("-estop")


@run_async
async def test_emergency_stop_from_a_dialog_with_no_run(
        make_app: Callable[[], ConsoleApp]) -> None:
    app = make_app()
    session = app.backend.session
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("f1")
        await wait_for(pilot, lambda: isinstance(app.screen, HelpScreen), what="help")
        before = session.daq.safe_stops
        await pilot.press("f12")
        await wait_for(pilot, lambda: session.daq.safe_stops > before, what="safe stop")
        assert not session.amplifier.state().enabled
        assert isinstance(app.screen, HelpScreen)  # the dialog stays; the stop happened


@run_async
async def test_bad_parameter_is_shown_at_the_field_and_nothing_starts(
        make_app: Callable[[], ConsoleApp]) -> None:
    app = make_app()
    async with app.run_test(size=(100, 30)) as pilot:
        form = await _choose(app, pilot, "staircase")
        field = form.query_one("#in-v_max_v", Input)
        field.focus()
        field.value = ""
        await pilot.press(*"200")
        await wait_for(pilot, lambda: "v_max_v" in form.errors(), what="the field error")
        err = form.errors()["v_max_v"]
        assert "Value of 200" in err and "not in range [0, 150]" in err
        assert form.query_one("#in-v_max_v").has_class("-invalid")
        await pilot.press("f5")
        await pilot.pause(0.2)
        assert app.backend.engine.runs == 0
        assert not app.run_active
        # Fix it: the error goes away.
        form.set_value("v_max_v", "100")
        await wait_for(pilot, lambda: "v_max_v" not in form.errors(), what="error cleared")


@run_async
async def test_low_preload_shows_the_separation_indicator(
        make_app: Callable[[], ConsoleApp]) -> None:
    app = make_app()
    async with app.run_test(size=(100, 30)) as pilot:
        app.action_tab("tab-sim")
        await pilot.pause()
        app.query_one("#sim-preload").value = "1"  # type: ignore[attr-defined]
        await pilot.click("#btn-sim-preload")
        await wait_for(pilot, lambda: app.last_snapshot.sim_state.get("preload_n") == 1.0,
                       what="the sim preload to be set")
        app.action_tab("tab-run")
        await _choose(app, pilot, "square", frequency_hz="50", cycles="10")
        await pilot.press("f5")
        banner = app.query_one("#sep-banner")
        await wait_for(pilot, lambda: banner.has_class("-separated"), what="separation")
        assert "SEPARATION" in _text(app, "#sep-banner")
        await wait_for(pilot, lambda: bool(app.history), what="run end")
        assert app.history[-1].separations > 0
        assert banner.has_class("-separated")
        # Preload back to 10 N: the next run shows contact, and the indicator clears.
        app.backend.session.sim_control.set_preload_n(10.0)
        n_runs = len(app.history)
        app.action_tab("tab-run")
        await pilot.press("f5")
        await wait_for(pilot, lambda: len(app.history) > n_runs, what="second run end")
        assert app.history[-1].separations == 0
        assert not banner.has_class("-separated")
        assert "no separation" in _text(app, "#sep-banner")


@run_async
async def test_a_device_error_is_a_notification_not_a_traceback(
        make_app: Callable[[], ConsoleApp]) -> None:
    app = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        app.action_tab("tab-sim")
        await pilot.pause()
        app.query_one("#sim-offset", Input).value = "9"
        await pilot.click("#btn-sim-offset")
        # The fake sim control refuses 9 mm with a LimitError, as the twin does.
        await wait_for(pilot, lambda: any("offset of 9" in n.message for n in app._notifications),
                       what="the notification")
        note = next(n for n in app._notifications if "offset of 9" in n.message)
        assert note.severity == "error"
        assert "sim_control: set_offset_mm:" in note.message
        assert app.is_running  # the console is still up
        assert app.backend.session.sim_control.offset_mm == 0.0  # refused, not clipped
