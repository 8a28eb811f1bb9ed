"""Pre-run checks: everything verified before anything moves.

`check(protocol, rig_limits, preload_estimate, model) -> CheckReport` compiles the protocol and
verifies:
- voltage: the PZT voltage within the rig's configured PZT limits and the amplifier's output
  range, and the AO voltage (PZT voltage / amplifier gain) within the AO channel's range;
- slew: the largest |dV/dt| within the rig's configured slew limit;
- current: the amplifier's current into the stack's capacitance, I = C·dV/dt, within its limit;
- separation: will PZT and stage separate under this drive at the preload estimate?
  With the calibrated model (app.rig_session.StageCriterion: it has `separates(...)`), the
  compiled drive itself is run through the model's time-domain simulation
  (sim_device.model.timedomain, the twin's own equations and the rig's amplifier) — a bounded
  stretch of it (`simulated_stretch`: a periodic drive's first 0.3 s, a staircase or sweep
  whole up to 6 s) — at the estimate and at the ends of its uncertainty band: it *separates*
  (even the band's upper end loses contact), *holds* (even the lower end keeps it) or is
  *uncertain* (the band straddles the threshold). The model's minimum preload is bisected on the
  same stretch within a time bound (`BISECT_BUDGET_S`). A square's message states the edge time
  that decides it: the protocol's edge or the amplifier's slew C·ΔV/I_max, whichever is slower.
  The paper's criterion (relation 6, acceleration matching, F_p,min = M_e·A_i·((2π·f_d)² −
  (2π·f_n)²) for each harmonic component (f_d, A_i) of the drive) is a supplementary line
  (`criterion`), never the verdict. "separates" is a warning, or with criterion_policy="refuse"
  an error; "uncertain" is a warning.
- Without the calibrated model (`CriterionModel`: the paper's relation with fixed effective
  values — interface mass M_e, the structure's f_n, the amplitude per volt at the interface) the
  relation decides, as the paper's example does (stage-model.md: f_n = 227.64 Hz, A_i = 10 µm at
  500 Hz needs 7.31 N, so M_e ≈ 93 g; ≈ 212 µm / 10.8 ≈ 0.2 µm/V at 100 V).
Relation 6 itself is sim_device.model.relations.min_preload_n (one copy).

The preload advisor (app.maps.advise, docs/advisor.md) adds an `advice` item (the preload to set
with its margin, and the screwdriver torque for it) and `CheckReport.advice`. When a complete
preload design map covers the drive, the map's interpolated threshold with its uncertainty
decides the separation item instead of the simulation (`_map_separation`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from app.protocols.base import CompiledProtocol
from app.protocols.campaign import Campaign
from app.protocols.waveforms import resolve_drive
from drivers.interfaces import PreloadEstimate
from sim_device.model.relations import min_preload_n as relation6_min_preload_n

Level = Literal["ok", "warning", "error"]
Verdict = Literal["separates", "holds", "uncertain"]

#: A periodic drive (square, triangle, sine) is simulated over its first this many seconds:
#: many cycles of every drive the rig runs (a 20 Hz square: 6; the response settles in tens of
#: ms), so a run that separates does so within it.
PERIODIC_STRETCH_S = 0.3
#: A staircase or a sweep is simulated whole up to this long (its falling steps, its highest
#: frequencies come last), s; beyond, its first WHOLE_STRETCH_MAX_S.
WHOLE_STRETCH_MAX_S = 6.0
#: Wall time the bisection for the model's minimum preload may take, s (the verdict itself is
#: three simulations at most and is always computed).
BISECT_BUDGET_S = 0.1
#: Bisection steps at most (and at least, whatever the time); the bracket is reported.
BISECT_MAX_STEPS = 12
BISECT_MIN_STEPS = 4


class SeparationModel(Protocol):
    """What the simulated check needs of a model (app.rig_session.StageCriterion)."""

    source: str
    max_preload_n: float

    def separates(self, pzt_v: np.ndarray, sample_rate_hz: float, offset_mm: float,
                  preload_n: float) -> bool:
        """Does contact open anywhere while this PZT voltage plays (model from rest)?"""
        ...


@dataclass
class SeparationVerdict:
    """The simulated check's outcome at the preload estimate and its band's ends."""

    verdict: Verdict
    preloads_n: tuple[float, ...]  # simulated (band's low end, estimate, high end)
    separated: tuple[bool, ...]  # at each of preloads_n
    min_preload_n: float | None  # the model's minimum (the bracket's upper end); None: not found
    min_bracket_n: tuple[float, float] | None  # the minimum lies in [low, high]
    stretch_s: float  # drive simulated, s
    elapsed_s: float  # wall time of the whole check, s
    edge_s: float | None = None  # a square's edge time used, s
    edge_note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"verdict": self.verdict, "preloads_n": list(self.preloads_n),
                "separated": list(self.separated), "min_preload_n": self.min_preload_n,
                "min_bracket_n": list(self.min_bracket_n) if self.min_bracket_n else None,
                "stretch_s": self.stretch_s, "elapsed_s": self.elapsed_s,
                "edge_s": self.edge_s, "edge_note": self.edge_note}


def simulated_stretch(compiled: CompiledProtocol) -> np.ndarray:
    """The PZT voltage the check simulates: a periodic drive's first PERIODIC_STRETCH_S, a
    staircase's or a sweep's whole waveform up to WHOLE_STRETCH_MAX_S (lead-in included)."""
    limit_s = WHOLE_STRETCH_MAX_S if compiled.kind in ("staircase", "sweep") else \
        PERIODIC_STRETCH_S
    n = min(compiled.n_samples, max(1, int(round(limit_s * compiled.sample_rate_hz))))
    return compiled.samples(0, n)


def square_edge_s(compiled: CompiledProtocol, limits: RigLimits) -> tuple[float, str] | None:
    """A square's edge time that decides its separation: the protocol's edge or the amplifier's
    slew over the step (C·ΔV/I_max), whichever is slower; and a sentence saying which."""
    meta = compiled.metadata
    if compiled.kind != "square" or "edge_samples" not in meta:
        return None
    protocol_s = float(meta["edge_samples"]) / compiled.sample_rate_hz
    step_v = abs(float(meta["high_v"]) - float(meta["low_v"]))
    slew_s = limits.pzt_capacitance_f * step_v / limits.current_limit_a
    if slew_s > protocol_s:
        return slew_s, (f"edge {slew_s * 1e3:.2f} ms: the amplifier's slew over the "
                        f"{step_v:g} V step (C·ΔV/I_max = {limits.pzt_capacitance_f * 1e6:g} µF"
                        f" × {step_v:g} V / {limits.current_limit_a * 1e3:g} mA), slower than "
                        f"the protocol's {protocol_s * 1e3:.2f} ms")
    return protocol_s, (f"edge {protocol_s * 1e3:.2f} ms: the protocol's, slower than the "
                        f"amplifier's slew over the {step_v:g} V step ({slew_s * 1e3:.2f} ms)")


def separation_by_simulation(model: SeparationModel, compiled: CompiledProtocol,
                             preload_n: float | None, uncertainty_n: float, offset_mm: float,
                             limits: RigLimits, *, bisect: bool = True) -> SeparationVerdict:
    """Run the compiled drive's stretch through the model at the preload estimate and its band's
    ends; bisect the model's minimum preload within BISECT_BUDGET_S (bisect=False: do not)."""
    t0 = time.perf_counter()
    pzt_v = simulated_stretch(compiled)
    rate = compiled.sample_rate_hz
    top_n = float(model.max_preload_n)
    cache: dict[float, bool] = {}

    def sep(f_n: float) -> bool:
        f_n = min(max(0.0, f_n), top_n)
        if f_n not in cache:
            cache[f_n] = model.separates(pzt_v, rate, offset_mm, f_n)
        return cache[f_n]

    if preload_n is None:
        points: tuple[float, ...] = ()
    else:
        est = min(max(0.0, preload_n), top_n)
        lo, hi = max(0.0, est - uncertainty_n), min(top_n, est + uncertainty_n)
        points = tuple(sorted({lo, est, hi}))
    flags = tuple(sep(f) for f in points)
    verdict: Verdict = ("separates" if flags and all(flags) else
                        "holds" if flags and not any(flags) else "uncertain")
    bracket: tuple[float, float] | None = None
    minimum: float | None = None
    if bisect:
        # bracket [a, b]: a separates (or is 0), b holds; start from what was simulated
        held = [f for f in points if not cache[f]]
        lost = [f for f in points if cache[f]]
        b = min(held) if held else top_n
        a = max([f for f in lost if f < b], default=0.0)
        if not held and sep(top_n):
            bracket = None  # no admissible preload holds: minimum is inf
            minimum = math.inf
        elif a == 0.0 and not sep(0.0):
            bracket, minimum = (0.0, 0.0), 0.0
        else:
            t_bisect = time.perf_counter()
            for step in range(BISECT_MAX_STEPS):
                if b - a <= max(0.02 * b, 0.02) or (
                        step >= BISECT_MIN_STEPS
                        and time.perf_counter() - t_bisect > BISECT_BUDGET_S):
                    break
                mid = 0.5 * (a + b)
                if sep(mid):
                    a = mid
                else:
                    b = mid
            bracket, minimum = (a, b), b
    edge = square_edge_s(compiled, limits)
    return SeparationVerdict(verdict, points, flags, minimum, bracket,
                             pzt_v.size / rate, time.perf_counter() - t0,
                             edge[0] if edge else None, edge[1] if edge else "")


