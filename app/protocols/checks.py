"""Pre-run checks: everything verified before anything moves.

`check(protocol, rig_limits, preload_estimate, model) -> CheckReport` compiles the protocol and
verifies:
- voltage: the PZT voltage within the rig's configured PZT limits and the amplifier's output
  range, and the AO voltage (PZT voltage / amplifier gain) within the AO channel's range;
- slew: the largest |dV/dt| within the rig's configured slew limit;
- current: the amplifier's current into the stack's capacitance, I = C·dV/dt, within its limit;
- the paper's no-separation criterion (acceleration matching) for the current preload estimate:
  F_p,min = M_e·A_i·((2π·f_d)² − (2π·f_n)²) for each harmonic drive component (f_d, A_i). Below it,
  a warning — or, with criterion_policy="refuse", an error — that names the minimum preload.

The criterion parameters come from a model object with `min_preload_n(drive_hz, amplitude_v,
offset_mm)` and `source`: `CriterionModel` is the paper's relation with fixed effective values
(interface mass M_e, the structure's natural frequency f_n, the actuation amplitude per volt at
the interface); app.rig_session.StageCriterion uses the calibrated lumped model's own criterion
(sim_device.model.criterion) instead. CriterionModel's defaults are the paper's example (stage-model.md: f_n = 227.64 Hz, A_i = 10 µm at 500 Hz needs 7.31 N, so
M_e ≈ 93 g) and the stroke at the PZT (≈ 212 µm / 10.8 ≈ 0.2 µm/V at 100 V).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from app.protocols.base import CompiledProtocol
from app.protocols.campaign import Campaign
from drivers.interfaces import PreloadEstimate

Level = Literal["ok", "warning", "error"]


def min_preload_n(effective_mass_kg: float, natural_hz: float, drive_hz: float,
                  amplitude_um: float) -> float:
    """The paper's criterion: F_p,min = M_e·A_i·((2π·f_d)² − (2π·f_n)²), N (0 below f_n).

    Contact holds while the stage's spring plus the preload can supply M_e·A_i·ω_d²
    (relation 6 of stage-model.md); below the natural frequency the spring alone suffices.
    """
    w_d = 2.0 * math.pi * drive_hz
    w_n = 2.0 * math.pi * natural_hz
    return max(0.0, effective_mass_kg * amplitude_um * 1e-6 * (w_d**2 - w_n**2))


@dataclass(frozen=True)
class CriterionModel:
    """The parameters of the no-separation criterion (effective values, see module docstring)."""

    effective_mass_kg: float = 0.093
    natural_hz: float = 227.64
    interface_um_per_v: float = 0.2
    source: str = "paper example (stage-model.md)"

    def min_preload_n(self, drive_hz: float, amplitude_v: float,
                      offset_mm: float | None = None) -> float:
        """Minimum preload, N, for a harmonic drive of amplitude_v (V at the PZT) at drive_hz."""
        return min_preload_n(self.effective_mass_kg, self.natural_hz, drive_hz,
                             amplitude_v * self.interface_um_per_v)


@dataclass(frozen=True)
class RigLimits:
    """What the rig allows, from configs/rig.toml (see from_rig_config in app.rig_session)."""

    pzt_min_v: float = 0.0
    pzt_max_v: float = 100.0
    amplifier_gain_v_per_v: float = 20.0
    amplifier_out_low_v: float = -30.0
    amplifier_out_high_v: float = 150.0
    ao_low_v: float = 0.0
    ao_high_v: float = 5.0
    max_slew_v_per_s: float = 1.0e6
    current_limit_a: float = 0.3
    pzt_capacitance_f: float = 1.0e-6
    max_sample_rate_hz: float = 345_000.0


@dataclass(frozen=True)
class CheckItem:
    name: str
    level: Level
    message: str
    value: float | None = None
    limit: float | None = None


@dataclass
class CheckReport:
    """The outcome of the pre-run checks; `ok` is False when any item is an error."""

    protocol: str
    items: list[CheckItem] = field(default_factory=list)
    min_preload_n: float = 0.0
    preload_n: float | None = None
    duration_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def errors(self) -> list[CheckItem]:
        return [i for i in self.items if i.level == "error"]

    @property
    def warnings(self) -> list[CheckItem]:
        return [i for i in self.items if i.level == "warning"]

    def add(self, name: str, level: Level, message: str, value: float | None = None,
            limit: float | None = None) -> None:
        self.items.append(CheckItem(name, level, message, value, limit))

    def summary(self) -> str:
        bad = [f"{i.level}: {i.message}" for i in self.items if i.level != "ok"]
        return "; ".join(bad) if bad else "all checks passed"

    def as_dict(self) -> dict[str, Any]:
        return {
            "protocol": self.protocol,
            "ok": self.ok,
            "min_preload_n": self.min_preload_n,
            "preload_n": self.preload_n,
            "duration_s": self.duration_s,
            "items": [i.__dict__ for i in self.items],
        }


def _preload_value(preload: PreloadEstimate | float | None) -> tuple[float | None, float]:
    if preload is None:
        return None, 0.0
    if isinstance(preload, PreloadEstimate):
        return preload.preload_n, preload.uncertainty_n
    return float(preload), 0.0


def check_compiled(compiled: CompiledProtocol, components: list[tuple[float, float]],
                   limits: RigLimits, preload: PreloadEstimate | float | None,
                   model: Any = None, *,
                   criterion_policy: Literal["warn", "refuse"] = "warn",
                   offset_mm: float | None = None) -> CheckReport:
    """Check an already compiled protocol (see `check`)."""
    model = model or CriterionModel()
    rep = CheckReport(protocol=compiled.name, duration_s=compiled.duration_s)
    v_lo, v_hi = compiled.voltage_range_v()

    # Voltage at the PZT against the configured stack limits and the amplifier's output range.
    lo_lim = max(limits.pzt_min_v, limits.amplifier_out_low_v)
    hi_lim = min(limits.pzt_max_v, limits.amplifier_out_high_v)
    if v_lo < lo_lim - 1e-9 or v_hi > hi_lim + 1e-9:
        rep.add("voltage", "error",
                f"PZT voltage spans [{v_lo:g}, {v_hi:g}] V, outside the allowed "
                f"[{lo_lim:g}, {hi_lim:g}] V", max(abs(v_lo), abs(v_hi)), hi_lim)
    else:
        rep.add("voltage", "ok", f"PZT voltage [{v_lo:g}, {v_hi:g}] V within "
                f"[{lo_lim:g}, {hi_lim:g}] V", v_hi, hi_lim)

    # AO voltage: the amplifier multiplies the AO pin voltage by its gain.
    g = limits.amplifier_gain_v_per_v
    ao_lo, ao_hi = v_lo / g, v_hi / g
    if ao_lo < limits.ao_low_v - 1e-9 or ao_hi > limits.ao_high_v + 1e-9:
        rep.add("ao_voltage", "error",
                f"AO voltage spans [{ao_lo:g}, {ao_hi:g}] V (PZT / gain {g:g}), outside the AO "
                f"range [{limits.ao_low_v:g}, {limits.ao_high_v:g}] V", ao_hi, limits.ao_high_v)
    else:
        rep.add("ao_voltage", "ok", f"AO voltage [{ao_lo:g}, {ao_hi:g}] V within range")

    if compiled.sample_rate_hz > limits.max_sample_rate_hz:
        rep.add("sample_rate", "error",
                f"sample rate of {compiled.sample_rate_hz:g} Hz is not in range "
                f"[1000, {limits.max_sample_rate_hz:g}] Hz", compiled.sample_rate_hz,
                limits.max_sample_rate_hz)

    slew = compiled.max_slew_v_per_s()
    if slew > limits.max_slew_v_per_s:
        rep.add("slew", "error", f"slew of {slew:g} V/s exceeds the rig's limit of "
                f"{limits.max_slew_v_per_s:g} V/s", slew, limits.max_slew_v_per_s)
    else:
        rep.add("slew", "ok", f"slew {slew:g} V/s within {limits.max_slew_v_per_s:g} V/s",
                slew, limits.max_slew_v_per_s)

    # Current into the stack's capacitance: I = C·dV/dt.
    current_a = limits.pzt_capacitance_f * slew
    if current_a > limits.current_limit_a:
        rep.add("current", "error",
                f"peak current C·dV/dt = {limits.pzt_capacitance_f:g} F × {slew:g} V/s = "
                f"{current_a * 1e3:.1f} mA exceeds the amplifier's limit of "
                f"{limits.current_limit_a * 1e3:.1f} mA", current_a, limits.current_limit_a)
    else:
        rep.add("current", "ok", f"peak current {current_a * 1e3:.1f} mA within "
                f"{limits.current_limit_a * 1e3:.1f} mA", current_a, limits.current_limit_a)

    # The no-separation criterion for each drive component; the worst one decides.
    need_n = max((model.min_preload_n(f, a, offset_mm) for f, a in components), default=0.0)
    rep.min_preload_n = need_n
    value_n, unc_n = _preload_value(preload)
    rep.preload_n = value_n
    bad_level: Level = "error" if criterion_policy == "refuse" else "warning"
    if math.isinf(need_n):
        rep.add("separation", bad_level, "no admissible preload keeps contact under this drive "
                f"({model.source})", value_n, need_n)
    elif need_n <= 0.0:
        rep.add("separation", "ok", "the drive stays below the natural frequency: no preload "
                "is needed by the criterion", 0.0, value_n)
    elif value_n is None:
        rep.add("separation", "warning", f"preload unknown; this drive needs at least "
                f"{need_n:.2f} N of preload to stay in contact", None, need_n)
    elif value_n - unc_n < need_n:
        rep.add("separation", bad_level,
                f"preload {value_n:.2f} ± {unc_n:.2f} N is below the minimum preload of "
                f"{need_n:.2f} N for this drive: PZT and stage are expected to separate",
                value_n, need_n)
    else:
        rep.add("separation", "ok", f"preload {value_n:.2f} ± {unc_n:.2f} N covers the minimum "
                f"preload of {need_n:.2f} N", value_n, need_n)
    return rep


def check(protocol: Any, rig_limits: RigLimits, preload_estimate: PreloadEstimate | float | None,
          model: Any = None, *,
          criterion_policy: Literal["warn", "refuse"] = "warn",
          offset_mm: float | None = None) -> CheckReport:
    """Check a protocol (or every run of a campaign) against the rig and the criterion.

    For a campaign, each run is checked with the preload its preceding steps set (or
    preload_estimate where none did yet); the items are prefixed with the run's name.
    """
    if isinstance(protocol, Campaign):
        rep = CheckReport(protocol=protocol.name)
        for k, (planned_mm, planned_n, run) in enumerate(protocol.plan()):
            pre = planned_n if planned_n is not None else preload_estimate
            off = planned_mm if planned_mm is not None else offset_mm
            sub = check(run, rig_limits, pre, model, criterion_policy=criterion_policy,
                        offset_mm=off)
            tag = f"{k + 1}:{run.label}"
            rep.items.extend(CheckItem(i.name, i.level, f"[{tag}] {i.message}", i.value, i.limit)
                             for i in sub.items)
            rep.min_preload_n = max(rep.min_preload_n, sub.min_preload_n)
            rep.duration_s += sub.duration_s
        value_n, _ = _preload_value(preload_estimate)
        rep.preload_n = value_n
        return rep
    try:
        compiled = protocol.compile(protocol.sample_rate_hz)
    except ValueError as exc:
        rep = CheckReport(protocol=getattr(protocol, "label", "protocol"))
        rep.add("compile", "error", str(exc))
        return rep
    return check_compiled(compiled, protocol.drive_components(), rig_limits, preload_estimate,
                          model, criterion_policy=criterion_policy, offset_mm=offset_mm)
