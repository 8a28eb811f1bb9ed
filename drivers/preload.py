"""The preload estimate from torque readings, always with its standard uncertainty.

Two methods (docs/serial-dialects.md, "Preload estimate", has the derivation):

1. Nut factor (`method = "nut_factor"`): the short-form torque–tension relation T = K·F·d
   (K the nut factor, d the screw's nominal diameter), inverted: F = T̄ / (K·d), with T̄ the mean
   of the torque readings. First-order (GUM) propagation of uncorrelated inputs:

       u_F² = (u_T / (K·d))² + (F · u_K / K)²

   u_T combines the scatter of repeated readings (type A: s/√n) with the tool's accuracy
   (± a fraction of reading, rectangular: a·T̄/√3) and resolution (rectangular: r/√12).
   u_K is the nut factor's scatter: a ± half-width δ·K taken as rectangular gives δ·K/√3 (the
   default: K = 0.2 ± 25 %), or as normal gives δ·K. K dominates: ±25 % on K alone is ±14 % (k=1)
   on F whatever the tool.

2. Calibration table (`method = "calibration_table"`): pairs (torque, load-cell force) measured on
   the rig. F(T̄) is interpolated piecewise-linearly through the mean force at each tabulated
   torque. Its uncertainty is the table's residual scatter s_table (pooled scatter of repeated
   points at the same torque; with no repeats, the residual standard deviation about the
   least-squares straight line, n − 2 degrees of freedom) combined with the readings' u_T through
   the local slope:  u_F² = s_table² + (dF/dT · u_T)².  Torques outside the table are refused
   (no extrapolation).

`estimate_preload(readings, config)` returns drivers.interfaces.PreloadEstimate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.errors import LimitError
from drivers.interfaces import PreloadEstimate, TorqueReading

DEVICE = "preload"


class CalibrationPoint(BaseModel):
    """One row of a torque → load-cell force calibration."""

    model_config = ConfigDict(extra="forbid")

    torque_nm: float = Field(ge=0.0, le=10.0, description="applied torque, N·m")
    force_n: float = Field(ge=0.0, le=10_000.0, description="load-cell force, N")


class PreloadConfig(BaseModel):
    """How a preload is estimated from torque (the torque section's `preload` sub-table)."""

    model_config = ConfigDict(extra="forbid")

    method: Literal["nut_factor", "calibration_table"] = Field(
        default="nut_factor", description="T = K·F·d inverted, or a torque→force table")
    nut_factor: float = Field(
        default=0.2, ge=0.05, le=0.6,
        description="nominal nut factor K (0.2 as received, 0.15 lubricated, 0.3 dry)",
    )
    nut_factor_rel_scatter: float = Field(
        default=0.25, ge=0.0, lt=1.0, description="relative scatter of K (0.25 = ±25 %)"
    )
    nut_factor_distribution: Literal["rectangular", "normal"] = Field(
        default="rectangular",
        description="rectangular: the scatter is a ± half-width; normal: it is one standard "
                    "deviation",
    )
    screw_diameter_mm: float = Field(
        default=3.0, ge=0.5, le=30.0, description="nominal diameter d of the preload screw, mm (M3 = 3)"
    )
    tool_rel_accuracy: float = Field(
        default=0.005, ge=0.0, le=0.2, description="tool accuracy, ± fraction of reading (rectangular)"
    )
    tool_resolution_nm: float = Field(
        default=1.0e-5, ge=0.0, le=1.0, description="tool display resolution, N·m"
    )
    calibration: list[CalibrationPoint] = Field(
        default_factory=list, description="torque→force table for method calibration_table"
    )

    @model_validator(mode="after")
    def _table(self) -> PreloadConfig:
        if self.method == "calibration_table":
            torques = {p.torque_nm for p in self.calibration}
            if len(self.calibration) < 3 or len(torques) < 2:
                raise ValueError(
                    f"calibration table of {len(self.calibration)} points at {len(torques)} "
                    "distinct torques: need at least 3 points at 2 or more torques"
                )
        return self

    @property
    def screw_diameter_m(self) -> float:
        return self.screw_diameter_mm * 1.0e-3

    @property
    def nut_factor_std(self) -> float:
        """Standard uncertainty of K (k = 1)."""
        half_or_sd = self.nut_factor * self.nut_factor_rel_scatter
        return half_or_sd / math.sqrt(3.0) if self.nut_factor_distribution == "rectangular" \
            else half_or_sd


def torque_for_preload_nm(preload_n: float, config: PreloadConfig) -> float:
    """The torque that gives `preload_n` by T = K·F·d (nominal K), N·m (the forward relation)."""
    return config.nut_factor * preload_n * config.screw_diameter_m


def torque_uncertainty_nm(readings_nm: Sequence[float], config: PreloadConfig) -> float:
    """Standard uncertainty of the mean torque, N·m.

    Type A from the readings' scatter (s/√n, for n ≥ 2) and type B from the tool: accuracy
    ±a·T̄ rectangular (a·T̄/√3) and resolution r rectangular (r/√12).
    """
    t = np.asarray(readings_nm, dtype=float)
    mean_nm = float(t.mean())
    u_a2 = float(t.var(ddof=1)) / t.size if t.size >= 2 else 0.0
    u_acc2 = (config.tool_rel_accuracy * abs(mean_nm)) ** 2 / 3.0
    u_res2 = config.tool_resolution_nm**2 / 12.0
    return math.sqrt(u_a2 + u_acc2 + u_res2)


def _readings(readings: Sequence[float] | Sequence[TorqueReading]) -> tuple[float, ...]:
    values = tuple(r.torque_nm if isinstance(r, TorqueReading) else float(r) for r in readings)
    if not values:
        raise LimitError(DEVICE, "estimate", "no torque readings: need at least 1")
    for v in values:
        if not math.isfinite(v) or not (0.0 <= v <= 10.0):
            raise LimitError(DEVICE, "estimate",
                             f"torque of {v:g} N·m is not in range [0, 10] N·m")
    return values


def estimate_preload(
    readings: Sequence[float] | Sequence[TorqueReading], config: PreloadConfig
) -> PreloadEstimate:
    """Estimate the preload, N, from torque readings (N·m or TorqueReading), with u (k = 1)."""
    values = _readings(readings)
    mean_nm = float(np.mean(values))
    u_t_nm = torque_uncertainty_nm(values, config)
    if config.method == "nut_factor":
        k, d_m = config.nut_factor, config.screw_diameter_m
        preload_n = mean_nm / (k * d_m)  # F = T / (K·d)
        # dF/dT = 1/(K·d); dF/dK = −F/K  (first order, uncorrelated)
        u_f = math.hypot(u_t_nm / (k * d_m), preload_n * config.nut_factor_std / k)
    else:
        table = CalibrationTable(config.calibration)
        preload_n, slope_n_per_nm = table.force_and_slope(mean_nm)
        u_f = math.hypot(table.scatter_n, slope_n_per_nm * u_t_nm)
    return PreloadEstimate(preload_n=preload_n, uncertainty_n=u_f, method=config.method,
                           torque_nm=mean_nm, readings_nm=values)


class CalibrationTable:
    """A torque→force table: interpolation through per-torque means and its residual scatter."""

    def __init__(self, points: Sequence[CalibrationPoint]) -> None:
        t = np.array([p.torque_nm for p in points], dtype=float)
        f = np.array([p.force_n for p in points], dtype=float)
        self.torques_nm, inverse = np.unique(t, return_inverse=True)
        counts = np.bincount(inverse)
        self.forces_n = np.bincount(inverse, weights=f) / counts
        n, groups = t.size, self.torques_nm.size
        if n > groups:
            # pooled within-torque scatter: Σ (f − mean_at_t)² / (n − groups)
            resid = f - self.forces_n[inverse]
            self.scatter_n = float(math.sqrt(np.sum(resid**2) / (n - groups)))
            self.scatter_kind = "pooled repeats"
        else:
            # residual standard deviation about the least-squares line, n − 2 dof
            slope, intercept = np.polyfit(t, f, 1)
            resid = f - (slope * t + intercept)
            self.scatter_n = float(math.sqrt(np.sum(resid**2) / max(n - 2, 1)))
            self.scatter_kind = "about the least-squares line"

    def force_and_slope(self, torque_nm: float) -> tuple[float, float]:
        """Interpolated force, N, and the local slope dF/dT, N/(N·m); refuses extrapolation."""
        lo, hi = float(self.torques_nm[0]), float(self.torques_nm[-1])
        if not (lo <= torque_nm <= hi):
            raise LimitError(
                DEVICE, "estimate",
                f"torque of {torque_nm:g} N·m is not in range [{lo:g}, {hi:g}] N·m "
                "of the calibration table (no extrapolation)",
            )
        force_n = float(np.interp(torque_nm, self.torques_nm, self.forces_n))
        i = int(np.clip(np.searchsorted(self.torques_nm, torque_nm, side="right") - 1, 0,
                        self.torques_nm.size - 2))
        dt = self.torques_nm[i + 1] - self.torques_nm[i]
        slope = float((self.forces_n[i + 1] - self.forces_n[i]) / dt)
        return force_n, slope
