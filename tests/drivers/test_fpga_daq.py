"""FpgaDaq against a fake nifpga Session. NO myRIO IS HERE: these tests check the driver's use of
the nifpga API (exactly the calls it makes: Session(bitfile=, resource=), registers[..].read/write,
fifos[..].configure/start/stop/read/write, close) and the FPGA interface documented in
docs/myrio-fpga.md, against a fake FPGA that plays AO scans into AI scans (AI sensor = AO code
looped back, AI monitor = a constant code). They cannot show that a real bitfile behaves so.
"""

from __future__ import annotations

import sys
from collections import deque
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import pytest

from drivers.config import DaqConfig, HalLimits
from drivers.errors import DeviceError, LimitError, NotConnected, StreamError
from drivers.interfaces import AcquisitionConfig, Daq
from drivers.myrio.fpga import FpgaDaq, MyRioConfig, sample_ticks

MONITOR_CODE = 1234


class FakeFifoTimeoutError(RuntimeError):
    """Stands for nifpga.FifoTimeoutError (status -50400)."""


class ReadValues(NamedTuple):
    data: list[int]
    elements_remaining: int


class FakeRegister:
    def __init__(self, fpga: FakeFpga, name: str) -> None:
        self.fpga, self.name = fpga, name

    def read(self) -> Any:
        return self.fpga.regs[self.name]

    def write(self, value: Any) -> None:
        self.fpga.writes.append((self.name, value))
        self.fpga.regs[self.name] = value
        if self.name == "Start" and value:
            # flags clear at Start; ScansPlayed and AiLostScans are free-running counters
            self.fpga.regs.update(Running=True, AoUnderflow=False, AiOverflow=False)
            self.fpga.run_played = 0
        if self.name == "Stop" and value:
            self.fpga.regs["Running"] = False


