"""Limits at two independent layers: the HAL (configs' [hal]) and the DAQ twin (its channel
ranges). Each refuses on its own — with the value and the range — and nothing is clipped: a
refused waveform is not loaded, a refused write leaves the output where it was."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.errors import DeviceError, LimitError, ProtocolError
from drivers.interfaces import AcquisitionConfig
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig

RATE_HZ = 10_000.0


@pytest.fixture
def rig_and_daq() -> Iterator[tuple[ThreadedRig, TwinDaq]]:
    # HAL: at most 90 V at the PZT (AO × gain 20 → 4.5 V); the AO channel itself allows 0–5 V
    cfg = RigConfig.model_validate({"sim": {"plant": "linear", "pace": "fast"},
                                    "hal": {"pzt_max_v": 90.0, "max_slew_v_per_s": 1e5}})
    r = ThreadedRig(cfg, "fast", plant_factory=linear_factory)
    assert r.endpoints is not None
    daq = TwinDaq(r.endpoints, cfg)
    daq.connect()
    daq.configure(AcquisitionConfig(RATE_HZ, ("ao0",), ("ai_sensor", "ai_monitor"), 500))
    try:
        yield r, daq
    finally:
        daq.close()
        r.stop()


def test_hal_refuses_beyond_its_voltage_limit_before_anything_is_sent(
        rig_and_daq: tuple[ThreadedRig, TwinDaq]) -> None:
    r, daq = rig_and_daq
    handled = r.server.requests_handled
    wave = np.linspace(0.0, 4.6, 2000)  # 92 V at the PZT: within the AO range, beyond the HAL
    with pytest.raises(LimitError) as exc:
        daq.load_waveform(wave)
    assert "92" in exc.value.message and "[0, 90]" in exc.value.message
    assert r.server.requests_handled == handled  # refused in the client: nothing went out
    with pytest.raises(LimitError):
        daq.write_ao_v("ao0", 4.6)
    assert r.server.requests_handled == handled


def test_hal_refuses_a_slew_beyond_its_limit(rig_and_daq: tuple[ThreadedRig, TwinDaq]) -> None:
    _, daq = rig_and_daq
    step = np.concatenate([np.zeros(10), np.full(10, 1.0)])  # 20 V in one sample = 2e5 V/s
    with pytest.raises(LimitError) as exc:
        daq.load_waveform(step)
    assert "slew" in exc.value.message and "1e+05" in exc.value.message


def test_twin_refuses_beyond_the_channel_range_when_the_hal_is_bypassed(
        rig_and_daq: tuple[ThreadedRig, TwinDaq]) -> None:
    """A client without the HAL (a raw request) meets the device's own limit."""
    r, daq = rig_and_daq
    with pytest.raises(LimitError) as exc:
        daq.link.request(wire.DaqLoadWaveform(id=0), [np.full((100, 1), 5.5)])
    assert "5.5" in exc.value.message and "[0, 5]" in exc.value.message
    with pytest.raises(LimitError) as exc2:
        daq.link.request(wire.DaqWriteAo(id=0, channel="ao0", voltage_v=-0.5))
    assert "-0.5" in exc2.value.message
    # NaN cannot travel as JSON (it goes out as null): refused as malformed, never played
    with pytest.raises((LimitError, ProtocolError)):
        daq.link.request(wire.DaqWriteAo(id=0, channel="ao0", voltage_v=float("nan")))
    # nothing was clipped into the device: no waveform loaded, output unchanged at 0 V
    with pytest.raises(DeviceError, match="no waveform loaded"):
        daq.link.request(wire.DaqStart(id=0))
    assert r.rig.ao_v()["ao0"] == 0.0


def test_a_valid_waveform_within_both_layers_plays(rig_and_daq: tuple[ThreadedRig, TwinDaq]) -> None:
    _, daq = rig_and_daq
    daq.load_waveform(np.linspace(0.0, 4.4, 4000))  # 88 V, 2.2e4 V/s: inside both
    daq.start()
    got = 0
    while (b := daq.read_block(timeout_s=5.0)) is not None:
        got += b.n_samples
    assert got == 4000
