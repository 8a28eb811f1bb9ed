"""The torque to set for a preload, and its uncertainty (the preload advisor's last step).

The torque–preload relation has one copy, drivers/preload.py (docs/serial-dialects.md,
"Preload estimate"): the forward relation `torque_for_preload_nm` (T = K·F·d, rig-hardware.md),
the tool's reading uncertainty `torque_uncertainty_nm` and the preload estimate from a reading
`estimate_preload` (its u_F). This module only asks them, for a target preload F:

- T: `torque_for_preload_nm(F)` (method nut_factor), or the calibration table's F(T) read
  backwards (method calibration_table: piecewise linear through the per-torque mean forces).
- u_T (k = 1), first order, uncorrelated inputs:
  nut factor: T = K·F·d with ∂T/∂K = F·d, so u_T² = (F·d·u_K)² + u_tool(T)²;
  table: u_T² = (s_table / (dF/dT))² + u_tool(T)².
  u_K is PreloadConfig.nut_factor_std (the scatter of K, rectangular or normal), u_tool the
  tool's accuracy and resolution at T (a single reading: no type A term).
- reading_uncertainty_n: the u_F of the preload the torque tool will report once tightened to T
  (`estimate_preload([T])`): what the advisor's margin adds for the screwdriver.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from drivers.errors import LimitError
from drivers.preload import (
    CalibrationTable,
    PreloadConfig,
    estimate_preload,
    torque_for_preload_nm,
    torque_uncertainty_nm,
)


@dataclass(frozen=True)
class TorqueAdvice:
    """The torque that gives a preload, with its standard uncertainty (k = 1)."""

    preload_n: float
    torque_nm: float
    uncertainty_nm: float  # u_T, k = 1
    method: str  # "nut_factor" or "calibration_table"
    nut_factor: float | None  # K (nut_factor method)
    nut_factor_std: float | None  # u_K
    screw_diameter_mm: float | None  # d
    tool_uncertainty_nm: float  # u_tool at T (accuracy, resolution)
    scatter_uncertainty_nm: float  # the K part F·d·u_K, or the table's s_table / slope

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def sentence(self, coverage: float = 1.0) -> str:
        """'T mN·m ± ΔT' in words, with what it rests on (ΔT = coverage·u_T)."""
        how = (f"at your screwdriver's nut factor K = {self.nut_factor:g} ± "
               f"{self.nut_factor_std:.3g} (u), d = {self.screw_diameter_mm:g} mm"
               if self.method == "nut_factor" else "by the torque tool's calibration table")
        k = "" if coverage == 1.0 else f" (k = {coverage:g})"
        return (f"{how} that is {self.torque_nm * 1e3:.3g} mN·m ± "
                f"{coverage * self.uncertainty_nm * 1e3:.2g} mN·m{k}")


def _check_preload(preload_n: float) -> float:
    if not isinstance(preload_n, (int, float)) or not math.isfinite(preload_n) or preload_n < 0:
        shown = f"{preload_n:g}" if isinstance(preload_n, (int, float)) else repr(preload_n)
        raise ValueError(f"preload_n: Value of {shown} N is not in range [0, inf) N")
    return float(preload_n)


def _table_torque(preload_n: float, table: CalibrationTable) -> tuple[float, float]:
    """The torque at which the table's F(T) reaches preload_n, and the local slope dF/dT."""
    forces, torques = table.forces_n, table.torques_nm
    if np.any(np.diff(forces) <= 0.0):
        raise ValueError("torque.preload.calibration: the mean force does not rise with the "
                         "torque: the table cannot be read backwards for a target preload")
    lo, hi = float(forces[0]), float(forces[-1])
    if not lo <= preload_n <= hi:
        raise ValueError(f"preload_n: Value of {preload_n:g} N is not in range [{lo:g}, {hi:g}]"
                         " N of the torque tool's calibration table (no extrapolation)")
    torque_nm = float(np.interp(preload_n, forces, torques))
    _, slope = table.force_and_slope(torque_nm)
    return torque_nm, slope


def torque_advice(preload_n: float, config: PreloadConfig) -> TorqueAdvice:
    """The torque to tighten to for preload_n (N), with u_T (module docstring)."""
    f_n = _check_preload(preload_n)
    if config.method == "nut_factor":
        t_nm = torque_for_preload_nm(f_n, config)  # T = K·F·d
        u_tool = torque_uncertainty_nm([t_nm], config)
        u_k_part = f_n * config.screw_diameter_m * config.nut_factor_std  # ∂T/∂K · u_K
        return TorqueAdvice(f_n, t_nm, math.hypot(u_k_part, u_tool), config.method,
                            config.nut_factor, config.nut_factor_std, config.screw_diameter_mm,
                            u_tool, u_k_part)
    table = CalibrationTable(config.calibration)
    t_nm, slope = _table_torque(f_n, table)
    u_tool = torque_uncertainty_nm([t_nm], config)
    u_table = table.scatter_n / slope  # the table's force scatter, as torque
    return TorqueAdvice(f_n, t_nm, math.hypot(u_table, u_tool), config.method, None, None,
                        None, u_tool, u_table)


def reading_uncertainty_n(preload_n: float, config: PreloadConfig) -> float:
    """u_F (k = 1) of the preload the torque tool reports when tightened to preload_n: the
    estimate of drivers.preload.estimate_preload for one reading of the torque that gives it."""
    f_n = _check_preload(preload_n)
    t_nm = torque_advice(f_n, config).torque_nm
    try:
        return float(estimate_preload([t_nm], config).uncertainty_n)
    except LimitError as exc:
        raise ValueError(f"preload_n: {f_n:g} N needs {t_nm:g} N·m: {exc}") from None
