"""The no-separation criterion (relation 6): the paper's form and the model's own.

Acceleration matching: while in contact the stage (mass M, restoring force F_s, damping c_s,
friction F_f) is moved by the PZT; the contact force it needs is

    F_c(t) = M·ü + c_s·u̇ + F_s(u) + F_f·sgn(u̇),

and contact is lost when F_c would go negative. For a harmonic interface motion of amplitude A
about the operating point and a linear spring K (f_n = sqrt(K/M)/2π), min F_c = F_p −
A·|K − M·ω²| − F_f: the paper's F_p,min = M·A·(ω_d² − ω_n²) (c_s = F_f = 0, ω_d > ω_n). The absolute
value also covers ω_d < ω_n, where the critical instant is the bottom of the stroke.

The model's own form (`model_min_preload`) keeps that structure with the model's parameters and
its hardening spring F_s (mechanics.py), by first-order harmonic balance (describing function):
- the cycle mean x̄ of the stage drops below the operating point x_p as A grows (the hardening
  spring's cycle mean <F_s(x̄ + A·sin θ)> exceeds F_s(x̄)), and the linear PZT branch and contact
  in series (k_ser) then push a little harder: mean contact force F̄ = F_p + k_ser·(x_p − x̄);
- the spring acts at the fundamental with its describing-function stiffness
  K_eq = (1/(π·A))·∫ F_s(x̄ + A·sin θ)·sin θ dθ in place of K (K_eq = K for a linear spring);
- contact holds iff F̄ − A·sqrt((K_eq − M·ω²)² + (c_s·ω)²) − F_f >= 0 (the viscous term
  matters only near the stage's own resonance).
With a linear spring and F_f = 0 this is exactly the paper's form with the model's M and f_n.
The smallest such preload is found by bisection.

"A" is the amplitude of the interface motion the PZT imposes on the stage while in contact
(output amplitude / lever): the quantity the criterion is about (see separation.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_device.model import relations
from sim_device.model.mechanics import stage_coefficients, stage_damping_n_s_per_m
from sim_device.model.params import StageParams, check_range

MIN_DRIVE_HZ = 1.0
MAX_DRIVE_HZ = 20_000.0
MIN_AMPLITUDE_UM = 0.01
MAX_AMPLITUDE_UM = 100.0


def _check_drive(drive_hz: float, amplitude_um: float) -> None:
    check_range("drive_hz", drive_hz, MIN_DRIVE_HZ, MAX_DRIVE_HZ, "Hz")
    check_range("amplitude_um", amplitude_um, MIN_AMPLITUDE_UM, MAX_AMPLITUDE_UM, "µm")


@dataclass(frozen=True)
class CriterionResult:
    min_preload_n: float  # the smallest preload that keeps contact (>= 0)
    raw_n: float  # paper: the value before ">= 0"; model: the tangent form M·A·|ωd² − ωn²|
    mass_kg: float
    fn_hz: float  # the structure's natural frequency used (stage alone at the operating point)
    drive_hz: float
    amplitude_um: float
    form: str  # "paper" or "model"
    friction_term_n: float = 0.0
    offset_mm: float | None = None


def paper_min_preload(
    stage: StageParams, drive_hz: float, amplitude_um: float, fn_hz: float
) -> CriterionResult:
    """Relation 6 as the paper states it, with the model's interface mass M_e.

    F_p,min = M_e·A·((2π·f_d)² − (2π·f_n)²); none needed (0) when f_d <= f_n.
    """
    _check_drive(drive_hz, amplitude_um)
    check_range("fn_hz", fn_hz, MIN_DRIVE_HZ, MAX_DRIVE_HZ, "Hz")
    raw = relations.min_preload_n(stage.stage_mass_kg, amplitude_um, drive_hz, fn_hz)
    return CriterionResult(max(raw, 0.0), raw, stage.stage_mass_kg, fn_hz, drive_hz,
                           amplitude_um, "paper")


_THETA = (np.arange(64) + 0.5) * (2.0 * np.pi / 64)  # midpoint rule: exact for trig polynomials
_SIN = np.sin(_THETA)


def _series_n_per_um(stage: StageParams) -> float:
    """k_ser = 1/(1/k_p + 1/k_c): PZT branch and interface in series."""
    return 1.0 / (1.0 / stage.pzt_stiffness_n_per_um + 1.0 / stage.contact_stiffness_n_per_um)


def mean_position_um(
    stage: StageParams, offset_mm: float, preload_n: float, amplitude_um: float
) -> float:
    """Mean stage position x̄ of a harmonic motion of amplitude A (first-order harmonic balance).

    Solves <F_s(x̄ + A·sin θ)> = F_p + k_ser·(x_p − x̄) by bisection (left minus right grows
    with x̄).
    """
    coeff = stage_coefficients(stage, offset_mm)
    x_p = coeff.deflection_um(preload_n)
    k_ser = _series_n_per_um(stage)

    def excess(x: float) -> float:
        mean_f = float(np.mean(coeff.force_n(x + amplitude_um * _SIN)))
        return mean_f - preload_n - k_ser * (x_p - x)

    lo, hi = x_p - amplitude_um - 1.0, x_p
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if excess(mid) > 0.0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def equivalent_stiffness_n_per_um(
    stage: StageParams, offset_mm: float, mean_um: float, amplitude_um: float
) -> float:
    """Describing-function stiffness K_eq = (1/(π·A))·∫ F_s(x̄ + A·sin θ)·sin θ dθ, N/µm."""
    coeff = stage_coefficients(stage, offset_mm)
    f = coeff.force_n(mean_um + amplitude_um * _SIN)
    return float(2.0 * np.mean(f * _SIN) / amplitude_um)


def contact_margin_n(
    stage: StageParams, offset_mm: float, preload_n: float, drive_hz: float, amplitude_um: float
) -> float:
    """The smallest contact force over a cycle of amplitude A, N (< 0: the contact opens).

    F̄ − A·sqrt((K_eq − M·ω²)² + (c_s·ω)²) − F_f with the harmonic-balance mean force F̄ and the
    describing-function stiffness K_eq (module docstring).
    """
    coeff = stage_coefficients(stage, offset_mm)
    x_p = coeff.deflection_um(preload_n)
    x_mean = mean_position_um(stage, offset_mm, preload_n, amplitude_um)
    mean_force = preload_n + _series_n_per_um(stage) * (x_p - x_mean)
    k_eq = equivalent_stiffness_n_per_um(stage, offset_mm, x_mean, amplitude_um) * 1e6
    w = 2.0 * math.pi * drive_hz
    c_s = stage_damping_n_s_per_m(stage)
    swing = amplitude_um * 1e-6 * math.hypot(k_eq - stage.stage_mass_kg * w * w, c_s * w)
    return mean_force - swing - stage.stage_friction_n


def model_min_preload(
    stage: StageParams, offset_mm: float, drive_hz: float, amplitude_um: float
) -> CriterionResult:
    """The criterion with the model's own M, F_s(Δy), PZT branch and F_f at Δy (bisection on F_p).

    Also reports fn_hz, the stage-alone frequency at the resulting operating point (relation 5),
    and raw_n, the paper's tangent form M·A·|ω_d² − ω_n²| with that f_n.
    """
    _check_drive(drive_hz, amplitude_um)
    hi = stage.max_preload_n
    if contact_margin_n(stage, offset_mm, hi, drive_hz, amplitude_um) < 0.0:
        raise ValueError(
            f"the criterion needs more than the largest admissible preload ({hi:g} N) for "
            f"{drive_hz:g} Hz, {amplitude_um:g} µm at Δy = {offset_mm:g} mm"
        )
    lo = 0.0
    if contact_margin_n(stage, offset_mm, lo, drive_hz, amplitude_um) >= 0.0:
        f = 0.0
    else:
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if contact_margin_n(stage, offset_mm, mid, drive_hz, amplitude_um) < 0.0:
                lo = mid
            else:
                hi = mid
        f = hi
    coeff = stage_coefficients(stage, offset_mm)
    kt = coeff.tangent_n_per_um(coeff.deflection_um(f))
    m = stage.stage_mass_kg
    fn = relations.natural_frequency_hz(kt, m)
    tangent = abs(relations.min_preload_n(m, amplitude_um, drive_hz, fn))
    return CriterionResult(f, tangent, m, fn, drive_hz, amplitude_um, "model",
                           friction_term_n=stage.stage_friction_n, offset_mm=offset_mm)
