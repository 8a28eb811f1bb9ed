"""SimRig on its own (no sockets): converters, ranges, block-size invariance, faults, ramps."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.config import RigConfig
from drivers.errors import DeviceError, LimitError
from drivers.interfaces import AcquisitionConfig
from sim_device.rig import SimRig, counter_gauss, linear_factory


def _play(rig: SimRig, wave: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rig.load_waveform(wave)
    rig.start()
    ai, idx = [], []
    while rig.playing:
        b = rig.advance_block()
        ai.append(b.ai_codes)
        idx.append(b.first_sample_index)
    return np.concatenate(ai), np.array(idx)


def _rig(block: int = 2000, **sim: object) -> SimRig:
    cfg = RigConfig.model_validate({"sim": {"block_samples": block, **sim}})
    return SimRig(cfg, linear_factory)


def test_samples_do_not_depend_on_block_size() -> None:
    wave = np.concatenate([np.linspace(0, 5, 3001), np.full(2000, 2.5)])
    a, ia = _play(_rig(2000), wave)
    b, ib = _play(_rig(77), wave)
    np.testing.assert_array_equal(a, b)
    assert ia[0] == 0 and np.all(np.diff(ib) == 77)


def test_sensor_path_is_the_sensor_law_then_a_12_bit_adc() -> None:
    rig = _rig()
    rig.write_ao_v("ao0", 2.5)  # 50 V at the PZT → LinearPlant: 2.1235 µm/V → 106.2 µm
    r = rig.ai_ranges[0]
    v = rig.read_ai_v("ai_sensor")
    x_um = rig.config.sensor.volts_to_um(v)
    assert abs(x_um - 2.1235 * 50.0) < 0.13  # within one AI LSB (4.883 mV · 25 µm/V)
    assert (v - r.low_v) / r.lsb_v == pytest.approx(round((v - r.low_v) / r.lsb_v))
    # amplifier monitor: 50 V · (1/30) on the 0–5 V MXP input
    assert rig.read_ai_v("ai_monitor") == pytest.approx(50.0 / 30.0, abs=5.0 / 4095)


def test_commands_outside_the_ranges_are_refused_not_clipped() -> None:
    rig = _rig()
    with pytest.raises(LimitError, match=r"Value of 5.1 V is not in range \[0, 5\] V"):
        rig.load_waveform(np.array([0.0, 5.1]))
    with pytest.raises(LimitError, match="not in range"):
        rig.write_ao_v("ao0", -0.1)
    with pytest.raises(LimitError, match="not finite"):
        rig.load_waveform(np.array([0.0, np.nan]))
    with pytest.raises(LimitError):
        rig.configure(AcquisitionConfig(300_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 1000))
    rig.configure(AcquisitionConfig(250_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 1000))
    assert rig.ao_v() == {"ao0": 0.0}


def test_state_machine() -> None:
    rig = _rig()
    with pytest.raises(DeviceError, match="no waveform"):
        rig.start()
    rig.load_waveform(np.full(5000, 1.0))
    rig.start()
    with pytest.raises(DeviceError, match="while a waveform plays"):
        rig.write_ao_v("ao0", 1.0)
    with pytest.raises(DeviceError, match="refused while it plays"):
        rig.load_waveform(np.full(10, 1.0))
    assert rig.load_waveform(np.full(10, 1.0), append=True) == 5010


def test_safe_stop_ramps_to_zero_over_ramp_s() -> None:
    rig = _rig()
    rig.write_ao_v("ao0", 5.0)
    rig.outbox.clear()
    marker, blocks = rig.safe_stop(0.05)
    assert marker is None
    ao = np.concatenate([b.ao_codes[:, 0] for b in blocks])
    assert ao.shape[0] == 5000 and np.all(np.diff(ao.astype(int)) <= 0) and ao[-1] == 0
    assert rig.ao_v()["ao0"] == 0.0


def test_unplugged_sensor_sits_at_the_rail_and_is_seen_as_over_range() -> None:
    rig = _rig()
    rig.inject_fault("sensor_unplugged")
    rig.write_ao_v("ao0", 1.0)
    v = rig.read_ai_v("ai_sensor")
    assert v == pytest.approx(rig.config.sensor.rail_high_v, abs=0.05)
    assert rig.config.sensor.over_range(np.array([v]), tolerance_v=0.05)[0]
    rig.inject_fault("clear")
    rig.write_ao_v("ao0", 1.0)
    assert rig.read_ai_v("ai_sensor") < 2.0


def test_counter_noise_is_keyed_by_index_only() -> None:
    idx = np.arange(10_000, dtype=np.uint64)
    a = counter_gauss(3, idx)
    np.testing.assert_array_equal(a[5000:], counter_gauss(3, idx[5000:]))
    assert abs(a.mean()) < 0.05 and abs(a.std() - 1.0) < 0.05
    assert not np.array_equal(a, counter_gauss(4, idx))


@pytest.mark.parametrize("real_model", [False, True])
def test_block_size_invariance_property(real_model: bool) -> None:
    """Any two block sizes give the same AI codes for the same waveform (hypothesis)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from sim_device.rig import model_plant_factory

    made = model_plant_factory(RigConfig()) if real_model else linear_factory

    @settings(max_examples=5 if real_model else 25, deadline=None)
    @given(st.integers(16, 4000), st.integers(16, 4000),
           st.lists(st.floats(0.0, 5.0), min_size=2, max_size=6), st.integers(0, 3))
    def prop(b1: int, b2: int, levels: list[float], seed: int) -> None:
        wave = np.repeat(np.array(levels), 1500)
        runs = []
        for b in (b1, b2):
            cfg = RigConfig.model_validate({"sim": {"block_samples": b, "seed": seed}})
            rig = SimRig(cfg, made)
            runs.append(_play(rig, wave)[0])
        np.testing.assert_array_equal(runs[0], runs[1])

    prop()


def test_a_streamed_waveform_that_runs_dry_reports_underflow() -> None:
    rig = _rig(1000)
    rig.load_waveform(np.full(2000, 1.0))
    rig.start()
    rig.load_waveform(np.full(1000, 1.0), append=True)  # streaming: appended while playing
    blocks = [rig.advance_block() for _ in range(3)]
    assert blocks[-1].end and blocks[-1].reason == "underflow" and rig.underflow
    rig.load_waveform(np.full(1000, 1.0))
    rig.start()
    assert not rig.underflow
    while rig.playing:
        last = rig.advance_block()
    assert last.reason == "complete"
