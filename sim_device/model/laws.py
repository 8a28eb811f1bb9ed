"""The model's constitutive laws, written once, in a form both numpy and numba run.

Every function here is plain Python over floats (and, where said, numpy arrays). The time-domain
kernel (kernel.py) compiles them with numba (`njit(inline="always")`), the statics and the modal
analysis (mechanics.py) call them as they are, and the separation detector's model bank and
held-contact reference call the kernel's compiled copies — so each equation exists once.
Units: any consistent set (the kernel works in SI: m, N, kg, s; mechanics.py in µm and N).
"""

from __future__ import annotations

import numpy as np


def amplifier_target_v(v_in: float, gain: float, enabled: bool, v_lo: float,
                       v_hi: float) -> float:
    """The amplifier's target output for an input v_in: clamp(g·v_in, V_lo, V_hi), 0 V when
    disabled (then it drives to 0 V within its slew)."""
    target = gain * v_in if enabled else 0.0
    if target < v_lo:
        target = v_lo
    elif target > v_hi:
        target = v_hi
    return target


def amplifier_step_v(v: float, target: float, a_bw: float, slew: float) -> float:
    """One sub-step of the amplifier's output: the exact first-order response to a held target,
    V' = V + (V* − V)·a_bw with a_bw = 1 − e^(−2π·f_bw·dt), then the slew limit into the
    stack's capacitance, |V' − V| <= (I_max/C)·dt = slew."""
    dv = (target - v) * a_bw
    if dv > slew:
        dv = slew
    elif dv < -slew:
        dv = -slew
    return v + dv


def sensor_step_um(y: float, x_prev: float, x: float, a: float, b: float) -> float:
    """The sensor's first-order low-pass, exact for an input linear between samples
    (first-order hold): y_k = y_{k−1} + a·(x_{k−1} − y_{k−1}) + b·(x_k − x_{k−1})."""
    return y + (x_prev - y) * a + (x - x_prev) * b


def stage_spring_n(u, k1, k2, ks):  # type: ignore[no-untyped-def]
    """Stage restoring force F_s(u) = k1·u + k2·u·|u| + κ_s·max(u, 0)^1.5 (floats or arrays).

    The NSM (linear plus a hardening term that grows with the offset Δy) in parallel with the
    preload path, a Hertz contact (relation 2's K_s in parallel with K_in), u from the stage's
    unloaded rest.
    """
    up = np.maximum(u, 0.0)
    return k1 * u + k2 * u * np.abs(u) + ks * up * np.sqrt(up)


def stage_tangent_n_per_m(u, k1, k2, ks):  # type: ignore[no-untyped-def]
    """Tangent stiffness K_t = dF_s/du = k1 + 2·k2·|u| + 1.5·κ_s·sqrt(max(u, 0)) (relation 5)."""
    return k1 + 2.0 * k2 * np.abs(u) + 1.5 * ks * np.sqrt(np.maximum(u, 0.0))


def contact_force_n(delta: float, delta_rate: float, k: float, alpha: float,
                    held: bool, n_exp: float, f_ref: float) -> float:
    """Force in the unilateral spring between the stack's end and the stage, N.

    The spring's elastic law: F_e(δ) = k·δ for n = 1 (linear), else the power law
    F_e = F_r·(k·δ/F_r)^n (n = 1.5 is Hertz's, a curved tip on a flat), whose secant stiffness at
    the reference force F_r = f_ref is k. F_c = F_e(δ)·(1 + α·δ̇) for δ > 0 (Hunt–Crossley-type
    impact damping), clipped at 0: the contact cannot pull. With `held` the contact is made
    bilateral (the detector's held-contact reference: what the stage would do if it never left):
    F_c = sgn(δ)·F_e(|δ|) + α·F_e(|δ|)·δ̇ (for n = 1: k·δ + k·α·|δ|·δ̇), which may be negative
    and whose damping stays dissipative when pulling. The n = 1 branches keep the linear law's
    rounding. (Inverse: contact_compression, the static compression at a force.)
    """
    if held:
        if n_exp == 1.0:
            return k * delta + k * alpha * abs(delta) * delta_rate
        e = f_ref * (k * abs(delta) / f_ref) ** n_exp
        return (e if delta >= 0.0 else -e) + alpha * e * delta_rate
    if delta <= 0.0:
        return 0.0
    e = k * delta if n_exp == 1.0 else f_ref * (k * delta / f_ref) ** n_exp
    f = e * (1.0 + alpha * delta_rate)
    return f if f > 0.0 else 0.0


