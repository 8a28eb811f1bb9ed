"""Constitutive laws shared by statics, modal analysis and the time-domain kernel.

All in the interface coordinate (µm at the PZT/stage contact), forces in N.

- NSM restoring force (hardening): F_s(u) = k1(Δy)·u + k3(Δy)·u³, u measured from the stage's
  unloaded rest position; tangent K_t(u) = k1 + 3·k3·u² (relation 5: K_t = dF/dx).
- k1(Δy), k3(Δy): monotone piecewise-cubic Hermite (PCHIP, Fritsch–Carlson) interpolation of
  ln k over the three tested offsets 0, 3.5, 7 mm: smooth (C¹), monotone, positive.
- Contact: a linear unilateral spring F_c = k_c·max(δ, 0) whose stiffness is Hertz's
  k = 1.5·κ^(2/3)·F^(1/3) at the static seating force F_p + F_0 (set by the preload screw), so
  the FNF rises steeply with preload at first and then flattens.
- PZT hysteresis: Prandtl–Ishlinskii, H(V) = (1 − λ)·V + λ·Σ w_i·play_{r_i}(V), normalised so
  that the rising branch from 0 reaches H = V_span at V_span (so d_eff is the mean slope) and the
  widest gap of the 0→V_span→0 loop is `hysteresis_fraction` of the span.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_device.model.params import (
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
    """The NSM's restoring-force coefficients at one offset Δy."""

    offset_mm: float
    k1_n_per_um: float
    k3_n_per_um3: float

    def force_n(self, u_um: float | np.ndarray) -> float | np.ndarray:
        """F_s(u) = k1·u + k3·u³, N (u from the unloaded rest position, µm)."""
        return self.k1_n_per_um * u_um + self.k3_n_per_um3 * u_um**3

    def tangent_n_per_um(self, u_um: float) -> float:
        """K_t(u) = dF_s/du = k1 + 3·k3·u², N/µm (relation 5)."""
        return float(self.k1_n_per_um + 3.0 * self.k3_n_per_um3 * u_um * u_um)

    def deflection_um(self, force_n: float) -> float:
        """Invert F_s(u) = F for u >= 0 (Cardano's real root of k3·u³ + k1·u − F = 0), µm."""
        if force_n <= 0.0:
            return 0.0
        a, c = self.k3_n_per_um3, self.k1_n_per_um
        # Depressed cubic u³ + p·u + q = 0, with p = c/a > 0: one real root.
        p = c / a
        q = -force_n / a
        disc = np.sqrt(q * q / 4.0 + p**3 / 27.0)
        return float(np.cbrt(-q / 2.0 + disc) + np.cbrt(-q / 2.0 - disc))


def stage_coefficients(stage: StageParams, offset_mm: float) -> StageCoefficients:
    """Interpolate k1 and k3 at any offset in [0, 7] mm (monotone PCHIP of ln k)."""
    check_range("offset_mm", offset_mm, OFFSET_MIN_MM, OFFSET_MAX_MM, "mm")
    xs = np.asarray(TESTED_OFFSETS_MM)
    k1 = np.exp(pchip_interp(xs, np.log(stage.stage_linear_stiffness_n_per_um), offset_mm))
    k3 = np.exp(pchip_interp(xs, np.log(stage.stage_cubic_stiffness_n_per_um3), offset_mm))
    return StageCoefficients(float(offset_mm), float(k1), float(k3))


def contact_stiffness_n_per_um(stage: StageParams, preload_n: float) -> float:
    """Contact stiffness set by the preload: k_c = 1.5·κ^(2/3)·(F_p + F_0)^(1/3), N/µm.

    Hertz's k = dF/dδ = 1.5·κ^(2/3)·F^(1/3) evaluated at the static seating force F_p + F_0
    (F_0: residual seating force of the assembled, untightened joint), then held constant while
    the stage moves: the contact is a linear unilateral spring F_c = k_c·max(δ, 0) about the
    preload's seating (docs/model.md: why not the instantaneous Hertz law).
    """
    f = max(preload_n, 0.0) + stage.contact_seating_force_n
    return float(1.5 * stage.contact_hertz_n_per_um1p5 ** (2.0 / 3.0) * f ** (1.0 / 3.0))


