"""Modal analysis: tangent stiffness and the first natural frequency (FNF) about an operating point.

The chain linearised about the static equilibrium (statics.py) is a 2-DOF system (relation 4 with
the stiffnesses and masses of each body; relation 5 for the stage's tangent stiffness):

    m_b·ü_b + k_h·u_b + k_c·(u_b + x0 − u_s) = 0
    M·ü_s  + K_t·u_s − k_c·(u_b + x0 − u_s) = 0

(base m_b on its mount k_h, the stack's free stroke x0 imposed between the base and the contact
spring k_c, the stage M on its tangent stiffness K_t = dF_s/du at the operating point — NSM plus
the preload path's Hertz stiffness, which grows with the preload). The stroke enters as a force
on both bodies, so the free vibration is that of [m_b 0; 0 M], [k_h+k_c  −k_c; −k_c  K_t+k_c]. The FNF is the lower eigenfrequency f = sqrt(λ_min)/2π of M⁻¹K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_device.model.mechanics import (
    contact_tangent_n_per_um,
    mount_damping_n_s_per_m,
    stage_coefficients,
    stage_damping_n_s_per_m,
)
from sim_device.model.params import ChainParams, StageParams
from sim_device.model.statics import check_preload, operating_point, static_state


@dataclass(frozen=True)
class ModalResult:
    offset_mm: float
    preload_n: float
    voltage_v: float
    fnf_hz: float  # first natural frequency of the coupled chain
    second_hz: float  # second natural frequency
    stage_alone_hz: float  # sqrt(K_t/M)/2π: the structure without the PZT, at its operating point
    tangent_stiffness_n_per_um: float  # K_t of the NSM at the operating point
    contact_stiffness_n_per_um: float
    contact_force_n: float


def coupled_frequencies_hz(
    m_b_kg: float, m_s_kg: float, k_h_n_per_um: float, k_c_n_per_um: float, k_t_n_per_um: float
) -> tuple[float, float]:
    """Eigenfrequencies (Hz, ascending) of the 2-DOF base/contact/stage chain (relation 4)."""
    m_p_kg = m_b_kg
    kp, kc, kt = k_h_n_per_um * 1e6, k_c_n_per_um * 1e6, k_t_n_per_um * 1e6
    # det(K − ω²M) = 0: a·λ² + b·λ + c = 0 with λ = ω².
    a = m_p_kg * m_s_kg
    b = -(m_p_kg * (kt + kc) + m_s_kg * (kp + kc))
    c = (kp + kc) * (kt + kc) - kc * kc
    disc = math.sqrt(max(b * b - 4.0 * a * c, 0.0))
    lam1 = (-b - disc) / (2.0 * a)
    lam2 = (-b + disc) / (2.0 * a)
    return math.sqrt(max(lam1, 0.0)) / (2 * math.pi), math.sqrt(max(lam2, 0.0)) / (2 * math.pi)


def modal(
    stage: StageParams,
    chain: ChainParams,
    offset_mm: float,
    preload_n: float,
    voltage_v: float = 0.0,
) -> ModalResult:
    """Linearise about the static state at (Δy, F_p, V) and return the coupled frequencies."""
    check_preload(stage, preload_n)
    st = static_state(stage, chain, offset_mm, preload_n, voltage_v)
    coeff = stage_coefficients(stage, offset_mm)
    kt = coeff.tangent_n_per_um(st.stage_um)
    kc = contact_tangent_n_per_um(stage, st.contact_force_n)  # k_c for the linear law
    f1, f2 = coupled_frequencies_hz(
        stage.base_mass_kg, stage.stage_mass_kg, stage.mount_stiffness_n_per_um, kc, kt
    )
    f_stage = math.sqrt(kt * 1e6 / stage.stage_mass_kg) / (2 * math.pi)
    return ModalResult(offset_mm, preload_n, voltage_v, f1, f2, f_stage, kt, kc,
                       st.contact_force_n)


def fnf_hz(
    stage: StageParams, chain: ChainParams, offset_mm: float, preload_n: float
) -> float:
    """First natural frequency (Hz) at the 0 V operating point of (Δy, F_p)."""
    return modal(stage, chain, offset_mm, preload_n).fnf_hz


def fnf_curve_hz(
    stage: StageParams, chain: ChainParams, offset_mm: float, preloads_n: np.ndarray
) -> np.ndarray:
    """FNF (Hz) for each preload, at the 0 V operating point."""
    return np.array([fnf_hz(stage, chain, offset_mm, float(f)) for f in preloads_n])


def free_stroke_gain(
    stage: StageParams, offset_mm: float, preload_n: float, drive_hz: float
) -> complex:
    """Linear transfer u_s/x0 at f_d about F_p's 0 V operating point (damped 2-DOF chain).

    The stack imposes x0 between the base and the contact spring:
        (k_h + k_c − m_b·ω² + iω·c_h)·u_b − k_c·u_s = −k_c·x0
        −k_c·u_b + (K_t + k_c − M·ω² + iω·c_s)·u_s = k_c·x0
    so u_s = k_c·(a11 − k_c)·x0/det. At low frequency this is 1/(1 + K_t/k_h + K_t/k_c): the
    static share of the stroke that reaches the stage. Its zero, where the base on its mount
    resonates (a11 − k_c = 0), sits below the first mode; the anti-phase second mode, which the
    stroke pushing between the two bodies excites strongly, above it.
    """
    op = operating_point(stage, offset_mm, preload_n)
    kt = stage_coefficients(stage, offset_mm).tangent_n_per_um(op.stage_um) * 1e6
    return _transfer(stage, kt, drive_hz,
                     contact_tangent_n_per_um(stage, op.preload_n) * 1e6)


def _transfer(stage: StageParams, kt: float, drive_hz: float, kc: float) -> complex:
    """u_s/x0 at drive_hz for a stage tangent stiffness kt and a contact tangent kc (N/m):
    free_stroke_gain's algebra."""
    kh = stage.mount_stiffness_n_per_um * 1e6
    mb, ms = stage.base_mass_kg, stage.stage_mass_kg
    ch, cs = mount_damping_n_s_per_m(stage), stage_damping_n_s_per_m(stage)
    w = 2 * math.pi * drive_hz
    a11 = kh + kc - mb * w * w + 1j * w * ch
    a22 = kt + kc - ms * w * w + 1j * w * cs
    det = a11 * a22 - kc * kc
    return complex(kc * (a11 - kc) / det)


