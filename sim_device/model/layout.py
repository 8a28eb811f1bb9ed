"""Index layout of the time-domain kernel's parameter, state and output arrays (no numba here).

Kept apart from kernel.py so that building a TimeDomainModel does not import numba; the kernel
module re-exports every name.
"""

from __future__ import annotations

# Indices into the parameter vector `p` (float64).
P_DT, P_NSUB, P_GAIN, P_VLO, P_VHI, P_ABW, P_SLEW, P_ENABLED = 0, 1, 2, 3, 4, 5, 6, 7
# P_KH, P_MB, P_CH: the mount's stiffness, the base's mass and the mount's damping; P_KC: the
# contact spring (stack, tip and lever input in series).
P_D, P_LIN, P_KH, P_MB, P_CH, P_KC, P_ALPHA = 8, 9, 10, 11, 12, 13, 14
P_M, P_CS, P_K1, P_K2, P_FF, P_VF, P_BASE = 15, 16, 17, 18, 19, 20, 21
P_LEVER, P_XREF, P_UPREF, P_ASENS, P_CAP, P_TS, P_MODE, P_HREF = 22, 23, 24, 25, 26, 27, 28, 29
P_KS, P_BSENS, P_SIGMA = 30, 31, 32
# P_NC: the contact law's exponent n (1: linear; laws.contact_force_n)
P_NC = 33
# P_FST, P_IVST: the friction's stiction excess (N) and 1/(its Stribeck velocity) (s/m); P_SST:
# the Stribeck curve's shape exponent δ (P_* indices are in the order they were added)
P_FST, P_IVST = 34, 35
# P_MR, P_KR, P_CR: the output mode's mass (kg; 0: no mode), spring (N/m) and damper (N·s/m)
P_MR, P_KR, P_CR = 36, 37, 38
# P_GCR, P_ACR: the stack's creep, its fraction G (0: none) and per-sub-step filter coefficient
# a = 1 − e^(−dt/τ)
P_GCR, P_ACR = 39, 40
P_SST = 41
N_PARAMS = 42
#: The reference force F_r of a nonlinear contact law (StageParams.contact_exponent), N: where
#: the law's secant stiffness is k_c (a choice of scale, the middle of the 0–10 N preloads the
#: rig is run at, so that k_c and n are little correlated; with n = 1 it drops out). Its one
#: copy: params.py re-exports it.
CONTACT_REFERENCE_FORCE_N = 5.0
# Rows of the output array `out` (float64, shape (6, n)); `contact` is a separate bool array.
O_AMP, O_PZT, O_DISP, O_SENS, O_FORCE, O_CURRENT = 0, 1, 2, 3, 4, 5
N_OUT = 6
# Indices into the state vector `s` (float64).
# S_UB, S_VB: the base (behind the stack); S_US, S_VS: the stage; S_X0: the stack's free stroke
# at the end of the last sub-step (its rate enters the contact damping).
S_VAMP, S_UB, S_VB, S_US, S_VS, S_YSENS, S_XPREV, S_X0 = 0, 1, 2, 3, 4, 5, 6, 7
# S_UR, S_VR: the output mode's mass (position in the stage's coordinate, velocity)
S_UR, S_VR = 8, 9
# S_CREEP: the creep filter's state (the lagged free stroke, m)
S_CREEP = 10
N_STATE = 11
#: P_MODE values: the input is the amplifier's input voltage (the rig), or the PZT free stroke in
#: µm directly (ideal drive: no amplifier, no hysteresis; used by the separation threshold).
MODE_VOLTAGE = 0.0
MODE_FREE_STROKE = 1.0
