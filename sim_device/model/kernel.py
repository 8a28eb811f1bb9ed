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
Contact (unilateral, stiffness k_c set by the preload, Hunt–Crossley-type damping), δ = u_p − u_s:
    F_c = k_c·δ·(1 + α·δ̇) if δ > 0, clipped at 0 (the contact cannot pull).
Stage (mass M): M·ü_s = F_c − F_s(u_s) − c_s·u̇_s − F_f·tanh(u̇_s/v_f),
    F_s(u) = k1·u + k2·u·|u| + κ_s·max(u, 0)^1.5 (NSM plus the preload path, mechanics.py).
Integrator: semi-implicit (symplectic) Euler — velocities first, with the linear damping and the
    linearised friction taken implicitly (stable for any dt), then positions with the new
    velocities. Stable for the contact's stiffness at the chosen max step (params.max_step_s).
Sensor: first-order low-pass of the true output per sample, y += (x − y)·(1 − e^(−2π·f_s·T));
    the white noise is added outside (counter-based, block-size invariant).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Indices into the parameter vector `p` (float64).
P_DT, P_NSUB, P_GAIN, P_VLO, P_VHI, P_ABW, P_SLEW, P_ENABLED = 0, 1, 2, 3, 4, 5, 6, 7
P_D, P_LIN, P_KP, P_MP, P_CP, P_KC, P_ALPHA = 8, 9, 10, 11, 12, 13, 14
P_M, P_CS, P_K1, P_K2, P_FF, P_VF, P_BASE = 15, 16, 17, 18, 19, 20, 21
P_LEVER, P_XREF, P_UPREF, P_ASENS, P_CAP, P_TS, P_MODE, P_HREF = 22, 23, 24, 25, 26, 27, 28, 29
P_KS = 30
N_PARAMS = 31
# Indices into the state vector `s` (float64).
S_VAMP, S_UP, S_VP, S_US, S_VS, S_YSENS = 0, 1, 2, 3, 4, 5
N_STATE = 6
#: P_MODE values: the input is the amplifier's input voltage (the rig), or the PZT free stroke in
#: µm directly (ideal drive: no amplifier, no hysteresis; used by the separation threshold).
MODE_VOLTAGE = 0.0
MODE_FREE_STROKE = 1.0


@njit(cache=True)
def step_block(
    drive: np.ndarray,
    p: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    r: np.ndarray,
    w: np.ndarray,
    amp_v: np.ndarray,
    pzt_um: np.ndarray,
    disp_um: np.ndarray,
    sens_um: np.ndarray,
    contact: np.ndarray,
    force_n: np.ndarray,
    current_a: np.ndarray,
) -> None:
    """Advance the state (s, z) over len(drive) samples, writing one output value per sample."""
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
    cap = p[P_CAP]
    ts = p[P_TS]
    free_stroke_mode = p[P_MODE] > 0.5
    n_play = z.shape[0]

    v_amp = s[S_VAMP]
    u_p = s[S_UP]
    v_p = s[S_VP]
    u_s = s[S_US]
    v_s = s[S_VS]
    y_sens = s[S_YSENS]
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
                h = lin * v_amp - h_ref
                for i in range(n_play):
                    lo_i = v_amp - r[i]
                    hi_i = v_amp + r[i]
                    zi = z[i]
                    if zi < lo_i:
                        zi = lo_i
                    elif zi > hi_i:
                        zi = hi_i
                    z[i] = zi
                    h += w[i] * zi
                x0 = d_eff * h
            # Unilateral contact with Hunt–Crossley-type damping.
            delta = u_p - u_s
            fc = 0.0
            if delta > 0.0:
                fc = kc * delta * (1.0 + alpha * (v_p - v_s))
                if fc < 0.0:
                    fc = 0.0
            # PZT branch: implicit viscous damping.
            f_p = kp * (base + x0 - u_p) - fc
            v_p = (mp * v_p / dt + f_p) / (mp / dt + cp)
            # Stage: hardening spring explicit; damping and linearised friction implicit.
            spring = k1 * u_s + k2 * u_s * abs(u_s)
            if u_s > 0.0:
                spring += ks * u_s * math.sqrt(u_s)
            f_s = fc - spring
            th = math.tanh(v_s / vf)
            fr = ff * th
            dfr = ff * (1.0 - th * th) / vf
            v_s = (m_s * v_s / dt + f_s - fr + dfr * v_s) / (m_s / dt + cs + dfr)
            u_p += v_p * dt
            u_s += v_s * dt
        x_out = lever * (u_s - x_ref) * 1e6
        y_sens += (x_out - y_sens) * a_sens
        amp_v[k] = v_amp
        pzt_um[k] = (u_p - up_ref) * 1e6
        disp_um[k] = x_out
        sens_um[k] = y_sens
        contact[k] = fc > 0.0
        force_n[k] = fc
        current_a[k] = cap * (v_amp - v_start) / ts
    s[S_VAMP] = v_amp
    s[S_UP] = u_p
    s[S_VP] = v_p
    s[S_US] = u_s
    s[S_VS] = v_s
    s[S_YSENS] = y_sens


