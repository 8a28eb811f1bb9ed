"""The paper's relations 1–6 as analytic functions (symbols as in the paper; units in the names).

Source: Wang, Zheng, Sun, Chen, Micromachines 2025, 16, 1024 (spec/stage-model.md). These are the
paper's idealised forms, kept beside the lumped model (which generalises them: nonlinear stage,
unilateral interface, PZT branch with mass); docs/model.md lists where the model departs from them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable


def natural_frequency_hz(stiffness_n_per_um: float, mass_kg: float) -> float:
    """Relation 4: f_n = (1/2π)·sqrt(K/M)."""
    if stiffness_n_per_um < 0 or mass_kg <= 0:
        raise ValueError(
            f"stiffness {stiffness_n_per_um:g} N/µm must be >= 0 and mass {mass_kg:g} kg > 0"
        )
    return math.sqrt(stiffness_n_per_um * 1e6 / mass_kg) / (2.0 * math.pi)


def stiffness_for_frequency_n_per_um(frequency_hz: float, mass_kg: float) -> float:
    """Relation 4 inverted: K = M·(2π·f)², N/µm."""
    return mass_kg * (2.0 * math.pi * frequency_hz) ** 2 * 1e-6


def series_stiffness_n_per_um(stiffnesses_n_per_um: Iterable[float]) -> float:
    """Relation 4: springs in series, 1/K_e = Σ 1/K_i."""
    ks = list(stiffnesses_n_per_um)
    if not ks or any(k <= 0 for k in ks):
        raise ValueError(f"series stiffnesses must all be > 0, got {ks}")
    return 1.0 / sum(1.0 / k for k in ks)


def parallel_stiffness_n_per_um(stiffnesses_n_per_um: Iterable[float]) -> float:
    """Relation 4: springs in parallel, K_e = Σ K_i."""
    return float(sum(stiffnesses_n_per_um))


def total_mass_kg(masses_kg: Iterable[float]) -> float:
    """Relation 4: masses of the moving parts add, M_e = Σ M_i."""
    return float(sum(masses_kg))


def lagrangian_acceleration_um_per_s2(
    force_n: float, displacement_um: float, mass_kg: float, stiffness_n_per_um: float
) -> float:
    """Relation 1: M_e·ü + K_e·u = F_in, solved for ü (µm/s²)."""
    return (force_n - stiffness_n_per_um * displacement_um) / mass_kg * 1e6


def free_stroke_um(c_v_um_per_v: float, voltage_v: float) -> float:
    """Relation 2: x_0 = C_V·U_in (free stroke of the PZT)."""
    return c_v_um_per_v * voltage_v


def loaded_stroke_um(
    free_stroke_um_: float, k_p_n_per_um: float, k_in_n_per_um: float, k_s_n_per_um: float
) -> float:
    """Relation 2: ΔL_t = ΔL_0·K_p/(K_p + K_in + K_s)."""
    return free_stroke_um_ * k_p_n_per_um / (k_p_n_per_um + k_in_n_per_um + k_s_n_per_um)


def interface_force_n(
    c_v_um_per_v: float,
    voltage_v: float,
    output_um: float,
    k_p_n_per_um: float,
    k_in_n_per_um: float,
    preload_n: float,
) -> float:
    """Relation 3: F = (C_V·U_in − δ)·K_p − δ·K_in − F_p."""
    return (c_v_um_per_v * voltage_v - output_um) * k_p_n_per_um - output_um * k_in_n_per_um \
        - preload_n


def tangent_stiffness_n_per_um(force_n_of_um: object, x_um: float, h_um: float = 1e-4) -> float:
    """Relation 5: K_t = dF(x)/dx, by a central difference of a callable F(x) (N, x in µm)."""
    f = force_n_of_um
    if not callable(f):
        raise TypeError("force_n_of_um must be callable")
    return float((f(x_um + h_um) - f(x_um - h_um)) / (2.0 * h_um))


def separation_frequency_hz(fn_hz: float, preload_displacement_um: float,
                            amplitude_um: float) -> float:
    """Relation 6: contact holds up to f_s = sqrt((A_0 + A_i)/A_i)·f_n."""
    if amplitude_um <= 0:
        raise ValueError(f"amplitude of {amplitude_um:g} µm must be > 0")
    return math.sqrt((preload_displacement_um + amplitude_um) / amplitude_um) * fn_hz


def min_preload_displacement_um(drive_hz: float, fn_hz: float, amplitude_um: float) -> float:
    """Relation 6: A_0 >= A_i·((f_d/f_n)² − 1)."""
    return amplitude_um * ((drive_hz / fn_hz) ** 2 - 1.0)


def min_preload_n(mass_kg: float, amplitude_um: float, drive_hz: float, fn_hz: float) -> float:
    """Relation 6: F_p,min = M_e·A_i·((2π·f_d)² − (2π·f_n)²), N (negative: none needed)."""
    wd = 2.0 * math.pi * drive_hz
    wn = 2.0 * math.pi * fn_hz
    return mass_kg * amplitude_um * 1e-6 * (wd * wd - wn * wn)
