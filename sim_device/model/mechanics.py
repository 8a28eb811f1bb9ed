"""Constitutive laws used by statics, modal analysis and the time-domain kernel.

All in the interface coordinate (µm at the stack/stage contact), forces in N. The laws
themselves are written once, in laws.py (numpy and numba run the same functions); this module
gives them the model's parameters.

- Stage restoring force (hardening), u from the stage's unloaded rest position:
  F_s(u) = k1(Δy)·u + k2(Δy)·u·|u| + κ_s·max(u, 0)^1.5 — the NSM (linear plus a hardening term
  that grows with the offset) in parallel with the preload path, a Hertz contact (relation 2's
  K_s in parallel with K_in; its stiffness 1.5·κ_s^(2/3)·F^(1/3) rises steeply at low force and
  flattens). Tangent K_t(u) = dF_s/du (relation 5).
- k1(Δy): monotone piecewise-cubic Hermite (PCHIP, Fritsch–Carlson) interpolation over the three
  tested offsets 0, 3.5, 7 mm: smooth (C¹), monotone, positive.
- k2(Δy) = γ·(k1(Δy) − k1(0))^n: the bolt offset that stiffens the NSM hardens it with the same
  geometry (γ fitted, n a choice), so the NSM's hardening is zero at Δy = 0 (the preload path's
  Hertz term hardens the stage there).
- Interface: the stack (stiff, massless), its tip contact and the lever's input compliance in
  series, one unilateral spring k_c = 1/(1/k_stack + 1/k_l) on δ = u_b + x0 − u_s (the base plus
  the stack's free stroke, minus the stage): F_c = k_c·δ·(1 + α·δ̇) for δ > 0, else 0.
- PZT hysteresis: Prandtl–Ishlinskii, H(V) = (1 − λ)·V + λ·Σ w_i·play_{r_i}(V) − H_ref, starting
  on the major loop at 0 V (closed at 0 V and at the span), normalised so that the rising branch
  from 0 reaches H = V_span at V_span (so d is the mean slope) and the widest gap of the
  0→V_span→0 loop is `hysteresis_fraction` of the span.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_device.model import laws
from sim_device.model.params import (
    CONTACT_REFERENCE_FORCE_N,
    OFFSET_MAX_MM,
    OFFSET_MIN_MM,
    TESTED_OFFSETS_MM,
    ChainParams,
    StageParams,
    check_range,
)


def pchip_interp(x_nodes: np.ndarray, y_nodes: np.ndarray, x: float) -> float:
    """Monotone cubic Hermite (Fritsch–Carlson) interpolation of (x_nodes, y_nodes) at x."""
    xs = np.asarray(x_nodes, dtype=float)
    ys = np.asarray(y_nodes, dtype=float)
    h = np.diff(xs)
    delta = np.diff(ys) / h
    n = len(xs)
    d = np.zeros(n)
    for k in range(1, n - 1):
        if delta[k - 1] * delta[k] > 0.0:
            w1 = 2.0 * h[k] + h[k - 1]
            w2 = h[k] + 2.0 * h[k - 1]
            d[k] = (w1 + w2) / (w1 / delta[k - 1] + w2 / delta[k])
    # End slopes: the non-centred three-point formula, limited to keep monotonicity (as SciPy).
    for end in (0, n - 1):
        if end == 0:
            h0, h1, m0, m1 = h[0], h[1], delta[0], delta[1]
        else:
            h0, h1, m0, m1 = h[-1], h[-2], delta[-1], delta[-2]
        de = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        if np.sign(de) != np.sign(m0):
            de = 0.0
        elif np.sign(m0) != np.sign(m1) and abs(de) > abs(3.0 * m0):
            de = 3.0 * m0
        d[end] = de
    k = int(np.clip(np.searchsorted(xs, x, side="right") - 1, 0, n - 2))
    t = (x - xs[k]) / h[k]
    h00 = (1 + 2 * t) * (1 - t) ** 2
    h10 = t * (1 - t) ** 2
    h01 = t * t * (3 - 2 * t)
    h11 = t * t * (t - 1)
    return float(h00 * ys[k] + h10 * h[k] * d[k] + h01 * ys[k + 1] + h11 * h[k] * d[k + 1])


@dataclass(frozen=True)
class StageCoefficients:
    """The stage's restoring-force law at one offset Δy (interface coordinate, µm; N)."""

    offset_mm: float
    k1_n_per_um: float
    k2_n_per_um2: float
    ks_n_per_um1p5: float

    def force_n(self, u_um: float | np.ndarray) -> float | np.ndarray:
        """F_s(u) = k1·u + k2·u·|u| + κ_s·max(u, 0)^1.5, N (u from the unloaded rest, µm)."""
        out = np.asarray(laws.stage_spring_n(np.asarray(u_um, dtype=float), self.k1_n_per_um,
                                             self.k2_n_per_um2, self.ks_n_per_um1p5))
        return float(out) if out.ndim == 0 else out

    def tangent_n_per_um(self, u_um: float) -> float:
        """K_t(u) = dF_s/du = k1 + 2·k2·|u| + 1.5·κ_s·sqrt(max(u, 0)), N/µm (relation 5)."""
        return float(laws.stage_tangent_n_per_m(float(u_um), self.k1_n_per_um, self.k2_n_per_um2,
                                                self.ks_n_per_um1p5))

    def tangent_array_n_per_um(self, u_um: np.ndarray) -> np.ndarray:
        """K_t for an array of positions, N/µm."""
        return np.asarray(laws.stage_tangent_n_per_m(np.asarray(u_um, dtype=float),
                                                     self.k1_n_per_um, self.k2_n_per_um2,
                                                     self.ks_n_per_um1p5))

    def deflection_um(self, force_n: float) -> float:
        """Invert F_s(u) = F for u >= 0 (Newton from above: F_s is convex and increasing), µm."""
        if force_n <= 0.0:
            return 0.0
        k1, k2, ks = self.k1_n_per_um, self.k2_n_per_um2, self.ks_n_per_um1p5
        u = force_n / k1  # F_s(u) >= k1·u, so this is at or above the root
        for _ in range(100):
            step = float((laws.stage_spring_n(u, k1, k2, ks) - force_n)
                         / laws.stage_tangent_n_per_m(u, k1, k2, ks))
            u -= step
            if abs(step) <= 1e-14 * max(u, 1e-12):
                break
        return float(u)