@dataclass(frozen=True)
class CriterionModel:
    """The parameters of the no-separation criterion (effective values, see module docstring)."""

    effective_mass_kg: float = 0.093
    natural_hz: float = 227.64
    interface_um_per_v: float = 0.2
    source: str = "paper example (stage-model.md)"

    def min_preload_n(self, drive_hz: float, amplitude_v: float,
                      offset_mm: float | None = None) -> float:
        """Minimum preload, N, for a harmonic drive of amplitude_v (V at the PZT) at drive_hz
        (relation 6; 0 below f_n, where the stage's spring alone suffices)."""
        return max(0.0, relation6_min_preload_n(self.effective_mass_kg,
                                                amplitude_v * self.interface_um_per_v,
                                                drive_hz, self.natural_hz))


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
    #: the simulated separation check (None where the paper's relation decided)
    separation: SeparationVerdict | None = None
    #: the preload advisor's answer (app.maps.advise.Advice, or CampaignAdvice); None if none
    advice: Any = None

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
            "separation": self.separation.as_dict() if self.separation else None,
            "advice": self.advice.as_dict() if self.advice is not None else None,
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
                   offset_mm: float | None = None, preload_config: Any = None,
                   map_search: list[Any] | None = None) -> CheckReport:
    """Check an already compiled protocol (see `check`). preload_config: the rig's
    [torque.preload] for the advice's torque (default its defaults); map_search: where the
    advisor looks for maps (default app.maps.advise.default_map_search())."""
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

    value_n, unc_n = _preload_value(preload)
    rep.preload_n = value_n
    bad_level: Level = "error" if criterion_policy == "refuse" else "warning"
    advise = _Advisor(compiled, components, limits, model, offset_mm, preload_config, map_search)
    if advise.source is not None:  # a map covers the drive: it decides
        _map_separation(rep, advise.source, value_n, unc_n, bad_level)
        advise(rep)
        return rep
    if callable(getattr(model, "separates", None)):
        _simulated_separation(rep, compiled, components, limits, model, value_n, unc_n,
                              offset_mm, bad_level)
        advise(rep)
        return rep
    # The paper's no-separation criterion for each drive component; the worst one decides.
    need_n = max((model.min_preload_n(f, a, offset_mm) for f, a in components), default=0.0)
    rep.min_preload_n = need_n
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
    advise(rep)
    return rep


