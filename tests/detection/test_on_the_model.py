"""The detector on the calibrated lumped model (sim_device.model), as the simulated rig runs it.

The model is the ground truth here and only the evaluation reads its contact array; the detector
sees what the rig's DAQ would deliver (daq_view_from_rig: configs/rig.toml's scaling, rails and
12-bit quantisation) and gets a preload estimate, never the true preload.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli.main import main as stagelab
from app.detection.evaluate import (
    Case,
    daq_view_from_rig,
    model_plant_factory,
    run_case,
    score_case,
    waveform_v,
)
from app.detection.kernel import reference_step
from app.detection.reference import load_reference

FS = 100_000.0


@pytest.fixture(scope="module")
def factory():  # type: ignore[no-untyped-def]
    return model_plant_factory()


def test_held_contact_reference_tracks_the_model_while_in_contact(factory) -> None:  # type: ignore[no-untyped-def]
    case = Case("square", 100.0, 20.0, 20.0, 10.0, 7.0, 0.0, 3, 1, "t")
    out = factory(case, FS).advance(waveform_v(case, FS) / 20.0)
    assert out.contact.all()  # 10 N holds this drive: the reference must match it throughout
    ref = load_reference(FS, 7.0, 10.0)
    y_ref = np.array([reference_step(v, ref.params, ref.state, ref.plays, ref.thresholds_v,
                                     ref.weights, False) for v in out.amplifier_v])
    # Same equations (friction F_f·v/(|v|+v_f), first-order-hold sensor), the model's own
    # amplifier output as the drive and the true preload: the mirror is exact to rounding.
    err = y_ref - out.sensor_um
    assert np.max(np.abs(err)) < 1e-6  # µm
    assert np.ptp(out.sensor_um) > 20.0


def test_held_contact_reference_departs_from_the_model_when_it_separates(factory) -> None:  # type: ignore[no-untyped-def]
    # The paper's square at 0.5 N separates: there the held contact must no longer match.
    case = Case("square", 20.0, 50.0, 50.0, 0.5, 7.0, 0.0, 1, 1, "t")
    out = factory(case, FS).advance(waveform_v(case, FS) / 20.0)
    assert not out.contact.all()
    ref = load_reference(FS, 7.0, 0.5)
    y_ref = np.array([reference_step(v, ref.params, ref.state, ref.plays, ref.thresholds_v,
                                     ref.weights, False) for v in out.amplifier_v])
    err = np.abs(y_ref - out.sensor_um)
    first_free = int(np.argmin(out.contact))
    assert err[:first_free].max() < 1e-6  # in contact: exact
    assert err[first_free:].max() > 5.0  # µm: the free flight leaves the held contact


def _run(case: Case, factory):  # type: ignore[no-untyped-def]
    events, contact, sat = run_case(case, factory, daq_view_from_rig(), FS, 100)
    score = score_case(case, events, contact, FS, min_separation_s=0.2e-3, merge_gap_s=1e-3,
                       match_tolerance_s=0.5e-3, saturated=sat)
    return [e for e in events if e.complete], score


def test_paper_square_flags_low_preload_and_not_10_n(factory) -> None:  # type: ignore[no-untyped-def]
    # The paper's 100 V square (0 ↔ 100 V, 20 Hz) at Δy = 7 mm, where the sensor stays in range.
    low, s_low = _run(Case("square", 20.0, 50.0, 50.0, 0.5, 7.0, 0.02, 4, 11, "t"), factory)
    assert s_low.n_scorable > 0, "the model should separate at 0.5 N"
    assert s_low.n_matched >= 0.5 * s_low.n_scorable
    assert s_low.n_true_events >= 1
    high, s_high = _run(Case("square", 20.0, 50.0, 50.0, 10.0, 7.0, 0.02, 4, 12, "t"), factory)
    assert s_high.n_episodes == 0 and high == []


def test_paper_triangle_at_10_n_raises_nothing(factory) -> None:  # type: ignore[no-untyped-def]
    events, score = _run(Case("triangle", 20.0, 50.0, 50.0, 10.0, 0.0, 0.02, 3, 13, "t"), factory)
    assert score.n_episodes == 0 and events == []


def test_eval_cli_quick_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert stagelab(["eval-detector", "--quick", "--limit", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("recall", "precision", "false_alarms_per_1e4_cycles", "latency_ms_p50",
                "latency_ms_p99", "matrix", "rules"):
        assert key in result
    assert result["matrix"]["cases"] == 3 and result["quick"] is True


def test_eval_cli_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert stagelab(["eval-detector", "--block-samples", "0"]) == 2
    assert "Value of 0 is not in range [1, 1000000]" in capsys.readouterr().err
