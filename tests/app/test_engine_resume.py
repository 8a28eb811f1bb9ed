"""Pause and resume after the DAQ has played to the pause boundary, on both DAQ back ends.

A pause stops loading at a segment boundary; the DAQ plays up to it and ends its waveform there
(marked final: not an underflow). A resume that comes only after the DAQ has reached the
boundary restarts the DAQ there (load the next part, start at that sample index): the run must
continue and end "complete", every sample recorded exactly once.

- the simulated rig (embedded, fast pace, own random loopback ports);
- the myRIO service (TwinDaq -> DaqService -> FpgaDaq -> the software FPGA emulator, its clock
  paced by the test's consumer so the engine's lead is never outrun): FpgaDaq's start(i) after
  an earlier run used to play from the wrong place, and the run ended "failed".

Waiting is on state (the handle's progress and the DAQ's own status), never a blind sleep.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from engine_fakes import ScriptedDetector, make_fake_rig, simple_analyzer

from app.engine import LiveBlock, RunEngine
from app.protocols import Staircase
from app.recorder import read_run
from app.rig_session import RigSession, open_rig
from drivers.config import EndpointsConfig
from drivers.daq_twin import TwinDaq
from drivers.myrio.emulator import EmulatedFpga, emulated_nifpga, linear_stage_plant
from drivers.myrio.fpga import FpgaDaq, MyRioConfig
from drivers.myrio.service import DaqService

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def session() -> RigSession:
    s = open_rig(None, sim=True, pace="fast", sim_offset_mm=0.0, sim_preload_n=10.0, seed=1)
    yield s
    s.close()


def _wait_for(cond: Any, timeout_s: float = 20.0) -> bool:
    """Wait (bounded) for a condition another thread makes true; False on timeout."""
    ev = threading.Event()
    while not cond():
        if ev.wait(0.01) or timeout_s <= 0:
            return False
        timeout_s -= 0.01
    return True


@pytest.mark.parametrize("pauses", [1, 2])
def test_resume_after_the_daq_reached_the_pause_boundary_completes_the_run(
        session: RigSession, tmp_path: Path, pauses: int) -> None:
    proto = Staircase(dwell_s=0.05, sample_rate_hz=100_000.0)
    compiled = proto.compile()
    boundaries = {s.start_index for s in compiled.segments}
    # a short lead, so loading stops at a boundary well before the end of the waveform
    engine = RunEngine(session, tmp_path, lead_s=0.01, block_samples=1000)
    firsts: list[int] = []

    def on_block(b: LiveBlock) -> None:
        firsts.append(b.first_sample_index)
        if len(firsts) == 1:
            handle.pause()

    handle = engine.start(proto, subscribers=[on_block])
    held_at: list[int] = []
    try:
        for k in range(pauses):
            assert _wait_for(lambda: handle.progress().state == "paused" or handle.done), \
                f"pause {k + 1}: never paused"
            assert not handle.done, f"the run ended instead of pausing: {handle.wait(1)}"
            # the DAQ itself has played up to the boundary and stopped there
            st = session.daq.raw_status()
            assert not st["running"] and not st["underflow"], st
            held_at.append(firsts[-1])
            if k + 1 < pauses:
                # pause again before resuming: the next boundary after this one
                handle.resume()
                assert _wait_for(lambda: handle.progress().state == "running" or handle.done)
                handle.pause()
            else:
                handle.resume()
        res = handle.wait(60)
    finally:
        handle.resume()
        if not handle.done:
            handle.abort("test cleanup")
            handle.wait(30)
    assert res.status == "complete", res.abort_reason
    rec = read_run(res.file)
    idx = np.asarray(rec.data["sample_index"])
    assert idx.tolist() == list(range(compiled.n_samples)), "samples lost or duplicated"
    assert not [e for e in rec.events if e["kind"] == "gap"]
    assert all(ix < compiled.n_samples for ix in held_at)
    assert boundaries  # the staircase has segments to pause between


class _PacedFpga(EmulatedFpga):
    """The FPGA emulator whose clock plays at most `play_gate` scans per run (the test's
    consumer opens it block by block: a credit window, so the engine's loads stay ahead)."""

    def __init__(self) -> None:
        super().__init__(MyRioConfig(), linear_stage_plant())
        self.play_gate = 0

    def play(self, scans: int) -> None:
        super().play(max(0, min(scans, self.play_gate - self.run_played)))

    def write_register(self, name: str, value: Any) -> None:
        super().write_register(name, value)
        if name == self.config.reg_start and value:
            self.play_gate = WINDOW_SCANS  # a new run: its first window


BLOCK = 1000
WINDOW_SCANS = 8 * BLOCK  # < the engine's lead (24 blocks ahead)


def test_resume_after_the_boundary_on_the_myrio_service_completes_the_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The FPGA's clock is gated by hand here (one block per block consumed): the service's stall
    # report (no AI data for STALL_S while playing) is not what this tests, and on a loaded
    # machine a turn of the in-process service can come late (as in tests/drivers/
    # test_myrio_final.py, which also tests the report itself).
    import drivers.myrio.service as service_module

    monkeypatch.setattr(service_module, "STALL_S", 30.0)
    rig = make_fake_rig()
    # The lease follows the engine loop's progress; this test's service, FPGA emulator and
    # engine share one process and its GIL on a loaded 2-core machine, so it gets the 2 s
    # watchdog the other in-process rig tests use (the 0.3 s default is for the rig).
    rig.session.rig_config = rig.session.rig_config.model_validate(
        {**rig.session.rig_config.model_dump(),
         "watchdog": {"timeout_s": 2.0, "safe_state_max_s": 2.5}})
    fpga = _PacedFpga()
    fpga_daq = FpgaDaq(MyRioConfig(fifo_depth_scans=8192), rig.session.rig_config.daq,
                       hal=rig.session.rig_config.hal, nifpga_module=emulated_nifpga(fpga),
                       sleep=lambda s: None)
    service = DaqService(fpga_daq, rig.session.rig_config, random_ports=True)
    ports = service.bind()
    thread = threading.Thread(target=service.serve, daemon=True)
    thread.start()
    daq = TwinDaq(EndpointsConfig(daq_port=ports["daq"], daq_stream_port=ports["daq_stream"]),
                  rig.session.rig_config, timeout_s=5.0)
    daq.connect()
    rig.session.daq = daq
    try:
        # long enough that the part after the pause is more than the engine's lead
        proto = Staircase(dwell_s=0.2, sample_rate_hz=50_000.0)
        compiled = proto.compile()
        engine = RunEngine(rig.session, tmp_path, analysis_factory=simple_analyzer, lead_s=0.0,
                           block_samples=BLOCK,
                           detector_factory=lambda rate, ctx: ScriptedDetector(rate, None))
        seen: list[int] = []

        def on_block(b: LiveBlock) -> None:
            seen.append(b.first_sample_index)
            fpga.play_gate += BLOCK  # consumed one: the clock may play one more
            if len(seen) == 1:
                handle.pause()

        handle = engine.start(proto, subscribers=[on_block])
        try:
            assert _wait_for(lambda: handle.progress().state == "paused" or handle.done)
            assert not handle.done, (f"the run ended instead of pausing: {handle.wait(1)}; "
                                     f"withheld {daq.link.heartbeats_withheld}, misses "
                                     f"{daq.link.heartbeat_misses}")
            st = daq.raw_status()
            assert not st["running"] and not st["underflow"], st  # held at the boundary
            handle.resume()
            res = handle.wait(60)
        finally:
            handle.resume()
            if not handle.done:
                handle.abort("test cleanup")
                handle.wait(30)
    finally:
        daq.close()
        service.request_stop()
        thread.join(5.0)
        service.close()
    assert res.status == "complete", res.abort_reason
    rec = read_run(res.file)
    assert np.asarray(rec.data["sample_index"]).tolist() == list(range(compiled.n_samples))
    assert not [e for e in rec.events if e["kind"] == "gap"]
    # what the FPGA played is what the protocol commands, across the pause
    np.testing.assert_allclose(rec.data["command_v"], compiled.pzt_v, atol=20 * 5.0 / 4095)
