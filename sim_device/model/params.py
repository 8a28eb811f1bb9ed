"""The model's parameters: pydantic models loaded from configs/stage.toml.

Coordinates and units
---------------------
Every mechanical quantity of the lumped model lives in the *interface coordinate* u: the motion of
the PZT/stage contact along the drive axis, in µm. The stage output (what the capacitive sensor
sees on the NSM platform) is ``lever_ratio · u`` (×10.8, the bridge-plus-lever amplification).
Forces are in N, stiffnesses in N/µm, masses in kg, times in s, voltages in V.

Two groups of parameters:
- ``StageParams``: the mechanics (stage, NSM, the stack, its base and mount, the contact spring). The *fitted* ones are produced
  by ``stagelab model calibrate`` from the measured tables (docs/model.md); the others are
  documented modelling choices, written to the same file with their value.
- ``ChainParams``: the electrical chain and the sensor (amplifier, PZT capacitance, hysteresis,
  sensor bandwidth and noise) and the integrator step: device-data defaults (rig-hardware.md).

Bad values are refused with the file, the field, the value and the allowed range.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from sim_device.model.layout import CONTACT_REFERENCE_FORCE_N  # noqa: F401  (re-exported)

#: The three offsets Δy at which the paper measured the stage (mm); the stiffness coefficients
#: are given at these and interpolated monotonically in between.
TESTED_OFFSETS_MM: tuple[float, float, float] = (0.0, 3.5, 7.0)

#: The admissible offset range of the NSM bolt, mm.
OFFSET_MIN_MM = 0.0
OFFSET_MAX_MM = 7.0



def default_stage_config_path() -> Path:
    """Return configs/stage.toml at the repository root."""
    from stagelab_configs import config_path  # the packaged configs, or $STAGELAB_CONFIGS

    return config_path("stage.toml")


class ModelConfigError(ValueError):
    """A configuration value outside its allowed range, or a missing/unreadable file."""


def _increasing3(name: str, values: list[float]) -> list[float]:
    if len(values) != 3:
        raise ValueError(f"{name} needs 3 values (at Δy = 0, 3.5, 7 mm), got {len(values)}")
    for v in values:
        if not (v > 0.0):
            raise ValueError(f"{name} value {v!r} is not in range (0, inf)")
    if not (values[0] <= values[1] <= values[2]):
        raise ValueError(
            f"{name} = {values} must be non-decreasing with Δy (a larger offset stiffens the NSM)"
        )
    return values


class StageParams(BaseModel):
    """Mechanical parameters of the lumped model, in the interface coordinate (µm at the contact).

    The structure (docs/model.md): frame —[preload path behind the stack: mount k_h]— base m_b
    (screw, housing, the stack's own mass) —[stack: stiff k_stack, massless, imposing its free
    stroke x0]— contact —[lever compliance k_l between its input and the stage mass]— stage M
    —[NSM F_s(u) ∥ preload path]— frame. The stack, its contact and the lever's input compliance
    are springs in series with no mass between them: one unilateral spring of stiffness
    k_c = 1/(1/k_stack + 1/k_l) that cannot pull.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    lever_ratio: float = Field(
        default=10.8, gt=1.0, le=100.0,
        description="Output/interface amplification of the bridge+lever flexure (paper: 10.8).",
    )
    stage_mass_kg: float = Field(
        gt=0.0, le=10.0,
        description="Effective stage mass at the interface; fixed (not fitted) by the paper's "
        "criterion example (227.64 Hz, 500 Hz, 10 µm -> 7.31 N) through relation 6, "
        "F = M·A·(ωd² − ωn²).",
    )
    stage_linear_stiffness_n_per_um: list[float] = Field(
        description="Linear term k1 of the NSM restoring force F_s = k1·u + k2·u·|u| + κ_s·u^1.5 "
        "at Δy = 0, 3.5, 7 mm; k1(0) fixed by the criterion example (M·(2π·227.64 Hz)², the "
        "structure alone), k1(3.5) and k1(7) fitted.",
    )
    hardening_coefficient: float = Field(
        ge=0.0, le=1e3,
        description="γ of the NSM's hardening law k2(Δy) = γ·(k1(Δy) − k1(0))^n, N/µm² per "
        "(N/µm)^n: the bolt offset bends the beams, which raises both the linear stiffness and "
        "the hardening together; fitted.",
    )
    hardening_exponent: float = Field(
        default=1.5, gt=0.0, le=4.0,
        description="n of the hardening law k2(Δy) = γ·(k1(Δy) − k1(0))^n (choice, selected by "
        "leave-one-out cross-validation among 1.25, 1.5 and 2; docs/model.md).",
    )
    preload_path_hertz_n_per_um1p5: float = Field(
        default=0.005, ge=0.0, le=10.0,
        description="Hertz coefficient κ_s of the preload path, in parallel with the NSM "
        "(relation 2's K_s): F = κ_s·max(u, 0)^1.5, stiffness 1.5·κ_s^(2/3)·F^(1/3) (choice: "
        "makes the FNF rise steeply at low preload and flatten; 0.005 gives the smallest "
        "leave-one-out errors of 0.005, 0.008 and 0.012; docs/model.md).",
    )
    stage_damping_ratio: float = Field(
        default=0.05, gt=0.0, lt=1.0,
        description="Viscous damping ratio of the stage alone at Δy = 0 (choice: an aluminium "
        "flexure with its preload path, a few %); c_s = 2ζ·sqrt(k1(0)·M).",
    )
    stage_friction_n: float = Field(
        default=0.02, ge=0.0, le=5.0,
        description="Coulomb friction in the stage/preload path (choice: small; with the damping "
        "and the clearance it makes the stage lag the PZT near the bottom of a slow fall at "
        "zero preload, spec modelling notes).",
    )
    pzt_creep_fraction: float = Field(
        default=0.0, ge=0.0, le=0.5,
        description="The stack's creep: the fraction G of its free stroke that follows the "
        "drive through a first-order lag of pzt_creep_time_s, x0 = (1 − G)·x0_PI + G·lag(x0_PI) "
        "(settled, the stroke the static tables hold); 0: none, the calibrated model. "
        "Identified from records when the model without it does not describe them "
        "(docs/identification.md).",
    )
    pzt_creep_time_s: float = Field(
        default=0.1, ge=1e-4, le=100.0,
        description="The creep lag's time constant τ, s (no effect at pzt_creep_fraction 0).",
    )
    output_mode_mass_ratio: float = Field(
        default=0.0, ge=0.0, le=2.0,
        description="An output mode: a mass μ·M on a spring and damper to the stage, which the "
        "sensor looks at (what carries the target, a bracket); μ = 0: none, the calibrated "
        "model. Identified from records when the model without it does not describe them "
        "(docs/identification.md). The modal analysis (relation 4) leaves it out.",
    )
    output_mode_frequency_hz: float = Field(
        default=1000.0, ge=50.0, le=20_000.0,
        description="The output mode's own frequency sqrt(k_r/m_r)/2π, Hz (no effect at μ = 0).",
    )
    output_mode_damping_ratio: float = Field(
        default=0.02, ge=0.0, le=0.5,
        description="The output mode's damping ratio, c_r = 2ζ_r·m_r·ω_r (no effect at μ = 0).",
    )
    stage_stiction_n: float = Field(
        default=0.0, ge=0.0, le=5.0,
        description="Stiction: the friction's excess over stage_friction_n at rest, fading above "
        "the Stribeck velocity, F(v) = F_f + F_st·exp(−|v/v_St|^δ) (0: the Coulomb law, the "
        "calibrated model). Identified from records when the Coulomb law does not describe "
        "them (docs/identification.md).",
    )
    stribeck_velocity_um_per_s: float = Field(
        default=100.0, gt=0.0, le=1e6,
        description="Stribeck velocity v_St of the stiction's fade, interface µm/s (no effect "
        "with stage_stiction_n = 0).",
    )
    stribeck_shape: float = Field(
        default=1.0, ge=0.25, le=4.0,
        description="Shape exponent δ of the Stribeck curve exp(−|v/v_St|^δ) (1: exponential, "
        "2: Gaussian; no effect with stage_stiction_n = 0).",
    )
    assembly_clearance_um: float = Field(
        default=0.3, ge=0.0, le=10.0,
        description="Clearance between the stack's end and the stage at zero preload, interface "
        "µm (choice; closed as soon as the screw is tightened, F_p > 0).",
    )
    friction_smoothing_um_per_s: float = Field(
        default=10.0, gt=0.0, le=1e4,
        description="Velocity scale v_f of the smoothed friction law F_f·v/(|v| + v_f) (numerical "
        "choice: small against the stage's speeds, so the law is nearly Coulomb's).",
    )
    pzt_free_stroke_um_per_v: float = Field(
        gt=0.0, le=10.0,
        description="Free stroke of the stack per amplifier volt on the rising branch "
        "(x0 = d·H(V)), µm/V at the interface; fitted (multilayer stacks: about 0.1–0.15 % of "
        "their length at 100 V).",
    )
    stack_stiffness_n_per_um: float = Field(
        default=50.0, gt=0.0, le=1e4,
        description="Stiffness of the piezo stack with its tip contact (choice: multilayer stacks "
        "of 10×10 mm cross-section and 20–60 mm length are 25–100 N/µm). Stiff and massless: it "
        "imposes its free stroke between the base and the contact.",
    )
    mount_stiffness_n_per_um: float = Field(
        gt=0.0, le=1e4,
        description="Stiffness k_h of the preload path behind the stack (the screw, its thread "
        "and the housing that carries the stack's base), seen at the interface; fitted.",
    )
    base_mass_kg: float = Field(
        gt=0.0, le=10.0,
        description="Mass m_b of the stack's base (screw, housing part and the stack itself) that "
        "the mount carries; fitted (the coupled FNF at Δy = 0, 10 N is below the structure's "
        "227.64 Hz).",
    )
    mount_damping_ratio: float = Field(
        default=0.10, gt=0.0, lt=1.0,
        description="Viscous damping ratio of the base on its mount (choice: a bolted, lossy "
        "joint); c_h = 2ζ_h·sqrt(k_h·m_b).",
    )
    lever_input_stiffness_n_per_um: float = Field(
        gt=0.0, le=1e4,
        description="Compliance of the bridge+lever between its input (where the stack pushes) "
        "and the stage mass, as a stiffness at the interface, k_l; fitted (sets how little the "
        "FNF grows with Δy).",
    )
    contact_exponent: float = Field(
        default=1.0, ge=1.0, le=3.0,
        description="Exponent n of the contact spring's law F = F_r·(k_c·δ/F_r)^n, F_r = "
        "CONTACT_REFERENCE_FORCE_N (1: linear, the calibrated model; 1.5: a Hertz tip on a "
        "flat); k_c is then the contact's secant stiffness at F_r. Identified from records "
        "when the linear law does not describe them (docs/identification.md).",
    )
    contact_damping_s_per_m: float = Field(
        default=0.5, ge=0.0, le=100.0,
        description="Contact damping α (Hunt–Crossley form): F_c = k_c·δ·(1 + α·δ̇) (choice; "
        "sets the restitution of impacts).",
    )
    max_preload_n: float = Field(
        default=50.0, gt=0.0, le=1000.0,
        description="Largest preload the screw may be set to (choice: well above the 10 N tested).",
    )

    @field_validator("stage_linear_stiffness_n_per_um")
    @classmethod
    def _k1_ok(cls, v: list[float]) -> list[float]:
        return _increasing3("stage_linear_stiffness_n_per_um", v)

    @property
    def contact_stiffness_n_per_um(self) -> float:
        """k_c = 1/(1/k_stack + 1/k_l): the stack and the lever's input compliance in series."""
        return 1.0 / (1.0 / self.stack_stiffness_n_per_um
                      + 1.0 / self.lever_input_stiffness_n_per_um)


