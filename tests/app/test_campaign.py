"""Campaigns: operator steps between runs, on the simulated rig (sim control) and on hardware
(operator confirmation), against the in-process fake rig."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import pytest
from engine_fakes import ScriptedDetector, make_fake_rig, simple_analyzer

from app.engine import RunEngine
from app.protocols import Campaign, Message, SetOffset, SetPreload, Sine, Staircase, Triangle
from app.recorder import read_run

RATE = 20_000.0


def _engine(rig, tmp_path: Path, **kw) -> RunEngine:
    c = itertools.count()
    return RunEngine(rig.session, tmp_path, analysis_factory=simple_analyzer, block_samples=500,
                     detector_factory=lambda r, ctx: ScriptedDetector(r, None),
                     clock=lambda: next(c) * 1e-3, **kw)


def _campaign() -> Campaign:
    return Campaign(name="mini", items=[
        Message(text="start"),
        SetOffset(offset_mm=3.5),
        SetPreload(preload_n=0.0),
        Staircase(name="st-0N", dwell_s=0.01, sample_rate_hz=RATE),
        SetPreload(preload_n=10.0),
        Triangle(name="tri-10N", cycles=2, sample_rate_hz=RATE),
    ])


def test_campaign_on_the_sim_carries_out_the_steps_and_records_each_run(tmp_path: Path) -> None:
    rig = make_fake_rig(sim=True)
    results = _engine(rig, tmp_path).run(_campaign())
    assert isinstance(results, list) and [r.protocol for r in results] == ["st-0N", "tri-10N"]
    assert all(r.status == "complete" for r in results)
    assert rig.sim_control.calls == [("offset", 3.5), ("preload", 0.0), ("preload", 10.0)]
    first, second = (read_run(r.file) for r in results)
    # each record carries the offset and the preload estimate read from the torque tool after
    # its step (T = K·F·d inverted), not the sim's true value
    assert first.metadata["offset_mm"] == 3.5 and second.metadata["offset_mm"] == 3.5
    assert first.metadata["preload"]["preload_n"] == pytest.approx(0.0, abs=1e-6)
    assert second.metadata["preload"]["preload_n"] == pytest.approx(10.0, rel=1e-6)
    assert second.metadata["preload"]["uncertainty_n"] > 0.5  # the nut factor's ±25 %
    assert first.metadata["campaign"] == "mini" and second.metadata["campaign_index"] == 1


def test_campaign_on_hardware_asks_the_operator_and_stops_when_declined(tmp_path: Path) -> None:
    rig = make_fake_rig(sim=False)
    asked: list[str] = []

    def operator(step) -> bool:
        asked.append(step.kind)
        return step.kind != "set_preload" or step.preload_n < 5.0  # declines the 10 N step

    results = _engine(rig, tmp_path).run(_campaign(), operator_step=operator)
    assert asked == ["message", "set_offset", "set_preload", "set_preload"]
    assert [r.status for r in results] == ["complete", "aborted"]
    assert results[0].protocol == "st-0N" and results[1].file is None
    assert "operator declined" in results[1].abort_reason
    assert read_run(results[0].file).metadata["offset_mm"] == 3.5


def test_campaign_on_hardware_without_an_operator_fails_clearly(tmp_path: Path) -> None:
    rig = make_fake_rig(sim=False)
    results = _engine(rig, tmp_path).run(_campaign())
    assert [r.status for r in results] == ["failed"] and results[0].file is None
    assert "needs an operator" in results[0].abort_reason


def test_a_failing_step_keeps_the_records_made_before_it(tmp_path: Path) -> None:
    rig = make_fake_rig(sim=True)

    def broken(offset_mm: float) -> None:
        from drivers.errors import DeviceTimeout

        raise DeviceTimeout("sim_control", "set_offset", "no reply")

    rig.sim_control.set_offset_mm = broken  # type: ignore[method-assign]
    camp = Campaign(items=[Sine(name="a", cycles=5, frequency_hz=100, sample_rate_hz=RATE),
                           SetOffset(offset_mm=3.5),
                           Sine(name="b", cycles=5, frequency_hz=100, sample_rate_hz=RATE)])
    results = _engine(rig, tmp_path).run(camp)
    assert [r.status for r in results] == ["complete", "failed"]
    assert read_run(results[0].file).status == "complete"
    assert "operator step failed: no reply" in results[1].abort_reason


def test_abort_during_a_campaign_stops_it_and_keeps_the_finished_records(tmp_path: Path) -> None:
    rig = make_fake_rig(sim=True)
    eng = _engine(rig, tmp_path)
    camp = Campaign(name="abortme", items=[
        Sine(name="a", cycles=10, frequency_hz=100, sample_rate_hz=RATE),
        Sine(name="b", cycles=40, frequency_hz=100, sample_rate_hz=RATE),
        Sine(name="c", cycles=10, frequency_hz=100, sample_rate_hz=RATE),
    ])
    runs_seen: set[int] = set()
    # Attached at start, so it sees the first run's blocks too (subscribed after start(), it
    # missed all of them on a loaded machine); it waits for start() to hand back the handle.
    started = threading.Event()
    handles: list = []

    def cb(block) -> None:
        assert started.wait(10.0), "start() did not return"
        handle = handles[0]
        p = handle.progress()
        runs_seen.add(p.run_index)
        if p.run_index == 1 and p.fraction > 0.5:
            handle.abort("stop the campaign")

    handle = eng.start(camp, subscribers=[cb])
    handles.append(handle)
    started.set()
    results = handle.wait(30)
    assert [r.status for r in results] == ["complete", "aborted"]
    assert results[1].abort_reason == "stop the campaign"
    assert read_run(results[0].file).status == "complete"
    assert read_run(results[1].file).status == "aborted"
    assert runs_seen == {0, 1}
    assert handle.progress().run_count == 3


def test_refused_run_in_a_campaign_is_reported_and_the_rest_goes_on(tmp_path: Path) -> None:
    rig = make_fake_rig(sim=True)
    camp = Campaign(name="refuse", stop_on_failure=False, items=[
        Staircase(name="too-high", v_max_v=120, sample_rate_hz=RATE, dwell_s=0.01),
        Staircase(name="fine", sample_rate_hz=RATE, dwell_s=0.01),
    ])
    results = _engine(rig, tmp_path).run(camp)
    assert [r.status for r in results] == ["failed", "complete"]
    assert results[0].file is None and "PZT voltage" in results[0].abort_reason


@pytest.mark.timeout(300)
def test_paper_campaign_end_to_end_on_the_simulated_rig(tmp_path: Path) -> None:
    """The shipped paper campaign through the whole chain: every run recorded, the staircases
    and sweeps agree with the model for the offset and true preload each step set."""
    from app.api import run_experiment
    from sim_device.model.modal import frf_fnf_hz
    from sim_device.model.params import load_model_params
    from sim_device.model.statics import static_displacement_um

    results = run_experiment("paper-campaign", sim=True, out_dir=tmp_path, seed=2)
    assert len(results) == 13
    stage, chain = load_model_params()
    seen = set()
    for r in results:
        assert r.file is not None and r.status in ("complete", "aborted"), r.abort_reason
        rec = read_run(r.file)
        assert rec.status == r.status
        offset_mm = rec.metadata["offset_mm"]
        true_n = rec.sim["true_preload_n"]
        if r.kind == "staircase":
            assert r.status == "complete", r.abort_reason
            want = static_displacement_um(stage, chain, offset_mm, true_n, 100.0)
            assert r.results["max_displacement_um"] == pytest.approx(want, rel=0.02), r.protocol
            seen.add(("staircase", offset_mm, true_n))
        elif r.kind == "sweep":
            assert r.status == "complete", r.abort_reason
            bias_v = rec.metadata["protocol_config"]["bias_v"]
            want = frf_fnf_hz(stage, chain, offset_mm, true_n, bias_v)  # the first FRF peak
            assert r.results["fnf_hz"] == pytest.approx(want, rel=0.02), r.protocol
            seen.add(("sweep", offset_mm, true_n))
    assert {k for k in seen if k[0] == "staircase"} == {
        ("staircase", o, p) for o in (0.0, 3.5, 7.0) for p in (0.0, 10.0)}
    assert {k for k in seen if k[0] == "sweep"} == {("sweep", o, 10.0) for o in (0.0, 3.5, 7.0)}


def test_pause_between_campaign_items_holds_until_resume(tmp_path: Path) -> None:

    rig = make_fake_rig(sim=True)
    eng = _engine(rig, tmp_path)
    camp = Campaign(name="pausing", items=[
        Sine(name="a", cycles=5, frequency_hz=100, sample_rate_hz=RATE),
        Message(text="check the stage"),
        Sine(name="b", cycles=5, frequency_hz=100, sample_rate_hz=RATE),
    ])
    holder: dict = {}

    def operator(step) -> bool:  # called from the worker at the message step
        holder["h"].pause()
        return True

    handle = eng.start(camp, operator_step=operator)
    holder["h"] = handle
    seen = []
    for _ in range(4000):  # bounded wait for the hold
        p = handle.progress()
        if p.state == "paused":
            seen.append(p.segment)
            break
        handle._done.wait(0.005)
    assert seen == ["paused between campaign items"]
    assert not handle.done
    handle.resume()
    results = handle.wait(30)
    assert [r.status for r in results] == ["complete", "complete"]
