"""The evaluation's labels, matching rules and scores (app/detection/evaluate.py)."""

from __future__ import annotations

import numpy as np
import pytest

from app.detection import SeparationEvent
from app.detection.evaluate import (
    Case,
    DaqView,
    build_matrix,
    evaluate,
    score_case,
    true_episodes,
    waveform_v,
)

FS = 100_000.0
CASE = Case("sine", 500.0, 10.0, 50.0, 1.0, 0.0, 0.02, 10, 1, "test")


def contact_with(runs: list[tuple[int, int]], n: int = 10_000) -> np.ndarray:
    c = np.ones(n, dtype=bool)
    for a, b in runs:
        c[a:b] = False
    return c


def event(start: int, end: int, alarm: int) -> SeparationEvent:
    return SeparationEvent(start_s=start / FS, end_s=end / FS, severity=1.0,
                           evidence={"alarm_s": alarm / FS}, detected_at_sample=alarm + 50,
                           event_id=1, start_sample=start, end_sample=end)


def test_episodes_merge_bounce_chatter_only() -> None:
    c = contact_with([(100, 130), (150, 200), (1000, 1100)])
    eps = true_episodes(c, merge_gap=50)
    assert [(e.start, e.end, e.longest_run) for e in eps] == [(100, 200, 50), (1000, 1100, 100)]


def test_scores_recall_precision_latency() -> None:
    c = contact_with([(1000, 1040), (3000, 3100), (6000, 6010)])  # 0.4 ms, 1 ms, 0.1 ms
    events = [event(1010, 1050, 1030), event(8000, 8020, 8010)]  # one hit, one false
    r = score_case(CASE, events, c, FS, min_separation_s=0.2e-3, merge_gap_s=1e-3,
                   match_tolerance_s=0.5e-3)
    assert (r.n_episodes, r.n_scorable, r.n_matched) == (3, 2, 1)  # the 0.1 ms one is not scored
    assert (r.n_events, r.n_true_events, r.false_alarms) == (2, 1, 0)
    assert r.latencies_ms == [pytest.approx((1080 - 1000) / FS * 1e3)]
    assert r.alarm_latencies_ms == [pytest.approx(0.3)]
    assert r.missed_longest_ms == [pytest.approx(1.0)]


def test_a_detector_that_never_alarms_scores_zero_recall() -> None:
    c = contact_with([(1000, 1100)])
    r = score_case(CASE, [], c, FS, min_separation_s=0.2e-3, merge_gap_s=1e-3,
                   match_tolerance_s=0.5e-3)
    assert r.n_scorable == 1 and r.n_matched == 0


def test_false_alarms_count_only_in_separation_free_runs() -> None:
    r = score_case(CASE, [event(500, 520, 510)], np.ones(5000, dtype=bool), FS,
                   min_separation_s=0.2e-3, merge_gap_s=1e-3, match_tolerance_s=0.5e-3)
    assert r.separation_free and r.false_alarms == 1 and r.cycles == 10


def test_separations_with_the_sensor_at_a_rail_are_not_scored() -> None:
    c = contact_with([(1000, 1100)])
    sat = np.zeros(c.shape[0], dtype=bool)
    sat[990:1110] = True
    r = score_case(CASE, [], c, FS, min_separation_s=0.2e-3, merge_gap_s=1e-3,
                   match_tolerance_s=0.5e-3, saturated=sat)
    assert r.unobservable == 1 and r.n_scorable == 0 and not r.separation_free


def test_daq_view_quantises_and_saturates_like_the_rig() -> None:
    daq = DaqView()
    y = daq.displacement_um(np.array([0.05, 100.0, 400.0, -80.0]))
    lsb = 25.0 * 20.0 / 4095
    assert np.allclose(np.round((y + 250.0) / lsb), (y + 250.0) / lsb)  # on the code grid
    assert y[2] == pytest.approx(250.0, abs=lsb) and y[3] == pytest.approx(-50.0, abs=lsb)
    amp = daq.amplifier_v(np.array([0.0, 100.0, 170.0]))
    assert amp[2] == pytest.approx(150.0, abs=0.05)  # the monitor's 0–5 V input saturates


def test_waveforms_start_from_rest_and_stay_in_range() -> None:
    for wf in ("square", "triangle", "sine", "sweep", "staircase"):
        v = waveform_v(Case(wf, 100.0, 40.0, 50.0, 1.0, 0.0, 0.0, 3, 1, "t"), FS)
        assert v[0] == 0.0 and np.all(np.diff(v[:1000]) >= -1e-9)  # the lead-in ramps up
        assert v.min() >= 10.0 - 1e-9 or wf in ("staircase",) or v[2000:].min() >= 10.0 - 1e-9
        assert v.max() <= 90.0 + 1e-9


def test_evaluate_end_to_end_on_a_toy_plant_returns_the_contract_keys() -> None:
    from detection.toyplant import toy_factory

    cases = [c for c in build_matrix(True) if c.waveform == "sine"][:2]
    r = evaluate(cases, toy_factory, DaqView(), block_samples=100)
    for key in ("recall", "precision", "false_alarms_per_1e4_cycles", "latency_ms_p50",
                "latency_ms_p99", "matrix"):
        assert key in r
    assert r["matrix"]["cases"] == 2 and r["rules"]["block_ms"] == pytest.approx(1.0)
