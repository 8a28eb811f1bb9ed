"""Hardware-in-loop: the simulated rig in its own process, this process a client. A 0→100 V
staircase uploaded as a waveform comes back, sample for sample, equal to the model run here
in-process with the same seed and put through the same converters (bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.interfaces import AcquisitionConfig
from drivers.wire import codes_to_volts, volts_to_codes
from sim_device.model.params import load_model_params
from sim_device.model.timedomain import TimeDomainModel
from sim_device.rig import SETTLE_S, chain_from_config
from sim_device.server import start_embedded

RATE_HZ = 100_000.0
STEP_SAMPLES = 4_000  # 40 ms per step
STAIRCASE_AO_V = np.repeat(np.linspace(0.0, 5.0, 11), STEP_SAMPLES)  # AO 0→5 V = PZT 0→100 V


def _expected(cfg: RigConfig) -> np.ndarray:
    """The model in-process, through the same converters: AO DAC, sensor law + rails, AI ADC."""
    stage, chain = load_model_params(cfg.sim.stage_params or None)
    model = TimeDomainModel(stage, chain_from_config(chain, cfg), RATE_HZ, cfg.sim.offset_mm,
                            cfg.sim.preload_n, cfg.sim.seed)
    model.advance(np.zeros(int(round(SETTLE_S * RATE_HZ))))  # the rig's power-on settle at 0 V
    ao = cfg.daq.ao_range("ao0")
    amp_in_v = codes_to_volts(volts_to_codes(STAIRCASE_AO_V, ao), ao.low_v, ao.lsb_v)
    out = model.advance(amp_in_v)
    sens = cfg.sensor
    sensor_v = sens.saturate_v(np.asarray(sens.um_to_volts(out.sensor_um)))
    ai = cfg.daq.ai_range("ai_sensor")
    mon = cfg.daq.ai_range("ai_monitor")
    monitor_v = out.amplifier_v * cfg.amplifier.monitor_ratio
    return np.stack([codes_to_volts(volts_to_codes(sensor_v, ai), ai.low_v, ai.lsb_v),
                     codes_to_volts(volts_to_codes(monitor_v, mon), mon.low_v, mon.lsb_v)], axis=1)


@pytest.mark.parametrize("pace,block", [("fast", 2000), ("realtime", 1500)])
def test_staircase_samples_equal_the_models_bit_for_bit(pace: str, block: int) -> None:
    cfg = RigConfig.model_validate({"sim": {"seed": 7, "preload_n": 10.0}})
    expected = _expected(cfg)
    with start_embedded(cfg, pace) as rig:  # type: ignore[arg-type]
        with TwinDaq(rig.endpoints, cfg) as daq:
            daq.configure(AcquisitionConfig(RATE_HZ, ("ao0",), ("ai_sensor", "ai_monitor"), block))
            daq.load_waveform(STAIRCASE_AO_V)
            daq.start()
            blocks = []
            while (blk := daq.read_block(timeout_s=5.0)) is not None:
                blocks.append(blk)
        assert rig.stop(5.0) == 0  # SIGTERM → clean shutdown, exit code 0
    got = np.concatenate([b.data_v for b in blocks])
    assert [b.first_sample_index for b in blocks] == list(range(0, STAIRCASE_AO_V.size, block))
    assert sum(b.lost_samples for b in blocks) == 0
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
    # and it is the physics we expect: ~189 µm at 100 V, Δy = 0, 10 N (paper: 189.33 µm)
    top_um = cfg.sensor.volts_to_um(got[-STEP_SAMPLES // 2:, 0].mean())
    assert 170.0 < float(top_um) < 210.0
