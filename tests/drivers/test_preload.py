"""The preload estimate: nut-factor formula and calibration table, with their uncertainty."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from drivers.errors import LimitError
from drivers.interfaces import TorqueReading
from drivers.preload import (
    CalibrationPoint,
    PreloadConfig,
    estimate_preload,
    torque_for_preload_nm,
    torque_uncertainty_nm,
)

preloads = st.floats(min_value=0.5, max_value=200.0)
nut_factors = st.floats(min_value=0.1, max_value=0.4)
diameters = st.floats(min_value=2.0, max_value=8.0)


def test_the_specs_example_10_n_on_m3_is_6_mnm() -> None:
    cfg = PreloadConfig()  # K = 0.2, d = 3 mm
    assert torque_for_preload_nm(10.0, cfg) == pytest.approx(0.006)
    est = estimate_preload([0.006], cfg)
    assert est.preload_n == pytest.approx(10.0)
    assert est.method == "nut_factor" and est.readings_nm == (0.006,)
    # ±25 % rectangular on K -> 25/√3 = 14.4 % (k = 1); the tool adds a little on top
    assert est.uncertainty_n == pytest.approx(10.0 * 0.25 / math.sqrt(3), rel=0.01)
    assert est.uncertainty_n > 10.0 * 0.25 / math.sqrt(3)


@given(preloads, nut_factors, diameters)
def test_formula_inverts(preload_n: float, k: float, d_mm: float) -> None:
    cfg = PreloadConfig(nut_factor=k, screw_diameter_mm=d_mm)
    t = torque_for_preload_nm(preload_n, cfg)
    assert t == pytest.approx(k * preload_n * d_mm * 1e-3)
    assert estimate_preload([t], cfg).preload_n == pytest.approx(preload_n, rel=1e-9)


@given(preloads, st.floats(0.0, 0.5), st.floats(0.0, 0.5))
def test_uncertainty_grows_with_nut_factor_scatter(preload_n: float, a: float, b: float) -> None:
    lo, hi = sorted((a, b))
    t = torque_for_preload_nm(preload_n, PreloadConfig())
    u_lo = estimate_preload([t], PreloadConfig(nut_factor_rel_scatter=lo)).uncertainty_n
    u_hi = estimate_preload([t], PreloadConfig(nut_factor_rel_scatter=hi)).uncertainty_n
    assert u_hi >= u_lo
    if hi > lo + 0.01:
        assert u_hi > u_lo


@given(st.lists(st.floats(0.0055, 0.0065), min_size=2, max_size=30), st.floats(1.5, 5.0))
def test_uncertainty_grows_with_reading_scatter(readings: list[float], factor: float) -> None:
    cfg = PreloadConfig(nut_factor_rel_scatter=0.0, tool_rel_accuracy=0.0, tool_resolution_nm=0.0)
    mean = float(np.mean(readings))
    wider = [mean + factor * (r - mean) for r in readings]
    u = estimate_preload(readings, cfg).uncertainty_n
    u_wide = estimate_preload(wider, cfg).uncertainty_n
    assert u_wide == pytest.approx(factor * u, rel=1e-6, abs=1e-9)


def test_repeated_readings_shrink_the_type_a_part_as_one_over_sqrt_n() -> None:
    cfg = PreloadConfig(tool_rel_accuracy=0.0, tool_resolution_nm=0.0)
    few = [0.0058, 0.0062] * 2
    many = few * 16
    s = np.std(few, ddof=1)
    assert torque_uncertainty_nm(few, cfg) == pytest.approx(s / 2.0)
    assert torque_uncertainty_nm(many, cfg) < torque_uncertainty_nm(few, cfg) / 3.5


def test_normal_scatter_is_larger_than_rectangular_of_the_same_width() -> None:
    rect = PreloadConfig(nut_factor_distribution="rectangular")
    norm = PreloadConfig(nut_factor_distribution="normal")
    assert norm.nut_factor_std == pytest.approx(0.05)
    assert rect.nut_factor_std == pytest.approx(0.05 / math.sqrt(3))


def test_readings_may_be_torque_readings() -> None:
    rs = [TorqueReading(torque_nm=0.006, unit="Ncm", raw="0.600 Ncm")] * 3
    assert estimate_preload(rs, PreloadConfig()).torque_nm == pytest.approx(0.006)


@pytest.mark.parametrize("readings", [[], [-0.001], [float("nan")], [11.0]])
def test_bad_readings_are_refused(readings: list[float]) -> None:
    with pytest.raises(LimitError):
        estimate_preload(readings, PreloadConfig())


# ---------------------------------------------------------------- calibration table


def _table(points: list[tuple[float, float]]) -> PreloadConfig:
    return PreloadConfig(method="calibration_table",
                         calibration=[CalibrationPoint(torque_nm=t, force_n=f) for t, f in points])


def test_table_interpolates_and_uses_the_pooled_scatter_of_repeats() -> None:
    cfg = _table([(0.002, 3.0), (0.002, 3.2), (0.006, 9.8), (0.006, 10.2), (0.010, 16.0)])
    est = estimate_preload([0.004], cfg)
    assert est.method == "calibration_table"
    assert est.preload_n == pytest.approx((3.1 + 10.0) / 2)
    pooled = math.sqrt((0.1**2 * 2 + 0.2**2 * 2) / (5 - 3))
    assert est.uncertainty_n >= pooled
    assert est.uncertainty_n == pytest.approx(pooled, rel=0.05)


def test_table_without_repeats_uses_the_residual_about_a_line() -> None:
    exact = _table([(0.0, 0.0), (0.005, 8.0), (0.010, 16.0)])
    bent = _table([(0.0, 0.0), (0.005, 9.0), (0.010, 16.0)])
    assert estimate_preload([0.005], exact).uncertainty_n < 0.05
    u_bent = estimate_preload([0.005], bent).uncertainty_n
    # residuals about the LS line through (0,0),(5,9),(10,16): ±1/3, ∓2/3, ±1/3; s = sqrt(2/3)/1
    assert u_bent >= math.sqrt((1 / 9 + 4 / 9 + 1 / 9) / 1) * 0.99


def test_table_refuses_extrapolation() -> None:
    cfg = _table([(0.002, 3.0), (0.006, 10.0), (0.010, 16.0)])
    with pytest.raises(LimitError, match=r"not in range \[0.002, 0.01\] N·m of the calibration"):
        estimate_preload([0.011], cfg)


def test_table_needs_enough_points() -> None:
    with pytest.raises(ValidationError, match="need at least 3 points at 2 or more torques"):
        _table([(0.002, 3.0), (0.002, 3.1), (0.002, 2.9)])


def test_config_refuses_out_of_range_nut_factor() -> None:
    with pytest.raises(ValidationError) as e:
        PreloadConfig(nut_factor=0.9)
    assert e.value.errors()[0]["loc"] == ("nut_factor",) and e.value.errors()[0]["input"] == 0.9


def test_first_order_uncertainty_agrees_with_monte_carlo_for_small_scatter() -> None:
    """GUM first order vs sampling F = T / (K·d) with K ~ N(K0, (δK0)²), δ = 5 % (seeded)."""
    cfg = PreloadConfig(nut_factor_rel_scatter=0.05, nut_factor_distribution="normal",
                        tool_rel_accuracy=0.0, tool_resolution_nm=0.0)
    t = torque_for_preload_nm(10.0, cfg)
    est = estimate_preload([t], cfg)
    rng = np.random.default_rng(20261213)
    k = rng.normal(cfg.nut_factor, cfg.nut_factor * 0.05, 200_000)
    f = t / (k * cfg.screw_diameter_m)
    assert est.uncertainty_n == pytest.approx(float(np.std(f)), rel=0.02)


@given(st.floats(100.0, 3000.0), st.floats(0.0, 1.0), st.floats(0.0005, 0.0095))
def test_exact_linear_table_inverts(slope_n_per_nm: float, offset_n: float, t_nm: float) -> None:
    """A table on the line F = F0 + s·T gives back F0 + s·T between its points, with the
    table's residual scatter zero, so only the reading's u_T·s remains."""
    torques = [0.0, 0.0025, 0.005, 0.0075, 0.01]
    cfg = _table([(t, offset_n + slope_n_per_nm * t) for t in torques])
    est = estimate_preload([t_nm], cfg)
    assert est.preload_n == pytest.approx(offset_n + slope_n_per_nm * t_nm, rel=1e-9, abs=1e-9)
    u_t = torque_uncertainty_nm([t_nm], cfg)
    assert est.uncertainty_n == pytest.approx(slope_n_per_nm * u_t, rel=1e-6, abs=1e-9)
