"""The run engine against an in-process fake rig: records, pause/resume, aborts and safe stops.

The fake rig (engine_fakes.py) has the simulated rig's DAQ semantics and a linear stage, so every
expectation here is computed from the protocol, not hard-coded. No sockets, no sleeps: the fake
DAQ produces blocks as fast as they are read; abort/pause are triggered from the live callback at
a chosen sample index.
"""

from __future__ import annotations

import itertools
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from engine_fakes import ScriptedDetector, make_fake_rig, simple_analyzer

from app.engine import LiveBlock, RunEngine, RunRefused
from app.protocols import CriterionModel, Sine, Square, Staircase, Sweep, Triangle
from app.recorder import read_run

PROTOCOLS = {
    "staircase": Staircase(dwell_s=0.01, step_ramp_s=0.001, sample_rate_hz=20_000),
    "square": Square(cycles=3, sample_rate_hz=20_000),
    "triangle": Triangle(cycles=3, sample_rate_hz=20_000),
    "sine": Sine(frequency_hz=100, cycles=20, sample_rate_hz=20_000),
    "sweep": Sweep(sweep_s=0.3, sample_rate_hz=20_000),
}


def _counter_clock(step_s: float = 0.001):
    c = itertools.count()
    return lambda: next(c) * step_s


def _engine(rig, tmp_path: Path, *, at_sample: int | None = None, clock_step_s: float = 0.001,
            **kw: Any) -> RunEngine:
    kw.setdefault("block_samples", 500)
    return RunEngine(rig.session, tmp_path, analysis_factory=simple_analyzer,
                     detector_factory=lambda rate, ctx: ScriptedDetector(rate, at_sample),
                     clock=_counter_clock(clock_step_s), **kw)


def test_complete_run_records_every_sample_once_and_analyses(tmp_path: Path) -> None:
    rig = make_fake_rig(um_per_v=2.0)
    eng = _engine(rig, tmp_path)
    proto = PROTOCOLS["staircase"]
    compiled = proto.compile(proto.sample_rate_hz)
    blocks: list[LiveBlock] = []
    handle = eng.start(proto)
    handle.subscribe(blocks.append)
    res = handle.wait(30)
    assert res.status == "complete" and res.abort_reason == ""
    rec = read_run(res.file)
    assert rec.status == "complete"
    n = compiled.n_samples
    assert rec.data["sample_index"].tolist() == list(range(n))
    # the command recorded is the PZT voltage played (AO × gain, quantised to 12 bit by nothing
    # here: the fake plays floats)
    np.testing.assert_allclose(rec.data["command_v"], compiled.pzt_v, atol=1e-9)
    # linear stage: 2 µm/V at 100 V after a dwell of 10 time constants → 200 µm
    assert res.results["max_displacement_um"] == pytest.approx(200.0, rel=1e-3)
    assert rec.analysis["max_displacement_um"] == pytest.approx(res.results["max_displacement_um"])
    assert rec.sim is not None and rec.sim["contact"].shape == (n,)
    # the live subscriber saw the same samples, contiguous
    firsts = [b.first_sample_index for b in blocks]
    sizes = [b.time_s.size for b in blocks]
    assert firsts[0] == 0 and sum(sizes) == n
    assert all(f + s == g for f, s, g in zip(firsts, sizes, firsts[1:], strict=False))
    assert handle.progress().state == "complete" and handle.progress().fraction == 1.0


def _abort_at(handle, index: int, reason: str = "test abort") -> None:
    def cb(block: LiveBlock) -> None:
        if block.first_sample_index >= index:
            handle.abort(reason)

    handle.subscribe(cb)