def contact_compression_um(stage: StageParams, preload_n: float, force_n: float) -> float:
    """δ = F/k_c(F_p), µm (0 for F <= 0): the linear unilateral contact at preload F_p."""
    if force_n <= 0.0:
        return 0.0
    return float(force_n / contact_stiffness_n_per_um(stage, preload_n))


def stage_damping_n_s_per_m(stage: StageParams) -> float:
    """c_s = 2ζ·sqrt(k1(0)·M), N·s/m (viscous damping of the stage alone at Δy = 0)."""
    k1 = stage.stage_linear_stiffness_n_per_um[0] * 1e6
    return float(2.0 * stage.stage_damping_ratio * np.sqrt(k1 * stage.stage_mass_kg))


def pzt_damping_n_s_per_m(stage: StageParams) -> float:
    """c_p = 2ζ_p·sqrt(k_p·m_p), N·s/m."""
    kp = stage.pzt_stiffness_n_per_um * 1e6
    return float(2.0 * stage.pzt_damping_ratio * np.sqrt(kp * stage.pzt_mass_kg))


# ----------------------------------------------------------------------------------------------
# Prandtl–Ishlinskii hysteresis
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hysteresis:
    """Play thresholds r_i (V) and weights (already including λ), plus the linear weight."""

    thresholds_v: np.ndarray
    weights: np.ndarray
    linear_weight: float

    def rising_from_zero(self, voltage_v: float | np.ndarray) -> float | np.ndarray:
        """H on the first rising branch from V = 0 with all plays at rest: plays give max(V−r,0)."""
        v = np.asarray(voltage_v, dtype=float)
        plays = np.maximum(v[..., None] - self.thresholds_v, 0.0)
        out = self.linear_weight * v + plays @ self.weights
        return float(out) if np.ndim(out) == 0 else out

    def run(self, voltage_v: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """H along a voltage history (plays start at `state`, default 0), for checks and docs."""
        z = np.zeros(len(self.thresholds_v)) if state is None else state.copy()
        out = np.empty(len(voltage_v))
        for i, v in enumerate(voltage_v):
            z = np.minimum(np.maximum(z, v - self.thresholds_v), v + self.thresholds_v)
            out[i] = self.linear_weight * v + float(z @ self.weights)
        return out


def _plays_only(n: int, span_v: float) -> tuple[np.ndarray, np.ndarray]:
    """Uniform-weight plays with thresholds spread over [0, span/2), normalised to span at span."""
    r = (np.arange(n) + 0.5) / n * (0.5 * span_v)
    w = np.ones(n)
    w = w * span_v / float(np.sum(w * (span_v - r)))
    return r, w


def _loop_width_fraction(r: np.ndarray, w: np.ndarray, lin: float, span_v: float) -> float:
    v = np.linspace(0.0, span_v, 201)
    up = lin * v + np.maximum(v[:, None] - r, 0.0) @ w
    down = lin * v + np.minimum(span_v - r, v[:, None] + r) @ w
    return float(np.max(down - up) / span_v)


def build_hysteresis(chain: ChainParams) -> Hysteresis:
    """Return the PI operator whose 0→span→0 loop gap is `hysteresis_fraction` of the span."""
    span = chain.hysteresis_span_v
    r, w = _plays_only(chain.hysteresis_plays, span)
    width_plays = _loop_width_fraction(r, w, 0.0, span)
    lam = chain.hysteresis_fraction / width_plays
    if lam > 1.0:
        raise ValueError(
            f"hysteresis_fraction of {chain.hysteresis_fraction:g} is not reachable with "
            f"{chain.hysteresis_plays} plays (max {width_plays:.3g})"
        )
    return Hysteresis(thresholds_v=r, weights=lam * w, linear_weight=1.0 - lam)