class _Advisor:
    """The preload advisor's part in the check (app.maps.advise): a covering map's threshold
    (`source`, looked up first), and the `advice` item from the map, the check's own
    simulated verdict or the paper's criterion, whichever decided."""

    def __init__(self, compiled: CompiledProtocol, components: list[tuple[float, float]],
                 limits: RigLimits, model: Any, offset_mm: float | None, preload_config: Any,
                 map_search: list[Any] | None) -> None:
        from app.maps.advise import default_map_search, threshold_from_map

        self.args = (compiled, components, model, limits)
        self.off = offset_mm if offset_mm is not None else float(
            getattr(model, "default_offset_mm", None) or 0.0)
        self.preload_config = preload_config
        search = default_map_search() if map_search is None else map_search
        try:
            self.source = threshold_from_map(compiled, self.off, search)
        except ValueError as exc:  # a damaged store: said in the advice, the check goes on
            self.source, self.problem = None, str(exc)
        else:
            self.problem = ""

    def __call__(self, rep: CheckReport) -> None:
        from app.maps.advise import advise_compiled, recommend
        from drivers.preload import PreloadConfig

        compiled, components, model, limits = self.args
        config = self.preload_config or PreloadConfig()
        top = getattr(model, "max_preload_n", None)
        try:
            if self.source is not None:
                rep.advice = recommend(self.source, config, protocol=compiled.name,
                                       offset_mm=self.off, max_preload_n=top)
            else:
                rep.advice = advise_compiled(compiled, components, model, limits, self.off,
                                             search=[], preload_config=config,
                                             verdict=rep.separation)
        except ValueError as exc:
            rep.add("advice", "warning", f"no preload advice: {exc}")
            return
        note = f" (a map could not be read: {self.problem})" if self.problem else ""
        rep.add("advice", "ok", rep.advice.sentence() + note, rep.preload_n,
                rep.advice.preload_n)


