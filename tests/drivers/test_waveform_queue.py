"""FpgaDaq and the myRIO service keep a streamed waveform as a queue of chunks, in bounded memory.

The limit is a budget on samples loaded but not yet played (`daq.max_queued_samples`), not on the
waveform's length: played chunks are dropped, appends never copy what is queued. NO myRIO IS
HERE: FpgaDaq runs on drivers/myrio/emulator.py's software FPGA (loopback plant), the service
in a thread with the host's TwinDaq on loopback.

- CodeQueue: appends keep the arrays given, drops from the front, reads across chunks;
- 10 000 appended chunks while playing: the queue holds a handful, every sample plays in order;
- a load over the budget is refused naming the queued samples, the budget and what to do;
- start(i) at an index still queued resumes there; at an index dropped it is refused clearly;
- a stream of 10× the budget completes on the service over the emulator, `complete`.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from drivers.config import DaqConfig, EndpointsConfig, HalLimits, RigConfig
from drivers.daq_twin import TwinDaq
from drivers.errors import LimitError
from drivers.interfaces import AcquisitionConfig
from drivers.myrio.emulator import EmulatedFpga, emulated_nifpga, loopback_plant
from drivers.myrio.fpga import CodeQueue, FpgaDaq, MyRioConfig
from drivers.myrio.service import DaqService

pytestmark = pytest.mark.timeout(120)
AO_LSB_V = 5.0 / 4095
BUDGET = 2000  # a small queue budget (daq.max_queued_samples), far above each test's lead


def _codes_v(v: np.ndarray) -> np.ndarray:
    """Volts as the AO converter quantises them (MXP A, 0-5 V, 12 bit)."""
    return np.rint(v / AO_LSB_V) * AO_LSB_V


def _ramp(first: int, n: int) -> np.ndarray:
    """A sawtooth over 0-4 V keyed by waveform index, so every sample's place can be checked."""
    return (np.arange(first, first + n) % 4000) * 1e-3


# ------------------------------------------------------------------ CodeQueue
def test_code_queue_appends_without_copying_and_drops_from_the_front() -> None:
    q = CodeQueue(1)
    a, b, c = (np.full((100, 1), k, dtype=np.uint16) for k in (1, 2, 3))
    q.replace(a)
    q.append(b)
    q.append(c)
    assert q.chunks[0] is a and q.chunks[1] is b and q.chunks[2] is c  # the arrays given
    assert (q.head, q.end, q.samples, q.n_chunks) == (0, 300, 300, 3)
    np.testing.assert_array_equal(q.take(90, 210)[:, 0], [1] * 10 + [2] * 100 + [3] * 10)
    assert np.shares_memory(q.take(110, 150), b)  # within one chunk: a view, no copy
    assert q.drop_before(199) == 100  # chunk a ends at 100 <= 199; b (to 200) is still needed
    assert (q.head, q.n_chunks) == (100, 2)
    assert q.row(99) is not None and int(q.row(99)[0]) == 1  # the last scan dropped is kept
    assert q.row(98) is None
    with pytest.raises(IndexError):
        q.take(50, 60)
    assert q.drop_before(300) == 100 and q.n_chunks == 1  # the last chunk stays ...
    assert q.drop_before(300, keep_last=False) == 100 and q.n_chunks == 0  # ... unless asked
    assert (q.head, q.end, q.samples) == (300, 300, 0)


# ------------------------------------------------------------------ FpgaDaq
@pytest.fixture
def daq() -> Iterator[FpgaDaq]:
    fpga = EmulatedFpga(MyRioConfig(), loopback_plant(1234))
    d = FpgaDaq(MyRioConfig(fifo_depth_scans=1024), DaqConfig(max_queued_samples=BUDGET),
                hal=HalLimits(), nifpga_module=emulated_nifpga(fpga), sleep=lambda s: None)
    d.connect()
    d.configure(AcquisitionConfig(sample_rate_hz=100_000.0, ai_channels=("ai_sensor",
                                  "ai_monitor"), ao_channels=("ao0",), block_samples=500))
    yield d
    d.close()


