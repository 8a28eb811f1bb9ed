"""The calibrated model with the contact held closed: what the stage would do if it never left.

Evidence for the detector: the calibrated lumped model (sim_device.model, parameters from
configs/stage.toml, written by `stagelab model calibrate` from the measured tables), driven by
the MEASURED amplifier voltage, with the PZT/stage contact made bilateral (it may pull). While
the real stage is in contact it moves as this reference does (up to calibration and preload
errors, which the detector absorbs with an online gain/offset fit); once it leaves the PZT it
follows its own free dynamics and the measured output departs from the reference.

It uses the calibrated parameters and the preload ESTIMATE (torque tool) — never the simulated
rig's ground truth. Equations are the model's (sim_device/model/kernel.py) except the contact:

    x0 = d_eff·(w_0·V + Σ w_i·play_{r_i}(V) − H_ref)                (Prandtl–Ishlinskii)
    F_c = k_c·δ·(1 + α·δ̇),  δ = u_p − u_s   (no max(0, ·): the contact is held closed)
    m_p·ü_p = k_p·(b + x0 − u_p) − c_p·u̇_p − F_c
    M·ü_s  = F_c − (k1·u_s + k3·u_s³) − c_s·u̇_s − F_f·tanh(u̇_s/v_f)
    y = lever·(u_s − x_p), through the sensor's first-order bandwidth.
Semi-implicit Euler with the model's largest step, at the detector's decimated rate.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

# parameter vector indices
R_DT, R_NSUB, R_D, R_LIN, R_HREF, R_KP, R_MP, R_CP, R_KC, R_ALPHA = range(10)
R_M, R_CS, R_K1, R_K3, R_FF, R_VF, R_BASE, R_LEVER, R_XREF, R_ASENS = range(10, 20)
N_RPAR = 20
# state vector indices
Q_UP, Q_VP, Q_US, Q_VS, Q_Y = range(5)
N_RSTATE = 5


@njit(cache=True)
def reference_step(v_amp: float, p: np.ndarray, q: np.ndarray, z: np.ndarray, r: np.ndarray,
                   w: np.ndarray) -> float:  # pragma: no cover - numba
    """Advance the held-contact reference by one (decimated) sample; return its output, µm."""
    dt = p[R_DT]
    u_p, v_p, u_s, v_s = q[Q_UP], q[Q_VP], q[Q_US], q[Q_VS]
    # Rate-independent hysteresis on the (held) amplifier voltage.
    h = p[R_LIN] * v_amp - p[R_HREF]
    for i in range(z.shape[0]):
        lo = v_amp - r[i]
        hi = v_amp + r[i]
        if z[i] < lo:
            z[i] = lo
        elif z[i] > hi:
            z[i] = hi
        h += w[i] * z[i]
    x0 = p[R_D] * h
    kp, mp, cp, kc, alpha = p[R_KP], p[R_MP], p[R_CP], p[R_KC], p[R_ALPHA]
    m_s, cs, k1, k3, ff, vf, base = p[R_M], p[R_CS], p[R_K1], p[R_K3], p[R_FF], p[R_VF], p[R_BASE]
    for _ in range(int(p[R_NSUB])):
        # Held closed: the spring may pull; its Hunt–Crossley damping scales with |δ| so that a
        # pulling contact is still damped (as the model's is while pushing).
        delta = u_p - u_s
        fc = kc * delta + kc * alpha * abs(delta) * (v_p - v_s)
        f_p = kp * (base + x0 - u_p) - fc
        v_p = (mp * v_p / dt + f_p) / (mp / dt + cp)
        f_s = fc - (k1 * u_s + k3 * u_s * u_s * u_s)
        th = math.tanh(v_s / vf)
        dfr = ff * (1.0 - th * th) / vf
        v_s = (m_s * v_s / dt + f_s - ff * th + dfr * v_s) / (m_s / dt + cs + dfr)
        u_p += v_p * dt
        u_s += v_s * dt
    q[Q_UP], q[Q_VP], q[Q_US], q[Q_VS] = u_p, v_p, u_s, v_s
    x_out = p[R_LEVER] * (u_s - p[R_XREF]) * 1e6
    q[Q_Y] += (x_out - q[Q_Y]) * p[R_ASENS]
    return q[Q_Y]


class HeldContactReference:
    """Parameters and state of the reference, built from the calibrated model's config.

    step_rate_hz: the rate it is stepped at (the detector's decimated rate), Hz.
    offset_mm: Δy; preload_n: the preload ESTIMATE, N.
    """

    def __init__(self, stage: Any, chain: Any, step_rate_hz: float, offset_mm: float,
                 preload_n: float):
        from sim_device.model.mechanics import (
            build_hysteresis,
            contact_stiffness_n_per_um,
            pzt_damping_n_s_per_m,
            stage_damping_n_s_per_m,
        )
        from sim_device.model.statics import operating_point

        ts = 1.0 / step_rate_hz
        n_sub = max(1, math.ceil(ts / chain.max_step_s - 1e-9))
        p = np.zeros(N_RPAR)
        p[R_DT] = ts / n_sub
        p[R_NSUB] = n_sub
        p[R_D] = stage.pzt_free_stroke_um_per_v * 1e-6
        hyst = build_hysteresis(chain)
        p[R_LIN] = hyst.linear_weight
        p[R_HREF] = hyst.reference
        p[R_KP] = stage.pzt_stiffness_n_per_um * 1e6
        p[R_MP] = stage.pzt_mass_kg
        p[R_CP] = pzt_damping_n_s_per_m(stage)
        p[R_ALPHA] = stage.contact_damping_s_per_m
        p[R_M] = stage.stage_mass_kg
        p[R_CS] = stage_damping_n_s_per_m(stage)
        p[R_FF] = stage.stage_friction_n
        p[R_VF] = stage.friction_smoothing_um_per_s * 1e-6
        p[R_LEVER] = stage.lever_ratio
        p[R_ASENS] = 1.0 - math.exp(-2.0 * math.pi * chain.sensor_bandwidth_hz * ts)
        op = operating_point(stage, offset_mm, preload_n)
        p[R_K1] = op.coefficients.k1_n_per_um * 1e6
        p[R_K3] = op.coefficients.k3_n_per_um3 * 1e18
        p[R_KC] = contact_stiffness_n_per_um(stage, preload_n) * 1e6
        p[R_BASE] = op.base_um * 1e-6
        p[R_XREF] = op.stage_um * 1e-6
        self.params = p
        self.state = np.zeros(N_RSTATE)
        self.state[Q_US] = op.stage_um * 1e-6
        self.state[Q_UP] = op.pzt_end_um * 1e-6
        # The model starts its plays on the major loop at 0 V (z_i = r_i, Hysteresis.initial_state).
        initial = getattr(hyst, "initial_state", None)
        self.plays = np.ascontiguousarray(
            initial() if callable(initial) else np.zeros(len(hyst.thresholds_v)), dtype=np.float64)
        self.thresholds_v = np.ascontiguousarray(hyst.thresholds_v, dtype=np.float64)
        self.weights = np.ascontiguousarray(hyst.weights, dtype=np.float64)


def load_reference(step_rate_hz: float, offset_mm: float, preload_n: float,
                   stage_path: str | None = None) -> HeldContactReference:
    """Build the reference from configs/stage.toml (or stage_path)."""
    from sim_device.model.params import load_model_params

    stage, chain = load_model_params(stage_path)
    return HeldContactReference(stage, chain, step_rate_hz, offset_mm, preload_n)


@njit(cache=True)
def reference_nudge(p: np.ndarray, q: np.ndarray, error_um: float, gain: float) -> None:  # pragma: no cover
    """Observer correction: move both bodies (the contact unchanged) by gain × the output error.

    Keeps the reference on the measured path while in contact, so calibration and preload
    errors cannot build up; never applied during an event (the separation is not absorbed).
    """
    du = gain * error_um * 1e-6 / p[R_LEVER]
    q[Q_US] += du
    q[Q_UP] += du
    q[Q_Y] += gain * error_um


@njit(cache=True)
def reference_resync(p: np.ndarray, q: np.ndarray, z: np.ndarray, w: np.ndarray,
                     v_amp: float, y_um: float, dy_um_per_s: float) -> None:  # pragma: no cover
    """Restart the reference in contact at the measured output after an event.

    The stage takes the measured position and velocity; the PZT end the quasi-static position
    between its own spring and the contact: k_p·(b + x0 − u_p) = k_c·(u_p − u_s).
    """
    u_s = p[R_XREF] + y_um * 1e-6 / p[R_LEVER]
    v_s = dy_um_per_s * 1e-6 / p[R_LEVER]
    h = p[R_LIN] * v_amp - p[R_HREF]
    for i in range(z.shape[0]):
        h += w[i] * z[i]
    x0 = p[R_D] * h
    kp, kc = p[R_KP], p[R_KC]
    q[Q_US] = u_s
    q[Q_VS] = v_s
    q[Q_UP] = (kp * (p[R_BASE] + x0) + kc * u_s) / (kp + kc)
    q[Q_VP] = v_s
    q[Q_Y] = y_um