def _map_separation(rep: CheckReport, source: Any, value_n: float | None, unc_n: float,
                    bad_level: Level) -> None:
    """The separation item from a map's threshold F ± k·u (k = the advisor's coverage): the
    preload band [estimate ± u] wholly above it holds, wholly below separates, else uncertain."""
    from app.maps.advise import DEFAULT_COVERAGE

    thr, band = source.threshold_n, DEFAULT_COVERAGE * source.uncertainty_n
    rep.min_preload_n = thr
    need = (f"the map's threshold is {thr:.2f} ± {band:.2f} N (k = {DEFAULT_COVERAGE:g}) "
            f"[{source.detail}]")
    if value_n is None:
        rep.add("separation", "warning", f"preload unknown; {need}", None, thr)
        return
    lo, hi = value_n - unc_n, value_n + unc_n
    text = f"preload {value_n:.2f} ± {unc_n:.2f} N"
    if hi < thr - band:
        rep.add("separation", bad_level, f"{text}: PZT and stage are expected to separate; "
                f"{need}", value_n, thr)
    elif lo >= thr + band:
        rep.add("separation", "ok", f"{text} holds contact; {need}", value_n, thr)
    else:
        rep.add("separation", "warning", f"{text} straddles the separation threshold: "
                f"separation uncertain; {need}", value_n, thr)