class FakeFifo:
    def __init__(self, fpga: FakeFpga, name: str, n_channels: int) -> None:
        self.fpga, self.name, self.n = fpga, name, n_channels
        self.depth = 0
        self.buf: deque[int] = deque()
        self.started = False
        self.write_sizes: list[int] = []

    def configure(self, requested_depth: int) -> int:
        self.depth = requested_depth
        return requested_depth

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        self.started = False

    def write(self, data: list[int], timeout_ms: int = 0) -> int:
        if len(self.buf) + len(data) > self.depth:
            raise FakeFifoTimeoutError("no room in the host-to-target FIFO")
        self.buf.extend(int(x) for x in data)
        self.write_sizes.append(len(data))
        return self.depth - len(self.buf)

    def read(self, number_of_elements: int, timeout_ms: int = 0) -> ReadValues:
        self.fpga.play(number_of_elements // self.n)
        if self.fpga.stall or len(self.buf) < number_of_elements:
            raise FakeFifoTimeoutError("elements did not arrive")
        data = [self.buf.popleft() for _ in range(number_of_elements)]
        return ReadValues(data, len(self.buf))


class FakeFpga:
    """The FPGA behind the fake session: plays AO scans, writes AI scans, keeps the flags."""

    def __init__(self, n_ai: int, n_ao: int, missing: tuple[str, ...] = ()) -> None:
        cfg = MyRioConfig()
        self.regs: dict[str, Any] = {r: 0 for r in cfg.register_names() if r not in missing}
        self.regs.update(Running=False, AoUnderflow=False, AiOverflow=False, C_AI0=2048,
                         A_AI0=MONITOR_CODE)
        self.writes: list[tuple[str, Any]] = []
        self.fifos = {"AO_FIFO": FakeFifo(self, "AO_FIFO", n_ao),
                      "AI_FIFO": FakeFifo(self, "AI_FIFO", n_ai)}
        self.n_ai, self.n_ao = n_ai, n_ao
        self.stall = False
        self.lose_next = 0
        self.last_ao = [0] * n_ao
        self.run_played = 0

    def play(self, scans: int) -> None:
        """Advance the sample clock by up to `scans`, within ScanCount."""
        if not self.regs["Running"]:
            return
        for _ in range(scans):
            if self.run_played >= self.regs["ScanCount"]:
                self.regs["Running"] = False
                return
            ao = self.fifos["AO_FIFO"]
            if len(ao.buf) >= self.n_ao:
                self.last_ao = [ao.buf.popleft() for _ in range(self.n_ao)]
            else:
                self.regs["AoUnderflow"] = True  # hold the last value
            self.regs["ScansPlayed"] += 1
            self.run_played += 1
            if self.lose_next:
                self.lose_next -= 1
                self.regs["AiLostScans"] += 1
                self.regs["AiOverflow"] = True
                continue
            self.fifos["AI_FIFO"].buf.extend([self.last_ao[0], MONITOR_CODE][: self.n_ai])


class FakeSession:
    opened: list[FakeSession] = []

    def __init__(self, bitfile: str, resource: str, fpga: FakeFpga) -> None:
        self.bitfile, self.resource = bitfile, resource
        self.registers = {n: FakeRegister(fpga, n) for n in fpga.regs}
        self.fifos = fpga.fifos
        self.closed = False

    def close(self) -> None:
        self.closed = True


class FakeNifpga:
    """The module stand-in: Session(bitfile=..., resource=...) and FifoTimeoutError."""

    FifoTimeoutError = FakeFifoTimeoutError

    def __init__(self, fpga: FakeFpga) -> None:
        self.fpga = fpga
        self.sessions: list[FakeSession] = []

    def Session(self, bitfile: str, resource: str) -> FakeSession:
        s = FakeSession(bitfile, resource, self.fpga)
        self.sessions.append(s)
        return s


class Sleeps:
    def __init__(self) -> None:
        self.calls: list[float] = []

    def __call__(self, s: float) -> None:
        self.calls.append(s)


@pytest.fixture
def rig() -> Iterator[tuple[FpgaDaq, FakeNifpga, Sleeps]]:
    fpga = FakeFpga(n_ai=2, n_ao=1)
    mod = FakeNifpga(fpga)
    sleeps = Sleeps()
    daq = FpgaDaq(MyRioConfig(fifo_depth_scans=1024), DaqConfig(), hal=HalLimits(),
                  nifpga_module=mod, sleep=sleeps)
    daq.connect()
    daq.configure(AcquisitionConfig(sample_rate_hz=100_000.0, ai_channels=("ai_sensor",
                                    "ai_monitor"), ao_channels=("ao0",), block_samples=500))
    yield daq, mod, sleeps
    daq.close()


def test_session_opened_once_with_the_configured_bitfile_and_resource(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    daq.connect()  # idempotent: never a second session (nifpga-python issue 35)
    assert len(mod.sessions) == 1
    s = mod.sessions[0]
    assert (s.bitfile, s.resource) == ("stagelab_myrio.lvbitx", "rio://172.22.11.2/RIO0")
    assert isinstance(daq, Daq)
    assert ("SampleTicks", 400) in mod.fpga.writes  # 40 MHz / 100 kHz


def test_missing_register_is_a_bitfile_mismatch_and_the_session_is_closed() -> None:
    mod = FakeNifpga(FakeFpga(2, 1, missing=("AiLostScans",)))
    daq = FpgaDaq(MyRioConfig(), DaqConfig(), nifpga_module=mod)
    with pytest.raises(DeviceError, match="lacks \\['AiLostScans'\\]") as e:
        daq.connect()
    assert e.value.code == "bitfile_mismatch" and mod.sessions[0].closed


def test_missing_nifpga_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "nifpga", None)  # import nifpga -> ImportError
    daq = FpgaDaq(MyRioConfig(), DaqConfig())
    with pytest.raises(DeviceError, match=r"stagelab\[hw\]") as e:
        daq.connect()
    assert e.value.code == "missing_driver"


def test_requests_before_connect_are_refused() -> None:
    daq = FpgaDaq(MyRioConfig(), DaqConfig(), nifpga_module=FakeNifpga(FakeFpga(2, 1)))
    with pytest.raises(NotConnected):
        daq.read_ai_v("ai_sensor")


@pytest.mark.parametrize("rate_hz,ticks", [(100_000.0, 400), (250_000.0, 160), (40_000.0, 1000)])
def test_sample_ticks(rate_hz: float, ticks: int) -> None:
    assert sample_ticks(rate_hz) == ticks


def test_configure_refuses_what_the_myrio_cannot_do(rig) -> None:  # type: ignore[no-untyped-def]
    daq, _, _ = rig
    with pytest.raises(LimitError, match="nearest exact rates 29985 and 30007.5 Hz"):
        daq.configure(AcquisitionConfig(sample_rate_hz=30_000.0, block_samples=500))  # 40 MHz / 1333.3
    with pytest.raises(LimitError, match="AI aggregate rate of 800000 S/s is not in range"):
        daq.configure(AcquisitionConfig(sample_rate_hz=400_000.0, block_samples=500))
    with pytest.raises(LimitError, match="FIFO layout"):
        daq.configure(AcquisitionConfig(sample_rate_hz=100_000.0, ai_channels=("ai_sensor",), block_samples=500))
    daq.configure(AcquisitionConfig(sample_rate_hz=250_000.0, block_samples=500))  # 2 x 250 k = 500 kS/s: allowed


def _play(daq: FpgaDaq, ao_v: np.ndarray, start: int = 0) -> list[Any]:
    daq.load_waveform(ao_v)
    daq.start(start)
    blocks = []
    while (b := daq.read_block(timeout_s=0.1)) is not None:
        blocks.append(b)
        assert len(blocks) < 1000
    return blocks


def test_waveform_round_trip_streams_through_a_small_fifo(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    ao_v = np.linspace(0.0, 5.0, 5000)  # MXP A AO0: 0-5 V, 12 bit
    blocks = _play(daq, ao_v)
    assert [b.seq for b in blocks] == list(range(10))
    assert [b.first_sample_index for b in blocks] == list(range(0, 5000, 500))
    assert all(b.lost_samples == 0 and not b.overflow and not b.underflow for b in blocks)
    sensor = np.concatenate([b.channel("ai_sensor") for b in blocks])
    monitor = np.concatenate([b.channel("ai_monitor") for b in blocks])
    # loopback: AI code = AO code; AO code = round(V / (5/4095)); AI on MSP C: -10 + code·20/4095
    codes = np.rint(ao_v / (5.0 / 4095)).astype(int)
    np.testing.assert_allclose(sensor, -10.0 + codes * 20.0 / 4095, atol=1e-12)
    np.testing.assert_allclose(monitor, MONITOR_CODE * 5.0 / 4095)
    assert len(mod.fpga.fifos["AO_FIFO"].write_sizes) > 1  # the waveform outgrew one FIFO fill
    assert ("ScanCount", 5000) in mod.fpga.writes and ("Start", True) in mod.fpga.writes
    assert daq.read_block() is None


def test_two_runs_in_a_row_on_one_session(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    for n in (1800, 2600):
        blocks = _play(daq, np.full(n, 2.0))
        assert sum(b.n_samples for b in blocks) == n
        assert not any(b.underflow or b.overflow for b in blocks)
        assert daq.status().samples_played == n
    assert len(mod.sessions) == 1


def test_start_from_a_sample_index(rig) -> None:  # type: ignore[no-untyped-def]
    daq, _, _ = rig
    blocks = _play(daq, np.linspace(0.0, 5.0, 2000), start=600)
    assert blocks[0].first_sample_index == 600
    assert sum(b.n_samples for b in blocks) == 1400


def test_lost_scans_are_reported_never_silent(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    daq.load_waveform(np.full(3000, 1.0))
    daq.start()
    first = daq.read_block()
    assert first is not None and first.lost_samples == 0
    mod.fpga.lose_next = 37
    blocks = [first]
    while (b := daq.read_block(timeout_s=0.1)) is not None:
        blocks.append(b)
    lossy = [b for b in blocks if b.lost_samples]
    assert lossy and lossy[0].overflow and sum(b.lost_samples for b in blocks) == 37
    idx = [(b.first_sample_index, b.n_samples, b.lost_samples) for b in blocks]
    for (i0, n0, _), (i1, _, lost1) in zip(idx, idx[1:], strict=False):
        assert i1 == i0 + n0 + lost1  # the index jumps by exactly the loss
    assert sum(b.n_samples for b in blocks) + 37 == 3000


def test_underflow_flag_is_reported(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    daq.load_waveform(np.full(1500, 1.0))
    daq.start()
    mod.fpga.fifos["AO_FIFO"].buf.clear()  # the host fell behind: the FPGA finds the FIFO empty
    block = daq.read_block()
    assert block is not None and block.underflow
    assert daq.status().underflow


def test_a_stall_is_a_stream_error(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    daq.load_waveform(np.full(1500, 1.0))
    daq.start()
    mod.fpga.stall = True
    with pytest.raises(StreamError, match="stalled"):
        daq.read_block(timeout_s=0.01)


def test_waveform_limits_are_refused_not_clipped(rig) -> None:  # type: ignore[no-untyped-def]
    daq, _, _ = rig
    with pytest.raises(LimitError, match="AO ao0 voltage of 5.5 V is not in range \\[0, 5\\] V"):
        daq.load_waveform(np.array([0.0, 5.5]))
    capped = FpgaDaq(MyRioConfig(), DaqConfig(), hal=HalLimits(pzt_max_v=80.0),
                     nifpga_module=FakeNifpga(FakeFpga(2, 1)))
    with pytest.raises(LimitError, match="PZT voltage of 90 V .AO × 20. is not in range"):
        capped.load_waveform(np.array([0.0, 4.5]))  # 4.5 V × 20 V/V = 90 V > 80 V
    with pytest.raises(LimitError, match="PZT slew"):  # 0 → 100 V in one sample: 1e7 V/s
        FpgaDaq(MyRioConfig(), DaqConfig(), hal=HalLimits(max_slew_v_per_s=1e6),
                nifpga_module=FakeNifpga(FakeFpga(2, 1))).load_waveform(np.array([0.0, 5.0]))
    with pytest.raises(LimitError, match="non-finite"):
        daq.load_waveform(np.array([0.0, np.nan]))


def test_single_point_io(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    daq.write_ao_v("ao0", 2.5)
    assert ("A_AO0", round(2.5 / (5.0 / 4095))) in mod.fpga.writes
    assert daq.read_ai_v("ai_monitor") == pytest.approx(MONITOR_CODE * 5.0 / 4095)
    assert daq.read_ai_v("ai_sensor") == pytest.approx(-10.0 + 2048 * 20.0 / 4095)
    with pytest.raises(LimitError, match="AO voltage of 6 V is not in range \\[0, 5\\] V"):
        daq.write_ao_v("ao0", 6.0)
    with pytest.raises(LimitError):
        daq.write_ao_v("ao7", 1.0)


def test_safe_stop_ramps_to_zero_within_the_time(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, sleeps = rig
    daq.write_ao_v("ao0", 4.0)
    mod.fpga.writes.clear()
    daq.safe_stop(ramp_s=0.05)
    ramp = [v for name, v in mod.fpga.writes if name == "A_AO0"]
    assert ("Stop", True) in mod.fpga.writes
    assert len(ramp) == 20 and ramp[-1] == 0
    assert all(a >= b for a, b in zip(ramp, ramp[1:], strict=False))
    assert sum(sleeps.calls) == pytest.approx(0.05 * 19 / 20) and len(sleeps.calls) == 19
    assert daq.status().ao_v["ao0"] == 0.0


def test_close_closes_the_session(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    daq.load_waveform(np.full(1500, 1.0))
    daq.start()
    daq.close()
    assert mod.sessions[0].closed and ("Stop", True) in mod.fpga.writes
    with pytest.raises(NotConnected):
        daq.status()


def test_config_refuses_inconsistent_names() -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="ai_registers lacks a register"):
        MyRioConfig(ai_order=["ai_sensor", "ai_other"])
    with pytest.raises(ValueError, match="not one of the DAQ's"):
        FpgaDaq(MyRioConfig(ai_order=["ai_x"], ai_registers={"ai_x": "X"}), DaqConfig())
