"""A small two-body unilateral-contact plant, used to test the detector without the real model.

Interface coordinate (µm at the PZT/stage contact), output = 10.8 × stage position.
    m_p·p'' = k_p·(x0(V) − p) − c_p·p' − F_c            (PZT branch, free stroke x0 = d·V)
    M·s''   = F_c − K·s − c_s·s' − F_p                    (stage: spring, damping, preload)
    F_c     = max(0, k_c·(p − s) + c_c·(p' − s'))  if p > s, else 0   (unilateral contact)
Units: forces N, stiffness N/µm, masses kg, so F/m in N/kg = m/s² = 1e6 µm/s².
The amplifier is a slew limit plus a first-order lag; the sensor a first-order lag plus white
noise. Stage 93 g / 0.191 N/µm (the spec's criterion example: 227.6 Hz). Semi-implicit Euler with
sub-steps; deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

LEVER = 10.8


@njit  # no on-disk cache: a test module's import name depends on how pytest is run
def _run(v_cmd, fs, sub, slew, amp_bw_hz, sens_bw_hz, d_um_per_v, m_p, k_p, c_p, m_s, k_s, c_s,
         f_p, k_c, c_c, state, noise, y_rest):  # pragma: no cover - numba
    n = v_cmd.shape[0]
    dt = 1.0 / (fs * sub)
    amp = np.empty(n)
    y_true = np.empty(n)
    y_sens = np.empty(n)
    contact = np.empty(n, dtype=np.bool_)
    v_slew, v_amp, p, pv, s, sv, ysen = state[0], state[1], state[2], state[3], state[4], state[5], state[6]
    a_amp = 1.0 - np.exp(-2.0 * np.pi * amp_bw_hz * dt)
    a_sen = 1.0 - np.exp(-2.0 * np.pi * sens_bw_hz / fs)
    for i in range(n):
        in_contact = False
        for _ in range(sub):
            step = v_cmd[i] - v_slew
            lim = slew * dt
            if step > lim:
                step = lim
            elif step < -lim:
                step = -lim
            v_slew += step
            v_amp += a_amp * (v_slew - v_amp)
            fc = 0.0
            if p > s:
                fc = k_c * (p - s) + c_c * (pv - sv)
                if fc < 0.0:
                    fc = 0.0
            if fc > 0.0:
                in_contact = True
            ap = (k_p * (d_um_per_v * v_amp - p) - c_p * pv - fc) / m_p * 1e6
            as_ = (fc - k_s * s - c_s * sv - f_p) / m_s * 1e6
            pv += ap * dt
            sv += as_ * dt
            p += pv * dt
            s += sv * dt
        amp[i] = v_amp
        y_true[i] = LEVER * s
        ysen += a_sen * (y_true[i] - y_rest - ysen)
        y_sens[i] = ysen + noise[i]
        contact[i] = in_contact
    state[0], state[1], state[2], state[3], state[4], state[5], state[6] = v_slew, v_amp, p, pv, s, sv, ysen
    return amp, y_true, y_sens, contact


@dataclass
class ToyParams:
    preload_n: float = 10.0
    slew_v_per_s: float = 1.5e5
    amp_bw_hz: float = 20e3
    sensor_bw_hz: float = 10e3
    noise_um_rms: float = 0.02
    d_um_per_v: float = 0.215
    m_pzt_kg: float = 0.02
    k_pzt_n_per_um: float = 3.0
    zeta_pzt: float = 0.05
    m_stage_kg: float = 0.093
    k_stage_n_per_um: float = 0.191
    zeta_stage: float = 0.02
    k_contact_n_per_um: float = 10.0
    zeta_contact: float = 0.1


class ToyPlant:
    """Advance the toy plant block by block; state carried exactly between blocks."""

    def __init__(self, params: ToyParams, sample_rate_hz: float, seed: int = 0, substeps: int = 4):
        self.p = params
        self.fs = float(sample_rate_hz)
        self.sub = int(substeps)
        self.rng = np.random.default_rng(seed)
        # Static equilibrium at 0 V: F_c = K·s + F_p, s = −F_c·(1/k_p + 1/k_c).
        comp = 1.0 / params.k_pzt_n_per_um + 1.0 / params.k_contact_n_per_um
        fc0 = params.preload_n / (1.0 + params.k_stage_n_per_um * comp)
        s0 = -fc0 * comp
        p0 = -fc0 / params.k_pzt_n_per_um
        self.state = np.array([0.0, 0.0, p0, 0.0, s0, 0.0, 0.0])
        #: output measured from the rest position at 0 V (as the model's is)
        self.rest_um = LEVER * s0

    def advance(self, pzt_v: np.ndarray) -> dict[str, np.ndarray]:
        p = self.p
        c_p = 2 * p.zeta_pzt * np.sqrt(p.k_pzt_n_per_um * 1e6 * p.m_pzt_kg) * 1e-6
        c_s = 2 * p.zeta_stage * np.sqrt(p.k_stage_n_per_um * 1e6 * p.m_stage_kg) * 1e-6
        c_c = 2 * p.zeta_contact * np.sqrt(p.k_contact_n_per_um * 1e6 * p.m_pzt_kg) * 1e-6
        noise = self.rng.normal(0.0, p.noise_um_rms, size=len(pzt_v))
        amp, y, ys, contact = _run(np.asarray(pzt_v, dtype=np.float64), self.fs, self.sub,
                                   p.slew_v_per_s, p.amp_bw_hz, p.sensor_bw_hz, p.d_um_per_v,
                                   p.m_pzt_kg, p.k_pzt_n_per_um, c_p, p.m_stage_kg,
                                   p.k_stage_n_per_um, c_s, p.preload_n, p.k_contact_n_per_um,
                                   c_c, self.state, noise, self.rest_um)
        return {"amplifier_v": amp, "displacement_um": y - self.rest_um,
                "sensor_um": ys, "contact": contact}


def quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    """Round to the nearest converter code (what a 12-bit AI does)."""
    return np.round(x / lsb) * lsb


class ToyAoPlant:
    """The toy plant behind an amplifier input: AO volts × gain → PZT volts (like the model)."""

    def __init__(self, params: ToyParams, sample_rate_hz: float, seed: int = 0,
                 gain_v_per_v: float = 20.0):
        self.plant = ToyPlant(params, sample_rate_hz, seed)
        self.gain = gain_v_per_v

    def advance(self, amp_input_v: np.ndarray) -> dict[str, np.ndarray]:
        return self.plant.advance(np.asarray(amp_input_v) * self.gain)


def toy_factory(case, sample_rate_hz: float) -> ToyAoPlant:  # type: ignore[no-untyped-def]
    """A PlantFactory for app.detection.evaluate built on the toy plant."""
    p = ToyParams(preload_n=case.preload_n, noise_um_rms=case.noise_um_rms, slew_v_per_s=1e5)
    return ToyAoPlant(p, sample_rate_hz, seed=case.seed)
