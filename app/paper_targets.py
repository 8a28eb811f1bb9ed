"""The paper's measured figures, the targets the twin is compared with in campaign reports.

Source: Wang, Zheng, Sun, Chen, "Coupling and Preload Analysis of Piezoelectric Actuator and
Nonlinear Stiffness Mechanism", Micromachines 2025, 16, 1024, doi 10.3390/mi16091024 (CC BY 4.0),
as transcribed in the shared spec, spec/stage-model.md ("Calibration targets").
"""

from __future__ import annotations

from dataclasses import dataclass

SOURCE = ("Wang, Zheng, Sun, Chen, Micromachines 2025, 16, 1024 "
          "(doi 10.3390/mi16091024), measured values")


@dataclass(frozen=True)
class StaticTarget:
    """Output displacement at 100 V after a stepwise 0 → 100 V drive."""

    offset_mm: float
    preload_n: float
    measured_um: float
    paper_simulation_um: float | None


@dataclass(frozen=True)
class ModalTarget:
    """First natural frequency measured by frequency response."""

    offset_mm: float
    preload_n: float
    fnf_hz: float


STATIC_VOLTAGE_V = 100.0

STATIC_TARGETS: tuple[StaticTarget, ...] = (
    StaticTarget(0.0, 0.0, 212.35, 216.73),
    StaticTarget(0.0, 10.0, 189.33, 192.64),
    StaticTarget(3.5, 0.0, 152.1, None),
    StaticTarget(3.5, 10.0, 129.42, None),
    StaticTarget(7.0, 0.0, 69.34, 71.81),  # the paper's simulated value is approximate
    StaticTarget(7.0, 10.0, 54.35, 58.72),
)

MODAL_TARGETS: tuple[ModalTarget, ...] = (
    ModalTarget(0.0, 10.0, 214.21),
    ModalTarget(3.5, 10.0, 233.47),
    ModalTarget(7.0, 10.0, 258.17),
)

#: The paper's criterion example: f_n 227.64 Hz, f_d 500 Hz, A_i 10 µm -> minimum preload 7.31 N.
CRITERION_EXAMPLE = {"natural_hz": 227.64, "drive_hz": 500.0, "amplitude_um": 10.0,
                     "min_preload_n": 7.31}
