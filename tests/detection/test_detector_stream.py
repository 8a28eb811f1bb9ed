"""The streaming detector's contract and its online-ARX evidence, on synthetic streams.

A linear second-order "contact" response is what the ARX contact model can represent exactly:
on it the detector must stay silent for thousands of cycles, and must flag a separation injected
into it (the stage left behind while the drive retracts) within a millisecond.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import bilinear, lfilter

from app.detection import DetectorConfig, DetectorContext, make_detector

FS_HZ = 100_000.0
LSB_UM = 25.0 * 20.0 / 4095  # sensor 25 µm/V into a ±10 V 12-bit AI
ARX_ONLY = DetectorConfig(use_reference=False)


def linear_stream(seconds: float, seed: int = 0, drive_hz: float = 300.0, amp_v: float = 20.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(amplifier V, displacement µm): y'' + 2ζω y' + ω² y = ω²·g·V, ζ = 0.05, 214 Hz, 2 µm/V."""
    n = int(seconds * FS_HZ)
    t = np.arange(n) / FS_HZ
    env = np.clip((t - 0.005) * drive_hz / 3.0, 0.0, 1.0)
    v = 50.0 - amp_v * env * np.cos(2 * np.pi * drive_hz * t)
    w = 2 * np.pi * 214.0
    b, a = bilinear([w * w * 2.0], [1.0, 2 * 0.05 * w, w * w], fs=FS_HZ)
    y = lfilter(b, a, v - 50.0, zi=np.zeros(2))[0] + 100.0
    y = y + np.random.default_rng(seed).normal(0.0, 0.02, n)
    return v, np.round(y / LSB_UM) * LSB_UM


def inject_separation(v: np.ndarray, y: np.ndarray, t0_s: float, length_s: float) -> np.ndarray:
    """The stage stays where it was (left behind) while the drive goes on, then rejoins."""
    y = y.copy()
    i0, n = int(t0_s * FS_HZ), int(length_s * FS_HZ)
    y[i0:i0 + n] = y[i0]
    return y


def feed(y: np.ndarray, v: np.ndarray, block: int, config: DetectorConfig = ARX_ONLY,
         context: DetectorContext | None = None) -> list:
    det = make_detector(FS_HZ, context or DetectorContext(protocol_kind="sine", drive_hz=300.0,
                                                          amplitude_v=20.0), config)
    out = []
    for i in range(0, y.shape[0], block):
        out += det.feed(i, v[i:i + block] / 20.0, y[i:i + block], v[i:i + block])
    return out + det.finish()


def completed(reports: list) -> list:
    return [e for e in reports if e.complete]


def test_silent_on_a_stream_it_can_model() -> None:
    v, y = linear_stream(1.0)
    assert completed(feed(y, v, 200)) == []  # 300 cycles, no separation, no alarm


def test_flags_an_injected_separation_quickly() -> None:
    v, y = linear_stream(0.3)
    # during a retraction (the drive falls from its top at phase 0.5 of the cycle)
    t0 = 0.2 + 0.5 / 300.0 + 0.2e-3
    events = completed(feed(inject_separation(v, y, t0, 1.5e-3), v, 100))
    assert len(events) >= 1, "a detector that never alarms must fail here"
    first = events[0]
    assert first.start_s == pytest.approx(t0, abs=0.6e-3)
    latency_s = first.detected_at_sample / FS_HZ - t0
    assert 0.0 <= latency_s <= 1.5e-3  # incl. waiting for the end of a 1 ms block
    assert all(abs(e.start_s - t0) < 3e-3 for e in events)  # nothing anywhere else


def test_onset_reported_before_its_completion_with_the_same_id() -> None:
    v, y = linear_stream(0.3)
    reports = feed(inject_separation(v, y, 0.2 + 0.5 / 300.0 + 0.2e-3, 1.5e-3), v, 100)
    first = reports[0]
    assert first.end_s is None and not first.complete
    done = [r for r in reports if r.event_id == first.event_id and r.complete]
    assert len(done) == 1 and done[0].start_s == first.start_s and done[0].end_s > first.start_s
    assert done[0].detected_at_sample == first.detected_at_sample


def test_decisions_do_not_depend_on_the_block_size() -> None:
    v, y = linear_stream(0.25)
    y = inject_separation(v, y, 0.2 + 0.5 / 300.0, 1.0e-3)
    spans = [[(e.start_sample, e.end_sample) for e in completed(feed(y, v, b))]
             for b in (37, 1000, 25_000)]
    assert spans[0] and spans[0] == spans[1] == spans[2]


def test_stream_contract_errors() -> None:
    det = make_detector(FS_HZ, DetectorContext(), ARX_ONLY)
    z = np.zeros(100)
    det.feed(0, z, z, z)
    with pytest.raises(ValueError, match="does not follow"):
        det.feed(150, z, z, z)  # a gap of 50 samples
    with pytest.raises(ValueError, match="same length"):
        det.feed(100, z, z[:50], z)
    with pytest.raises(ValueError, match="NaN"):
        det.feed(100, z, np.full(100, np.nan), z)
    with pytest.raises(ValueError, match="sample_rate_hz"):
        make_detector(10.0, DetectorContext())


def test_missing_monitor_falls_back_to_command_times_gain() -> None:
    v, y = linear_stream(0.3)
    y = inject_separation(v, y, 0.2 + 0.5 / 300.0 + 0.2e-3, 1.5e-3)
    ctx = DetectorContext(protocol_kind="sine", drive_hz=300.0, amplitude_v=20.0,
                          amplifier_gain_v_per_v=20.0)
    det = make_detector(FS_HZ, ctx, ARX_ONLY)
    nan = np.full(100, np.nan)
    reports = []
    for i in range(0, y.shape[0], 100):
        reports += det.feed(i, v[i:i + 100] / 20.0, y[i:i + 100], nan)
    assert completed(reports + det.finish())


def test_saturated_sensor_raises_nothing() -> None:
    v, y = linear_stream(0.3)
    y = np.minimum(y, 105.0)  # the sensor's rail: the top of every cycle is lost
    ctx = DetectorContext(protocol_kind="sine", drive_hz=300.0, amplitude_v=20.0,
                          sensor_range_um=(-50.0, 105.0))
    assert completed(feed(y, v, 100, context=ctx)) == []
    # the same clipped stream, without telling the detector where the rails are, looks like
    # the stage failing to follow: that is why the rails are part of the context
    assert completed(feed(y, v, 100))
