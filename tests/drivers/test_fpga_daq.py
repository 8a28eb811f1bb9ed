"""FpgaDaq against a fake nifpga Session. NO myRIO IS HERE: these tests check the driver's use of
the nifpga API (exactly the calls it makes: Session(bitfile=, resource=), registers[..].read/write,
fifos[..].configure/start/stop/read/write, close) and the FPGA interface documented in
docs/myrio-fpga.md, against drivers/myrio/emulator.py's software FPGA with a loopback plant
(AI sensor = AO code looped back, AI monitor = a constant code). They cannot show that a real
bitfile behaves so.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from drivers.config import DaqConfig, HalLimits
from drivers.errors import DeviceError, LimitError, NotConnected, StreamError
from drivers.interfaces import AcquisitionConfig, Daq
from drivers.myrio.emulator import EmulatedFpga, emulated_nifpga, loopback_plant
from drivers.myrio.fpga import FpgaDaq, MyRioConfig, sample_ticks

MONITOR_CODE = 1234  # the loopback plant's constant ai_monitor code


def make_fpga(n_ai: int = 2, n_ao: int = 1, missing: tuple[str, ...] = ()) -> EmulatedFpga:
    """The emulated FPGA with a loopback plant: AI sensor = AO code, AI monitor = a constant."""
    assert (n_ai, n_ao) == (2, 1), "the default MyRioConfig layout"
    return EmulatedFpga(MyRioConfig(), loopback_plant(MONITOR_CODE), missing=missing)


def make_nifpga(fpga: EmulatedFpga) -> Any:
    return emulated_nifpga(fpga)


class Sleeps:
    def __init__(self) -> None:
        self.calls: list[float] = []

    def __call__(self, s: float) -> None:
        self.calls.append(s)


@pytest.fixture
def rig() -> Iterator[tuple[FpgaDaq, Any, Sleeps]]:
    fpga = make_fpga(n_ai=2, n_ao=1)
    mod = make_nifpga(fpga)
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
    mod = make_nifpga(make_fpga(2, 1, missing=("AiLostScans",)))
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
    daq = FpgaDaq(MyRioConfig(), DaqConfig(), nifpga_module=make_nifpga(make_fpga(2, 1)))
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


def test_blocks_report_the_ao_played_and_stop_holds_the_last_scan(rig) -> None:  # type: ignore[no-untyped-def]
    daq, mod, _ = rig
    ao_v = np.linspace(0.5, 4.5, 3000)
    daq.load_waveform(ao_v)
    daq.start()
    first = daq.read_block()
    assert first is not None and first.ao_v is not None
    np.testing.assert_allclose(first.ao_v[:, 0], ao_v[:500], atol=5.0 / 4095 / 2 + 1e-12)
    daq.stop()  # after 500 scans: the DACs hold scan 499, not the waveform's end
    assert daq.status().ao_v["ao0"] == pytest.approx(ao_v[499], abs=5.0 / 4095)
    assert mod.fpga.held_ao[0] == round(ao_v[499] / (5.0 / 4095))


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
                     nifpga_module=make_nifpga(make_fpga(2, 1)))
    with pytest.raises(LimitError, match="PZT voltage of 90 V .AO × 20. is not in range"):
        capped.load_waveform(np.array([0.0, 4.5]))  # 4.5 V × 20 V/V = 90 V > 80 V
    with pytest.raises(LimitError, match="PZT slew"):  # 0 → 100 V in one sample: 1e7 V/s
        FpgaDaq(MyRioConfig(), DaqConfig(), hal=HalLimits(max_slew_v_per_s=1e6),
                nifpga_module=make_nifpga(make_fpga(2, 1))).load_waveform(np.array([0.0, 5.0]))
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