def test_ten_thousand_appended_chunks_play_in_a_bounded_queue(daq: FpgaDaq) -> None:
    chunk, lead, n_chunks = 20, 1500, 10_000
    total = chunk * n_chunks  # 200 000 samples: 100 × the queue budget
    daq.load_waveform(_ramp(0, chunk))
    for first in range(chunk, lead, chunk):
        daq.load_waveform(_ramp(first, chunk), append=True)
    loaded = lead
    daq.start()
    played: list[np.ndarray] = []
    firsts: list[int] = []
    most_samples = most_chunks = 0
    while (b := daq.read_block(timeout_s=1.0)) is not None:
        firsts.append(b.first_sample_index)
        assert b.ao_v is not None and not b.underflow and b.lost_samples == 0
        played.append(b.ao_v[:, 0])
        acquired = b.first_sample_index + b.n_samples
        while loaded < total and loaded - acquired < lead:
            daq.load_waveform(_ramp(loaded, chunk), append=True)
            loaded += chunk
            q = daq.queue_state()
            most_samples, most_chunks = max(most_samples, q["samples"]), max(most_chunks,
                                                                              q["chunks"])
            assert q["end_sample_index"] == loaded
            assert q["samples"] <= BUDGET
    assert loaded == total
    assert firsts == list(range(0, total, 500))
    np.testing.assert_allclose(np.concatenate(played), _codes_v(_ramp(0, total)), atol=1e-9)
    # the queue held the lead and the chunk playing, never the run: played chunks were dropped
    assert most_samples <= lead + 500 + chunk, most_samples
    assert most_chunks <= (lead + 500) // chunk + 2, most_chunks
    q = daq.queue_state()
    assert q["chunks"] == 1 and q["first_sample_index"] == total - chunk  # only the last is kept
    st = daq.status()
    assert not st.running and st.samples_played == total and not st.underflow
    assert st.ao_v["ao0"] == pytest.approx(_ramp(total - 1, 1)[0], abs=AO_LSB_V)


def test_a_load_over_the_queue_budget_is_refused_with_the_reason(daq: FpgaDaq) -> None:
    with pytest.raises(LimitError, match=r"0 samples queued \(loaded, not yet played\) \+ 2001 "
                       r"in this load exceed the queue budget of 2000 samples "
                       r"\(daq.max_queued_samples\): stream a long waveform a lead ahead"):
        daq.load_waveform(np.full(BUDGET + 1, 1.0))
    daq.load_waveform(np.full(1500, 1.0))
    with pytest.raises(LimitError, match=r"1500 samples queued .* \+ 600 in this load exceed "
                       r"the queue budget of 2000 samples"):
        daq.load_waveform(np.full(600, 1.0), append=True)
    assert daq.queue_state()["samples"] == 1500  # refused: nothing loaded
    daq.load_waveform(np.full(500, 1.0), append=True)  # exactly the budget: taken
    # once played, those samples no longer count: the same append fits
    daq.start()
    while daq.read_block(timeout_s=1.0) is not None:
        pass
    daq.load_waveform(np.full(1500, 1.0), append=True)
    assert daq.queue_state()["samples"] <= BUDGET


def test_resume_at_a_queued_index_and_refusal_at_a_dropped_one(daq: FpgaDaq) -> None:
    daq.load_waveform(_ramp(0, 1000))
    daq.load_waveform(_ramp(1000, 1000), append=True)
    daq.start()
    for _ in range(3):  # 1500 scans read: the first chunk [0, 1000) is played and dropped
        assert daq.read_block(timeout_s=1.0) is not None
    daq.stop()
    assert daq.queue_state()["first_sample_index"] == 1000
    assert daq.status().ao_v["ao0"] == pytest.approx(_codes_v(_ramp(1499, 1))[0], abs=1e-9)
    with pytest.raises(LimitError, match=r"start_sample_index 400 was played and dropped from "
                       r"the waveform queue, which holds samples 1000..1999 .* load the "
                       r"waveform again"):
        daq.start(400)
    daq.start(1200)  # still queued: a resume plays on from there
    blocks = []
    while (b := daq.read_block(timeout_s=1.0)) is not None:
        blocks.append(b)
    assert [b.first_sample_index for b in blocks] == [1200, 1700]
    ao = np.concatenate([b.ao_v[:, 0] for b in blocks if b.ao_v is not None])
    np.testing.assert_allclose(ao, _codes_v(_ramp(1200, 800)), atol=1e-9)
    with pytest.raises(LimitError, match="is not in range"):
        daq.start(2000)  # past the end: never loaded


def test_a_new_load_replaces_the_queue(daq: FpgaDaq) -> None:
    daq.load_waveform(_ramp(0, 1000))
    daq.load_waveform(_ramp(1000, 500), append=True)
    daq.load_waveform(np.full(300, 2.0))
    assert daq.queue_state() == {"first_sample_index": 0, "end_sample_index": 300,
                                 "samples": 300, "chunks": 1, "budget_samples": BUDGET}