class ChainParams(BaseModel):
    """Amplifier, PZT electrical side, hysteresis, sensor and integrator settings.

    The amplifier's and sensor's fields here are the model's stand-alone defaults; wherever a rig
    is configured (the twin, `stagelab model ...`) they are replaced by the configured amplifier
    model's electricals and the sensor's bandwidth (sim_device.rig.chain_from_config).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    gain_v_per_v: float = Field(
        default=20.0, gt=0.0, le=1000.0,
        description="Amplifier voltage gain (PiezoDrive PDu150-like: 20, so 0–5 V AO -> 0–100 V).",
    )
    output_low_v: float = Field(default=-30.0, ge=-1000.0, le=0.0,
                                description="Amplifier output rail, low (PDu150: −30 V).")
    output_high_v: float = Field(default=150.0, gt=0.0, le=1000.0,
                                 description="Amplifier output rail, high (PDu150: +150 V).")
    current_limit_a: float = Field(
        default=0.3, gt=0.0, le=100.0,
        description="Amplifier peak current; slew limit into the PZT is I_max/C (PDu150: 300 mA).",
    )
    bandwidth_hz: float = Field(
        default=20_000.0, gt=0.0, le=1e6,
        description="Amplifier small-signal bandwidth, first-order (typical: tens of kHz).",
    )
    pzt_capacitance_f: float = Field(
        default=1.0e-6, gt=0.0, le=1e-3,
        description="PZT stack capacitance (a 10 mm stack: 0.3–1.8 µF).",
    )
    hysteresis_fraction: float = Field(
        default=0.12, ge=0.0, le=0.3,
        description="Open-loop hysteresis: widest loop gap over span for a 0→100→0 V cycle "
        "(typical stacks 10–15 %).",
    )
    hysteresis_plays: int = Field(
        default=6, ge=1, le=32, description="Number of play operators of the Prandtl–Ishlinskii model."
    )
    hysteresis_span_v: float = Field(
        default=100.0, gt=0.0, le=1000.0,
        description="Voltage span the hysteresis is normalised to (the rig's 0–100 V).",
    )
    sensor_bandwidth_hz: float = Field(
        default=10_000.0, gt=0.0, le=1e6,
        description="Capacitive sensor −3 dB bandwidth, first-order (several kHz to 15 kHz).",
    )
    sensor_noise_um_rms: float = Field(
        default=0.015, ge=0.0, le=10.0,
        description="Sensor white noise at the output, µm rms (0.004 % FS at 15 kHz of ~400 µm).",
    )
    max_step_s: float = Field(
        default=1.0e-5, gt=0.0, le=1e-3,
        description="Largest internal integration step; each sample is split into "
        "ceil(1/(rate·max_step)) equal sub-steps (numerical choice, stable for the contact).",
    )

    @model_validator(mode="after")
    def _rails_ordered(self) -> ChainParams:
        if not self.output_low_v < self.output_high_v:
            raise ValueError(
                f"output_low_v ({self.output_low_v:g} V) must be below output_high_v "
                f"({self.output_high_v:g} V)"
            )
        return self


def _format_validation_error(path: Path | str, section: str, err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"])
        value = e.get("input")
        msg = e["msg"]
        ctx = e.get("ctx") or {}
        bounds = []
        for key, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            if key in ctx:
                bounds.append(f"{sym} {ctx[key]}")
        rng = f" (allowed: {', '.join(bounds)})" if bounds else ""
        parts.append(f"{path}: [{section}] {loc}: value {value!r}: {msg}{rng}")
    return "; ".join(parts)


def _read_toml(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise ModelConfigError(
            f"{path}: no such file (create it with `stagelab model calibrate`)"
        )
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ModelConfigError(f"{path}: not valid TOML: {exc}") from exc


def _section(path: Path, data: dict[str, Any], name: str) -> dict[str, Any]:
    sec = data.get(name)
    if sec is None:
        raise ModelConfigError(f"{path}: missing section [{name}]")
    if not isinstance(sec, dict):
        raise ModelConfigError(f"{path}: [{name}] must be a table")
    return sec


def load_stage_params(path: str | Path | None = None) -> StageParams:
    """Load the [stage] section of configs/stage.toml (or `path`) into StageParams.

    Raises ModelConfigError naming the file, the field, the value and the allowed range.
    """
    p = Path(path) if path is not None else default_stage_config_path()
    data = _read_toml(p)
    try:
        return StageParams.model_validate(_section(p, data, "stage"))
    except ValidationError as exc:
        raise ModelConfigError(_format_validation_error(p, "stage", exc)) from exc


def load_chain_params(path: str | Path | None = None) -> ChainParams:
    """Load the [chain] section of configs/stage.toml (or `path`); defaults if it is absent."""
    p = Path(path) if path is not None else default_stage_config_path()
    data = _read_toml(p)
    sec = data.get("chain", {})
    if not isinstance(sec, dict):
        raise ModelConfigError(f"{p}: [chain] must be a table")
    try:
        return ChainParams.model_validate(sec)
    except ValidationError as exc:
        raise ModelConfigError(_format_validation_error(p, "chain", exc)) from exc


def load_model_params(path: str | Path | None = None) -> tuple[StageParams, ChainParams]:
    """Load both sections of the model's config file."""
    return load_stage_params(path), load_chain_params(path)


def check_range(name: str, value: float, low: float, high: float, unit: str = "") -> float:
    """Return value if low <= value <= high (NaN refused), else raise ValueError naming both."""
    if not (low <= value <= high):
        u = f" {unit}" if unit else ""
        raise ValueError(f"{name}: value of {value:g}{u} is not in range [{low:g}, {high:g}]{u}")
    return float(value)