def contact_compression(force: float, k: float, n_exp: float, f_ref: float) -> float:
    """The contact's static compression at an elastic force F >= 0 (contact_force_n's inverse):
    δ = F/k for n = 1, else δ = (F_r/k)·(F/F_r)^(1/n); 0 for F <= 0."""
    if force <= 0.0:
        return 0.0
    if n_exp == 1.0:
        return force / k
    return f_ref / k * (force / f_ref) ** (1.0 / n_exp)


def contact_tangent(force: float, k: float, n_exp: float, f_ref: float) -> float:
    """The contact's tangent stiffness dF_e/dδ at an elastic force F >= 0: k for n = 1, else
    n·k·(F/F_r)^((n−1)/n) (= n·F/δ; 0 at F = 0 for n > 1)."""
    if n_exp == 1.0:
        return k
    return n_exp * k * (max(force, 0.0) / f_ref) ** ((n_exp - 1.0) / n_exp)


def friction_magnitude_n(v: float, ff: float, f_st: float, inv_v_st: float,
                         shape: float) -> float:
    """The magnitude of the stage's sliding friction at velocity v, N.

    F(v) = F_f + F_st·exp(−|v/v_St|^δ): the Coulomb level F_f plus a stiction excess F_st that
    fades above the Stribeck velocity v_St (the generalised exponential Stribeck curve,
    Armstrong-Hélouvry's; δ = `shape`, 2 Gaussian, 1 exponential; inv_v_st = 1/v_St).
    F_st = 0 is the smoothed Coulomb law's F_f exactly.
    """
    if f_st == 0.0:
        return ff
    x = abs(v) * inv_v_st
    return ff + f_st * np.exp(-(x ** shape))


def crept_stroke(x0: float, c: float, g: float, a: float) -> tuple[float, float]:
    """The stack's creep on its free stroke: one first-order lag c of the rate-independent
    stroke x0, c' = c + a·(x0 − c) (a = 1 − e^(−dt/τ)), and the stroke (1 − G)·x0 + G·c'
    (G: the fraction that creeps; settled, the stroke is x0, the static tables' one).
    Returns (stroke, c')."""
    c = c + a * (x0 - c)
    return x0 - g * (x0 - c), c


def mode_coupling_force_n(u_s: float, v_s: float, u_r: float, v_r: float, k_r: float,
                          c_r: float) -> float:
    """The output mode's spring and damper on the stage, F_r = k_r·(u_r − u_s) + c_r·(v_r − v_s)
    (−F_r on the mode's mass m_r: m_r·ü_r = −F_r)."""
    return k_r * (u_r - u_s) + c_r * (v_r - v_s)


def damped_velocity(v: float, force: float, m_dt: float, c: float, ff: float,
                    vf: float) -> float:
    """Semi-implicit velocity update of a body (mass m, m_dt = m/dt) under `force`.

    Viscous damping c and the smoothed Coulomb friction f(v) = F_f·v/(|v| + v_f) are taken
    implicitly, the friction linearised about v (slope f'(v) = F_f·v_f/q², q = |v| + v_f):
        v' = (m/dt·v + F − f(v) + f'(v)·v) / (m/dt + c + f'(v)),
    both sides multiplied by q² so that one division is needed. With F_f = 0 this is the plain
    implicit viscous step v' = (m/dt·v + F)/(m/dt + c).
    """
    q = abs(v) + vf
    q2 = q * q
    return ((m_dt * v + force) * q2 - ff * v * q + ff * vf * v) / ((m_dt + c) * q2 + ff * vf)


def viscous_velocity(v: float, force: float, m_dt: float, inv_m_dt_c: float) -> float:
    """Implicit viscous velocity update without friction: v' = (m/dt·v + F)/(m/dt + c).

    inv_m_dt_c = 1/(m/dt + c), precomputed (the base on its mount: no friction in the model).
    """
    return (m_dt * v + force) * inv_m_dt_c


def pi_step(v: float, z: np.ndarray, r: np.ndarray, w: np.ndarray, lin: float,
            h_ref: float) -> float:
    """Prandtl–Ishlinskii hysteresis: update the plays z at voltage v (in place), return H(v).

    z_i <- clamp(z_i, v − r_i, v + r_i); H = w_0·v + Σ w_i·z_i − H_ref (V).
    """
    h = lin * v - h_ref
    for i in range(z.shape[0]):
        lo = v - r[i]
        hi = v + r[i]
        zi = z[i]
        if zi < lo:
            zi = lo
        elif zi > hi:
            zi = hi
        z[i] = zi
        h += w[i] * zi
    return h
