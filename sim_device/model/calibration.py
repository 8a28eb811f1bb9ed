"""Calibration: fit the effective parameters to the paper's measured tables (least squares).

Fixed first, in closed form, from the criterion example (spec, relation 6):
    M = F_min / (A·((2π·f_d)² − (2π·f_n)²)) with f_n = 227.64 Hz, f_d = 500 Hz, A = 10 µm,
    F_min = 7.31 N  ->  M ≈ 93.4 g;  k1(Δy=0) = M·(2π·227.64 Hz)²  ≈ 0.191 N/µm
(227.64 Hz read as the structure alone, no PZT, at Δy = 0 and zero preload).

Then scipy.optimize.least_squares on nine log-parameters — d_eff, k_p, m_p, k_c, k1(3.5)/k1(0),
k1(7)/k1(3.5), k2(0), k2(3.5)/k2(0), k2(7)/k2(3.5) (the ratios bounded >= 1 so the stiffness is
monotone in Δy) — against nine relative residuals: the six static outputs (measured, after a
stepwise 0→100 V rise) and the three FNFs at 10 N. The chain's non-fitted parameters (damping,
clearance, hysteresis, the preload path's Hertz coefficient) are the documented defaults and
enter the statics as they do in the time-domain model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_device.model.modal import fnf_hz
from sim_device.model.params import ChainParams, StageParams
from sim_device.model.statics import static_displacement_um

#: Measured static output at 100 V (µm) after a stepwise 0→100 V rise: (Δy mm, F_p N) -> µm.
STATIC_TARGETS_UM: dict[tuple[float, float], float] = {
    (0.0, 0.0): 212.35,
    (0.0, 10.0): 189.33,
    (3.5, 0.0): 152.1,
    (3.5, 10.0): 129.42,
    (7.0, 0.0): 69.34,
    (7.0, 10.0): 54.35,
}
#: Measured first natural frequency at 10 N preload (Hz): Δy mm -> Hz.
FNF_TARGETS_HZ: dict[float, float] = {0.0: 214.21, 3.5: 233.47, 7.0: 258.17}
#: The criterion example: structure-alone f_n, drive f_d, amplitude A, minimum preload.
CRITERION_FN_HZ = 227.64
CRITERION_FD_HZ = 500.0
CRITERION_AMPLITUDE_UM = 10.0
CRITERION_MIN_PRELOAD_N = 7.31
STATIC_VOLTAGE_V = 100.0
TOLERANCE = 0.03  # every table target within 3 % (issue 2)


def criterion_mass_kg() -> float:
    """M = F_min / (A·(ωd² − ωn²)) from the criterion example (relation 6 solved for M)."""
    wd = 2 * math.pi * CRITERION_FD_HZ
    wn = 2 * math.pi * CRITERION_FN_HZ
    return CRITERION_MIN_PRELOAD_N / (CRITERION_AMPLITUDE_UM * 1e-6 * (wd * wd - wn * wn))


def criterion_stiffness_n_per_um() -> float:
    """K = M·(2π·f_n)² (relation 4), N/µm."""
    return criterion_mass_kg() * (2 * math.pi * CRITERION_FN_HZ) ** 2 * 1e-6


@dataclass
class TargetRow:
    kind: str  # "static" or "fnf"
    offset_mm: float
    preload_n: float
    target: float
    model: float
    unit: str

    @property
    def error_pct(self) -> float:
        return 100.0 * (self.model - self.target) / self.target

    def as_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "offset_mm": self.offset_mm,
            "preload_n": self.preload_n,
            "target": self.target,
            "model": round(self.model, 4),
            "unit": self.unit,
            "error_pct": round(self.error_pct, 3),
            "within_tolerance": abs(self.error_pct) <= 100 * TOLERANCE,
        }


@dataclass
class CalibrationResult:
    stage: StageParams
    rows: list[TargetRow]
    cost: float
    nfev: int
    success: bool
    message: str
    notes: list[str] = field(default_factory=list)

    @property
    def all_within_tolerance(self) -> bool:
        return all(abs(r.error_pct) <= 100 * TOLERANCE for r in self.rows)


#: Starting point and bounds of the nine log-parameters (wide, physically plausible).
_X0 = {
    "d_um_per_v": 0.5,
    "kp_n_per_um": 0.1,
    "mp_kg": 0.05,
    "kc_n_per_um": 0.3,
    "k1_ratio_35": 1.5,
    "k1_ratio_7": 2.0,
    "k2_0": 1e-4,
    "k2_ratio_35": 2.0,
    "k2_ratio_7": 2.0,
}
_LO = {
    "d_um_per_v": 0.01, "kp_n_per_um": 1e-3, "mp_kg": 1e-4, "kc_n_per_um": 1e-3,
    "k1_ratio_35": 1.0, "k1_ratio_7": 1.0, "k2_0": 1e-9, "k2_ratio_35": 1.0, "k2_ratio_7": 1.0,
}
_HI = {
    "d_um_per_v": 10.0, "kp_n_per_um": 100.0, "mp_kg": 1.0, "kc_n_per_um": 100.0,
    "k1_ratio_35": 50.0, "k1_ratio_7": 50.0, "k2_0": 1.0, "k2_ratio_35": 1e6, "k2_ratio_7": 1e6,
}
_KEYS = list(_X0)


def _stage_from(x: np.ndarray, template: dict[str, Any]) -> StageParams:
    v = dict(zip(_KEYS, np.exp(x), strict=True))
    m = criterion_mass_kg()
    k10 = criterion_stiffness_n_per_um()
    k1 = [k10, k10 * v["k1_ratio_35"], k10 * v["k1_ratio_35"] * v["k1_ratio_7"]]
    k20 = v["k2_0"]
    k2 = [k20, k20 * v["k2_ratio_35"], k20 * v["k2_ratio_35"] * v["k2_ratio_7"]]
    return StageParams(
        **template,
        stage_mass_kg=m,
        stage_linear_stiffness_n_per_um=k1,
        stage_quadratic_stiffness_n_per_um2=k2,
        pzt_free_stroke_um_per_v=v["d_um_per_v"],
        pzt_stiffness_n_per_um=v["kp_n_per_um"],
        pzt_mass_kg=v["mp_kg"],
        contact_stiffness_n_per_um=v["kc_n_per_um"],
    )


def evaluate(stage: StageParams, chain: ChainParams) -> list[TargetRow]:
    """Model versus every table target."""
    rows = []
    for (dy, fp), target in STATIC_TARGETS_UM.items():
        model = static_displacement_um(stage, chain, dy, fp, STATIC_VOLTAGE_V)
        rows.append(TargetRow("static", dy, fp, target, model, "um"))
    for dy, target in FNF_TARGETS_HZ.items():
        rows.append(TargetRow("fnf", dy, 10.0, target, fnf_hz(stage, chain, dy, 10.0), "Hz"))
    return rows


def calibrate(
    chain: ChainParams | None = None, choices: dict[str, Any] | None = None
) -> CalibrationResult:
    """Fit the effective parameters; `choices` overrides the non-fitted StageParams defaults."""
    from scipy.optimize import least_squares  # imported here: keeps the package import cheap

    chain = chain or ChainParams()
    template = dict(choices or {})
    targets = [*STATIC_TARGETS_UM.values(), *FNF_TARGETS_HZ.values()]

    def residuals(x: np.ndarray) -> np.ndarray:
        rows = evaluate(_stage_from(x, template), chain)
        return np.array([(r.model - t) / t for r, t in zip(rows, targets, strict=True)])

    x0 = np.log([_X0[k] for k in _KEYS])
    lo = np.log([_LO[k] for k in _KEYS])
    hi = np.log([_HI[k] for k in _KEYS])
    best = None
    # A few deterministic starts (the problem is small): keep the lowest cost.
    for scale in (1.0, 0.3, 3.0):
        start = np.clip(x0 + np.log(scale) * np.array([0, 1, 0, 1, 0, 0, 1, 0, 0]), lo, hi)
        sol = least_squares(residuals, start, bounds=(lo, hi), x_scale=1.0, xtol=1e-12,
                            ftol=1e-12, gtol=1e-12, max_nfev=3000)
        if best is None or sol.cost < best.cost:
            best = sol
        if best.cost < 1e-16:  # exact to round-off: no need for another start
            break
    assert best is not None
    stage = _stage_from(best.x, template)
    rows = evaluate(stage, chain)
    return CalibrationResult(stage, rows, float(best.cost), int(best.nfev), bool(best.success),
                             str(best.message))


# ----------------------------------------------------------------------------------------------
# configs/stage.toml: rendered here as text (the CLI writes the file; the model does no I/O)
# ----------------------------------------------------------------------------------------------

#: StageParams fields produced by the fit (the others are documented modelling choices).
FITTED_FIELDS = (
    "stage_mass_kg",
    "stage_linear_stiffness_n_per_um",
    "stage_quadratic_stiffness_n_per_um2",
    "pzt_free_stroke_um_per_v",
    "pzt_stiffness_n_per_um",
    "pzt_mass_kg",
    "contact_stiffness_n_per_um",
)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot render {v!r} as TOML")


def _comment(text: str) -> str:
    return "\n".join("# " + line for line in text.splitlines())


def render_stage_toml(result: CalibrationResult, chain: ChainParams, generated_by: str) -> str:
    """Return configs/stage.toml's text: [stage], [chain] and the [calibration] report."""
    lines = [
        "# The lumped model's parameters. WRITTEN BY `stagelab model calibrate` — do not edit by",
        "# hand: change a modelling choice with `--choice NAME=VALUE` and re-run it.",
        f"# {generated_by}",
        "# Units are in the names; the interface coordinate u is µm at the PZT/stage contact,",
        "# the output is lever_ratio·u. See docs/model.md.",
        "",
        "[stage]",
    ]
    for name, info in StageParams.model_fields.items():
        tag = "fitted" if name in FITTED_FIELDS else "choice"
        lines.append(_comment(f"({tag}) {info.description}"))
        lines.append(f"{name} = {_toml_value(getattr(result.stage, name))}")
    lines += ["", "[chain]"]
    for name, info in ChainParams.model_fields.items():
        lines.append(_comment(f"{info.description}"))
        lines.append(f"{name} = {_toml_value(getattr(chain, name))}")
    lines += [
        "",
        "# Target versus model, as printed by the calibration (not read back by the model).",
        "[calibration]",
        f"cost = {_toml_value(result.cost)}",
        f"evaluations = {result.nfev}",
        f"success = {_toml_value(result.success)}",
        f"tolerance_pct = {_toml_value(100 * TOLERANCE)}",
        f"all_within_tolerance = {_toml_value(result.all_within_tolerance)}",
        f"criterion_mass_kg = {_toml_value(criterion_mass_kg())}",
    ]
    for row in result.rows:
        d = row.as_dict()
        lines += [
            "",
            "[[calibration.rows]]",
            *(f"{k} = {_toml_value(v)}" for k, v in d.items()),
        ]
    return "\n".join(lines) + "\n"
