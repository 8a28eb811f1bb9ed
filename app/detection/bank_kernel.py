"""The model bank's per-sample loop, compiled with numba (see app/detection/bank.py).

Each member is the calibrated two-body model (sim_device.model) at one preload of a ladder around
the estimate, driven by the MEASURED amplifier voltage. The equations are not copied: the
hysteresis and the contact sub-step are the model kernel's own functions (`pi_free_stroke`,
`contact_substep`, and the structure terms' laws: `_crept_stroke`, `_mode_force`), inlined
here; a stage file with structure (docs/model.md: creep, an output mode, a power-law contact,
stiction) is stepped with it. Per member step (d raw samples boxcar-averaged into one):

    x0 = d_eff·(w_0·V̄ + Σ w_i·play_{r_i}(V̄) − H_ref)          (one hysteresis, shared;
                                                                 then the creep lag, shared)
    (u_b, v_b, u_s, v_s, F_c) ← n_sub × contact_substep(x0, …)    (base, stage; unilateral;
                                                                 the output mode u_r with it)
    x = lever·(u_r or u_s − x_ref)·1e6 + c_j;  y += (x_prev − y)·a + (x − x_prev)·b  (sensor)
    ŷ = y − (y − y_prev)·(d − 1)/(2d)                             (mean over the d raw samples)
    e_j = ȳ − ŷ;  L_j ← L0_j + λ·(L_j − L0_j) − e_j²/(2σ²τ)       (log-likelihood, forgetting
                                                                 towards the prior L0_j; τ the
                                                                 best member's innovation
                                                                 correlation time, AR(1), when
                                                                 C_TAU_MAX > 1, else 1)
    observer: u_s, y, x_prev += g·e_j (and the base u_b with them while in contact)
    zeroing: while V̄ stays within C_ZERO_DV of the run's first voltage, c_j is the running mean
    of the innovation (the sensor's zero), and nothing is learned

The posterior weight of member j is w_j ∝ exp(L_j); P(separated) = Σ_j w_j·[F_c,j = 0]. σ² is
the running mean square of the best member's innovation, floored. Events: P(separated) above
the onset level opens one, below it for the quiet time closes it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from numba import njit

from sim_device.model.kernel import _crept_stroke, _mode_force, contact_substep, pi_free_stroke

# Member parameters (per row of the (n_members, N_MP) array)
M_DT, M_NSUB, M_KH, M_MBDT, M_INVB, M_KC, M_ALPHA, M_MSDT, M_CS = 0, 1, 2, 3, 4, 5, 6, 7, 8
M_K1, M_K2, M_KS, M_FF, M_VF, M_BASE, M_LEVER, M_XREF, M_PRELOAD, M_PRIOR, M_UPREF = (
    9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19)
M_NC = 20  # the contact law's exponent (1: linear)
M_FST, M_IVST = 21, 22  # the friction's stiction excess, N; 1/(Stribeck velocity), s/m
# the output mode: dt/m_r (0: no mode), its spring k_r (N/m) and damper c_r (N·s/m)
M_MODE_DT_M, M_KR, M_CR = 23, 24, 25
M_SST = 26  # the Stribeck curve's shape exponent
N_MP = 27
# Member state (per row of the (n_members, N_MS) array)
Q_UB, Q_VB, Q_US, Q_VS, Q_Y, Q_XPREV, Q_FC, Q_OFFSET, Q_SEP_SINCE, Q_LL, Q_ACTIVE = (
    0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10)
Q_X0 = 11  # the free stroke of the member's last step, m (its rate enters the contact damping)
Q_UR, Q_VR = 12, 13  # the output mode's mass (position in the stage's coordinate, velocity)
N_MS = 14
# Shared configuration
C_D, C_DLIN, C_HREF, C_ASENS, C_BSENS, C_LAMBDA, C_GAIN, C_S2_ALPHA, C_S2_FLOOR = (
    0, 1, 2, 3, 4, 5, 6, 7, 8)
C_ON, C_QUIET, C_WARM, C_MAX_EVENT, C_Y_LOW, C_Y_HIGH, C_LIN, C_ZERO_DV = (
    9, 10, 11, 12, 13, 14, 15, 16)
C_WINDOW, C_PRUNE_K, C_MIN_GAP = 17, 18, 19
C_TAU_MAX = 20  # the largest correlation time the likelihood is deflated by, steps (<= 1: off)
C_GCR, C_ACR = 21, 22  # the stack's creep: its fraction G, its lag's coefficient per step
N_CFG = 23
# Shared state
S_K, S_ACC_N, S_ACC_Y, S_ACC_V, S_ACC_SAT, S_S2, S_IN_EVENT, S_EV_START, S_EV_ALARM = (
    0, 1, 2, 3, 4, 5, 6, 7, 8)
S_EV_LAST, S_EV_PEAK, S_EV_GAP, S_EV_FIT, S_PSEP, S_BEST, S_FIT2, S_VALID_STEPS = (
    9, 10, 11, 12, 13, 14, 15, 16)
S_ZEROING, S_ZERO_N, S_V_START, S_LO, S_HI, S_MOVED_K = 17, 18, 19, 20, 21, 22
# the best member's last innovation and the running lag-1 product of its innovations (their
# correlation time, which deflates the members' log-likelihoods)
S_E_PREV, S_C1, S_TAU = 23, 24, 25
S_CREEP = 26  # the creep lag's state (the lagged free stroke), m
N_ST = 27
# Output rows: one per onset (kind 1) or completion (kind 2)
O_KIND, O_START_K, O_END_K, O_ALARM_K, O_PEAK, O_GAP, O_BEST, O_FIT = 0, 1, 2, 3, 4, 5, 6, 7
N_OUT = 8
# Trace columns (diagnostics, one row per member step): ȳ, ŷ_best, P(sep), best, σ
N_TRACE = 5


@njit(cache=True, error_model="numpy", inline="always")
def _member_step(x0: float, mps: np.ndarray, qs: np.ndarray, j: int, a_s: float, b_s: float,
                 mid: float) -> float:
    """Advance member j by one step at the held free stroke x0; return its predicted ȳ, µm.

    (2-D indexing throughout: a row view per member and step costs reference counting.)
    """
    u_b = qs[j, Q_UB]
    v_b = qs[j, Q_VB]
    u_s = qs[j, Q_US]
    v_s = qs[j, Q_VS]
    dt = mps[j, M_DT]
    fc = 0.0
    n_sub = int(mps[j, M_NSUB])
    # x0 is held over the step; its rate over the step enters the contact damping, as in the
    # model (where x0 moves with the amplifier within the step)
    dx0 = (x0 - qs[j, Q_X0]) / (dt * n_sub)
    # the output mode, as the model's step_block has it (the sensor then looks at its mass)
    dt_m = mps[j, M_MODE_DT_M]
    mode_on = dt_m > 0.0
    u_r = qs[j, Q_UR]
    v_r = qs[j, Q_VR]
    for _ in range(n_sub):
        f_r = _mode_force(u_s, v_s, u_r, v_r, mps[j, M_KR], mps[j, M_CR]) if mode_on else 0.0
        u_b, v_b, u_s, v_s, fc = contact_substep(
            x0, dx0, u_b, v_b, u_s, v_s, dt, mps[j, M_KH], mps[j, M_MBDT], mps[j, M_INVB],
            mps[j, M_KC], mps[j, M_ALPHA], mps[j, M_NC], mps[j, M_MSDT], mps[j, M_CS],
            mps[j, M_K1], mps[j, M_K2], mps[j, M_KS], mps[j, M_FF], mps[j, M_VF],
            mps[j, M_FST], mps[j, M_IVST], mps[j, M_SST], mps[j, M_BASE], f_r, False)
        if mode_on:
            v_r -= f_r * dt_m
            u_r += v_r * dt
    qs[j, Q_X0] = x0
    qs[j, Q_UR] = u_r
    qs[j, Q_VR] = v_r
    x_out = (mps[j, M_LEVER] * ((u_r if mode_on else u_s) - mps[j, M_XREF]) * 1e6
             + qs[j, Q_OFFSET])
    y_old = qs[j, Q_Y]
    y_new = y_old + (qs[j, Q_XPREV] - y_old) * a_s + (x_out - qs[j, Q_XPREV]) * b_s
    qs[j, Q_UB] = u_b
    qs[j, Q_VB] = v_b
    qs[j, Q_US] = u_s
    qs[j, Q_VS] = v_s
    qs[j, Q_Y] = y_new
    qs[j, Q_XPREV] = x_out
    qs[j, Q_FC] = fc
    return y_new - (y_new - y_old) * mid


@njit(cache=True, error_model="numpy")
def _bank_step(ybar: float, vbar: float, valid: bool, cfg: np.ndarray, mps: np.ndarray,
               qs: np.ndarray, z: np.ndarray, r: np.ndarray, w: np.ndarray, st: np.ndarray,
               out: np.ndarray, n_out: int, trace: np.ndarray) -> int:
    k = st[S_K]
    d = cfg[C_D]
    mid = (d - 1.0) / (2.0 * d)
    x0 = pi_free_stroke(vbar, z, r, w, cfg[C_LIN], cfg[C_HREF], cfg[C_DLIN])
    if cfg[C_GCR] > 0.0:
        # the stack's creep, as the model's (shared by every member, as the hysteresis is);
        # its lag starts settled at the first step's stroke
        if k == 0:
            st[S_CREEP] = x0
        x0, st[S_CREEP] = _crept_stroke(x0, st[S_CREEP], cfg[C_GCR], cfg[C_ACR])
    n_m = mps.shape[0]
    # the active members lie in [lo, hi] (all of them until the window applies)
    lo = int(st[S_LO])
    hi = int(st[S_HI])
    s2 = st[S_S2]
    # Innovations correlated over τ steps carry one sample's worth of evidence per τ steps: the
    # members' log-likelihoods grow by e²/(2σ²τ), not e²/(2σ²) (what the model misses is slow,
    # and counted sample by sample it would outweigh the preload's prior many times over).
    inv2s2 = 0.5 / (s2 * st[S_TAU])
    lam = cfg[C_LAMBDA]
    g = cfg[C_GAIN]
    # Zeroing: while the drive still rests at its starting voltage, each member's output is
    # re-zeroed on the running mean of its innovation (the sensor's zero is the rig's).
    zeroing = st[S_ZEROING] > 0.5
    if zeroing and abs(vbar - st[S_V_START]) > cfg[C_ZERO_DV]:
        zeroing = False
        st[S_ZEROING] = 0.0
    if zeroing and valid:
        st[S_ZERO_N] += 1.0
    learn = valid and k >= cfg[C_WARM] and not zeroing
    best = 0
    best_ll = -1e300
    best_e = 0.0
    for j in range(lo, hi + 1):
        if qs[j, Q_ACTIVE] < 0.5:
            continue
        yhat = _member_step(x0, mps, qs, j, cfg[C_ASENS], cfg[C_BSENS], mid)
        e = ybar - yhat
        if learn:
            prior = mps[j, M_PRIOR]
            qs[j, Q_LL] = prior + lam * (qs[j, Q_LL] - prior) - e * e * inv2s2
        if zeroing and valid:
            dz = e / st[S_ZERO_N]
            qs[j, Q_OFFSET] += dz
            qs[j, Q_Y] += dz
            qs[j, Q_XPREV] += dz
        elif valid:
            # Observer: pull the member's stage (and the PZT with it while in contact) onto the
            # measured path, g of the innovation per step; the sensor filter's states move too.
            corr = g * e
            du = corr / (mps[j, M_LEVER] * 1e6)
            qs[j, Q_US] += du
            qs[j, Q_UR] += du  # the output mode with it (its deflection kept)
            if qs[j, Q_FC] > 0.0:
                qs[j, Q_UB] += du
            qs[j, Q_Y] += corr
            qs[j, Q_XPREV] += corr
        if qs[j, Q_FC] > 0.0:
            qs[j, Q_SEP_SINCE] = -1.0
        elif qs[j, Q_SEP_SINCE] < 0.0:
            qs[j, Q_SEP_SINCE] = k
        if qs[j, Q_LL] > best_ll:
            best_ll = qs[j, Q_LL]
            best = j
            best_e = e
    # Keep the log-likelihoods relative to the best (differences, and so the weights, are
    # unchanged: every active member shifts by the same amount), so a member that leaves the
    # active window keeps a value comparable with the others'.
    for j in range(lo, hi + 1):
        if qs[j, Q_ACTIVE] > 0.5:
            qs[j, Q_LL] -= best_ll
    best_ll = 0.0
    # Posterior weights and the probability of separation.
    wsum = 0.0
    psep = 0.0
    for j in range(lo, hi + 1):
        dl = qs[j, Q_LL] - best_ll
        if dl < -40.0 or qs[j, Q_ACTIVE] < 0.5:  # weight below 4e-18: nothing to add
            continue
        wj = math.exp(dl)
        wsum += wj
        if qs[j, Q_FC] <= 0.0:
            psep += wj
    psep /= wsum
    if valid:
        a2 = cfg[C_S2_ALPHA]
        s2 = (1.0 - a2) * s2 + a2 * best_e * best_e
        if s2 < cfg[C_S2_FLOOR]:
            s2 = cfg[C_S2_FLOOR]
        st[S_S2] = s2
        st[S_FIT2] = (1.0 - a2) * st[S_FIT2] + a2 * best_e * best_e
        if cfg[C_TAU_MAX] > 1.0:
            # AR(1) estimate of the innovation's integrated correlation time, (1+ρ)/(1−ρ)
            st[S_C1] = (1.0 - a2) * st[S_C1] + a2 * best_e * st[S_E_PREV]
            rho = st[S_C1] / st[S_FIT2] if st[S_FIT2] > 0.0 else 0.0
            rho = 0.0 if rho < 0.0 else rho
            tau = (1.0 + rho) / (1.0 - rho) if rho < 1.0 else cfg[C_TAU_MAX]
            st[S_TAU] = tau if tau < cfg[C_TAU_MAX] else cfg[C_TAU_MAX]
        st[S_E_PREV] = best_e
        st[S_VALID_STEPS] += 1.0
    st[S_PSEP] = psep
    st[S_BEST] = best
    # Active window: once the fit has settled, only the members within C_WINDOW rungs of the
    # best are stepped; a rung re-entering the window starts from the best member's state
    # (moved by the difference of their operating points) with the likelihood it had when it
    # left the window (at most 10 below the best's).
    win = cfg[C_WINDOW]
    # The settle time counts from the first step the drive leaves its starting voltage: a run
    # that rests at 0 V says nothing about the preload, and the window must not narrow on the
    # prior alone.
    if st[S_MOVED_K] < 0.0 and abs(vbar - st[S_V_START]) > 0.5:
        st[S_MOVED_K] = k
    if win > 0.0 and st[S_MOVED_K] >= 0.0 and k - st[S_MOVED_K] >= cfg[C_PRUNE_K]:
        new_lo = max(0, best - int(win))
        new_hi = min(n_m - 1, best + int(win))
        for j in range(min(lo, new_lo), max(hi, new_hi) + 1):
            inside = new_lo <= j <= new_hi
            if inside and qs[j, Q_ACTIVE] < 0.5:
                qs[j, Q_US] = qs[best, Q_US] - mps[best, M_XREF] + mps[j, M_XREF]
                qs[j, Q_UB] = qs[best, Q_UB] - mps[best, M_UPREF] + mps[j, M_UPREF]
                qs[j, Q_VS] = qs[best, Q_VS]
                qs[j, Q_VB] = qs[best, Q_VB]
                qs[j, Q_X0] = qs[best, Q_X0]
                qs[j, Q_Y] = qs[best, Q_Y]
                qs[j, Q_XPREV] = qs[best, Q_XPREV]
                qs[j, Q_FC] = qs[best, Q_FC]
                qs[j, Q_OFFSET] = qs[best, Q_OFFSET]
                qs[j, Q_SEP_SINCE] = qs[best, Q_SEP_SINCE]
                # its likelihood is the one it had when it left the window (it was far then)
                if qs[j, Q_LL] > -10.0:
                    qs[j, Q_LL] = -10.0
                qs[j, Q_ACTIVE] = 1.0
            elif not inside:
                qs[j, Q_ACTIVE] = 0.0
        st[S_LO] = new_lo
        st[S_HI] = new_hi
    # the stage ahead of the stack's end (base + free stroke), µm at the output
    gap = (qs[best, Q_US] - qs[best, Q_UB] - x0) * mps[best, M_LEVER] * 1e6
    # No new event from the model alone: the step's measurement must be usable (not at a rail).
    # Nor before the drive has moved for C_WARM steps: at rest the fit is the prior's, not the
    # data's (and a model at an untightened preload rests with its assembly clearance open).
    sep_now = (psep > cfg[C_ON] and st[S_MOVED_K] >= 0.0 and k - st[S_MOVED_K] >= cfg[C_WARM]
               and (valid or st[S_IN_EVENT] > 0.5))
    if st[S_IN_EVENT] < 0.5:
        # An event opens once the best member's contact has opened by at least C_MIN_GAP: a
        # model a rung away from the truth near the threshold lifts off by a few hundredths of
        # a µm at edges where the stage stays put; a real flight of 0.2 ms opens microns.
        if sep_now and gap >= cfg[C_MIN_GAP]:
            st[S_IN_EVENT] = 1.0
            since = qs[best, Q_SEP_SINCE]
            start = since if (0.0 <= since <= k) else k
            st[S_EV_START] = start
            st[S_EV_ALARM] = k
            st[S_EV_LAST] = k
            st[S_EV_PEAK] = psep
            st[S_EV_GAP] = gap if gap > 0.0 else 0.0
            st[S_EV_FIT] = math.sqrt(st[S_FIT2])
            row = out[n_out]
            row[O_KIND] = 1.0
            row[O_START_K] = start
            row[O_END_K] = -1.0
            row[O_ALARM_K] = k
            row[O_PEAK] = psep
            row[O_GAP] = st[S_EV_GAP]
            row[O_BEST] = best
            row[O_FIT] = st[S_EV_FIT]
            n_out += 1
    else:
        if sep_now:
            st[S_EV_LAST] = k
            if psep > st[S_EV_PEAK]:
                st[S_EV_PEAK] = psep
            if gap > st[S_EV_GAP]:
                st[S_EV_GAP] = gap
        too_long = k - st[S_EV_START] >= cfg[C_MAX_EVENT]
        if k - st[S_EV_LAST] >= cfg[C_QUIET] or too_long:
            row = out[n_out]
            row[O_KIND] = 2.0
            row[O_START_K] = st[S_EV_START]
            row[O_END_K] = st[S_EV_LAST]
            row[O_ALARM_K] = st[S_EV_ALARM]
            row[O_PEAK] = st[S_EV_PEAK]
            row[O_GAP] = st[S_EV_GAP]
            row[O_BEST] = best
            row[O_FIT] = st[S_EV_FIT]
            n_out += 1
            st[S_IN_EVENT] = 0.0
    if trace.shape[0] > 0:
        t_i = int(k) % trace.shape[0]
        trace[t_i, 0] = ybar
        trace[t_i, 1] = ybar - best_e
        trace[t_i, 2] = psep
        trace[t_i, 3] = best
        trace[t_i, 4] = math.sqrt(s2)
    st[S_K] = k + 1.0
    return n_out


@njit(cache=True, error_model="numpy")
def bank_run_block(y_raw: np.ndarray, v_raw: np.ndarray, cfg: np.ndarray, mps: np.ndarray,
                   qs: np.ndarray, z: np.ndarray, r: np.ndarray, w: np.ndarray,
                   st: np.ndarray, out: np.ndarray, trace: np.ndarray) -> int:
    """Feed one block of raw samples; return the number of event rows written to out.

    Raw samples are averaged in groups of cfg[C_D] (a group may straddle blocks: the partial
    sums live in st), so any split of the stream into blocks gives the same decisions.
    """
    d = int(cfg[C_D])
    y_lo = cfg[C_Y_LOW]
    y_hi = cfg[C_Y_HIGH]
    n_out = 0
    for i in range(y_raw.shape[0]):
        y = y_raw[i]
        st[S_ACC_Y] += y
        st[S_ACC_V] += v_raw[i]
        st[S_ACC_N] += 1.0
        if y <= y_lo or y >= y_hi:
            st[S_ACC_SAT] = 1.0
        if int(st[S_ACC_N]) >= d:
            ybar = st[S_ACC_Y] / d
            vbar = st[S_ACC_V] / d
            valid = st[S_ACC_SAT] < 0.5
            st[S_ACC_Y] = 0.0
            st[S_ACC_V] = 0.0
            st[S_ACC_N] = 0.0
            st[S_ACC_SAT] = 0.0
            n_out = _bank_step(ybar, vbar, valid, cfg, mps, qs, z, r, w, st, out, n_out, trace)
    return n_out


@njit(cache=True, error_model="numpy")
def bank_prime(v_seq: np.ndarray, cfg: np.ndarray, mps: np.ndarray, qs: np.ndarray,
               z: np.ndarray, r: np.ndarray, w: np.ndarray) -> None:
    """Drive every member (and the shared hysteresis) through v_seq without learning or events."""
    d = cfg[C_D]
    mid = (d - 1.0) / (2.0 * d)
    for i in range(v_seq.shape[0]):
        x0 = pi_free_stroke(v_seq[i], z, r, w, cfg[C_LIN], cfg[C_HREF], cfg[C_DLIN])
        for j in range(mps.shape[0]):
            _member_step(x0, mps, qs, j, cfg[C_ASENS], cfg[C_BSENS], mid)


@contextmanager
def interpreted() -> Iterator[None]:
    """Within this block the bank's kernels (and the model functions they call) run in the
    Python interpreter (numba's .py_func): the benchmark's baseline."""
    g = globals()
    names = ("bank_run_block", "bank_prime", "_bank_step", "_member_step", "pi_free_stroke",
             "contact_substep")
    saved = {n: g[n] for n in names}
    try:
        for n in names:
            g[n] = saved[n].py_func
        yield
    finally:
        g.update(saved)


def _guard_stale_cache() -> None:
    """Drop this module's compiled cache when the model kernel's (or its laws') source changed:
    the bank inlines them from other files (sim_device.model.kernel.flush_stale_cache)."""
    from sim_device.model import kernel as model_kernel

    model_kernel.flush_stale_cache((bank_run_block, bank_prime, _bank_step, _member_step),
                                   (model_kernel.__file__, *model_kernel.LAW_SOURCES),
                                   "bank_kernel.model-kernel.sha256")


_guard_stale_cache()