def frf_fnf_hz(stage: StageParams, chain: ChainParams, offset_mm: float,
               preload_n: float, voltage_v: float = 0.0) -> float:
    """The first natural frequency as a frequency response shows it (the paper's measurement):
    the first resonance peak of |u_s/x0|, between 0.7·f1 and sqrt(f1·f2) of the eigenfrequencies
    (golden-section search on the analytic transfer), linearised at the static state of V."""
    m = modal(stage, chain, offset_mm, preload_n, voltage_v)
    lo, hi = 0.7 * m.fnf_hz, math.sqrt(m.fnf_hz * m.second_hz)
    kt = m.tangent_stiffness_n_per_um * 1e6
    kc = m.contact_stiffness_n_per_um * 1e6

    def neg_gain(f_hz: float) -> float:
        return -abs(_transfer(stage, kt, f_hz, kc))

    # coarse scan for the bracket, then golden section
    grid = np.linspace(lo, hi, 60)
    vals = [neg_gain(float(x)) for x in grid]
    k = int(np.argmin(vals))
    a, b = float(grid[max(k - 1, 0)]), float(grid[min(k + 1, len(grid) - 1)])
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    for _ in range(40):
        if neg_gain(c) < neg_gain(d):
            b = d
        else:
            a = c
        c, d = b - g * (b - a), a + g * (b - a)
    return 0.5 * (a + b)
