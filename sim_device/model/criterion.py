"""The no-separation criterion (relation 6): the paper's form and the model's own.

Acceleration matching: while in contact, the stage (mass M, restoring force F_s, damping c_s,
friction F_f) is moved by the actuator; the contact force it needs is

    F_c(t) = M·ü + c_s·u̇ + F_s(u) + F_f·sgn(u̇).

For a harmonic interface motion u = x_p + A·sin(ωt) about the preload's operating point x_p
(F_s(x_p) = F_p) and the linearised spring F_s ≈ F_p + K_t·(u − x_p),

    min F_c = F_p − A·sqrt((M·ω² − K_t)² + (c_s·ω)²) − F_f,

so contact holds throughout iff F_p >= A·sqrt((M·ω² − K_t)² + (c_s·ω)²) + F_f. With c_s = 0,
F_f = 0 and ω > ω_n = sqrt(K_t/M) this is exactly the paper's F_p,min = M·A·(ω_d² − ω_n²);
the absolute value also covers ω < ω_n, where the critical instant is the bottom of the stroke
(the actuator retracts below the operating point and the spring plus preload must push the stage
after it). K_t depends on F_p through the operating point (relation 5), so the model's value is
the fixed point F = g(F), found by bisection (g grows more slowly than F).

"A" is the amplitude of the interface motion the PZT imposes on the stage while in contact
(output amplitude / lever): the quantity the criterion is about (see separation.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
    raw_n: float  # the formula's value before the ">= 0" (negative: no preload needed)
    mass_kg: float
    fn_hz: float  # the structure's natural frequency used (stage alone at the operating point)
    drive_hz: float
    amplitude_um: float
    form: str  # "paper" or "model"
    damping_term_n: float = 0.0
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


def required_preload_n(
    stage: StageParams, offset_mm: float, preload_n: float, drive_hz: float, amplitude_um: float
) -> tuple[float, float]:
    """g(F_p): the preload the criterion asks for if the stage sits at F_p's operating point.

    Returns (g, K_t) with g = A·sqrt((Mω² − K_t)² + (c_s·ω)²) + F_f.
    """
    coeff = stage_coefficients(stage, offset_mm)
    x_p = coeff.deflection_um(preload_n)
    kt = coeff.tangent_n_per_um(x_p) * 1e6  # N/m
    w = 2.0 * math.pi * drive_hz
    m = stage.stage_mass_kg
    cs = stage_damping_n_s_per_m(stage)
    a_m = amplitude_um * 1e-6
    return a_m * math.hypot(m * w * w - kt, cs * w) + stage.stage_friction_n, kt * 1e-6


def model_min_preload(
    stage: StageParams, offset_mm: float, drive_hz: float, amplitude_um: float
) -> CriterionResult:
    """The criterion with the model's own M, K_t(F_p), c_s and F_f at offset Δy (fixed point)."""
    _check_drive(drive_hz, amplitude_um)
    hi = stage.max_preload_n

    def h(f: float) -> float:
        return f - required_preload_n(stage, offset_mm, f, drive_hz, amplitude_um)[0]

    if h(hi) < 0.0:
        raise ValueError(
            f"the criterion needs more than the largest admissible preload ({hi:g} N) for "
            f"{drive_hz:g} Hz, {amplitude_um:g} µm at Δy = {offset_mm:g} mm"
        )
    lo = 0.0
    if h(lo) >= 0.0:
        f = 0.0
    else:
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if h(mid) < 0.0:
                lo = mid
            else:
                hi = mid
        f = hi
    g, kt = required_preload_n(stage, offset_mm, f, drive_hz, amplitude_um)
    w = 2.0 * math.pi * drive_hz
    m = stage.stage_mass_kg
    fn = relations.natural_frequency_hz(kt, m)
    undamped = amplitude_um * 1e-6 * abs(m * w * w - kt * 1e6)
    damping_term = g - stage.stage_friction_n - undamped
    raw = relations.min_preload_n(m, amplitude_um, drive_hz, fn)
    del raw
    return CriterionResult(f, f, m, fn, drive_hz, amplitude_um, "model",
                           damping_term_n=damping_term, friction_term_n=stage.stage_friction_n,
                           offset_mm=offset_mm)
