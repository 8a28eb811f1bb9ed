"""The detector's compiled per-block kernel (numba): decimate, predict, score, decide.

Everything here is a plain function over numpy arrays so numba can compile it; the state lives
in arrays owned by `app.detection.detector.StreamingDetector` and is carried exactly across
blocks (block-size invariant: the kernel walks the raw samples one by one, so any split of the
stream gives the same decisions).

Per decimated step k (D raw samples averaged, boxcar):
1. Hysteresis basis (Prandtl–Ishlinskii play operators): play_r[k] = clamp(play_r[k−1], V−r, V+r).
2. Contact model, a Hammerstein ARX fitted online by recursive least squares:
       y[k] = Σ_i a_i·y[k−i] + Σ_j b_j·V[k−j] + Σ_r c_r·play_r[k] + d + e[k]
   i.e. displacement driven by the amplifier voltage through the PZT's hysteresis and the
   coupled (in-contact) dynamics. While in contact e is small and white; once the stage leaves
   the retracting PZT it follows its own free dynamics and e turns positive (the stage is left
   ahead of where the contact model pulls it: measured − predicted > 0).
3. Standardised innovation ε = e / sqrt(s²·(1 + φᵀPφ)): the RLS predictive variance, so a
   regressor direction the model has not seen yet (first reversal, first edge) cannot alarm.
4. One-sided evidence: leaky single (v) and double (g) integrals of ε, normalised by their own
   running RMS in contact. v ~ the velocity mismatch, g ~ the gap between the stage and the
   contact model's trajectory; the leak (time constant tau) bounds the memory.
5. Decision with hysteresis: onset when max(v/σ_v, g/σ_g, ε/ε_scale) > h_on; the event starts
   where v last left zero (the change point); it ends after `quiet` steps with |ε| < h_end.
The RLS and the noise statistics learn only outside events and below a gate.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sim_device.model import kernel as _model_kernel
from sim_device.model.kernel import contact_substep, pi_free_stroke

# Indices into the float state vector `st`.
S_ACC_Y = 0
S_ACC_V = 1
S_ACC_N = 2
S_K = 3  # decimated steps done
S_S2 = 4  # EWMA of e²/(1+φPφ), µm²
S_SV2 = 5  # EWMA of v² in contact
S_SG2 = 6  # EWMA of g² in contact
S_V = 7
S_G = 8
S_LAST_NONPOS = 9  # last step where v <= 0 (change-point estimate)
S_IN_EVENT = 10
S_EV_START = 11
S_EV_LAST_ACTIVE = 12
S_EV_PEAK_SCORE = 13
S_EV_GAP = 14  # raw (µm) double integral of e during the event
S_EV_GAP_V = 15
S_EV_MAX_GAP = 16
S_EV_MAX_EPS = 17
S_EV_QUIET = 18
S_EV_MIN_EPS = 19  # most negative ε: the impact at re-contact
S_PREV_EPS = 20
S_EV_ALARM_K = 21
S_COOLDOWN = 22
S_Y_PREV = 23
S_V_PREV = 24
S_EV_STEPS = 25
S_DV_EWMA = 26  # EWMA of |ΔV| per step, V
S_LAST_EXCITED = 27  # last step with the input moving
S_LEARNED = 28  # excited steps learned so far
S_ACC_SAT = 29  # raw samples at a rail in the current decimation group
S_SAT = 30  # steps since the last saturated one
S_OE_Y = 31  # output-error simulation: displacement, µm
S_OE_R2 = 32  # EWMA of the output error² in contact, µm²
S_ACC_REF = 33  # sum of the reference's raw outputs in the current decimation group
S_REF_PREV = 34  # the reference's previous decimated output
S_REARM = 35  # steps of re-acquisition so far
S_REF_LAST_OK = 36  # last step where the reference agreed with the measurement
S_EV_CONFIRMED = 37  # 1 once the event is confirmed (reported)
S_DISCARDED = 38  # alarms the gap observer did not confirm
S_REF_ACC_V = 39  # reference input accumulator (V) and count
S_REF_ACC_N = 40
S_REF_OUT = 41  # the reference's latest output, µm
S_EV_CLOSED = 42  # 1 once the gap observer saw the gap close (the reference resynced there)
S_ACC_PZT = 43  # sum of the PZT end's sensor-filtered output over the decimation group, µm
S_PZT_AVG = 44  # ... its mean over the last complete group, µm
N_STATE = 46

# Indices into the float config vector `cfg`.
C_D = 0  # decimation factor
C_LAMBDA = 1  # RLS forgetting factor per decimated step
C_LEAK = 2  # leak of the v/g integrators per step
C_STAT_ALPHA = 3  # EWMA weight for the noise statistics
C_H_ON = 4
C_H_END = 5
C_QUIET = 6  # steps of quiet to end an event
C_GATE = 7  # |ε| gate for learning
C_WARM = 8  # steps before any alarm
C_EPS_SCALE = 9  # one-step ε is divided by this before joining the score
C_S2_FLOOR = 10
C_P_TRACE_MAX = 11
C_NA = 12
C_NB = 13
C_NPLAY = 14
C_COOLDOWN = 15  # steps after an event before learning resumes
C_MAX_EVENT = 16  # longest event, steps (then it is closed and learning resumes)
C_EXC_DV = 17  # |ΔV| per step (EWMA) above which the input counts as moving, V
C_EXC_HOLD = 18  # steps after the input stopped moving that are still learned (ringing)
C_MATURE = 19  # excited steps learned before any alarm
C_EXC_ALPHA = 20  # EWMA weight of the |ΔV| average
C_EVENT_WEIGHT = 21  # learning weight inside events and cooldowns
C_Y_LOW = 22  # sensor rails (µm, raw samples at or beyond them mark the step saturated)
C_Y_HIGH = 23
C_OE_GAIN = 24  # anchoring gain of the output-error simulation per step
C_IMPACT_SCALE = 25  # |ε| / this joins the score (two-sided: impacts)
C_OE_SCALE = 26  # output-error score divisor
C_REF_ON = 27  # 1: the held-contact reference (calibrated model) is used
C_REF_SCALE = 28  # reference score divisor
C_REF_GAIN = 29  # observer gain that keeps the reference on the measured path in contact
C_FS_D = 30  # decimated rate, Hz
C_REL_FLOOR = 31  # relative model-error floor (fraction of the predicted step)
C_REF_REL = 32  # the reference's timing floor (fraction of its own step)
C_ARX_ON = 33  # 1: the online ARX evidence joins the score
C_REARM_MAX = 34  # longest re-acquisition after an event, steps
C_CONFIRM_GAP = 35  # gap (µm) the gap observer must see before an alarm is reported
C_REF_GROUP = 36  # raw samples per reference step
C_FREE_TRUST = 37  # events shorter than this (steps) resync on the free PZT's state
C_REF_STAT_GATE = 38  # clip of the reference residual in its variance estimate (σ units)
C_SHADOW_ON = 39  # 1: the gap observer starts from the shadow PZT (free since the change point)
C_CLOSE_RESYNC = 40  # 1: the reference resyncs the moment the gap closes (not after the quiet)
C_SHADOW_MAX = 41  # the shadow PZT is used only if it has been free at most this many steps
C_REF_VGAIN = 42  # the reference observer's velocity gain factor
C_GAP_FILTERED = 43  # 1: the gap compares the PZT end through the sensor filter, group-averaged
C_HOLD = 44  # 1: the reference stays held until an alarm is confirmed (the gap uses the shadow)
N_CFG = 46

# The reference's statistics live after its mechanical state (app/detection/reference.py uses
# indices 0..4).
F_S2 = 8  # EWMA of the reference residual² in contact, µm²
N_REF_STATE = 12

# Output event columns (float64 matrix, one row per report).
O_KIND = 0  # 1 onset, 2 end
O_START_K = 1
O_END_K = 2
O_ALARM_K = 3
O_GAP_UM = 4
O_PEAK_SCORE = 5
O_MAX_EPS = 6
O_MIN_EPS = 7
N_OUT = 8


# ------------------------------------------------------------------------------------------------
# The held-contact reference (app/detection/reference.py builds its parameters from the model).
# Kept in this file on purpose: numba's on-disk cache of run_block is only invalidated by changes
# to this file, so everything run_block calls lives here and reads only constants defined here.
# ------------------------------------------------------------------------------------------------
# R_KH, R_MB, R_CH: the base's mount stiffness, mass and damping; R_KC: the contact spring.
R_DT, R_NSUB, R_D, R_LIN, R_HREF, R_KH, R_MB, R_CH, R_KC, R_ALPHA = range(10)
R_M, R_CS, R_K1, R_K2, R_KS, R_FF, R_VF, R_BASE, R_LEVER, R_XREF, R_ASENS, R_BSENS = range(10, 22)
R_GAP_SHADOW = 22  # not the model's: 1 when the gap observer's PZT is the shadow PZT (detector)
R_NC = 23  # the contact law's exponent (1: linear)
R_FST, R_IVST = 24, 25  # the friction's stiction excess, N; 1/(Stribeck velocity), s/m
R_SST = 26  # the Stribeck curve's shape exponent
N_RPAR = 27
# Q_UB, Q_VB: the base behind the stack (its end is at u_b + x0); Q_US, Q_VS: the stage.
Q_UB, Q_VB, Q_US, Q_VS, Q_Y, Q_XPREV = range(6)
N_RSTATE = 6
# The shadow PZT (free, no contact force), snapped to the reference's PZT while the reference
# agrees with the measurement: at an alarm it holds the PZT's free motion since the change point.
Q_SUP, Q_SVP = 6, 7
# The PZT end seen through the sensor's filter (as the stage is), for the gap observer.
Q_PY, Q_PXPREV = 9, 10
# The stack's free stroke of the last step, m.
Q_X0 = 11


@njit(cache=True)
def reference_step(v_amp: float, p: np.ndarray, q: np.ndarray, z: np.ndarray, r: np.ndarray,
                   w: np.ndarray, free_pzt: bool) -> float:  # pragma: no cover - numba
    """Advance the held-contact reference by one sample; return its output, µm.

    The model's own sub-step (sim_device.model.kernel.contact_substep) with `held=True`: the
    contact may pull. free_pzt (during an event): the base and the stack move on their own (no
    contact force) and the stage is not integrated — the stage is where the sensor says; at the
    event's end `reference_resync` puts the stage back at the measurement with the stack where
    it got to. The shadow base is always free (contact stiffness 0).
    """
    dt = p[R_DT]
    u_b, v_b, u_s, v_s = q[Q_UB], q[Q_VB], q[Q_US], q[Q_VS]
    # Rate-independent hysteresis on the (held) amplifier voltage: the model's own function.
    x0 = pi_free_stroke(v_amp, z, r, w, p[R_LIN], p[R_HREF], p[R_D])
    n_sub = int(p[R_NSUB])
    dx0 = (x0 - q[Q_X0]) / (dt * n_sub)  # its rate over the step (the contact's damping)
    kh, mb, ch, kc, alpha = p[R_KH], p[R_MB], p[R_CH], p[R_KC], p[R_ALPHA]
    n_exp = p[R_NC]
    mb_dt = mb / dt
    inv_b = 1.0 / (mb_dt + ch)
    ms_dt = p[R_M] / dt
    cs, k1, k2, ks = p[R_CS], p[R_K1], p[R_K2], p[R_KS]
    ff, vf, base = p[R_FF], p[R_VF], p[R_BASE]
    fst, ivst, sst = p[R_FST], p[R_IVST], p[R_SST]
    for _ in range(n_sub):
        # Shadow base, free of the stage (contact stiffness 0; its stage result is unused).
        sub, svb, _, _, _ = contact_substep(x0, 0.0, q[Q_SUP], q[Q_SVP], 0.0, 0.0, dt, kh,
                                            mb_dt, inv_b, 0.0, alpha, n_exp, ms_dt, cs, k1, k2,
                                            ks, ff, vf, fst, ivst, sst, base, 0.0, False)
        q[Q_SUP] = sub
        q[Q_SVP] = svb
        if free_pzt:
            u_b, v_b, _, _, _ = contact_substep(x0, 0.0, u_b, v_b, 0.0, 0.0, dt, kh, mb_dt, inv_b,
                                                0.0, alpha, n_exp, ms_dt, cs, k1, k2, ks, ff, vf,
                                                fst, ivst, sst, base, 0.0, False)
            continue
        u_b, v_b, u_s, v_s, _ = contact_substep(x0, dx0, u_b, v_b, u_s, v_s, dt, kh, mb_dt,
                                                inv_b, kc, alpha, n_exp, ms_dt, cs, k1, k2, ks,
                                                ff, vf, fst, ivst, sst, base, 0.0, True)
    q[Q_UB], q[Q_VB], q[Q_US], q[Q_VS] = u_b, v_b, u_s, v_s
    q[Q_X0] = x0
    x_out = p[R_LEVER] * (u_s - p[R_XREF]) * 1e6
    # Sensor: first-order low-pass, exact for an input linear between samples (first-order
    # hold): y += (x_prev − y)·a + (x − x_prev)·b, as the model's sensor.
    q[Q_Y] += (q[Q_XPREV] - q[Q_Y]) * p[R_ASENS] + (x_out - q[Q_XPREV]) * p[R_BSENS]
    q[Q_XPREV] = x_out
    # The stack's end (base + free stroke) through the same filter: the gap observer compares
    # like with like.
    x_pzt = p[R_LEVER] * ((q[Q_SUP] if p[R_GAP_SHADOW] > 0.5 else u_b) + x0 - p[R_XREF]) * 1e6
    q[Q_PY] += (q[Q_PXPREV] - q[Q_PY]) * p[R_ASENS] + (x_pzt - q[Q_PXPREV]) * p[R_BSENS]
    q[Q_PXPREV] = x_pzt
    return q[Q_Y]


@njit(cache=True)
def reference_nudge(p: np.ndarray, q: np.ndarray, error_um: float, gain: float,
                    vgain_per_s: float) -> None:  # pragma: no cover
    """Observer correction: move both bodies (the contact unchanged) by gain × the output error.

    Keeps the reference on the measured path while in contact, so calibration and preload
    errors cannot build up; never applied during an event (the separation is not absorbed).
    """
    du = gain * error_um * 1e-6 / p[R_LEVER]
    q[Q_US] += du
    q[Q_UB] += du
    # and both velocities (a second-order observer: a velocity error left by a resync would
    # otherwise ring on at the coupled mode and re-emerge once the position gain drops)
    dv = vgain_per_s * error_um * 1e-6 / p[R_LEVER]
    q[Q_VS] += dv
    q[Q_VB] += dv
    q[Q_Y] += gain * error_um
    q[Q_XPREV] += gain * error_um


@njit(cache=True)
def reference_resync(p: np.ndarray, q: np.ndarray, z: np.ndarray, w: np.ndarray, v_amp: float,
                     y_um: float, dy_um_per_s: float, trust_free_pzt: bool) -> None:  # pragma: no cover
    """Restart the held contact at re-contact, the stage at the measured position and velocity.

    trust_free_pzt (short events): the PZT end where its free motion during the event
    (reference_step, free_pzt) took it — the gap observer ended the event when it caught up.
    Otherwise (long flights, where that free prediction has drifted): the base at its
    quasi-static place against the stage, k_h·(b − u_b) = k_c·(u_b + x0 − u_s).
    """
    u_s = p[R_XREF] + y_um * 1e-6 / p[R_LEVER]
    v_s = dy_um_per_s * 1e-6 / p[R_LEVER]
    q[Q_US] = u_s
    q[Q_VS] = v_s
    q[Q_Y] = y_um
    q[Q_XPREV] = y_um
    x0 = q[Q_X0]
    if trust_free_pzt:
        if q[Q_UB] + x0 < u_s:
            q[Q_UB] = u_s - x0  # the contact is closed again: no gap left
        return
    # The base where the contact spring and the mount balance: k_h·(b − u_b) = k_c·(u_b + x0 − u_s).
    kh, kc = p[R_KH], p[R_KC]
    q[Q_UB] = (kh * p[R_BASE] + kc * (u_s - x0)) / (kh + kc)
    q[Q_VB] = v_s


@njit(cache=True)
def _step(y, v, sat, st, cfg, yh, vh, sh, radii, play, theta, p_mat, phi, pphi, out, n_out,
          trace, t_i, rp, rq, rz, rr, rw, y_ref):  # pragma: no cover
    na = int(cfg[C_NA])
    nb = int(cfg[C_NB])
    npl = int(cfg[C_NPLAY])
    npar = na + nb + npl
    k = st[S_K]
    # Velocity form: the model predicts the step Δy from past steps and the input's steps, so a
    # constant offset or a slow drift of the sensor carries no weight and a still input carries
    # no information (the RLS then neither learns nor forgets, see the trace cap).
    dy = y - st[S_Y_PREV]
    dv = v - st[S_V_PREV]
    st[S_Y_PREV] = y
    st[S_V_PREV] = v
    # Excitation: learn only while the input moves (and shortly after, for the ringing); a still
    # input carries no information about the contact model, only the sensor's noise.
    st[S_DV_EWMA] += cfg[C_EXC_ALPHA] * (abs(dv) - st[S_DV_EWMA])
    if st[S_DV_EWMA] > cfg[C_EXC_DV]:
        st[S_LAST_EXCITED] = k
    excited = (k - st[S_LAST_EXCITED]) <= cfg[C_EXC_HOLD]
    # 1. hysteresis basis: steps of the play operators
    for r in range(npl):
        old = play[r]
        lo = v - radii[r]
        hi = v + radii[r]
        if play[r] < lo:
            play[r] = lo
        elif play[r] > hi:
            play[r] = hi
        phi[na + nb + r] = play[r] - old
    for i in range(na):
        phi[i] = yh[i]
    phi[na] = dv
    for j in range(1, nb):
        phi[na + j] = vh[j - 1]
    y_level = y
    y = dy  # from here on the regression target is the step
    # 2. prediction and predictive variance
    yhat = 0.0
    for i in range(npar):
        yhat += phi[i] * theta[i]
    e = y - yhat
    # P·φ
    for i in range(npar):
        acc = 0.0
        for j in range(npar):
            acc += p_mat[i, j] * phi[j]
        pphi[i] = acc
    q = 0.0
    for i in range(npar):
        q += phi[i] * pphi[i]
    s2 = max(st[S_S2], cfg[C_S2_FLOOR])
    # A linear model of a nonlinear stage is only good to a few per cent of the step it
    # predicts: that relative error joins the noise, so fast motion in contact cannot alarm.
    rel = cfg[C_REL_FLOOR] * yhat
    eps = e / np.sqrt(s2 * (1.0 + q) + rel * rel)
    # Output-error simulation: the same contact model run on its own past steps (not the
    # measured ones), driven by the input only, and pulled gently towards the measurement
    # (gain κ per step). While in contact it follows the stage; once the stage flies free or
    # bounces off the PZT its path leaves the one the drive imposes and r = y − ŷ_sim grows.
    ds = 0.0
    for i in range(na):
        ds += theta[i] * sh[i]
    for i in range(na, npar):
        ds += theta[i] * phi[i]
    kap = cfg[C_OE_GAIN]
    ysim = st[S_OE_Y] + ds
    r_oe = y_level - ysim
    st[S_OE_Y] = ysim + kap * r_oe
    for i in range(na - 1, 0, -1):
        sh[i] = sh[i - 1]
    sh[0] = ds + kap * (dy - ds)
    s_oe = r_oe / (cfg[C_OE_SCALE] * np.sqrt(max(st[S_OE_R2], cfg[C_S2_FLOOR])))
    # Held-contact reference (the calibrated model driven by the measured voltage): the measured
    # output leaves it when the stage leaves the PZT. An observer keeps it on the measured path
    # while in contact (calibration and preload-estimate errors), never during an event.
    # (y_ref: the reference's output averaged over the same raw samples as y; run_block steps
    # it at the raw sample rate with the raw measured voltage.)
    e_ref = 0.0
    s_ref = 0.0
    ref_on = cfg[C_REF_ON] > 0.5
    if ref_on:
        e_ref = y_level - y_ref
        # Timing within a decimation group is uncertain (sensor lag, AI sampling): a fraction
        # of the reference's own step joins the noise.
        rel_ref = cfg[C_REF_REL] * (y_ref - st[S_REF_PREV])
        st[S_REF_PREV] = y_ref
        s_ref = e_ref / (cfg[C_REF_SCALE]
                         * np.sqrt(max(rq[F_S2], cfg[C_S2_FLOOR]) + rel_ref * rel_ref))
        if s_ref <= 1.0:
            st[S_REF_LAST_OK] = k  # change-point estimate: the reference last agreed here
            if st[S_IN_EVENT] < 0.5 and cfg[C_HOLD] < 0.5:
                # the shadow PZT restarts from the held-contact PZT here
                rq[Q_SUP] = rq[Q_UB]
                rq[Q_SVP] = rq[Q_VB]
        if cfg[C_HOLD] > 0.5 and st[S_IN_EVENT] < 0.5:
            # Outside events the shadow PZT (the gap observer's) is the held-contact PZT; during
            # an alarm it flies free from there while the reference itself stays held until
            # the alarm is confirmed (an unconfirmed alarm then leaves the reference intact).
            rq[Q_SUP] = rq[Q_UB]
            rq[Q_SVP] = rq[Q_VB]
        if st[S_IN_EVENT] < 0.5 and not sat:
            # After an event (cooldown) the reference re-acquires the measured path fast, and
            # the cooldown lasts until it has (bounded by C_REARM_MAX steps).
            gain = cfg[C_REF_GAIN]
            if st[S_COOLDOWN] > 0.0:
                gain = min(1.0, 10.0 * gain)
                if abs(s_ref) > cfg[C_H_END] and st[S_REARM] < cfg[C_REARM_MAX]:
                    st[S_COOLDOWN] = max(st[S_COOLDOWN], 2.0)
                st[S_REARM] += 1.0
            # velocity gain L2 = c·g²·f_s (c = C_REF_VGAIN; c = 1/4 with L1 = g: the error's
            # double-integrator dynamics critically damped)
            reference_nudge(rp, rq, e_ref, gain, cfg[C_REF_VGAIN] * gain * gain * cfg[C_FS_D])
    # 4. leaky integrals of the standardised innovation (one-sided evidence)
    leak = cfg[C_LEAK]
    vv = leak * st[S_V] + eps
    gg = leak * st[S_G] + vv
    st[S_V] = vv
    st[S_G] = gg
    if vv <= 0.0:
        st[S_LAST_NONPOS] = k
    sv = np.sqrt(st[S_SV2])
    sg = np.sqrt(st[S_SG2])
    score = s_ref
    if cfg[C_ARX_ON] > 0.5:
        score = max(score, vv / sv, gg / sg, eps / cfg[C_EPS_SCALE],
                    abs(eps) / cfg[C_IMPACT_SCALE], s_oe)
    if t_i < trace.shape[0]:
        trace[t_i, 0] = e
        trace[t_i, 1] = eps
        trace[t_i, 2] = vv / sv
        trace[t_i, 3] = gg / sg
        trace[t_i, 4] = y
        trace[t_i, 5] = yhat
        trace[t_i, 6] = r_oe
        trace[t_i, 7] = s_oe
        if trace.shape[1] > 8:
            trace[t_i, 8] = e_ref
            trace[t_i, 9] = s_ref
            trace[t_i, 10] = y_ref
            if ref_on:
                trace[t_i, 6] = st[S_PZT_AVG]  # PZT end through the sensor filter, µm
    in_event = st[S_IN_EVENT] > 0.5
    # A step with the sensor at a rail carries no information: no alarm, no learning, and the
    # evidence integrators restart once the sensor is back in range.
    if sat:
        st[S_SAT] = 0.0
    else:
        st[S_SAT] += 1.0
    # ... and the steps right after it are still computed from saturated history.
    if st[S_SAT] <= na + 1:
        vv = 0.0
        gg = 0.0
        st[S_V] = 0.0
        st[S_G] = 0.0
        st[S_LAST_NONPOS] = k
        score = 0.0
        eps = 0.0
        st[S_OE_Y] = y_level
        for i in range(na):
            sh[i] = yh[i]
    warm = (k >= cfg[C_WARM]) and (st[S_LEARNED] >= cfg[C_MATURE])
    # 5. decisions
    if in_event:
        st[S_EV_STEPS] += 1.0
        st[S_EV_GAP_V] += e
        st[S_EV_GAP] += st[S_EV_GAP_V]
        if not ref_on and st[S_EV_GAP] > st[S_EV_MAX_GAP]:
            st[S_EV_MAX_GAP] = st[S_EV_GAP]
        if score > st[S_EV_PEAK_SCORE]:
            st[S_EV_PEAK_SCORE] = score
        if eps > st[S_EV_MAX_EPS]:
            st[S_EV_MAX_EPS] = eps
        if eps < st[S_EV_MIN_EPS]:
            st[S_EV_MIN_EPS] = eps
        if ref_on:
            # Gap observer: the PZT end moves freely (reference_step, free_pzt) while the stage
            # is where the sensor puts it; the event lasts while the stage is beyond the PZT.
            active = False
            if st[S_EV_CLOSED] < 0.5:
                # stage (measured) − PZT end, both through the sensor's filter and averaged
                # over the same raw samples
                gap_um = y_level - st[S_PZT_AVG]
                if cfg[C_GAP_FILTERED] < 0.5:
                    u_gap = (rq[Q_SUP] if cfg[C_HOLD] > 0.5 else rq[Q_UB]) + rq[Q_X0]
                    gap_um = y_level - rp[R_LEVER] * (u_gap - rp[R_XREF]) * 1e6
                if gap_um > st[S_EV_MAX_GAP]:
                    st[S_EV_MAX_GAP] = gap_um
                active = gap_um > 0.0
                if (not active and st[S_EV_MAX_GAP] > 0.0 and cfg[C_CLOSE_RESYNC] > 0.5
                        and (st[S_EV_CONFIRMED] > 0.5 or cfg[C_HOLD] < 0.5)):
                    # Re-contact: the gap opened and has closed. Restart the held contact now,
                    # the stage at the measurement and the PZT where its free flight took it
                    # (waiting for the quiet time would let the free PZT fly on into the stage).
                    reference_resync(rp, rq, rz, rw, v, y_level, dy * cfg[C_FS_D], True)
                    st[S_EV_CLOSED] = 1.0
        else:
            active = abs(eps) > cfg[C_H_END]
        if active:
            st[S_EV_LAST_ACTIVE] = k
            st[S_EV_QUIET] = 0.0
        else:
            st[S_EV_QUIET] += 1.0
        # With the reference, an alarm is reported only once the gap observer confirms that
        # the stage really is beyond the PZT end (a reference mismatch alone is not enough).
        if st[S_EV_CONFIRMED] < 0.5 and st[S_EV_MAX_GAP] > cfg[C_CONFIRM_GAP]:
            st[S_EV_CONFIRMED] = 1.0
            if cfg[C_HOLD] > 0.5:
                # a real separation: the reference's PZT flies free from here, where the
                # shadow's free flight since the alarm took it
                rq[Q_UB] = rq[Q_SUP]
                rq[Q_VB] = rq[Q_SVP]
            st[S_EV_ALARM_K] = k
            row = n_out
            out[row, O_KIND] = 1.0
            out[row, O_START_K] = st[S_EV_START]
            out[row, O_END_K] = -1.0
            out[row, O_ALARM_K] = k
            out[row, O_GAP_UM] = st[S_EV_MAX_GAP]
            out[row, O_PEAK_SCORE] = st[S_EV_PEAK_SCORE]
            out[row, O_MAX_EPS] = st[S_EV_MAX_EPS]
            out[row, O_MIN_EPS] = st[S_EV_MIN_EPS]
            n_out += 1
        if st[S_EV_QUIET] >= cfg[C_QUIET] or st[S_EV_STEPS] >= cfg[C_MAX_EVENT]:
            if st[S_EV_CONFIRMED] > 0.5:
                row = n_out
                out[row, O_KIND] = 2.0
                out[row, O_START_K] = st[S_EV_START]
                out[row, O_END_K] = st[S_EV_LAST_ACTIVE]
                out[row, O_ALARM_K] = st[S_EV_ALARM_K]
                out[row, O_GAP_UM] = max(st[S_EV_MAX_GAP], 0.0)
                out[row, O_PEAK_SCORE] = st[S_EV_PEAK_SCORE]
                out[row, O_MAX_EPS] = st[S_EV_MAX_EPS]
                out[row, O_MIN_EPS] = st[S_EV_MIN_EPS]
                n_out += 1
            else:
                st[S_DISCARDED] += 1.0
            st[S_IN_EVENT] = 0.0
            st[S_V] = 0.0
            st[S_G] = 0.0
            resync = ref_on and st[S_EV_CLOSED] < 0.5
            if cfg[C_HOLD] > 0.5 and st[S_EV_CONFIRMED] < 0.5:
                resync = False  # the reference stayed held through the unconfirmed alarm
            if resync:
                reference_resync(rp, rq, rz, rw, v, y_level, dy * cfg[C_FS_D],
                                 st[S_EV_STEPS] < cfg[C_FREE_TRUST])
            st[S_EV_CLOSED] = 0.0
            st[S_LAST_NONPOS] = k
            st[S_COOLDOWN] = cfg[C_COOLDOWN]
            st[S_REARM] = 0.0
    elif warm and score > cfg[C_H_ON] and st[S_COOLDOWN] <= 0.0:
        st[S_IN_EVENT] = 1.0
        st[S_EV_START] = (st[S_REF_LAST_OK] if ref_on else st[S_LAST_NONPOS]) + 1.0
        st[S_EV_ALARM_K] = k
        st[S_EV_LAST_ACTIVE] = k
        st[S_EV_PEAK_SCORE] = score
        st[S_EV_GAP_V] = e
        st[S_EV_GAP] = e
        st[S_EV_MAX_GAP] = e
        st[S_EV_MAX_EPS] = eps
        st[S_EV_MIN_EPS] = eps
        st[S_EV_QUIET] = 0.0
        st[S_EV_STEPS] = 0.0
        if ref_on:
            st[S_EV_MAX_GAP] = 0.0
            st[S_EV_CONFIRMED] = 0.0  # reported once the gap observer confirms it
            st[S_EV_CLOSED] = 0.0
            # The gap observer's PZT: where its free motion since the change point took it
            # (the held-contact PZT was dragged along with the stage until the alarm).
            if cfg[C_SHADOW_ON] > 0.5 and k - st[S_REF_LAST_OK] <= cfg[C_SHADOW_MAX]:
                rq[Q_UB] = rq[Q_SUP]
                rq[Q_VB] = rq[Q_SVP]
        else:
            st[S_EV_CONFIRMED] = 1.0
            row = n_out
            out[row, O_KIND] = 1.0
            out[row, O_START_K] = st[S_EV_START]
            out[row, O_END_K] = -1.0
            out[row, O_ALARM_K] = k
            out[row, O_GAP_UM] = max(e, 0.0)
            out[row, O_PEAK_SCORE] = score
            out[row, O_MAX_EPS] = eps
            out[row, O_MIN_EPS] = eps
            n_out += 1
    # 3. learning: RLS and noise statistics, outside events only, Huber-weighted so that an
    # outlier is learned a little (the model can always recover) but cannot drag the fit.
    # Inside an event (and for a cooldown after it) the weight is scaled down, not to zero: a
    # false alarm caused by a model error must not stop the model from correcting that error.
    learn = excited and (st[S_SAT] > na + 1)
    wscale = 1.0
    if st[S_IN_EVENT] > 0.5 or st[S_COOLDOWN] > 0.0:
        wscale = cfg[C_EVENT_WEIGHT]
        learn = learn and wscale > 0.0
    if st[S_COOLDOWN] > 0.0:
        st[S_COOLDOWN] -= 1.0
    if learn:
        st[S_LEARNED] += 1.0
        gate = cfg[C_GATE]
        aeps = abs(eps)
        w = wscale if aeps <= gate else wscale * gate / aeps
        trace = 0.0
        for i in range(npar):
            trace += p_mat[i, i]
        lam = cfg[C_LAMBDA] if trace < cfg[C_P_TRACE_MAX] else 1.0
        denom = lam + w * q
        for i in range(npar):
            theta[i] += w * pphi[i] * e / denom
        for i in range(npar):
            for j in range(npar):
                p_mat[i, j] = (p_mat[i, j] - w * pphi[i] * pphi[j] / denom) / lam
        a = cfg[C_STAT_ALPHA] * wscale
        # the innovation's own variance (not the floored ε's), Huber-clipped
        st[S_S2] = (1.0 - a) * st[S_S2] + a * min(e * e / (1.0 + q), gate * gate * s2)
        vn = min(vv * vv, gate * gate * st[S_SV2])
        gn = min(gg * gg, gate * gate * st[S_SG2])
        st[S_SV2] = (1.0 - a) * st[S_SV2] + a * vn
        st[S_SG2] = (1.0 - a) * st[S_SG2] + a * gn
        rn = min(r_oe * r_oe, gate * gate * max(st[S_OE_R2], cfg[C_S2_FLOOR]))
        st[S_OE_R2] = (1.0 - a) * st[S_OE_R2] + a * rn
        if ref_on:
            # Not while re-acquiring after an event (that residual is the resync's, not the
            # contact model's), and clipped tighter than the learning gate, so repeated
            # separations cannot ratchet the reference's noise level up and blind it.
            if st[S_COOLDOWN] <= 0.0:
                rg = cfg[C_REF_STAT_GATE]
                en = min(e_ref * e_ref, rg * rg * max(rq[F_S2], cfg[C_S2_FLOOR]))
                rq[F_S2] = (1.0 - a) * rq[F_S2] + a * en
    # shift histories
    for i in range(na - 1, 0, -1):
        yh[i] = yh[i - 1]
    yh[0] = dy
    for j in range(nb - 2, 0, -1):
        vh[j] = vh[j - 1]
    if nb > 1:
        vh[0] = dv
    st[S_PREV_EPS] = eps
    st[S_K] = k + 1.0
    return n_out


@njit(cache=True)
def run_block(y_raw, v_raw, st, cfg, yh, vh, sh, radii, play, theta, p_mat, out, trace, rp, rq,
              rz, rr, rw):  # pragma: no cover
    """Walk one block of raw samples; return the number of event rows written into `out`.

    trace: (n_steps, 8 or 11) array filled with e, ε, v/σ_v, g/σ_g, Δy, Δŷ, r_oe (with the
    reference on: the gap observer's PZT end through the sensor filter, µm), r_oe score and, with
    11 columns, the reference's residual, score and output per decimated step when it has rows
    (diagnostics); pass a (0, 8) array otherwise.
    """
    d = cfg[C_D]
    na = int(cfg[C_NA])
    nb = int(cfg[C_NB])
    npl = int(cfg[C_NPLAY])
    phi = np.zeros(na + nb + npl)
    pphi = np.zeros(na + nb + npl)
    n_out = 0
    t_i = 0
    for i in range(y_raw.shape[0]):
        st[S_ACC_Y] += y_raw[i]
        st[S_ACC_V] += v_raw[i]
        st[S_ACC_N] += 1.0
        if cfg[C_REF_ON] > 0.5:
            # The reference runs at raw rate / C_REF_GROUP (>= 100 kHz, the model's own step):
            # the voltage is averaged over a group, the output held over the next one.
            st[S_REF_ACC_V] += v_raw[i]
            st[S_REF_ACC_N] += 1.0
            if st[S_REF_ACC_N] >= cfg[C_REF_GROUP]:
                st[S_REF_OUT] = reference_step(st[S_REF_ACC_V] / st[S_REF_ACC_N], rp, rq, rz, rr,
                                               rw, st[S_IN_EVENT] > 0.5
                                               and st[S_EV_CLOSED] < 0.5
                                               and (st[S_EV_CONFIRMED] > 0.5
                                                    or cfg[C_HOLD] < 0.5))
                st[S_REF_ACC_V] = 0.0
                st[S_REF_ACC_N] = 0.0
            st[S_ACC_REF] += st[S_REF_OUT]
            st[S_ACC_PZT] += rq[Q_PY]
        if y_raw[i] <= cfg[C_Y_LOW] or y_raw[i] >= cfg[C_Y_HIGH]:
            st[S_ACC_SAT] += 1.0
        if st[S_ACC_N] >= d:
            sat = st[S_ACC_SAT] > 0.0
            st[S_ACC_SAT] = 0.0
            y_ref = st[S_ACC_REF] / st[S_ACC_N]
            st[S_ACC_REF] = 0.0
            st[S_PZT_AVG] = st[S_ACC_PZT] / st[S_ACC_N]
            st[S_ACC_PZT] = 0.0
            y = st[S_ACC_Y] / st[S_ACC_N]
            v = st[S_ACC_V] / st[S_ACC_N]
            st[S_ACC_Y] = 0.0
            st[S_ACC_V] = 0.0
            st[S_ACC_N] = 0.0
            # `out` has two rows per decimated step of the block: it cannot overflow.
            n_out = _step(y, v, sat, st, cfg, yh, vh, sh, radii, play, theta, p_mat, phi, pphi, out, n_out,
                          trace, t_i, rp, rq, rz, rr, rw, y_ref)
            t_i += 1
    return n_out


# run_block and the reference inline the model kernel's functions (and its laws) from other
# files: a change there drops this module's compiled cache.
_model_kernel.flush_stale_cache((run_block, reference_step, reference_nudge, reference_resync),
                                (_model_kernel.__file__, *_model_kernel.LAW_SOURCES),
                                "detection_kernel.model-kernel.sha256")