def hardening_n_per_um2(stage: StageParams, k1_n_per_um: float) -> float:
    """k2 = γ·(k1 − k1(0))^n: the NSM's hardening for a linear stiffness k1, N/µm²."""
    dk = max(k1_n_per_um - stage.stage_linear_stiffness_n_per_um[0], 0.0)
    return float(stage.hardening_coefficient * dk ** stage.hardening_exponent)


def stage_coefficients(stage: StageParams, offset_mm: float) -> StageCoefficients:
    """k1 at any offset in [0, 7] mm (monotone PCHIP over 0, 3.5, 7 mm) and k2 from its law."""
    check_range("offset_mm", offset_mm, OFFSET_MIN_MM, OFFSET_MAX_MM, "mm")
    xs = np.asarray(TESTED_OFFSETS_MM)
    k1 = pchip_interp(xs, np.asarray(stage.stage_linear_stiffness_n_per_um), offset_mm)
    return StageCoefficients(float(offset_mm), float(k1), hardening_n_per_um2(stage, k1),
                             stage.preload_path_hertz_n_per_um1p5)


def contact_stiffness_n_per_um(stage: StageParams) -> float:
    """k_c: the stack and the lever's input compliance in series (unilateral), N/µm."""
    return stage.contact_stiffness_n_per_um


def contact_compression_um(stage: StageParams, force_n: float) -> float:
    """δ at a static contact force: F/k_c for the linear law, else the power law's inverse
    (laws.contact_compression), µm (0 for F <= 0)."""
    return float(laws.contact_compression(force_n, stage.contact_stiffness_n_per_um,
                                          stage.contact_exponent,
                                          CONTACT_REFERENCE_FORCE_N))


def contact_tangent_n_per_um(stage: StageParams, force_n: float) -> float:
    """The contact's tangent stiffness at a static contact force, N/µm (k_c for the linear law)."""
    return float(laws.contact_tangent(force_n, stage.contact_stiffness_n_per_um,
                                      stage.contact_exponent, CONTACT_REFERENCE_FORCE_N))


