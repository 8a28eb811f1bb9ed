"""Shared helpers for the detector tests: a toy-plant run fed like the rig's DAQ."""

from __future__ import annotations

import numpy as np
import pytest

from app.detection import DetectorConfig, DetectorContext, SeparationEvent, make_detector
from app.detection.evaluate import Case, DaqView, waveform_v
from detection.toyplant import ToyParams, ToyPlant

FS_HZ = 100_000.0
#: the toy plant is not the calibrated model: its tests run without the held-contact reference
TOY_CONFIG = DetectorConfig(use_reference=False)


#: a well-damped toy stage: its contact response is clean, its separations unmistakable
TOY_ZETA = 0.1


def run_toy(case: Case, block_samples: int = 100, config: DetectorConfig = TOY_CONFIG,
            context: DetectorContext | None = None, zeta: float = TOY_ZETA
            ) -> tuple[list[SeparationEvent], np.ndarray, np.ndarray]:
    """Drive the toy plant with a case's waveform; return (all reports, contact, saturated)."""
    daq = DaqView()
    plant = ToyPlant(ToyParams(preload_n=case.preload_n, noise_um_rms=case.noise_um_rms,
                               slew_v_per_s=1e5, zeta_stage=zeta), FS_HZ, seed=case.seed)
    pzt_v = waveform_v(case, FS_HZ)
    ctx = context or DetectorContext(protocol_kind=case.waveform, drive_hz=case.drive_hz,
                                     amplitude_v=case.amplitude_v, bias_v=case.bias_v,
                                     amplifier_gain_v_per_v=20.0,
                                     sensor_range_um=(daq.sensor_range_low_um,
                                                      daq.sensor_range_high_um))
    det = make_detector(FS_HZ, ctx, config)
    reports: list[SeparationEvent] = []
    contact, sat = [], []
    for i in range(0, pzt_v.shape[0], block_samples):
        ao = daq.ao(pzt_v[i:i + block_samples])
        out = plant.advance(ao * daq.gain_v_per_v)
        contact.append(out["contact"])
        sat.append((out["sensor_um"] <= daq.sensor_range_low_um)
                   | (out["sensor_um"] >= daq.sensor_range_high_um))
        reports += det.feed(i, ao, daq.displacement_um(out["sensor_um"]),
                            daq.amplifier_v(out["amplifier_v"]))
    reports += det.finish()
    return reports, np.concatenate(contact), np.concatenate(sat)


@pytest.fixture
def sine_case() -> Case:
    """A 500 Hz, 15 V sine about 50 V on the toy plant (preload set by the test)."""
    return Case("sine", 500.0, 15.0, 50.0, 0.0, 0.0, 0.02, 40, 7, "test")