@pytest.mark.parametrize("kind", sorted(PROTOCOLS))
def test_abort_mid_protocol_leaves_an_aborted_record_and_0_v(kind: str, tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = _engine(rig, tmp_path)
    proto = PROTOCOLS[kind]
    n = proto.compile(proto.sample_rate_hz).n_samples
    handle = eng.start(proto)
    _abort_at(handle, n // 2)
    res = handle.wait(30)
    assert res.status == "aborted" and res.abort_reason == "test abort"
    rec = read_run(res.file)
    assert rec.status == "aborted" and rec.attrs["abort_reason"] == "test abort"
    assert n // 2 <= rec.data["sample_index"].size < n
    assert rig.daq.safe_stops, "the abort must ramp the output through daq.safe_stop"
    assert rig.daq.held_ao_v == 0.0
    assert abs(rig.stage.state_um) < 1.0  # the stage followed the ramp back to ~0


def test_abort_ramp_respects_the_slew_and_current_limits(tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = _engine(rig, tmp_path, safe_ramp_s=0.001)
    handle = eng.start(Staircase(dwell_s=0.01, sample_rate_hz=20_000))
    n = Staircase(dwell_s=0.01, sample_rate_hz=20_000).compile().n_samples
    _abort_at(handle, n // 2)  # near the top: about 100 V
    handle.wait(30)
    lim = rig.session.limits()
    slowest_v_per_s = min(lim.max_slew_v_per_s, lim.current_limit_a / lim.pzt_capacitance_f)
    assert rig.daq.safe_stops[-1] >= 90.0 / slowest_v_per_s


def test_pause_lands_on_a_segment_boundary_and_resume_loses_nothing(tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = _engine(rig, tmp_path, lead_s=0.01, block_samples=200)
    proto = Staircase(dwell_s=0.05, sample_rate_hz=20_000)
    compiled = proto.compile()
    handle = eng.start(proto)
    paused = threading.Event()
    handle.subscribe(lambda b: handle.pause() if b.first_sample_index == 0 else None)
    watcher_states: list[str] = []

    def watch() -> None:
        # wait for the pause (bounded), then resume
        for _ in range(2000):
            st = handle.progress().state
            if st == "paused":
                watcher_states.append(st)
                paused.set()
                handle.resume()
                return
            if handle.done:
                return
            threading.Event().wait(0.005)

    t = threading.Thread(target=watch)
    t.start()
    res = handle.wait(30)
    t.join(5)
    assert paused.is_set(), "the run never paused"
    assert res.status == "complete"
    starts = [int(c.split(":")[1]) for c in rig.daq.calls if c.startswith("start:")]
    assert len(starts) == 2 and starts[0] == 0
    assert starts[1] in {s.start_index for s in compiled.segments}
    rec = read_run(res.file)
    assert rec.data["sample_index"].tolist() == list(range(compiled.n_samples))
    np.testing.assert_allclose(rec.data["command_v"], compiled.pzt_v, atol=1e-9)


def test_emergency_stop_disables_the_amplifier_and_aborts(tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = _engine(rig, tmp_path)
    proto = PROTOCOLS["square"]
    handle = eng.start(proto)
    handle.subscribe(lambda b: eng.emergency_stop() if b.first_sample_index >= 2000 else None)
    res = handle.wait(30)
    assert res.status == "aborted" and res.abort_reason == "emergency stop"
    assert not rig.amp.enabled and rig.daq.held_ao_v == 0.0
    assert read_run(res.file).status == "aborted"


def test_stalled_stream_stops_safely_with_a_reason(tmp_path: Path) -> None:
    rig = make_fake_rig()
    rig.daq.stall_at = 1500
    res = _engine(rig, tmp_path).run(PROTOCOLS["triangle"])
    assert res.status == "aborted" and "stalled" in res.abort_reason
    assert rig.daq.safe_stops and read_run(res.file).status == "aborted"


@pytest.mark.parametrize("policy", ["abort", "warn"])
def test_sample_gap_is_reported_and_aborts_by_config(policy: str, tmp_path: Path) -> None:
    rig = make_fake_rig()
    rig.daq.drop_at, rig.daq.drop_samples = 1500, 250
    res = _engine(rig, tmp_path, on_stream_gap=policy).run(PROTOCOLS["sine"])
    rec = read_run(res.file)
    gaps = [e for e in rec.events if e["kind"] == "gap"]
    assert gaps and gaps[0]["start_s"] == pytest.approx(1500 / 20_000)
    if policy == "abort":
        assert res.status == "aborted" and "gap" in res.abort_reason
    else:
        assert res.status == "complete" and res.results["gap_samples"] == 250


def test_sensor_over_range_stops_the_run(tmp_path: Path) -> None:
    rig = make_fake_rig(um_per_v=3.0)  # 300 µm at 100 V: beyond the sensor's 250 µm
    res = _engine(rig, tmp_path).run(PROTOCOLS["staircase"])
    assert res.status == "aborted" and "sensor over range" in res.abort_reason
    assert rig.daq.held_ao_v == 0.0


def test_amplifier_trip_is_polled_and_stops_the_run(tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = _engine(rig, tmp_path, clock_step_s=0.02)
    handle = eng.start(PROTOCOLS["sweep"])

    def trip(b: LiveBlock) -> None:
        if b.first_sample_index >= 1000:
            rig.amp.tripped = True

    handle.subscribe(trip)
    res = handle.wait(30)
    assert res.status == "aborted" and "amplifier tripped at t" in res.abort_reason
    rec = read_run(res.file)
    assert rec.data["sample_index"].size < PROTOCOLS["sweep"].compile().n_samples


def test_amplifier_trip_in_the_last_poll_interval_is_still_caught(tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = _engine(rig, tmp_path, clock_step_s=1e-6)  # the 10 Hz poll never comes round again
    handle = eng.start(PROTOCOLS["sine"])
    handle.subscribe(lambda b: setattr(rig.amp, "tripped", True))
    res = handle.wait(30)
    assert res.status == "aborted" and "amplifier tripped during the run" in res.abort_reason
    # before the start, the first poll, the final check, and the supervisor's read-back after
    # disabling it in the safe state: rate-bounded
    assert rig.amp.polls == 4


@pytest.mark.parametrize("policy", ["warn", "abort"])
def test_detected_separation_is_recorded_and_aborts_by_config(policy: str, tmp_path: Path) -> None:
    rig = make_fake_rig()
    res = _engine(rig, tmp_path, at_sample=2100, on_separation=policy).run(PROTOCOLS["square"])
    rec = read_run(res.file)
    seps = [e for e in rec.events if e["kind"] == "separation"]
    assert len(seps) == 1 and seps[0]["start_s"] == pytest.approx(2100 / 20_000)
    assert len(res.events) == 1 and res.results["detected_separations"] == 1
    crit = res.results["criterion"]
    assert crit["detected_separation"] is True and crit["preload_n"] == pytest.approx(10.0)
    assert crit["agrees"] == crit["predicted_separation"]  # detected: agrees iff predicted
    assert res.status == ("aborted" if policy == "abort" else "complete")


def test_a_separation_abort_still_records_the_state_read_back_after_the_ramp(
        tmp_path: Path) -> None:
    """The detector's sink stops the run after the recorder took the block: the record is then
    ahead of the loop's count, and the final row (the state after the safe stop) must follow the
    record, not the count (it was refused as overlapping before)."""
    rig = make_fake_rig()
    res = _engine(rig, tmp_path, at_sample=2100, on_separation="abort").run(PROTOCOLS["square"])
    rec = read_run(res.file)
    assert res.status == "aborted"
    idx = rec.data["sample_index"]
    assert (np.diff(idx) == 1).all()
    final = [e for e in rec.events if e["kind"] == "other" and "read back after" in e["detail"]]
    assert len(final) == 1
    assert final[0]["start_s"] == pytest.approx(idx[-1] / 20_000)
    assert rec.data["command_v"][-1] == pytest.approx(0.0, abs=1e-9)


def test_checks_refuse_before_anything_moves(tmp_path: Path) -> None:
    rig = make_fake_rig()
    # the paper's relation with its example values (the calibrated model's verdict on a drive
    # moves with its calibration: tests/app/test_separation_check.py follows it)
    eng = _engine(rig, tmp_path, criterion_policy="refuse", criterion_model=CriterionModel())
    with pytest.raises(RunRefused, match="minimum preload"):
        eng.start(Square(edge_s=0.0005))  # 0.5 ms edges need far more than the fake's 10 N
    with pytest.raises(RunRefused, match="PZT voltage"):
        eng.start(Staircase(v_max_v=120))  # above hal.pzt_max_v = 100 V
    assert rig.daq.calls == [] and list(tmp_path.iterdir()) == []


def test_progress_reports_fraction_segment_and_remaining(tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = _engine(rig, tmp_path)
    seen: list[Any] = []
    handle = eng.start(PROTOCOLS["staircase"])
    handle.subscribe(lambda b: seen.append(handle.progress()))
    handle.wait(30)
    fractions = [p.fraction for p in seen]
    assert fractions == sorted(fractions) and 0 < fractions[0] < 0.2
    assert any(p.segment.startswith("r1 up") for p in seen)
    assert all(p.state == "running" for p in seen)


class _BrokenDetector:
    def feed(self, first, command_v, displacement_um, amplifier_v):
        if first >= 1000:
            raise ValueError("detector broke")
        return []

    def finish(self):
        return []


def _broken_factory(rate, ctx):
    raise RuntimeError("no detector today")


@pytest.mark.parametrize("policy", ["warn", "abort"])
def test_a_failing_detector_never_blocks_acquisition_unless_the_run_relies_on_it(
        policy: str, tmp_path: Path) -> None:
    rig = make_fake_rig()
    eng = RunEngine(rig.session, tmp_path, analysis_factory=simple_analyzer, block_samples=500,
                    detector_factory=lambda r, c: _BrokenDetector(), on_separation=policy,
                    clock=_counter_clock())
    res = eng.run(PROTOCOLS["sine"])
    rec = read_run(res.file)
    assert any(e["kind"] == "fault" and "detector broke" in e["detail"] for e in rec.events)
    if policy == "warn":
        assert res.status == "complete" and res.results["detector_error"].endswith("broke")
    else:
        assert res.status == "aborted" and "detector failed" in res.abort_reason
    eng.detector_factory = _broken_factory
    res = eng.run(PROTOCOLS["sine"])
    if policy == "warn":
        assert res.status == "complete" and "no detector today" in res.results["detector_error"]
    else:
        assert res.status == "failed" and res.file is None


def test_running_dry_at_the_intended_end_is_not_an_underflow(tmp_path: Path) -> None:
    # A DAQ that streams appended waveforms flags the end of one as an underflow (the twin does);
    # the engine knows it stopped loading there on purpose.
    rig = make_fake_rig()
    rig.daq.underflow_at_end = True
    eng = _engine(rig, tmp_path, lead_s=0.01, block_samples=200)  # forces appends
    res = eng.run(Sine(frequency_hz=100, cycles=200, sample_rate_hz=20_000))  # 40 000 samples
    assert "append" in rig.daq.calls
    assert res.status == "complete", res.abort_reason
    assert not [e for e in read_run(res.file).events if e["kind"] == "gap"]


def _refusing_recorder(fail_on_call: int):  # type: ignore[no-untyped-def]
    """A recorder factory whose add_event raises on its fail_on_call-th call."""
    from app.recorder import RunRecorder

    def factory(path: Path, **kw: Any) -> Any:
        rec = RunRecorder(path, **kw)
        real, calls = rec.add_event, itertools.count(1)

        def add_event(*a: Any, **k: Any) -> None:
            if next(calls) == fail_on_call:
                raise RuntimeError("event table refused")
            real(*a, **k)
        rec.add_event = add_event  # type: ignore[method-assign]
        return rec
    return factory


def test_a_detected_separation_the_record_refuses_stops_the_run(tmp_path: Path) -> None:
    # on_separation = warn: the run would go on, but a record that silently lacks a detected
    # separation would say less than the run saw: the next block stops it as the recorder's
    # failure, at 0 V, the reason naming it, the record readable and aborted
    rig = make_fake_rig()
    res = _engine(rig, tmp_path, at_sample=2100, on_separation="warn",
                  recorder_factory=_refusing_recorder(1)).run(PROTOCOLS["square"])
    assert res.status == "aborted" and "event table refused" in res.abort_reason, res.abort_reason
    rec = read_run(res.file)
    assert rec.status == "aborted"
    assert rec.data["command_v"][-1] == pytest.approx(0.0, abs=1e-9)
    assert not [e for e in rec.events if e["kind"] == "separation"]


def test_an_event_refused_in_the_safe_stops_tail_is_a_fault_of_the_run(tmp_path: Path) -> None:
    # the separation aborts the run; the tail's own event (the state read back at 0 V) is
    # refused: no block follows to raise it, so the run's faults say so
    rig = make_fake_rig()
    res = _engine(rig, tmp_path, at_sample=2100, on_separation="abort",
                  recorder_factory=_refusing_recorder(2)).run(PROTOCOLS["square"])
    assert res.status == "aborted"
    assert any("event not recorded" in f and "event table refused" in f
               for f in res.results.get("faults", [])), res.results.get("faults")
    assert read_run(res.file).data["command_v"][-1] == pytest.approx(0.0, abs=1e-9)


def test_an_event_refused_in_the_last_block_leaves_no_complete_record(tmp_path: Path) -> None:
    # the event comes with the run's last block: no block follows to stop the run, so the run
    # ends aborted with the refusal as its reason and fault (a record lacking an event the run
    # saw is not a complete one), at 0 V
    rig = make_fake_rig()
    proto = PROTOCOLS["square"]
    n = proto.compile(proto.sample_rate_hz).n_samples
    res = _engine(rig, tmp_path, at_sample=n - 10, on_separation="warn",
                  recorder_factory=_refusing_recorder(1)).run(proto)
    assert res.status == "aborted" and "event not recorded" in res.abort_reason, res.abort_reason
    assert any("event table refused" in f for f in res.results.get("faults", []))
    assert read_run(res.file).status == "aborted"
    assert rig.daq.held_ao_v == 0.0
