"""The per-sample loop of the time-domain model, compiled with numba (plain Python is `.py_func`).

`step_block` advances the whole chain over a block of samples. It is written once; numba compiles
it (`@njit(cache=True)`, lazily on first call) and `step_block.py_func` is the very same equations
run by the Python interpreter — the benchmark's baseline and the reference the tests compare to.

Equations (SI inside: m, N, kg, s, V; each sample is split into n_sub equal sub-steps of dt, the
input held constant over the sample — zero-order hold, as the DAQ's AO does):

Amplifier (per sub-step): target V* = clamp(g·v_in, V_lo, V_hi) (0 V when disabled);
    first-order bandwidth, exact for a held target: V' = V + (V* − V)·(1 − e^(−2π·f_bw·dt));
    slew limit into the PZT's capacitance: |V' − V| <= (I_max/C)·dt; current i = C·dV/dt.
Hysteresis (Prandtl–Ishlinskii, rate independent): z_i <- clamp(z_i, V − r_i, V + r_i),
    H = w_0·V + Σ w_i·z_i − H_ref; free stroke x0 = d_eff·H.
PZT branch (mass m_p): m_p·ü_p = k_p·(b + x0 − u_p) − c_p·u̇_p − F_c.
Interface (unilateral, stiffness k_c, Hunt–Crossley-type damping), δ = u_p − u_s:
    F_c = k_c·δ·(1 + α·δ̇) if δ > 0, clipped at 0 (the contact cannot pull).
Stage (mass M): M·ü_s = F_c − F_s(u_s) − c_s·u̇_s − F_f·u̇_s/(|u̇_s| + v_f),
    F_s(u) = k1·u + k2·u·|u| + κ_s·max(u, 0)^1.5 (NSM plus the preload path, mechanics.py).
Integrator: semi-implicit (symplectic) Euler — velocities first, with the linear damping and the
    linearised friction taken implicitly (stable for any dt), then positions with the new
    velocities. Stable for the contact's stiffness at the chosen max step (params.max_step_s).
Sensor: first-order low-pass of the true output (time constant τ = 1/(2π·f_s)), discretised
    exactly for an input linear between samples: y_k = y_{k−1} + a·(x_{k−1} − y_{k−1})
    + b·(x_k − x_{k−1}), a = 1 − e^(−T/τ), b = 1 − a·τ/T; the white noise is added outside
    (counter-based, block-size invariant).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from numba import njit

from sim_device.model.layout import (  # noqa: F401  (re-exported: the kernel's array layout)
    MODE_FREE_STROKE,
    MODE_VOLTAGE,
    N_OUT,
    N_PARAMS,
    N_STATE,
    O_AMP,
    O_CURRENT,
    O_DISP,
    O_FORCE,
    O_PZT,
    O_SENS,
    P_ABW,
    P_ALPHA,
    P_ASENS,
    P_BASE,
    P_BSENS,
    P_CAP,
    P_CP,
    P_CS,
    P_D,
    P_DT,
    P_ENABLED,
    P_FF,
    P_GAIN,
    P_HREF,
    P_K1,
    P_K2,
    P_KC,
    P_KP,
    P_KS,
    P_LEVER,
    P_LIN,
    P_M,
    P_MODE,
    P_MP,
    P_NSUB,
    P_SIGMA,
    P_SLEW,
    P_TS,
    P_UPREF,
    P_VF,
    P_VHI,
    P_VLO,
    P_XREF,
    S_UP,
    S_US,
    S_VAMP,
    S_VP,
    S_VS,
    S_XPREV,
    S_YSENS,
)
from sim_device.model.noise import (  # noqa: F401  (re-exported)
    _GOLDEN,
    _MIX1,
    _MIX2,
    NOISE_TABLE_SIZE,
    counter_normals_numpy,
    noise_key,
    noise_table,
)


@njit(cache=True, inline="always")
def _mix_scalar(x: np.uint64) -> np.uint64:
    x = x + np.uint64(_GOLDEN)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(_MIX1)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(_MIX2)
    return x ^ (x >> np.uint64(31))


@njit(cache=True, inline="always")
def pi_free_stroke(v_amp: float, z: np.ndarray, r: np.ndarray, w: np.ndarray, lin: float,
                   h_ref: float, d_eff: float) -> float:
    """Prandtl–Ishlinskii hysteresis: update the plays z at voltage v_amp, return the free stroke, m.

    z_i <- clamp(z_i, V − r_i, V + r_i); H = w_0·V + Σ w_i·z_i − H_ref; x0 = d_eff·H.
    Shared by step_block and anything else that needs the PZT's free stroke from a voltage.
    """
    h = lin * v_amp - h_ref
    for i in range(z.shape[0]):
        lo_i = v_amp - r[i]
        hi_i = v_amp + r[i]
        zi = z[i]
        if zi < lo_i:
            zi = lo_i
        elif zi > hi_i:
            zi = hi_i
        z[i] = zi
        h += w[i] * zi
    return d_eff * h


@njit(cache=True, inline="always")
def contact_substep(x0: float, u_p: float, v_p: float, u_s: float, v_s: float, dt: float,
                    kp: float, mp_dt: float, inv_p: float, kc: float, alpha: float,
                    ms_dt: float, cs: float, k1: float, k2: float, ks: float, ff: float,
                    vf: float, base: float) -> tuple[float, float, float, float, float]:
    """One sub-step dt of the two bodies in unilateral contact; returns (u_p, v_p, u_s, v_s, F_c).

    The equations of the module docstring (PZT branch, Hunt–Crossley contact that cannot pull,
    hardening stage spring, implicit damping and linearised friction, symplectic Euler).
    mp_dt = m_p/dt, inv_p = 1/(m_p/dt + c_p), ms_dt = M/dt. Shared by step_block and the
    separation detector's model bank (app/detection/bank.py), so there is one copy of them.
    """
    # Unilateral contact with Hunt–Crossley-type damping.
    delta = u_p - u_s
    fc = 0.0
    if delta > 0.0:
        fc = kc * delta * (1.0 + alpha * (v_p - v_s))
        if fc < 0.0:
            fc = 0.0
    # PZT branch: implicit viscous damping.
    f_p = kp * (base + x0 - u_p) - fc
    v_p = (mp_dt * v_p + f_p) * inv_p
    # Stage: hardening spring explicit; damping and linearised friction implicit.
    spring = k1 * u_s + k2 * u_s * abs(u_s)
    if u_s > 0.0:
        spring += ks * u_s * math.sqrt(u_s)
    f_s = fc - spring
    # Smoothed Coulomb friction f(v) = F_f·v/q, q = |v| + v_f, slope f'(v) = F_f·v_f/q²,
    # linearised about v and taken implicitly:
    #   v' = (m/dt·v + f_s − f(v) + f'(v)·v) / (m/dt + c_s + f'(v)),
    # both sides multiplied by q² to need a single division.
    q = abs(v_s) + vf
    q2 = q * q
    v_s = ((ms_dt * v_s + f_s) * q2 - ff * v_s * q + ff * vf * v_s) / (
        (ms_dt + cs) * q2 + ff * vf)
    u_p += v_p * dt
    u_s += v_s * dt
    return u_p, v_p, u_s, v_s, fc


@njit(cache=True, error_model="numpy")
def step_block(
    drive: np.ndarray,
    p: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    r: np.ndarray,
    w: np.ndarray,
    table: np.ndarray,
    ctr: np.ndarray,
    out: np.ndarray,
    contact: np.ndarray,
) -> None:
    """Advance the state (s, z) over len(drive) samples, writing one output value per sample.

    table: the seed's noise deviates; ctr: uint64 [noise key, absolute index of drive[0]];
    out: (N_OUT, n) float64 rows O_*; contact: (n,) bool.
    """
    dt = p[P_DT]
    n_sub = int(p[P_NSUB])
    gain = p[P_GAIN]
    v_lo = p[P_VLO]
    v_hi = p[P_VHI]
    a_bw = p[P_ABW]
    slew = p[P_SLEW]
    enabled = p[P_ENABLED] > 0.5
    d_eff = p[P_D]
    lin = p[P_LIN]
    h_ref = p[P_HREF]
    kp = p[P_KP]
    mp = p[P_MP]
    cp = p[P_CP]
    kc = p[P_KC]
    alpha = p[P_ALPHA]
    m_s = p[P_M]
    cs = p[P_CS]
    k1 = p[P_K1]
    k2 = p[P_K2]
    ks = p[P_KS]
    ff = p[P_FF]
    vf = p[P_VF]
    base = p[P_BASE]
    lever = p[P_LEVER]
    x_ref = p[P_XREF]
    up_ref = p[P_UPREF]
    a_sens = p[P_ASENS]
    b_sens = p[P_BSENS]
    sigma = p[P_SIGMA]
    key = ctr[0]
    first = ctr[1]
    mask = np.uint64(table.shape[0] - 1)
    cap = p[P_CAP]
    ts = p[P_TS]
    free_stroke_mode = p[P_MODE] > 0.5
    mp_dt = mp / dt
    inv_p = 1.0 / (mp_dt + cp)
    ms_dt = m_s / dt

    v_amp = s[S_VAMP]
    u_p = s[S_UP]
    v_p = s[S_VP]
    u_s = s[S_US]
    v_s = s[S_VS]
    y_sens = s[S_YSENS]
    x_prev = s[S_XPREV]
    fc = 0.0
    for k in range(drive.shape[0]):
        v_start = v_amp
        x0 = 0.0
        target = 0.0
        if free_stroke_mode:
            x0 = drive[k] * 1e-6
        else:
            target = gain * drive[k] if enabled else 0.0
            if target < v_lo:
                target = v_lo
            elif target > v_hi:
                target = v_hi
        for _ in range(n_sub):
            if not free_stroke_mode:
                # Amplifier: first-order response to the held target, then the slew limit.
                dv = (target - v_amp) * a_bw
                if dv > slew:
                    dv = slew
                elif dv < -slew:
                    dv = -slew
                v_amp += dv
                # Prandtl–Ishlinskii plays on the amplifier output.
                x0 = pi_free_stroke(v_amp, z, r, w, lin, h_ref, d_eff)
            u_p, v_p, u_s, v_s, fc = contact_substep(
                x0, u_p, v_p, u_s, v_s, dt, kp, mp_dt, inv_p, kc, alpha, ms_dt, cs, k1, k2, ks,
                ff, vf, base)
        x_out = lever * (u_s - x_ref) * 1e6
        # Sensor: exact discretisation of the first-order low-pass for an input varying
        # linearly between samples (first-order hold), so a ramp lags by exactly 1/(2π·f_c).
        y_sens += (x_prev - y_sens) * a_sens + (x_out - x_prev) * b_sens
        x_prev = x_out
        # White noise: a function of (seed, absolute sample index) only.
        h = _mix_scalar((first + np.uint64(k)) ^ key)
        out[O_AMP, k] = v_amp
        out[O_PZT, k] = (u_p - up_ref) * 1e6
        out[O_DISP, k] = x_out
        out[O_SENS, k] = y_sens + sigma * table[h & mask]
        out[O_FORCE, k] = fc
        out[O_CURRENT, k] = cap * (v_amp - v_start) / ts
        contact[k] = fc > 0.0
    s[S_VAMP] = v_amp
    s[S_UP] = u_p
    s[S_VP] = v_p
    s[S_US] = u_s
    s[S_VS] = v_s
    s[S_YSENS] = y_sens
    s[S_XPREV] = x_prev


@contextmanager
def interpreted() -> Iterator[None]:
    """Within this block the module's kernels run in the Python interpreter (numba's .py_func).

    step_block calls the helpers through the module's globals, so swapping all three makes the
    whole chain plain Python: the benchmark's baseline and the tests' reference.
    """
    g = globals()
    names = ("step_block", "pi_free_stroke", "contact_substep")
    saved = {n: g[n] for n in names}
    try:
        for n in names:
            g[n] = saved[n].py_func
        yield
    finally:
        g.update(saved)
