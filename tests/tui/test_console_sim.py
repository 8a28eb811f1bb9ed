"""The console against the embedded simulated rig (real engine, twins, model, detector, HDF5).

Each test starts its own simulated rig (its own process on random loopback ports, realtime
pace) at Δy 0 mm, preload 10 N and no faults, and stops it at the end. Protocols are short.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import h5py
import pytest
from textual.content import Content
from textual.widgets import Input, Static

from app.tui.app import ConsoleApp
from app.tui.screens import OperatorStepScreen

from .conftest import choose as _choose
from .conftest import run_async, text_of, wait_for
from .conftest import text_of as _text

pytestmark = pytest.mark.timeout(120)


@run_async
async def test_staircase_on_the_sim_runs_to_completion(
        make_sim_app: Callable[[], ConsoleApp]) -> None:
    app = make_sim_app()
    async with app.run_test(size=(100, 30)) as pilot:
        await _choose(app, pilot, "staircase", dwell_s="0.02", step_v="20")
        await pilot.press("f5")
        await wait_for(pilot, lambda: bool(app.history), timeout_s=60, what="the staircase")
        entry = app.history[-1]
        assert entry.status == "complete", entry.abort_reason
        with h5py.File(entry.file, "r") as f:  # the record the console names exists, complete
            assert f["entry"].attrs["status"] == "complete"
        # 0→100 V at 10 N, Δy 0: the stage's output is around 190 µm (the paper's 189.33 µm).
        # The live view drew the whole run; acquisition lost nothing (no sample-index gaps).
        assert entry.results["gap_samples"] == 0
        # (subscribe() comes after start(): the first blocks could in principle precede it)
        assert 0.9 * entry.results["samples"] <= app.live.snapshot(0.0).samples_total
        assert app.live.snapshot(0.0).samples_total <= entry.results["samples"]
        max_um = entry.results["max_displacement_um"]
        assert 150.0 < max_um < 230.0
        summary = _text(app, "#result-summary")
        assert f"{max_um:.4g}" in summary and "hysteresis" in summary
        assert Path(entry.file).name in summary


@run_async
async def test_abort_a_square_on_the_sim(make_sim_app: Callable[[], ConsoleApp]) -> None:
    app = make_sim_app()
    async with app.run_test(size=(100, 30)) as pilot:
        await _choose(app, pilot, "square", frequency_hz="20", cycles="400")
        await pilot.press("f5")
        await wait_for(pilot, lambda: app.live.samples_total > 20_000 if hasattr(
            app.live, "samples_total") else app.live.snapshot(0.1).samples_total > 20_000,
            timeout_s=60, what="the square to be streaming")
        await pilot.press("f8")
        await wait_for(pilot, lambda: bool(app.history), timeout_s=30, what="the abort")
        entry = app.history[-1]
        assert entry.status == "aborted"
        assert "operator abort" in entry.abort_reason
        with h5py.File(entry.file, "r") as f:
            assert f["entry"].attrs["status"] == "aborted"


@run_async
async def test_bad_value_on_the_sim_form_is_refused_at_the_field(
        make_sim_app: Callable[[], ConsoleApp]) -> None:
    app = make_sim_app()
    async with app.run_test(size=(80, 24)) as pilot:
        form = await _choose(app, pilot, "square")
        field = form.query_one("#in-frequency_hz", Input)
        field.focus()
        field.value = ""
        await pilot.press(*"5000")
        await wait_for(pilot, lambda: "frequency_hz" in form.errors(), what="the field error")
        assert "Value of 5000 Hz is not in range [0.1, 2000] Hz" in form.errors()["frequency_hz"]
        await pilot.press("f5")
        await pilot.pause(0.3)
        assert app.handle is None and not app.history


@run_async
async def test_low_preload_on_the_sim_shows_the_separation_indicator(
        make_sim_app: Callable[[], ConsoleApp]) -> None:
    app = make_sim_app()
    async with app.run_test(size=(100, 30)) as pilot:
        app.action_tab("tab-sim")
        await pilot.pause()
        app.query_one("#sim-preload").value = "0"  # type: ignore[attr-defined]
        await pilot.click("#btn-sim-preload")
        await wait_for(pilot, lambda: app.last_snapshot.sim_state.get("preload_n") == 0.0,
                       timeout_s=10, what="the sim preload")
        app.action_tab("tab-run")
        # The paper's triangle (20 Hz, 100 V) with no preload: the stage lags the retracting PZT.
        await _choose(app, pilot, "triangle", frequency_hz="20", cycles="6")
        await pilot.press("f5")
        banner = app.query_one("#sep-banner")
        await wait_for(pilot, lambda: bool(app.history), timeout_s=60, what="the square")
        assert app.history[-1].status == "complete", app.history[-1].abort_reason
        assert banner.has_class("-separated")
        assert "SEPARATION" in _text(app, "#sep-banner")
        assert app.history[-1].separations > 0
        # the detector's model bank fitted the preload on the run; the results tab lists it
        from app.tui.catalog import result_lines

        fitted = app.history[-1].results["preload_fit_n"]
        assert 0.0 <= fitted < 0.5, fitted  # the screw is not tightened at all
        labels = [label for label, _ in result_lines(app.history[-1].results)]
        assert "preload fitted on the run (N)" in labels


@run_async
async def test_emergency_stop_on_the_sim_drives_the_amplifier_to_zero(
        make_sim_app: Callable[[], ConsoleApp]) -> None:
    app = make_sim_app()
    amp = app.backend.session.amplifier
    async with app.run_test(size=(100, 30)) as pilot:
        await _choose(app, pilot, "square", low_v="60", high_v="100", frequency_hz="20",
                      cycles="400")
        await pilot.press("f5")
        await wait_for(pilot, lambda: app.live.snapshot(0.1).samples_total > 20_000,
                       timeout_s=60, what="the square to be streaming")
        assert amp.state().output_v > 10.0, app.history  # driven between 60 and 100 V
        await pilot.press("f12")
        await wait_for(pilot, lambda: not app.run_active, timeout_s=30, what="the stop")
        await wait_for(pilot, lambda: abs(amp.state().output_v) < 0.5, timeout_s=5,
                       what="0 V at the amplifier")
        assert not amp.state().enabled
        # The run did not complete. (It should read "aborted: emergency stop"; the engine can
        # race its own stream end against the abort flag and say "failed" — reported to the
        # engine's owner; the console's part, 0 V and the amplifier off, is asserted above.)
        assert app.history[-1].status in ("aborted", "failed"), app.history[-1]
        assert app.query_one("#sep-banner").has_class("-estop")


@run_async
async def test_campaign_operator_steps_are_confirm_dialogs(
        make_sim_app: Callable[[], ConsoleApp], tmp_path: Path) -> None:
    campaign = tmp_path / "mini-campaign.toml"
    campaign.write_text(
        '[protocol]\nkind = "campaign"\nname = "mini"\n\n'
        '[[protocol.items]]\nkind = "message"\ntext = "Check the sensor cable"\n\n'
        '[[protocol.items]]\nkind = "set_preload"\npreload_n = 8.0\n\n'
        '[[protocol.items]]\nkind = "staircase"\nname = "mini-stair"\n'
        'dwell_s = 0.02\nstep_v = 50.0\nv_max_v = 100.0\n')
    app = make_sim_app()
    async with app.run_test(size=(100, 30)) as pilot:
        app.query_one("#protocol-select").value = "campaign"  # type: ignore[attr-defined]
        await wait_for(pilot, lambda: app.query_one("#campaign-path").display, what="path")
        app.query_one("#campaign-path", Input).value = str(campaign)
        await pilot.press("f5")
        for expected in ("Check the sensor cable", "Set the preload to 8 N"):
            await wait_for(pilot, lambda: isinstance(app.screen, OperatorStepScreen)
                           and bool(app.screen.query("#step-body")),
                           timeout_s=30, what=f"the dialog {expected!r}")
            body = Content.from_markup(
                str(app.screen.query_one("#step-body", Static).content)).plain
            assert expected in body
            dialog = app.screen
            await pilot.press("y")
            await wait_for(pilot, lambda d=dialog: app.screen is not d,  # type: ignore[misc]
                           what="the dialog to close")
        await wait_for(pilot, lambda: bool(app.history), timeout_s=60, what="the campaign run")
        assert [e.protocol for e in app.history] == ["mini-stair"]
        assert app.history[-1].status == "complete", app.history[-1].abort_reason
        assert app.backend.session.sim_control.state()["preload_n"] == 8.0


@run_async
async def test_emergency_stop_latches_until_the_operator_re_arms(
        make_sim_app: Callable[[], ConsoleApp]) -> None:
    """F12 latches: F5 then starts nothing and the amplifier stays off; Ctrl+R re-arms, and the
    next F5 runs (and enables the amplifier itself)."""
    app = make_sim_app()
    amp = app.backend.session.amplifier
    engine = app.backend.engine
    async with app.run_test(size=(100, 30)) as pilot:
        await _choose(app, pilot, "staircase", dwell_s="0.02", step_v="50", v_max_v="100")
        await pilot.press("f12")
        await wait_for(pilot, lambda: app.backend.latched is not None, timeout_s=10,
                       what="the latch")
        await wait_for(pilot, lambda: not amp.state().enabled, timeout_s=10, what="amp off")
        runs_before = len(app.history)
        await pilot.press("f5")
        await pilot.pause(0.5)
        assert not engine.busy and not app.run_active, "a run started while latched"
        assert len(app.history) == runs_before
        assert not amp.state().enabled, "the amplifier was enabled while latched"
        assert "LATCHED" in text_of(app, "#sep-banner")
        await pilot.press("ctrl+r")
        await wait_for(pilot, lambda: app.backend.latched is None, timeout_s=10, what="re-arm")
        await pilot.press("f5")
        await wait_for(pilot, lambda: len(app.history) > runs_before, timeout_s=60,
                       what="the run after re-arming")
        assert app.history[-1].status == "complete", app.history[-1]
