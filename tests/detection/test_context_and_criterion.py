"""The detector's boundary (DetectorContext, DetectorConfig) and the criterion check."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.detection import (
    DetectorConfig,
    DetectorContext,
    SeparationEvent,
    compare_with_criterion,
    criterion_check,
)
from app.detection.criterion import SPEC_FN_HZ, SPEC_MASS_KG, min_preload_n, spec_fn_hz


def test_context_refuses_out_of_range_values_with_value_and_range() -> None:
    with pytest.raises(ValidationError) as err:
        DetectorContext(offset_mm=9.0)
    assert "Value of 9 mm is not in range [0, 7] mm" in str(err.value)
    with pytest.raises(ValidationError) as err:
        DetectorContext(preload_estimate_n=-1.0)
    assert "not in range [0, 200] N" in str(err.value)
    with pytest.raises(ValidationError):
        DetectorContext(drive_hz=float("nan"))
    with pytest.raises(ValidationError):
        DetectorContext(sensor_range_um=(250.0, -50.0))
    with pytest.raises(ValidationError):
        DetectorContext(unknown_field=1)  # type: ignore[call-arg]


def test_config_refuses_bad_tuning() -> None:
    with pytest.raises(ValidationError):
        DetectorConfig(onset_threshold=0.0)
    with pytest.raises(ValidationError):
        DetectorConfig(ar_order=12)


def test_paper_criterion_example_gives_7_31_n() -> None:
    # Spec: f_n = 227.64 Hz, f_d = 500 Hz, A = 10 µm → 7.31 N fixes M_e at about 93 g.
    assert SPEC_MASS_KG == pytest.approx(0.093, abs=0.001)
    assert min_preload_n(500.0, 10.0, SPEC_FN_HZ, SPEC_MASS_KG) == pytest.approx(7.31, abs=0.05)
    # relation 6 is linear in the amplitude and grows as f_d²
    assert min_preload_n(500.0, 20.0, SPEC_FN_HZ, SPEC_MASS_KG) == pytest.approx(14.62, abs=0.1)
    # (2π·800)² − (2π·227.64)² = 2.32e7 s⁻² against 7.82e6 at 500 Hz: 2.97× the 500 Hz value
    assert min_preload_n(800.0, 10.0, SPEC_FN_HZ, SPEC_MASS_KG) == pytest.approx(21.70, abs=0.05)
    # Below resonance the spring alone holds contact: the requirement is negative.
    assert min_preload_n(100.0, 10.0, SPEC_FN_HZ, SPEC_MASS_KG) < 0


def test_fn_rises_with_offset_like_the_measured_table() -> None:
    assert spec_fn_hz(0.0) == pytest.approx(SPEC_FN_HZ)
    assert spec_fn_hz(0.0) < spec_fn_hz(3.5) < spec_fn_hz(7.0)


def test_criterion_check_predicts_from_the_preload_estimate_and_unpacks() -> None:
    # 50 V amplitude × 0.2 µm/V = 10 µm at the interface: the paper's example.
    base = dict(protocol_kind="sine", drive_hz=500.0, amplitude_v=50.0, offset_mm=0.0)
    low = criterion_check(DetectorContext(**base, preload_estimate_n=5.0), stroke_um_per_v=0.2)
    high = criterion_check(DetectorContext(**base, preload_estimate_n=10.0), stroke_um_per_v=0.2)
    fmin, text = low  # the pre-run display unpacks (min_preload_n, text)
    assert fmin == pytest.approx(7.31, abs=0.05)
    assert "7.31 N" in text and "separation expected" in text
    assert low.predicted_separation is True
    assert high.predicted_separation is False
    unknown = criterion_check(DetectorContext(protocol_kind="sine"))
    assert unknown.min_preload_n is None and unknown.predicted_separation is None


def test_square_edges_are_judged_by_their_slew_limited_acceleration() -> None:
    ctx = DetectorContext(protocol_kind="square", drive_hz=20.0, amplitude_v=50.0,
                          preload_estimate_n=10.0)
    check = criterion_check(ctx, slew_v_per_s=3e5)
    # a 100 V edge at 3e5 V/s lasts 0.33 ms → half-cosine at 1.5 kHz, far above f_n
    assert check.equivalent_drive_hz == pytest.approx(1500.0)
    assert check.min_preload_n is not None and check.min_preload_n > 10.0
    with pytest.raises(ValueError, match="slew_v_per_s"):
        criterion_check(ctx, slew_v_per_s=0.0)


def test_compare_with_criterion_reports_agreement_and_disagreement() -> None:
    ctx = DetectorContext(protocol_kind="sine", drive_hz=500.0, amplitude_v=50.0,
                          preload_estimate_n=5.0)
    check = criterion_check(ctx, stroke_um_per_v=0.2)
    event = SeparationEvent(start_s=0.010, end_s=0.0112, severity=3.0, event_id=1)
    agree = compare_with_criterion([event], check)
    assert agree["agree"] is True and agree["n_events"] == 1
    assert agree["separated_s"] == pytest.approx(0.0012)
    disagree = compare_with_criterion([], check)
    assert disagree["agree"] is False and "predicted separation" in disagree["text"]
    # an onset report (end_s None) is not a completed event
    ongoing = SeparationEvent(start_s=0.01, end_s=None, severity=1.0, event_id=2)
    assert compare_with_criterion([ongoing], check)["n_events"] == 0
