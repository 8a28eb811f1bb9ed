"""The model-bank detector (app/detection/bank.py) on the calibrated lumped model.

The plant is sim_device.model (the simulated rig's); only the tests read its contact array and
true preload. The detector gets what the rig's DAQ delivers and a preload ESTIMATE.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli.main import main as stagelab
from app.detection import DetectorConfig, DetectorContext, StreamingDetector, make_detector
from app.detection import bank_kernel as B
from app.detection.bank import BankDetector, member_preloads_n
from app.detection.evaluate import (
    Case,
    daq_view_from_rig,
    mismatched_stage,
    model_plant_factory,
    waveform_v,
)

FS = 100_000.0


@pytest.fixture(scope="module")
def factory():  # type: ignore[no-untyped-def]
    return model_plant_factory()


def _stream(case: Case, factory, sensor_offset_um: float = 0.0):  # type: ignore[no-untyped-def]
    """(command AO V, displacement µm, monitor V, true contact, raw model output) of a case."""
    daq = daq_view_from_rig()
    ao = daq.ao(waveform_v(case, FS))
    out = factory(case, FS).advance(ao)
    y = daq.displacement_um(out.sensor_um + sensor_offset_um)
    return ao, y, daq.amplifier_v(out.amplifier_v), out.contact.astype(bool), out


def _context(case: Case, estimate_n: float) -> DetectorContext:
    daq = daq_view_from_rig()
    return case.context(daq.gain_v_per_v, estimate_n,
                        (daq.sensor_range_low_um, daq.sensor_range_high_um))


def _threshold_n(factory, kind: str, hz: float, amp_v: float, bias_v: float, dy: float,
                 cycles: int) -> float:  # type: ignore[no-untyped-def]
    """The plant's own separation threshold for a drive (ground truth, bisection to 1 %): the
    tests follow the model wherever its calibration puts it."""
    lo, hi = 0.0, 20.0
    while hi - lo > 0.01 * hi:
        mid = 0.5 * (lo + hi)
        _, _, _, contact, _ = _stream(Case(kind, hz, amp_v, bias_v, mid, dy, 0.0, cycles, 1, "t"),
                                      factory)
        lo, hi = (mid, hi) if not contact.all() else (lo, mid)
    return hi


def _feed(det, ao, y, amp, block: int):  # type: ignore[no-untyped-def]
    events = []
    for i in range(0, y.shape[0], block):
        events += det.feed(i, ao[i:i + block], y[i:i + block], amp[i:i + block])
    events += det.finish()
    return [e for e in events if e.complete]


def test_a_member_at_the_true_preload_is_the_model_itself(factory) -> None:  # type: ignore[no-untyped-def]
    # Noise-free, the model's own amplifier voltage as the drive, a ladder centred on the true
    # preload, no observer: the best member's prediction IS the model's sensor output (the same
    # kernel functions, not a copy of its equations), through a separation and back.
    case = Case("square", 100.0, 20.0, 20.0, 0.35, 7.0, 0.0, 3, 1, "t")
    ao, _, _, contact, out = _stream(case, factory)
    assert not contact.all()
    det = make_detector(FS, _context(case, 0.35), DetectorConfig(
        bank_span=1.01, bank_step=0.5, bank_observer_tau_s=0.0))
    assert isinstance(det, BankDetector) and det.member_preloads_n.tolist()[1] == 0.35
    det.keep_trace = True
    det.feed(0, ao, out.sensor_um, out.amplifier_v)
    trace = np.concatenate(det.trace)
    assert np.all(trace[:, 3] == 1)  # the member at 0.35 N is the best throughout
    predicted = trace[:, 1]
    np.testing.assert_allclose(predicted, out.sensor_um, rtol=0, atol=1e-9)


def test_a_member_with_the_structure_terms_is_the_model_with_them(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # The same with a stage file that has every structure term identification can add (a
    # power-law contact, stiction, an output mode, creep: docs/model.md): the members step the
    # model's own kernel functions with them, so the member at the true preload is still the
    # model's sensor output.
    from app.identify import render_params_toml
    from sim_device.model.params import load_model_params

    stage, chain = load_model_params()
    rich = stage.model_copy(update={
        "contact_exponent": 1.4, "stage_stiction_n": 0.05, "stribeck_velocity_um_per_s": 150.0,
        "stribeck_shape": 1.5, "output_mode_mass_ratio": 0.04, "output_mode_frequency_hz": 1400.0,
        "output_mode_damping_ratio": 0.03, "pzt_creep_fraction": 0.03, "pzt_creep_time_s": 0.02})
    path = tmp_path / "rich.toml"
    path.write_text(render_params_toml(rich, chain, "every structure term on"))
    case = Case("square", 100.0, 20.0, 20.0, 0.35, 7.0, 0.0, 3, 1, "t")
    ao, _, _, contact, out = _stream(case, model_plant_factory(str(path)))
    assert not contact.all()
    plain = _stream(case, model_plant_factory())[4]
    assert np.abs(plain.sensor_um - out.sensor_um).max() > 0.5  # the terms show
    det = make_detector(FS, _context(case, 0.35), DetectorConfig(
        bank_span=1.01, bank_step=0.5, bank_observer_tau_s=0.0, stage_path=str(path)))
    assert isinstance(det, BankDetector) and det.member_preloads_n.tolist()[1] == 0.35
    det.keep_trace = True
    det.feed(0, ao, out.sensor_um, out.amplifier_v)
    trace = np.concatenate(det.trace)
    assert np.all(trace[:, 3] == 1)
    np.testing.assert_allclose(trace[:, 1], out.sensor_um, rtol=0, atol=1e-9)


def test_fits_the_preload_from_a_wrong_estimate(factory) -> None:  # type: ignore[no-untyped-def]
    # a 100 Hz, 0–40 V square at 1.5× its threshold: contact throughout
    true_n = 1.5 * _threshold_n(factory, "square", 100.0, 20.0, 20.0, 0.0, 6)
    case = Case("square", 100.0, 20.0, 20.0, true_n, 0.0, 0.02, 6, 3, "t")
    ao, y, amp, contact, _ = _stream(case, factory)
    assert contact.all()
    for estimate in (0.75 * true_n, 1.25 * true_n):  # 25 % low, 25 % high
        det = make_detector(FS, _context(case, estimate))
        _feed(det, ao, y, amp, 100)
        assert isinstance(det, BankDetector)
        assert abs(det.preload_fit_n / true_n - 1.0) < 0.07, (estimate, det.preload_fit_n)
        assert det.fit_rms_um < 0.1  # quantisation (0.056 µm rms) and noise, no model error


def test_finds_a_near_threshold_separation_and_nothing_just_above(factory) -> None:  # type: ignore[no-untyped-def]
    # The 100 Hz, 0–40 V square at Δy = 0, 10 % below and above its threshold (ground truth);
    # the estimate is 12 % off in both cases.
    thr = _threshold_n(factory, "square", 100.0, 20.0, 20.0, 0.0, 10)
    below = Case("square", 100.0, 20.0, 20.0, 0.9 * thr, 0.0, 0.02, 10, 5, "t")
    ao, y, amp, contact, _ = _stream(below, factory)
    first_free = int(np.argmin(contact))
    assert not contact.all()
    events = _feed(make_detector(FS, _context(below, 0.9 * thr * 1.12)), ao, y, amp, 100)
    assert len(events) >= 1
    assert abs(events[0].start_sample - first_free) < 50  # within 0.5 ms
    above = Case("square", 100.0, 20.0, 20.0, 1.1 * thr, 0.0, 0.02, 10, 6, "t")
    ao, y, amp, contact, _ = _stream(above, factory)
    assert contact.all()
    assert _feed(make_detector(FS, _context(above, 1.1 * thr * 0.88)), ao, y, amp, 100) == []


def test_decisions_do_not_depend_on_the_block_split(factory) -> None:  # type: ignore[no-untyped-def]
    case = Case("square", 100.0, 20.0, 20.0, 0.35, 7.0, 0.05, 4, 9, "t")
    ao, y, amp, _, _ = _stream(case, factory)
    runs = []
    for block in (1000, 37, 100, 4096):
        det = make_detector(FS, _context(case, 0.4))
        events = _feed(det, ao, y, amp, block)
        runs.append(([(e.start_sample, e.end_sample, e.severity, e.detected_at_sample // block)
                      for e in events], det._qs.copy(), det._st.copy()))
    assert len(runs[0][0]) >= 3
    for events, qs, st in runs[1:]:
        assert [e[:3] for e in events] == [e[:3] for e in runs[0][0]]
        np.testing.assert_array_equal(qs, runs[0][1])
        np.testing.assert_array_equal(st, runs[0][2])


def test_the_interpreted_kernel_gives_the_same_decisions(factory) -> None:  # type: ignore[no-untyped-def]
    case = Case("square", 100.0, 20.0, 20.0, 0.35, 7.0, 0.02, 1, 2, "t")
    ao, y, amp, _, _ = _stream(case, factory)
    n = 3000  # through the lead-in and the first falling edge (a flight)
    cfg = DetectorConfig(bank_span=1.15)  # a short ladder: the interpreter is slow
    compiled = make_detector(FS, _context(case, 0.35), cfg)
    a = compiled.feed(0, ao[:n], y[:n], amp[:n])
    interp = make_detector(FS, _context(case, 0.35), cfg)
    with B.interpreted():
        b = interp.feed(0, ao[:n], y[:n], amp[:n])
    assert [(e.start_sample, e.end_sample) for e in a] == [(e.start_sample, e.end_sample) for e in b]
    assert len(a) >= 1
    np.testing.assert_allclose(interp._qs, compiled._qs, rtol=1e-12, atol=1e-12)


def test_an_unzeroed_sensor_needs_the_zeroing_option(factory) -> None:  # type: ignore[no-untyped-def]
    # A sensor reading +4 µm at rest: taken literally it is a 4 µm stroke error; with
    # bank_zero_dv the bank zeroes on the rest before the drive moves, and is right again.
    case = Case("square", 100.0, 20.0, 20.0, 10.0, 0.0, 0.05, 6, 4, "t")
    ao, y, amp, contact, _ = _stream(case, factory, sensor_offset_um=4.0)
    assert contact.all()
    plain = make_detector(FS, _context(case, 10.0))
    _feed(plain, ao, y, amp, 100)
    zeroed = make_detector(FS, _context(case, 10.0), DetectorConfig(bank_zero_dv=0.5))
    assert _feed(zeroed, ao, y, amp, 100) == []
    assert zeroed.fit_rms_um < 0.5 * plain.fit_rms_um


def test_at_a_rail_the_model_alone_raises_nothing(factory) -> None:  # type: ignore[no-untyped-def]
    case = Case("square", 100.0, 20.0, 20.0, 0.35, 7.0, 0.02, 3, 2, "t")
    ao, y, amp, contact, _ = _stream(case, factory)
    assert not contact.all()
    lo, hi = daq_view_from_rig().sensor_range_low_um, daq_view_from_rig().sensor_range_high_um
    pinned = np.where(np.arange(y.shape[0]) >= 2000, hi, y)  # the sensor at its rail from 20 ms
    det = make_detector(FS, _context(case, 0.35))
    assert _feed(det, ao, pinned, amp, 100) == []
    assert det.context.sensor_range_um == (lo, hi)


def test_falls_back_to_the_online_arx_without_an_estimate_or_a_model(tmp_path) -> None:  # type: ignore[no-untyped-def]
    no_estimate = make_detector(FS, DetectorContext(offset_mm=0.0))
    assert isinstance(no_estimate, StreamingDetector)
    assert "online ARX" in no_estimate.evidence
    missing = tmp_path / "absent.toml"
    no_model = make_detector(FS, DetectorContext(preload_estimate_n=2.0),
                             DetectorConfig(stage_path=str(missing)))
    assert isinstance(no_model, StreamingDetector)
    assert any("model bank off" in n for n in no_model.notes)
    held = make_detector(FS, DetectorContext(preload_estimate_n=2.0),
                         DetectorConfig(method="held_reference"))
    assert isinstance(held, StreamingDetector) and "held-contact" in held.evidence


def test_bank_stream_contract_errors(factory) -> None:  # type: ignore[no-untyped-def]
    det = make_detector(FS, DetectorContext(preload_estimate_n=2.0))
    z = np.zeros(10)
    with pytest.raises(ValueError, match="same length"):
        det.feed(0, z, z, np.zeros(9))
    det.feed(0, z, z, z)
    with pytest.raises(ValueError, match="does not follow"):
        det.feed(25, z, z, z)
    with pytest.raises(ValueError, match="NaN"):
        det.feed(10, z, np.full(10, np.nan), z)
    with pytest.raises(ValueError, match="sample_rate_hz"):
        make_detector(10.0, DetectorContext(preload_estimate_n=2.0))


def test_the_ladder_holds_the_estimate_and_stays_in_range() -> None:
    ladder = member_preloads_n(2.0, 0.06, 1.7, 50.0)
    assert np.any(np.isclose(ladder, 2.0))
    assert ladder.min() >= 2.0 / 1.7 / 1.07 and ladder.max() <= 2.0 * 1.7 * 1.07
    assert np.all(np.diff(ladder) > 0)
    assert member_preloads_n(45.0, 0.06, 1.7, 50.0).max() <= 50.0
    low = member_preloads_n(0.0, 0.06, 1.7, 50.0)  # a 0 N estimate: 0 N and rungs above it
    assert low[0] == 0.0 and low.size > 3 and np.all(np.diff(low) > 0)
    assert member_preloads_n(2.0, 0.06, 1.7, 50.0).min() > 0.0  # far from 0: no 0 N rung


def test_mismatched_plant_moves_the_parameters_and_refuses_bad_fractions() -> None:
    from sim_device.model.params import load_model_params

    stage, _ = load_model_params()
    moved = mismatched_stage(stage, 0.05)
    assert moved.stage_mass_kg == pytest.approx(stage.stage_mass_kg * 1.05)
    assert moved.lever_input_stiffness_n_per_um == pytest.approx(
        stage.lever_input_stiffness_n_per_um * 0.95)
    assert mismatched_stage(stage, 0.0) is stage
    with pytest.raises(ValueError, match="Value of 0.5 is not in range"):
        mismatched_stage(stage, 0.5)


def test_eval_cli_reports_method_and_mismatch(capsys: pytest.CaptureFixture[str]) -> None:
    assert stagelab(["eval-detector", "--quick", "--limit", "2", "--json", "--mismatch", "0.02",
                     "--method", "held_reference"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["plant_mismatch"] == 0.02 and result["method"] == "held_reference"
    assert result["rules"]["detector_method"] == "held_reference"
    assert stagelab(["eval-detector", "--mismatch", "0.4"]) == 2
    assert "Value of 0.4 is not in range [0, 0.3]" in capsys.readouterr().err


def test_a_changed_model_kernel_drops_the_banks_compiled_cache() -> None:
    # The bank inlines the model kernel's functions from another file; numba keys its disk cache
    # on the bank's own file only, so the guard stamps the model kernel's source beside it.
    import os

    path = B.bank_run_block._cache.cache_path
    stamp = os.path.join(path, "bank_kernel.model-kernel.sha256")
    with open(stamp, "w", encoding="ascii") as fh:
        fh.write("not the model kernel's digest")
    B._guard_stale_cache()
    with open(stamp, encoding="ascii") as fh:
        digest = fh.read()
    assert len(digest) == 64 and digest != "not the model kernel's digest"
    # flushed: the next call compiles against the current model kernel
    assert B.bank_run_block._cache._cache_file._load_index() == {}


def test_a_badly_low_estimate_at_rest_raises_nothing(factory) -> None:  # type: ignore[no-untyped-def]
    # A 100 Hz triangle from 0 V that keeps contact (1.5× its threshold), the torque estimate
    # 58 % low: at rest the rungs near the estimate have the model's assembly clearance open.
    # The fit may narrow, and an event may open, only once the drive has moved.
    # (on the current model this drive holds at any positive preload: then a small one)
    true_n = max(1.5 * _threshold_n(factory, "triangle", 100.0, 50.0, 50.0, 0.0, 4), 0.118)
    case = Case("triangle", 100.0, 50.0, 50.0, true_n, 0.0, 0.02, 4, 8, "t")
    ao, y, amp, contact, _ = _stream(case, factory)
    assert contact.all()
    det = make_detector(FS, _context(case, 0.42 * true_n))
    assert _feed(det, ao, y, amp, 100) == []
    assert abs(det.preload_fit_n / true_n - 1.0) < 0.05


def test_the_observer_follows_the_stage_files_provenance(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # The shipped stage (calibrated to the paper's tables): a strong observer, no deflation; the
    # same stage written by `stagelab identify` (it has [identification]): the weak observer and
    # the likelihoods deflated by the innovations' correlation time; an explicit value wins.
    from pathlib import Path

    from app.detection.bank import BANK_CORRELATION_MAX_S, BANK_OBSERVER_TAU_S, stage_provenance

    shipped = Path(__file__).resolve().parents[2] / "configs" / "stage.toml"
    identified = tmp_path / "identified.toml"
    identified.write_text(shipped.read_text(encoding="utf-8")
                          + "\n[identification]\npreload_scale = 1.0\n", encoding="utf-8")
    assert stage_provenance(None) == stage_provenance(str(shipped)) == "tables"
    assert stage_provenance(str(identified)) == "identified"
    assert stage_provenance(str(tmp_path / "missing.toml")) == "tables"
    case = Case("square", 100.0, 20.0, 20.0, 5.0, 0.0, 0.02, 2, 3, "t")
    for path, kind in ((None, "tables"), (str(identified), "identified")):
        det = make_detector(FS, _context(case, 5.0), DetectorConfig(stage_path=path))
        assert isinstance(det, BankDetector)
        assert det.observer_tau_s == BANK_OBSERVER_TAU_S[kind]
        assert det.correlation_max_s == BANK_CORRELATION_MAX_S[kind]
        assert det._cfg[B.C_GAIN] == pytest.approx(min(1.0, 1.0 / (det.observer_tau_s * FS)))
    det = make_detector(FS, _context(case, 5.0), DetectorConfig(
        stage_path=str(identified), bank_observer_tau_s=2e-3, bank_correlation_max_s=0.0))
    assert isinstance(det, BankDetector)
    assert (det.observer_tau_s, det.correlation_max_s) == (2e-3, 0.0)
    assert BANK_OBSERVER_TAU_S["tables"] < BANK_OBSERVER_TAU_S["identified"]


def test_correlated_innovations_deflate_the_likelihood() -> None:
    # A 100 Hz square in contact, 0.02 µm noise: on the plant that is the model the best
    # member's innovation is the noise (correlation time ~1 step); on a plant 5 % off, what the
    # model misses is slow and the correlation time reaches its cap (10 ms = 1000 steps).
    daq = daq_view_from_rig()
    case = Case("square", 100.0, 20.0, 20.0, 5.0, 0.0, 0.02, 6, 3, "t")
    taus = []
    for mismatch in (0.0, 0.05):
        ao = daq.ao(waveform_v(case, FS))
        out = model_plant_factory(mismatch=mismatch)(case, FS).advance(ao)
        det = make_detector(FS, _context(case, 5.0), DetectorConfig(
            bank_observer_tau_s=5e-3, bank_correlation_max_s=0.01))
        _feed(det, ao, daq.displacement_um(out.sensor_um), daq.amplifier_v(out.amplifier_v), 100)
        taus.append(float(det._st[B.S_TAU]))
    assert taus[0] < 1.5 and taus[1] == pytest.approx(1000.0), taus
