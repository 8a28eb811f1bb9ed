"""The per-sample loop of the time-domain model, compiled with numba (plain Python is `.py_func`).

`step_block` advances the whole chain over a block of samples. It is written once; numba compiles
it (`@njit(cache=True)`, lazily on first call) and `step_block.py_func` is the very same equations
run by the Python interpreter — the benchmark's baseline and the reference the tests compare to.
The constitutive laws are laws.py's functions (one copy, compiled here); `contact_substep` is the
one mechanical sub-step, called by step_block and by the separation detector's model bank and
held-contact reference (app/detection/), which pass `held=True` for a contact that may pull.

Equations (SI inside: m, N, kg, s, V; each sample is split into n_sub equal sub-steps of dt, the
input held constant over the sample — zero-order hold, as the DAQ's AO does):

Amplifier (per sub-step): target V* = clamp(g·v_in, V_lo, V_hi) (0 V when disabled);
    first-order bandwidth, exact for a held target: V' = V + (V* − V)·(1 − e^(−2π·f_bw·dt));
    slew limit into the PZT's capacitance: |V' − V| <= (I_max/C)·dt; current i = C·dV/dt.
Hysteresis (Prandtl–Ishlinskii, rate independent): z_i <- clamp(z_i, V − r_i, V + r_i),
    H = w_0·V + Σ w_i·z_i − H_ref; free stroke x0 = d·H.
Base behind the stack (mass m_b on the preload path's mount k_h, rest b set by the screw):
    m_b·ü_b = k_h·(b − u_b) − c_h·u̇_b − F_c.
The stack: stiff and massless, it imposes x0 between the base and its end, u_e = u_b + x0.
Contact spring (the stack, its tip and the lever's input compliance in series, unilateral),
    δ = u_b + x0 − u_s: F_c = k_c·δ·(1 + α·δ̇) if δ > 0, clipped at 0 (it cannot pull); with a
    contact exponent n ≠ 1 the elastic part is F_r·(k_c·δ/F_r)^n (laws.contact_force_n).
Stage (mass M): M·ü_s = F_c − F_s(u_s) − c_s·u̇_s − F_f·u̇_s/(|u̇_s| + v_f),
    F_s(u) = k1·u + k2·u·|u| + κ_s·max(u, 0)^1.5 (NSM plus the preload path).
Integrator: semi-implicit (symplectic) Euler — velocities first, with the linear damping and the
    linearised friction taken implicitly (stable for any dt), then positions with the new
    velocities. The stiff stack is in series with the soft lever input, so the contact spring
    stays soft and the fastest mode of the chain under 1 kHz (ω·dt < 0.1 at 100 kHz).
Sensor: first-order low-pass of the true output (time constant τ = 1/(2π·f_s)), discretised
    exactly for an input linear between samples: y_k = y_{k−1} + a·(x_{k−1} − y_{k−1})
    + b·(x_k − x_{k−1}), a = 1 − e^(−T/τ), b = 1 − a·τ/T; the white noise is added outside
    (counter-based, block-size invariant).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from numba import njit

from sim_device.model import laws
from sim_device.model.layout import (  # noqa: F401  (re-exported: the kernel's array layout)
    CONTACT_REFERENCE_FORCE_N,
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
    P_ACR,
    P_ALPHA,
    P_ASENS,
    P_BASE,
    P_BSENS,
    P_CAP,
    P_CH,
    P_CR,
    P_CS,
    P_D,
    P_DT,
    P_ENABLED,
    P_FF,
    P_FST,
    P_GAIN,
    P_GCR,
    P_HREF,
    P_IVST,
    P_K1,
    P_K2,
    P_KC,
    P_KH,
    P_KR,
    P_KS,
    P_LEVER,
    P_LIN,
    P_M,
    P_MB,
    P_MODE,
    P_MR,
    P_NC,
    P_NSUB,
    P_SIGMA,
    P_SLEW,
    P_SST,
    P_TS,
    P_UPREF,
    P_VF,
    P_VHI,
    P_VLO,
    P_XREF,
    S_CREEP,
    S_UB,
    S_UR,
    S_US,
    S_VAMP,
    S_VB,
    S_VR,
    S_VS,
    S_X0,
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


# The laws, compiled once here (laws.py is their only copy).
_spring = njit(cache=True, inline="always")(laws.stage_spring_n)
_contact_force = njit(cache=True, inline="always")(laws.contact_force_n)
_damped_velocity = njit(cache=True, inline="always")(laws.damped_velocity)
_friction_magnitude = njit(cache=True, inline="always")(laws.friction_magnitude_n)
_mode_force = njit(cache=True, inline="always")(laws.mode_coupling_force_n)
_crept_stroke = njit(cache=True, inline="always")(laws.crept_stroke)
_viscous_velocity = njit(cache=True, inline="always")(laws.viscous_velocity)
_pi_step = njit(cache=True, inline="always")(laws.pi_step)
_amplifier_target = njit(cache=True, inline="always")(laws.amplifier_target_v)
_amplifier_step = njit(cache=True, inline="always")(laws.amplifier_step_v)
_sensor_step = njit(cache=True, inline="always")(laws.sensor_step_um)


@njit(cache=True, inline="always")
def pi_free_stroke(v_amp: float, z: np.ndarray, r: np.ndarray, w: np.ndarray, lin: float,
                   h_ref: float, d_eff: float) -> float:
    """Prandtl–Ishlinskii hysteresis: update the plays z at voltage v_amp, return the free stroke, m.

    x0 = d·H(V) with H from laws.pi_step. Shared by step_block and the detector's members.
    """
    return d_eff * _pi_step(v_amp, z, r, w, lin, h_ref)


@njit(cache=True, inline="always")
def contact_substep(x0: float, dx0: float, u_b: float, v_b: float, u_s: float, v_s: float,
                    dt: float, kh: float, mb_dt: float, inv_b: float, kc: float, alpha: float,
                    n_exp: float, ms_dt: float, cs: float, k1: float, k2: float, ks: float,
                    ff: float, vf: float, fst: float, ivst: float, sst: float, base: float,
                    f_ext: float, held: bool) -> tuple[float, float, float, float, float]:
    """One sub-step dt of the base and the stage; returns (u_b, v_b, u_s, v_s, F_c).

    x0: the stack's free stroke, dx0 its rate; the base at u_b behind the stack, its end at
    u_b + x0; mb_dt = m_b/dt, inv_b = 1/(m_b/dt + c_h), ms_dt = M/dt. `held`: the contact may
    pull (the detector's held-contact reference). kc = 0 leaves the base and the stage each on its
    own (the detector's free-PZT shadow). The one copy of the mechanics: step_block and the
    detector's model bank and reference (app/detection/) call it.
    """
    fc = _contact_force(u_b + x0 - u_s, v_b + dx0 - v_s, kc, alpha, held, n_exp,
                         CONTACT_REFERENCE_FORCE_N)
    # Base on its mount: implicit viscous damping, no friction.
    v_b = _viscous_velocity(v_b, kh * (base - u_b) - fc, mb_dt, inv_b)
    # Stage: hardening spring explicit; damping and linearised friction implicit.
    # (friction's magnitude at the step's start velocity: Stribeck's curve, F_f when fst = 0)
    # (f_ext: a force from outside the chain on the stage, the output mode's F_r, or 0)
    v_s = _damped_velocity(v_s, fc - _spring(u_s, k1, k2, ks) + f_ext, ms_dt, cs,
                           _friction_magnitude(v_s, ff, fst, ivst, sst), vf)
    u_b += v_b * dt
    u_s += v_s * dt
    return u_b, v_b, u_s, v_s, fc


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
    kh = p[P_KH]
    mb = p[P_MB]
    ch = p[P_CH]
    kc = p[P_KC]
    alpha = p[P_ALPHA]
    n_exp = p[P_NC]
    m_s = p[P_M]
    cs = p[P_CS]
    k1 = p[P_K1]
    k2 = p[P_K2]
    ks = p[P_KS]
    ff = p[P_FF]
    vf = p[P_VF]
    fst = p[P_FST]
    ivst = p[P_IVST]
    sst = p[P_SST]
    # the output mode (a mass on a spring and damper to the stage that the sensor looks at)
    mode_on = p[P_MR] > 0.0
    k_r = p[P_KR]
    c_r = p[P_CR]
    inv_mr_dt = dt / p[P_MR] if mode_on else 0.0
    # the stack's creep (a lag of the free stroke, G of it)
    g_creep = p[P_GCR]
    a_creep = p[P_ACR]
    creep_on = g_creep > 0.0
    c_creep = s[S_CREEP]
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
    mb_dt = mb / dt
    inv_b = 1.0 / (mb_dt + ch)
    ms_dt = m_s / dt
    inv_dt = 1.0 / dt
    cap_per_ts = cap / ts

    v_amp = s[S_VAMP]
    u_b = s[S_UB]
    v_b = s[S_VB]
    x0 = s[S_X0]
    u_s = s[S_US]
    v_s = s[S_VS]
    y_sens = s[S_YSENS]
    u_r = s[S_UR]
    v_r = s[S_VR]
    x_prev = s[S_XPREV]
    fc = 0.0
    for k in range(drive.shape[0]):
        v_start = v_amp
        target = 0.0
        x0_held = drive[k] * 1e-6
        if not free_stroke_mode:
            target = _amplifier_target(drive[k], gain, enabled, v_lo, v_hi)
        for _ in range(n_sub):
            x0_prev = x0
            if free_stroke_mode:
                x0 = x0_held
            else:
                # Amplifier: first-order response to the held target, then the slew limit.
                v_amp = _amplifier_step(v_amp, target, a_bw, slew)
                # Prandtl–Ishlinskii plays on the amplifier output.
                x0 = pi_free_stroke(v_amp, z, r, w, lin, h_ref, d_eff)
                if creep_on:
                    x0, c_creep = _crept_stroke(x0, c_creep, g_creep, a_creep)
            f_r = _mode_force(u_s, v_s, u_r, v_r, k_r, c_r) if mode_on else 0.0
            u_b, v_b, u_s, v_s, fc = contact_substep(
                x0, (x0 - x0_prev) * inv_dt, u_b, v_b, u_s, v_s, dt, kh, mb_dt, inv_b, kc, alpha,
                n_exp, ms_dt, cs, k1, k2, ks, ff, vf, fst, ivst, sst, base, f_r, False)
            if mode_on:
                v_r -= f_r * inv_mr_dt
                u_r += v_r * dt
        x_out = lever * ((u_r if mode_on else u_s) - x_ref) * 1e6
        # Sensor: exact discretisation of the first-order low-pass for an input varying
        # linearly between samples (first-order hold), so a ramp lags by exactly 1/(2π·f_c).
        y_sens = _sensor_step(y_sens, x_prev, x_out, a_sens, b_sens)
        x_prev = x_out
        # White noise: a function of (seed, absolute sample index) only.
        h = _mix_scalar((first + np.uint64(k)) ^ key)
        out[O_AMP, k] = v_amp
        out[O_PZT, k] = (u_b + x0 - up_ref) * 1e6
        out[O_DISP, k] = x_out
        out[O_SENS, k] = y_sens + sigma * table[h & mask]
        out[O_FORCE, k] = fc
        out[O_CURRENT, k] = cap_per_ts * (v_amp - v_start)
        contact[k] = fc > 0.0
    s[S_VAMP] = v_amp
    s[S_UB] = u_b
    s[S_VB] = v_b
    s[S_X0] = x0
    s[S_US] = u_s
    s[S_VS] = v_s
    s[S_YSENS] = y_sens
    s[S_UR] = u_r
    s[S_VR] = v_r
    s[S_CREEP] = c_creep
    s[S_XPREV] = x_prev


@contextmanager
def interpreted() -> Iterator[None]:
    """Within this block the module's kernels run in the Python interpreter (numba's .py_func).

    step_block calls the helpers through the module's globals, so swapping all of them makes the
    whole chain plain Python: the benchmark's baseline and the tests' reference.
    """
    g = globals()
    names = ("step_block", "pi_free_stroke", "contact_substep", "_spring", "_contact_force",
             "_damped_velocity", "_friction_magnitude", "_mode_force", "_crept_stroke", "_viscous_velocity", "_pi_step", "_amplifier_target",
             "_amplifier_step", "_sensor_step")
    saved = {n: g[n] for n in names}
    try:
        for n in names:
            g[n] = saved[n].py_func
        yield
    finally:
        g.update(saved)


def flush_stale_cache(functions: tuple[object, ...], sources: tuple[str, ...],
                      stamp_name: str) -> None:
    """Drop the compiled on-disk cache of `functions` when any of `sources` has changed.

    numba's cache is keyed on the file a function lives in; functions inlined from another file
    (laws.py here, this kernel in the detector's) would otherwise leave a stale compiled copy
    after an edit there. A stamp of those sources' contents beside the cache decides.
    """
    import hashlib
    import os

    first = functions[0]
    path = getattr(getattr(first, "_cache", None), "cache_path", None)
    if not path:
        return
    h = hashlib.sha256()
    for src in sources:
        with open(src, "rb") as fh:
            h.update(fh.read())
    digest = h.hexdigest()
    stamp = os.path.join(path, stamp_name)
    try:
        with open(stamp, encoding="ascii") as fh:
            if fh.read().strip() == digest:
                return
    except OSError:
        pass
    for fn in functions:
        cache = getattr(fn, "_cache", None)
        if cache is not None:
            cache.flush()
    try:
        os.makedirs(path, exist_ok=True)
        with open(stamp, "w", encoding="ascii") as fh:
            fh.write(digest)
    except OSError:  # a read-only install: the cache is then numba's own business
        pass


#: The sources this module's compiled functions inline (laws.py): a change there drops the cache.
LAW_SOURCES = (laws.__file__,)
flush_stale_cache((step_block, pi_free_stroke, contact_substep, _spring, _contact_force,
                   _damped_velocity, _friction_magnitude, _mode_force, _crept_stroke, _viscous_velocity, _pi_step, _amplifier_target,
                   _amplifier_step, _sensor_step), LAW_SOURCES,
                  "kernel.laws.sha256")
