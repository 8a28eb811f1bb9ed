"""The myRIO service honours `daq.load_waveform`'s `final` flag as the DAQ twin does.

Host TwinDaq -> ZeroMQ on loopback -> DaqService -> FpgaDaq -> the software FPGA emulator
(drivers/myrio/emulator.py), with two gates the test opens: the scans the FPGA's clock may play
and the AI scans its FIFO may hand over. So "appended while it plays" and "appended after the
clock stopped" are states the test sets up, not timings.

- a streamed waveform (appended while it plays) whose last chunk is marked final ends
  `complete`; without the mark it ends `underflow` (the end marker's flag, daq.status);
- a chunk that comes after the FPGA's clock has stopped is too late, marked or not: `underflow`,
  and FpgaDaq does not wait for scans that will never come (no stall);
- a later append clears the mark; a waveform loaded whole ends `complete`;
- a resume: start(i) after the run plays the waveform loaded from sample i on.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from drivers.config import EndpointsConfig, RigConfig
from drivers.daq_twin import TwinDaq
from drivers.errors import StreamError
from drivers.interfaces import AiBlock
from drivers.myrio import service as service_module
from drivers.myrio.emulator import EmulatedFpga, FifoTimeoutError, emulated_nifpga, loopback_plant
from drivers.myrio.fpga import FpgaDaq, MyRioConfig
from drivers.myrio.service import DaqService

pytestmark = pytest.mark.timeout(60)
BLOCK = 2000  # the service's default block (configs' sim.block_samples)
AO_LSB_V = 5.0 / 4095
OPEN = 10**12


class GatedFpga(EmulatedFpga):
    """The emulator; its clock plays at most `play_gate` scans per run and its AI FIFO hands
    over at most `read_gate` scans per run (the test opens them)."""

    def __init__(self) -> None:
        super().__init__(MyRioConfig(), loopback_plant(1234))
        self.play_gate = OPEN
        self.read_gate = OPEN
        self.delivered = 0
        ai = self.fifos[self.config.ai_fifo]
        plain_read = ai.read

        def gated_read(number_of_elements: int, timeout_ms: int = 0) -> Any:
            scans = number_of_elements // ai.n
            self.play(scans)
            if self.delivered + scans > self.read_gate:
                raise FifoTimeoutError("gated by the test")
            values = plain_read(number_of_elements, timeout_ms)
            self.delivered += scans
            return values

        ai.read = gated_read  # type: ignore[method-assign]

    def play(self, scans: int) -> None:
        super().play(max(0, min(scans, self.play_gate - self.run_played)))

    def write_register(self, name: str, value: Any) -> None:
        if name == self.config.reg_start and value:
            self.delivered = 0
        super().write_register(name, value)


class Gated:
    def __init__(self) -> None:
        self.config = RigConfig()
        self.fpga = GatedFpga()
        self.daq = FpgaDaq(MyRioConfig(fifo_depth_scans=8192), self.config.daq,
                           hal=self.config.hal, nifpga_module=emulated_nifpga(self.fpga),
                           sleep=lambda s: None)
        self.service = DaqService(self.daq, self.config, random_ports=True)
        ports = self.service.bind()
        self.endpoints = EndpointsConfig(daq_port=ports["daq"], daq_stream_port=ports["daq_stream"])
        self.thread = threading.Thread(target=self.service.serve, daemon=True)
        self.thread.start()
        self.client = TwinDaq(self.endpoints, self.config, timeout_s=2.0)
        self.client.connect()
        # connect() registers the stream's consumer with a credit on the stream socket, which
        # the service reads on a turn of its own: a block played before that turn has no
        # consumer and is dropped (realtime: the FPGA's clock waits for no one). The tests
        # start from a registered consumer, a state set up, not a timing.
        assert _wait_for(lambda: self.service.stream_identity is not None), \
            "the service did not register the stream's consumer within 5 s"

    def stop(self) -> None:
        try:
            self.client.close()
        finally:
            self.service.request_stop()
            self.thread.join(5.0)
            assert not self.thread.is_alive(), "the service did not stop within 5 s"
            self.service.close()


@pytest.fixture
def rig(monkeypatch: pytest.MonkeyPatch) -> Iterator[Gated]:
    # These tests gate the FPGA's clock and FIFO by hand; the service's stall report (no AI
    # data for STALL_S while playing) is not what they test, and on a loaded machine a turn of
    # the service thread can come late. test_a_fifo_that_delivers_nothing_is_reported_stalled
    # tests the report itself.
    monkeypatch.setattr(service_module, "STALL_S", 30.0)
    g = Gated()
    yield g
    g.stop()


def test_a_fifo_that_delivers_nothing_is_reported_stalled(rig: Gated,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(service_module, "STALL_S", 0.2)
    c = rig.client
    rig.fpga.read_gate = 0  # the FIFO never hands over a scan
    c.load_waveform(np.full(4000, 1.0))
    c.start()
    with pytest.raises(StreamError, match="no AI data from the FPGA for 0.2 s"):
        c.read_block(timeout_s=5.0)


def _rest(client: TwinDaq) -> list[AiBlock]:
    out = []
    while (b := client.read_block(timeout_s=2.0)) is not None:
        out.append(b)
    return out


def _wait_for(cond: Any, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.002)  # polling a state with a bound, not waiting "to give time"
    return False


def _codes_v(v: np.ndarray) -> np.ndarray:
    return np.rint(v / AO_LSB_V) * AO_LSB_V


def test_the_service_says_it_honours_final(rig: Gated) -> None:
    assert rig.client.load_marks_final  # from the service's hello


@pytest.mark.parametrize("final", [True, False], ids=["final", "unmarked"])
def test_a_streamed_waveform_ends_complete_if_marked_final_else_underflow(rig: Gated,
                                                                         final: bool) -> None:
    c = rig.client
    ramp = np.linspace(0.0, 2.0, 9000)
    rig.fpga.play_gate = BLOCK  # the clock waits after the first block until the appends are in
    c.load_waveform(ramp[:4000])
    c.start()
    blocks = [c.read_block(timeout_s=2.0)]
    c.load_waveform(ramp[4000:6000], append=True)  # appended while it plays: streamed
    c.load_waveform(ramp[6000:], append=True, final=final)
    rig.fpga.play_gate = OPEN
    blocks += _rest(c)
    st = c.raw_status()
    data = [b for b in blocks if b is not None and b.n_samples]
    assert sum(b.n_samples for b in data) == 9000 and c.lost_samples == 0
    played = np.concatenate([b.ao_v[:, 0] for b in data if b.ao_v is not None])
    np.testing.assert_allclose(played, _codes_v(ramp), atol=1e-9)
    if final:
        assert c.end_reason == "complete"
        assert not any(b.underflow for b in blocks if b is not None) and not st["underflow"], st
    else:
        assert c.end_reason == "underflow"
        last = blocks[-1]
        assert last is not None and last.n_samples == 0 and last.underflow
        assert last.first_sample_index == 9000  # where it ran dry
        assert not any(b.underflow for b in data)
        assert st["underflow"], st


def test_a_chunk_after_the_clock_stopped_is_too_late_even_marked_final(rig: Gated) -> None:
    c = rig.client
    rig.fpga.read_gate = BLOCK  # the FIFO holds back the rest: the client is behind the clock
    c.load_waveform(np.full(4000, 1.0))
    c.start()
    assert c.read_block(timeout_s=2.0) is not None
    # the clock plays the 4000 scans loaded and stops at ScanCount before the next chunk comes
    assert _wait_for(lambda: not rig.fpga.regs[rig.fpga.config.reg_running])
    c.load_waveform(np.full(2000, 1.0), append=True, final=True)
    rig.fpga.read_gate = OPEN
    rest = _rest(c)  # ends, no stall waiting for the late chunk's scans
    assert sum(b.n_samples for b in rest) == 2000
    assert c.end_reason == "underflow" and rest[-1].underflow
    st = c.raw_status()
    assert st["underflow"] and not st["running"], st
    # the late chunk stays loaded: a resume from 4000 plays it
    c.start(start_sample_index=4000)
    again = _rest(c)
    assert [b.first_sample_index for b in again] == [4000]
    assert sum(b.n_samples for b in again) == 2000 and c.end_reason == "complete"


def test_a_later_append_clears_the_final_mark(rig: Gated) -> None:
    c = rig.client
    rig.fpga.play_gate = BLOCK
    c.load_waveform(np.full(4000, 1.0))
    c.start()
    first = c.read_block(timeout_s=2.0)
    c.load_waveform(np.full(2000, 1.0), append=True, final=True)
    c.load_waveform(np.full(2000, 1.0), append=True)  # more after all: this is now the end
    rig.fpga.play_gate = OPEN
    rest = _rest(c)
    assert first is not None and first.n_samples + sum(b.n_samples for b in rest) == 8000
    assert c.end_reason == "underflow"


def test_a_waveform_loaded_whole_ends_complete_and_resumes_at_an_index(rig: Gated) -> None:
    c = rig.client
    ramp = np.linspace(0.0, 2.0, 5000)
    c.load_waveform(ramp)
    c.start()
    blocks = _rest(c)
    assert c.end_reason == "complete"  # never appended to: its end is the end
    assert sum(b.n_samples for b in blocks) == 5000 and not any(b.underflow for b in blocks)
    # start again from sample 3000 of the same waveform (a resume at a boundary)
    c.start(start_sample_index=3000)
    again = _rest(c)
    assert [b.first_sample_index for b in again] == [3000]
    np.testing.assert_allclose(again[0].ao_v[:, 0], _codes_v(ramp[3000:]), atol=1e-9)
