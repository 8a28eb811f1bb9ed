"""Calibration: fit the effective parameters to the paper's measured tables, with evidence.

Fixed first, in closed form, from the criterion example (spec, relation 6) — these two rows are
the definition of M and k1(0), not evidence:
    M = F_min / (A·((2π·f_d)² − (2π·f_n)²)) with f_n = 227.64 Hz, f_d = 500 Hz, A = 10 µm,
    F_min = 7.31 N  ->  M ≈ 93.4 g;  k1(Δy=0) = M·(2π·227.64 Hz)²  ≈ 0.191 N/µm
(227.64 Hz read as the structure alone, no stack, at Δy = 0 and zero preload).

Then scipy.optimize.least_squares on SEVEN log-parameters against the NINE measured table values
(six static outputs after a stepwise 0→100 V rise, three FNFs at 10 N — each the first resonance
peak of the model's frequency response, as the paper measured it): the stack's free stroke
per volt d, the mount's stiffness k_h, the base's mass m_b, the lever's input stiffness k_l,
k1(3.5)/k1(0), k1(7)/k1(3.5) (bounded >= 1: the offset stiffens) and the hardening coefficient γ
of k2(Δy) = γ·(k1(Δy) − k1(0))^n. Residuals are weighted by the stated target uncertainties
(TARGET_UNCERTAINTY), so the fit's two spare degrees of freedom are a test, and:
- every target is also predicted by a refit that leaves it out (leave-one-out);
- the fitted values carry standard errors from the Jacobian, cov = (JᵀJ)⁻¹ on the weighted
  residuals;
- every fitted value is compared with its physically plausible range (PLAUSIBLE, with sources).
The chain's non-fitted parameters (damping, clearance, hysteresis, the preload path's Hertz
coefficient, the stack's stiffness, the hardening exponent n) are documented choices and enter
the statics as they do in the time-domain model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_device.model import paper, relations
from sim_device.model.modal import frf_fnf_hz
from sim_device.model.params import ChainParams, StageParams
from sim_device.model.statics import static_displacement_um

#: Measured static output at 100 V (µm) after a stepwise 0→100 V rise: (Δy mm, F_p N) -> µm.
STATIC_TARGETS_UM: dict[tuple[float, float], float] = {
    (t.offset_mm, t.preload_n): t.measured_um for t in paper.STATIC_TARGETS}
#: Measured first natural frequency at 10 N preload (Hz): Δy mm -> Hz.
FNF_TARGETS_HZ: dict[float, float] = {t.offset_mm: t.fnf_hz for t in paper.MODAL_TARGETS}
FNF_PRELOAD_N = paper.MODAL_TARGETS[0].preload_n
STATIC_VOLTAGE_V = paper.STATIC_VOLTAGE_V
TOLERANCE = 0.03  # every table target within 3 %
LOO_TOLERANCE = 0.05  # every leave-one-out prediction within 5 %
LOO_MAX_EVALUATIONS = 60
#: Stated 1σ uncertainty of the targets, relative (a choice, docs/model.md): the static outputs
#: ±1 % (sensor calibration and settling after the stepwise rise), the FNFs ±1 % (about 2 Hz at
#: 200–260 Hz: the frequency response's resolution and the peak's shift with drive level).
TARGET_UNCERTAINTY = {"static": 0.01, "fnf": 0.01}


def criterion_mass_kg() -> float:
    """M = F_min / (A·(ωd² − ωn²)): relation 6 solved for the mass (its value per kg inverted)."""
    per_kg = relations.min_preload_n(1.0, paper.CRITERION_AMPLITUDE_UM, paper.CRITERION_FD_HZ,
                                     paper.CRITERION_FN_HZ)
    return paper.CRITERION_MIN_PRELOAD_N / per_kg


def criterion_stiffness_n_per_um() -> float:
    """K = M·(2π·f_n)² (relation 4), N/µm."""
    return relations.stiffness_for_frequency_n_per_um(paper.CRITERION_FN_HZ, criterion_mass_kg())


@dataclass
class TargetRow:
    kind: str  # "static" or "fnf"
    offset_mm: float
    preload_n: float
    target: float
    model: float
    unit: str
    loo_model: float | None = None  # the value predicted by a fit without this target

    @property
    def error_pct(self) -> float:
        return 100.0 * (self.model - self.target) / self.target

    @property
    def loo_error_pct(self) -> float | None:
        if self.loo_model is None:
            return None
        return 100.0 * (self.loo_model - self.target) / self.target

    def as_dict(self) -> dict[str, Any]:
        loo = self.loo_error_pct
        return {
            "kind": self.kind,
            "offset_mm": self.offset_mm,
            "preload_n": self.preload_n,
            "target": self.target,
            "model": round(self.model, 4),
            "unit": self.unit,
            "error_pct": round(self.error_pct, 3),
            "loo_error_pct": None if loo is None else round(loo, 3),
            "fitted": True,
            "within_tolerance": abs(self.error_pct) <= 100 * TOLERANCE,
        }


@dataclass(frozen=True)
class Plausible:
    low: float
    high: float
    unit: str
    source: str


#: Physically plausible ranges of the fitted values (interface coordinate), with where they come
#: from. A fit outside them is reported (`CalibrationResult.implausible`).
PLAUSIBLE: dict[str, Plausible] = {
    "pzt_free_stroke_um_per_v": Plausible(
        0.1, 1.5, "um/V", "multilayer PZT stacks give about 0.1–0.15 % of their length at 100 V "
        "(rig-hardware.md: a 10 mm stack 10–15 µm): 0.1–1.5 µm/V is a 10–100 mm stack"),
    "mount_stiffness_n_per_um": Plausible(
        0.02, 5.0, "N/um", "a preload screw acting through a compliant housing: softer than the "
        "stack (25–100 N/µm), of the order of the stage's own 0.19 N/µm at the interface "
        "(stage-model.md, modelling notes)"),
    "base_mass_kg": Plausible(
        0.01, 0.3, "kg", "the stack's base: screw, housing part and stack (a 10×10×36 mm stack "
        "alone is about 28 g at 7.8 g/cm³); the spec's estimate is about 1.2·M ≈ 110 g"),
    "lever_input_stiffness_n_per_um": Plausible(
        0.02, 5.0, "N/um", "a bridge-type flexure amplifier's input stiffness is low (its "
        "compliance grows with the amplification ratio, ×10.8 here); same order as the stage"),
    "stage_linear_stiffness_n_per_um[1]": Plausible(
        0.19, 2.0, "N/um", "must not fall with Δy (a larger offset stiffens the NSM, spec)"),
    "stage_linear_stiffness_n_per_um[2]": Plausible(
        0.19, 5.0, "N/um", "must not fall with Δy (a larger offset stiffens the NSM, spec)"),
    "hardening_coefficient": Plausible(
        0.0, 1.0, "N/um^2 per (N/um)^n", "the hardening must stay a correction over the stroke "
        "(k2·u < k1 over the 0–25 µm interface stroke)"),
}


@dataclass
class FittedValue:
    name: str
    value: float
    std_error: float
    unit: str
    plausible: Plausible

    @property
    def is_plausible(self) -> bool:
        return self.plausible.low <= self.value <= self.plausible.high

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "value": self.value, "std_error": self.std_error,
                "unit": self.unit, "plausible_low": self.plausible.low,
                "plausible_high": self.plausible.high, "plausible": self.is_plausible,
                "source": self.plausible.source}


@dataclass
class CalibrationResult:
    stage: StageParams
    rows: list[TargetRow]
    cost: float
    nfev: int
    success: bool
    message: str
    fitted: list[FittedValue] = field(default_factory=list)
    reduced_chi2: float = float("nan")
    notes: list[str] = field(default_factory=list)

    @property
    def all_within_tolerance(self) -> bool:
        return all(abs(r.error_pct) <= 100 * TOLERANCE for r in self.rows)

    @property
    def all_loo_within_tolerance(self) -> bool | None:
        loo = [r.loo_error_pct for r in self.rows]
        if any(x is None for x in loo):
            return None
        return all(abs(x) <= 100 * LOO_TOLERANCE for x in loo if x is not None)

    @property
    def implausible(self) -> list[str]:
        return [f.name for f in self.fitted if not f.is_plausible]

    def criterion_row(self) -> dict[str, Any]:
        """The criterion example: it defines M (so it is met by construction, not evidence)."""
        from sim_device.model.criterion import paper_min_preload

        model = paper_min_preload(self.stage, paper.CRITERION_FD_HZ, paper.CRITERION_AMPLITUDE_UM,
                                  paper.CRITERION_FN_HZ).min_preload_n
        target = paper.CRITERION_MIN_PRELOAD_N
        return {"kind": "criterion", "offset_mm": 0.0, "preload_n": None, "target": target,
                "model": round(model, 4), "unit": "N",
                "error_pct": round(100.0 * (model - target) / target, 3), "loo_error_pct": None,
                "fitted": False,
                "note": "defines the stage mass M (relation 6 solved for M): met by construction"}


#: The seven log-parameters: starting point and bounds (wide, physically plausible).
_X0 = {
    "d_um_per_v": 0.9,
    "kh_n_per_um": 0.1,
    "mb_kg": 0.08,
    "kl_n_per_um": 0.13,
    "k1_ratio_35": 1.5,
    "k1_ratio_7": 2.4,
    "gamma": 0.025,
}
_LO = {"d_um_per_v": 0.01, "kh_n_per_um": 1e-3, "mb_kg": 1e-4, "kl_n_per_um": 1e-3,
       "k1_ratio_35": 1.0, "k1_ratio_7": 1.0, "gamma": 1e-9}
_HI = {"d_um_per_v": 10.0, "kh_n_per_um": 100.0, "mb_kg": 1.0, "kl_n_per_um": 100.0,
       "k1_ratio_35": 50.0, "k1_ratio_7": 50.0, "gamma": 10.0}
_KEYS = list(_X0)


def _stage_from(x: np.ndarray, template: dict[str, Any]) -> StageParams:
    v = dict(zip(_KEYS, np.exp(x), strict=True))
    k10 = criterion_stiffness_n_per_um()
    k1 = [k10, k10 * v["k1_ratio_35"], k10 * v["k1_ratio_35"] * v["k1_ratio_7"]]
    return StageParams(
        **template,
        stage_mass_kg=criterion_mass_kg(),
        stage_linear_stiffness_n_per_um=k1,
        hardening_coefficient=v["gamma"],
        pzt_free_stroke_um_per_v=v["d_um_per_v"],
        mount_stiffness_n_per_um=v["kh_n_per_um"],
        base_mass_kg=v["mb_kg"],
        lever_input_stiffness_n_per_um=v["kl_n_per_um"],
    )


def evaluate(stage: StageParams, chain: ChainParams) -> list[TargetRow]:
    """Model versus every table target."""
    rows = []
    for (dy, fp), target in STATIC_TARGETS_UM.items():
        model = static_displacement_um(stage, chain, dy, fp, STATIC_VOLTAGE_V)
        rows.append(TargetRow("static", dy, fp, target, model, "um"))
    for dy, target in FNF_TARGETS_HZ.items():
        # the paper measured the FNF by frequency response: the model's first resonance peak
        rows.append(TargetRow("fnf", dy, FNF_PRELOAD_N, target,
                              frf_fnf_hz(stage, chain, dy, FNF_PRELOAD_N), "Hz"))
    return rows


def _sigmas() -> np.ndarray:
    return np.array([TARGET_UNCERTAINTY["static"]] * len(STATIC_TARGETS_UM)
                    + [TARGET_UNCERTAINTY["fnf"]] * len(FNF_TARGETS_HZ))


def _targets() -> np.ndarray:
    return np.array([*STATIC_TARGETS_UM.values(), *FNF_TARGETS_HZ.values()])


def _fit(chain: ChainParams, template: dict[str, Any], keep: list[int],
         start: np.ndarray | None = None, max_nfev: int = 2000) -> Any:
    from scipy.optimize import least_squares  # imported here: keeps the package import cheap

    targets, sig = _targets(), _sigmas()

    def residuals(x: np.ndarray) -> np.ndarray:
        rows = evaluate(_stage_from(x, template), chain)
        r = np.array([(row.model - t) / (t * s) for row, t, s in zip(rows, targets, sig,
                                                                      strict=True)])
        return r[keep]

    lo = np.log([_LO[k] for k in _KEYS])
    hi = np.log([_HI[k] for k in _KEYS])
    starts = [start] if start is not None else [
        np.clip(np.log([_X0[k] for k in _KEYS]) + np.log(f) * np.array([0, 1, 0, 1, 0, 0, 0]),
                lo, hi) for f in (1.0, 0.5, 2.0)]
    best = None
    for x0 in starts:
        sol = least_squares(residuals, x0, bounds=(lo, hi), x_scale=1.0, xtol=1e-10,
                            ftol=1e-10, gtol=1e-10, max_nfev=max_nfev)
        if best is None or sol.cost < best.cost:
            best = sol
        # A start that fits within the stated uncertainties (χ² per target below 1) is the
        # answer; the other starts are for a fit that did not get there.
        if 2.0 * best.cost < len(keep):
            break
    return best


def _fitted_values(stage: StageParams, x: np.ndarray, jac: np.ndarray) -> list[FittedValue]:
    """The fitted values with standard errors: cov_x = (JᵀJ)⁻¹ on log-parameters, se = θ·σ_x."""
    cov_x = np.linalg.pinv(jac.T @ jac)
    se_x = np.sqrt(np.maximum(np.diag(cov_x), 0.0))
    th = np.exp(x)
    # Map the log-parameters' errors onto the stage's fields (first-order propagation).
    k10 = criterion_stiffness_n_per_um()
    k1 = stage.stage_linear_stiffness_n_per_um
    se_k1_35 = k1[1] * se_x[4]
    se_k1_7 = k1[2] * math.sqrt(cov_x[4, 4] + cov_x[5, 5] + 2 * cov_x[4, 5])
    del k10
    values = [
        ("pzt_free_stroke_um_per_v", th[0], th[0] * se_x[0], "um/V"),
        ("mount_stiffness_n_per_um", th[1], th[1] * se_x[1], "N/um"),
        ("base_mass_kg", th[2], th[2] * se_x[2], "kg"),
        ("lever_input_stiffness_n_per_um", th[3], th[3] * se_x[3], "N/um"),
        ("stage_linear_stiffness_n_per_um[1]", k1[1], se_k1_35, "N/um"),
        ("stage_linear_stiffness_n_per_um[2]", k1[2], se_k1_7, "N/um"),
        ("hardening_coefficient", th[6], th[6] * se_x[6], "N/um^2 per (N/um)^n"),
    ]
    return [FittedValue(n, float(v), float(e), u, PLAUSIBLE[n]) for n, v, e, u in values]


def calibrate(
    chain: ChainParams | None = None, choices: dict[str, Any] | None = None,
    leave_one_out: bool = True,
) -> CalibrationResult:
    """Fit the effective parameters; `choices` overrides the non-fitted StageParams defaults.

    With leave_one_out, every target is also predicted by a refit without it (9 more fits).
    """
    chain = chain or ChainParams()
    template = dict(choices or {})
    n = len(_targets())
    best = _fit(chain, template, list(range(n)))
    stage = _stage_from(best.x, template)
    rows = evaluate(stage, chain)
    if leave_one_out:
        for i in range(n):
            keep = [j for j in range(n) if j != i]
            # from the full fit; the left-out prediction settles long before the flat valley
            # a dropped target leaves is walked to its end (checked: 60 evaluations move it
            # by < 0.05 % against a full convergence)
            sol = _fit(chain, template, keep, start=best.x, max_nfev=LOO_MAX_EVALUATIONS)
            rows[i].loo_model = evaluate(_stage_from(sol.x, template), chain)[i].model
    dof = n - len(_KEYS)
    result = CalibrationResult(stage, rows, float(best.cost), int(best.nfev), bool(best.success),
                               str(best.message), _fitted_values(stage, best.x, best.jac),
                               float(2.0 * best.cost / dof))
    result.notes.append(
        f"{len(_KEYS)} fitted parameters for {n} measured targets ({dof} degrees of freedom); "
        "M and k1(0) are fixed by the criterion example and 227.64 Hz, not fitted")
    return result


# ----------------------------------------------------------------------------------------------
# configs/stage.toml: rendered here as text (the CLI writes the file; the model does no I/O)
# ----------------------------------------------------------------------------------------------

#: StageParams fields produced by the fit (the others are documented modelling choices).
FITTED_FIELDS = (
    "stage_mass_kg",
    "stage_linear_stiffness_n_per_um",
    "hardening_coefficient",
    "pzt_free_stroke_um_per_v",
    "mount_stiffness_n_per_um",
    "base_mass_kg",
    "lever_input_stiffness_n_per_um",
)


def toml_value(v: Any) -> str:
    """One TOML value: bool, int, float (nan and ±inf as TOML spells them), str, list/tuple."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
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
        lines.append(f"{name} = {toml_value(getattr(result.stage, name))}")
    lines += ["", "[chain]"]
    for name, info in ChainParams.model_fields.items():
        lines.append(_comment(f"{info.description}"))
        lines.append(f"{name} = {toml_value(getattr(chain, name))}")
    lines += [
        "",
        "# Target versus model, as printed by the calibration (not read back by the model).",
        "[calibration]",
        f"cost = {toml_value(result.cost)}",
        f"evaluations = {result.nfev}",
        f"success = {toml_value(result.success)}",
        f"tolerance_pct = {toml_value(100 * TOLERANCE)}",
        f"all_within_tolerance = {toml_value(result.all_within_tolerance)}",
        f"criterion_mass_kg = {toml_value(criterion_mass_kg())}",
        f"reduced_chi2 = {toml_value(result.reduced_chi2)}",
    ]
    for row in result.rows:
        d = row.as_dict()
        lines += [
            "",
            "[[calibration.rows]]",
            *(f"{k} = {toml_value(v)}" for k, v in d.items() if v is not None),
        ]
    for fv in result.fitted:
        lines += [
            "",
            "[[calibration.fitted]]",
            *(f"{k} = {toml_value(v)}" for k, v in fv.as_dict().items() if v is not None),
        ]
    return "\n".join(lines) + "\n"