def stage_damping_n_s_per_m(stage: StageParams) -> float:
    """c_s = 2ζ·sqrt(k1(0)·M), N·s/m (viscous damping of the stage alone at Δy = 0)."""
    k1 = stage.stage_linear_stiffness_n_per_um[0] * 1e6
    return float(2.0 * stage.stage_damping_ratio * np.sqrt(k1 * stage.stage_mass_kg))


def mount_damping_n_s_per_m(stage: StageParams) -> float:
    """c_h = 2ζ_h·sqrt(k_h·m_b), N·s/m (the base on its mount)."""
    kh = stage.mount_stiffness_n_per_um * 1e6
    return float(2.0 * stage.mount_damping_ratio * np.sqrt(kh * stage.base_mass_kg))


# ----------------------------------------------------------------------------------------------
# Prandtl–Ishlinskii hysteresis
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hysteresis:
    """Prandtl–Ishlinskii operator: play thresholds r_i (V), weights (λ included), linear weight.

    H(V) = w_0·V + Σ w_i·z_i − H_ref with plays z_i <- clamp(z_i, V − r_i, V + r_i). The plays
    start at z_i = r_i — the state at 0 V after the 0→span→0 major loop (a cycled actuator) — and
    H_ref = Σ w_i·r_i, so H(0) = 0 there and the major loop is closed at 0 V and at the span
    (a piezo's lens-shaped loop), with no remanent offset.
    """

    thresholds_v: np.ndarray
    weights: np.ndarray
    linear_weight: float

    @property
    def reference(self) -> float:
        """H_ref = Σ w_i·r_i."""
        return float(self.weights @ self.thresholds_v)

    def initial_state(self) -> np.ndarray:
        """Play states at 0 V on the major loop (z_i = r_i)."""
        return self.thresholds_v.copy()

    def rising_from_zero(self, voltage_v: float | np.ndarray) -> float | np.ndarray:
        """H on the rising branch from 0 V: one step of the plays from the initial state."""
        v = np.asarray(voltage_v, dtype=float)
        out = np.array([laws.pi_step(float(x), self.initial_state(), self.thresholds_v,
                                     self.weights, self.linear_weight, self.reference)
                        for x in v.ravel()]).reshape(v.shape)
        return float(out) if np.ndim(out) == 0 else out

    def run(self, voltage_v: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """H along a voltage history (plays start at `state`, default the initial state)."""
        z = self.initial_state() if state is None else state.copy()
        ref = self.reference
        return np.array([laws.pi_step(float(v), z, self.thresholds_v, self.weights,
                                      self.linear_weight, ref) for v in voltage_v])


def _plays_only(n: int, span_v: float) -> tuple[np.ndarray, np.ndarray]:
    """Uniform-weight plays, thresholds spread over (0, span/2), normalised: H(span) = span."""
    r = (np.arange(n) + 0.5) / n * (0.5 * span_v)
    w = np.ones(n)
    # Rising from the initial state: z_i goes r_i -> span − r_i, so H(span) = Σ w_i·(span − 2r_i).
    w = w * span_v / float(np.sum(w * (span_v - 2.0 * r)))
    return r, w


def _loop_width_fraction(r: np.ndarray, w: np.ndarray, span_v: float) -> float:
    """Widest gap between the falling and rising branches of the 0→span→0 loop, / span."""
    v = np.linspace(0.0, span_v, 401)
    up = np.maximum(v[:, None] - r, r) @ w
    down = np.minimum(span_v - r, v[:, None] + r) @ w
    return float(np.max(down - up) / span_v)


def build_hysteresis(chain: ChainParams) -> Hysteresis:
    """Return the PI operator whose 0→span→0 loop gap is `hysteresis_fraction` of the span."""
    span = chain.hysteresis_span_v
    r, w = _plays_only(chain.hysteresis_plays, span)
    width_plays = _loop_width_fraction(r, w, span)
    lam = chain.hysteresis_fraction / width_plays
    if lam > 1.0:
        raise ValueError(
            f"hysteresis_fraction of {chain.hysteresis_fraction:g} is not reachable with "
            f"{chain.hysteresis_plays} plays (max {width_plays:.3g})"
        )
    return Hysteresis(thresholds_v=r, weights=lam * w, linear_weight=1.0 - lam)