def _simulated_separation(rep: CheckReport, compiled: CompiledProtocol,
                          components: list[tuple[float, float]], limits: RigLimits, model: Any,
                          value_n: float | None, unc_n: float, offset_mm: float | None,
                          bad_level: Level) -> None:
    """The separation item from the model's simulation of the drive, and the paper's
    criterion as a supplementary `criterion` item."""
    off = offset_mm if offset_mm is not None else float(getattr(model, "default_offset_mm",
                                                                None) or 0.0)
    v = separation_by_simulation(model, compiled, value_n, unc_n, off, limits)
    rep.separation = v
    rep.min_preload_n = v.min_preload_n if v.min_preload_n is not None else 0.0
    how = f"simulated {v.stretch_s:.2f} s of the drive at Δy = {off:g} mm ({model.source})"
    if v.edge_note:
        how += f"; {v.edge_note}"
    if v.min_preload_n is None:
        need = ""
    elif math.isinf(v.min_preload_n):
        need = f"no preload up to {model.max_preload_n:g} N keeps contact"
    elif v.min_bracket_n and v.min_bracket_n[1] > v.min_bracket_n[0]:
        need = (f"the model's minimum preload is {v.min_preload_n:.2f} N "
                f"(between {v.min_bracket_n[0]:.2f} and {v.min_bracket_n[1]:.2f} N)")
    else:
        need = f"the model's minimum preload is {v.min_preload_n:.2f} N"
    tail = (f"; {need}" if need else "") + f" [{how}]"
    if value_n is None:
        rep.add("separation", "warning", f"preload unknown{tail}", None, v.min_preload_n)
    else:
        band = f"{value_n:.2f} ± {unc_n:.2f} N"
        if v.verdict == "separates":
            rep.add("separation", bad_level,
                    f"preload {band}: PZT and stage are expected to separate (the model loses "
                    f"contact at {v.preloads_n[-1]:.2f} N, the band's upper end){tail}",
                    value_n, v.min_preload_n)
        elif v.verdict == "uncertain":
            lost = [f"{f:.2f}" for f, s in zip(v.preloads_n, v.separated, strict=True) if s]
            kept = [f"{f:.2f}" for f, s in zip(v.preloads_n, v.separated, strict=True) if not s]
            rep.add("separation", "warning",
                    f"preload {band} straddles the separation threshold: separation uncertain "
                    f"(the model separates at {', '.join(lost)} N and holds at "
                    f"{', '.join(kept)} N){tail}", value_n, v.min_preload_n)
        else:
            rep.add("separation", "ok",
                    f"preload {band} holds contact (the model keeps contact down to "
                    f"{v.preloads_n[0]:.2f} N, the band's lower end){tail}", value_n,
                    v.min_preload_n)
    # the paper's relation 6 beside it, for reference only
    paper = getattr(model, "paper_min_preload_n", model.min_preload_n)
    try:
        paper_n = max((paper(f, a, off) for f, a in components), default=0.0)
    except ValueError as exc:
        rep.add("criterion", "ok", f"paper's criterion (relation 6) not applicable: {exc}")
        return
    text = ("no admissible preload" if math.isinf(paper_n) else f"at least {paper_n:.2f} N")
    rep.add("criterion", "ok", f"paper's criterion (relation 6, acceleration matching) for "
            f"the drive's harmonic content: {text} (supplementary: the simulation decides)",
            value_n, paper_n)


def check(protocol: Any, rig_limits: RigLimits, preload_estimate: PreloadEstimate | float | None,
          model: Any = None, *,
          criterion_policy: Literal["warn", "refuse"] = "warn",
          offset_mm: float | None = None, preload_config: Any = None,
          map_search: list[Any] | None = None) -> CheckReport:
    """Check a protocol (or every run of a campaign) against the rig and the criterion.

    For a campaign, each run is checked with the preload its preceding steps set (or
    preload_estimate where none did yet); the items are prefixed with the run's name.
    """
    if isinstance(protocol, Campaign):
        rep = CheckReport(protocol=protocol.name)
        steps: list[Any] = []
        for k, (planned_mm, planned_n, run) in enumerate(protocol.plan()):
            pre = planned_n if planned_n is not None else preload_estimate
            off = planned_mm if planned_mm is not None else offset_mm
            sub = check(run, rig_limits, pre, model, criterion_policy=criterion_policy,
                        offset_mm=off, preload_config=preload_config, map_search=map_search)
            if sub.advice is not None:
                steps.append(sub.advice)
            tag = f"{k + 1}:{run.label}"
            rep.items.extend(CheckItem(i.name, i.level, f"[{tag}] {i.message}", i.value, i.limit)
                             for i in sub.items)
            rep.min_preload_n = max(rep.min_preload_n, sub.min_preload_n)
            rep.duration_s += sub.duration_s
        value_n, _ = _preload_value(preload_estimate)
        rep.preload_n = value_n
        if steps:
            from app.maps.advise import CampaignAdvice

            rep.advice = CampaignAdvice(protocol.name, steps)
            rep.add("advice", "ok", rep.advice.sentence())
        return rep
    try:
        protocol = resolve_drive(protocol, model, _preload_value(preload_estimate)[0], offset_mm)
        compiled = protocol.compile(protocol.sample_rate_hz)
    except ValueError as exc:
        rep = CheckReport(protocol=getattr(protocol, "label", "protocol"))
        rep.add("compile", "error", str(exc))
        return rep
    return check_compiled(compiled, protocol.drive_components(), rig_limits, preload_estimate,
                          model, criterion_policy=criterion_policy, offset_mm=offset_mm,
                          preload_config=preload_config, map_search=map_search)