# ------------------------------------------------------------------ the service
class PacedFpga(EmulatedFpga):
    """The emulator whose clock plays no further than `play_gate` scans in a run (the test
    opens it as it loads, to one scan short of what is loaded until the last chunk), so the
    service's thread, reading as fast as it can, never runs the clock to ScanCount before
    the next append."""

    def __init__(self) -> None:
        super().__init__(MyRioConfig(), loopback_plant(1234))
        self.play_gate = 0

    def play(self, scans: int) -> None:
        super().play(max(0, min(scans, self.play_gate - self.run_played)))


class Served:
    def __init__(self, budget: int) -> None:
        self.config = RigConfig.model_validate({"daq": {"max_queued_samples": budget}})
        self.fpga = PacedFpga()
        self.daq = FpgaDaq(MyRioConfig(fifo_depth_scans=8192), self.config.daq,
                           hal=self.config.hal, nifpga_module=emulated_nifpga(self.fpga),
                           sleep=lambda s: None)
        self.service = DaqService(self.daq, self.config, random_ports=True)
        ports = self.service.bind()
        self.thread = threading.Thread(target=self.service.serve, daemon=True)
        self.thread.start()
        self.client = TwinDaq(EndpointsConfig(daq_port=ports["daq"],
                                              daq_stream_port=ports["daq_stream"]),
                              self.config, timeout_s=5.0)
        self.client.connect()

    def stop(self) -> None:
        try:
            self.client.close()
        finally:
            self.service.request_stop()
            self.thread.join(5.0)
            assert not self.thread.is_alive(), "the service did not stop within 5 s"
            self.service.close()


@pytest.fixture
def served(monkeypatch: pytest.MonkeyPatch) -> Iterator[Served]:
    from drivers.myrio import service as service_module

    # the gate holds the clock by design between loads; the stall report is not tested here
    monkeypatch.setattr(service_module, "STALL_S", 30.0)
    s = Served(budget=20_000)
    yield s
    s.stop()


def test_a_stream_of_ten_times_the_budget_completes_on_the_service(served: Served) -> None:
    c, fpga = served.client, served.fpga
    budget, chunk, lead, total = 20_000, 5_000, 8_000, 200_000
    c.load_waveform(_ramp(0, lead))
    loaded = lead
    fpga.play_gate = loaded - 1
    c.start()
    blocks: list[Any] = []
    most_queued = 0
    while (b := c.read_block(timeout_s=5.0)) is not None:
        blocks.append(b)
        acquired = b.first_sample_index + b.n_samples
        if loaded < total and loaded - acquired < lead:
            k = min(chunk, total - loaded)
            c.load_waveform(_ramp(loaded, k), append=True, final=loaded + k >= total)
            loaded += k
            # the chunk is in ScanCount: the clock may play it (all of it once it is the last)
            fpga.play_gate = loaded if loaded >= total else loaded - 1
            q = c.raw_status()["queue"]
            most_queued = max(most_queued, q["samples"])
            assert q["samples"] <= budget and q["end_sample_index"] == loaded, q
    data = [b for b in blocks if b.n_samples]
    assert sum(b.n_samples for b in data) == total and c.lost_samples == 0
    assert c.end_reason == "complete", c.end_reason
    played = np.concatenate([b.ao_v[:, 0] for b in data if b.ao_v is not None])
    np.testing.assert_allclose(played, _codes_v(_ramp(0, total)), atol=1e-9)
    # the lead and the chunk playing (counted whole), never the run
    assert most_queued <= lead + 2 * chunk, most_queued
    st = c.raw_status()
    assert not st["underflow"] and st["queue"]["chunks"] == 1, st


def test_the_service_refuses_a_load_over_the_budget_with_the_reason(served: Served) -> None:
    with pytest.raises(LimitError, match=r"0 samples queued \(loaded, not yet played\) \+ 20001 "
                       r"in this load exceed the queue budget of 20000 samples"):
        served.client.load_waveform(np.full(20_001, 1.0))


def test_the_service_states_its_memory_budget(served: Served) -> None:
    line = served.service.memory_line()
    # 20 000 scans × 1 AO channel × 2 B + chunk bookkeeping; 8192 scans × 3 channels × 2 B DMA
    assert "daq.max_queued_samples = 20000 scans" in line and "DMA buffers 0.0" in line, line
    parts = served.daq.memory_budget_bytes(stream_blocks=64)
    assert parts["queue"] == 20_000 * 2 + 65_536 * 150
    assert parts["dma"] == 8192 * 3 * 2 and parts["stream"] == 64 * 2000 * 3 * 2