_GOLDEN = 0x9E3779B97F4A7C15
_MIX1 = 0xBF58476D1CE4E5B9
_MIX2 = 0x94D049BB133111EB
_TWO53_INV = 1.0 / 9007199254740992.0


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on uint64 arrays (numpy array arithmetic wraps modulo 2^64)."""
    x = x + np.uint64(_GOLDEN)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(_MIX1)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(_MIX2)
    return x ^ (x >> np.uint64(31))


def counter_normals_numpy(seed: int, first_index: int, n: int) -> np.ndarray:
    """Standard normal deviates for samples first_index … first_index+n−1 (Box–Muller).

    Each value depends only on (seed, absolute sample index), so any block split gives the same
    samples. Plain-numpy reference of `counter_normals`.
    """
    idx = np.arange(first_index, first_index + n, dtype=np.uint64)
    pair = idx >> np.uint64(1)
    key = _splitmix64(np.full(n, np.uint64(seed & 0xFFFFFFFFFFFFFFFF)))
    h1 = _splitmix64((pair << np.uint64(1)) ^ key)
    h2 = _splitmix64(((pair << np.uint64(1)) | np.uint64(1)) ^ key)
    # 53-bit uniforms in (0, 1] and [0, 1); even samples take r·cos θ, odd ones r·sin θ.
    u1 = ((h1 >> np.uint64(11)).astype(np.float64) + 1.0) * _TWO53_INV
    u2 = (h2 >> np.uint64(11)).astype(np.float64) * _TWO53_INV
    rad = np.sqrt(-2.0 * np.log(u1))
    theta = 2.0 * np.pi * u2
    odd = (idx & np.uint64(1)).astype(bool)
    return np.where(odd, rad * np.sin(theta), rad * np.cos(theta))


@njit(cache=True)
def _mix_scalar(x: np.uint64) -> np.uint64:
    x = x + np.uint64(_GOLDEN)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(_MIX1)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(_MIX2)
    return x ^ (x >> np.uint64(31))


@njit(cache=True)
def _counter_normals_jit(seed: np.uint64, first_index: np.uint64, out: np.ndarray) -> None:
    key = _mix_scalar(seed)
    one = np.uint64(1)
    rad = 0.0
    theta = 0.0
    for k in range(out.shape[0]):
        idx = first_index + np.uint64(k)
        odd = (idx & one) == one
        if k == 0 or not odd:
            pair = idx >> one
            h1 = _mix_scalar((pair << one) ^ key)
            h2 = _mix_scalar(((pair << one) | one) ^ key)
            u1 = (float(h1 >> np.uint64(11)) + 1.0) * _TWO53_INV
            u2 = float(h2 >> np.uint64(11)) * _TWO53_INV
            rad = math.sqrt(-2.0 * math.log(u1))
            theta = 2.0 * math.pi * u2
        out[k] = rad * math.sin(theta) if odd else rad * math.cos(theta)


def counter_normals(seed: int, first_index: int, n: int) -> np.ndarray:
    """Compiled `counter_normals_numpy` (same values): normals for samples first_index…+n−1."""
    out = np.empty(n)
    _counter_normals_jit(np.uint64(seed & 0xFFFFFFFFFFFFFFFF), np.uint64(first_index), out)
    return out
