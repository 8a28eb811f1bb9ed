"""The preload advisor: how much preload a drive needs, the margin, and the torque to set.

    advice = advise(protocol, model, limits, offset_mm=0.0, search=[Path("maps")])
    advice.sentence()   # "set at least 3.27 N (+ margin 1.37 N); at your screwdriver's ..."

For one compiled drive it finds the separation threshold F (the least preload that keeps PZT
and stage in contact) from the first source that applies, in this order:

1. map: a complete preload design map (`stagelab map`, docs/maps.md) that covers the drive
   (app.maps.lookup.find_map over the search paths: --map, then $STAGELAB_MAPS, then the user's
   `maps/` directory); interpolated, with u_src = √(std² + e_interp²): the standard deviation
   over the map's Monte-Carlo samples of the stage parameters and the largest interpolation
   error the map found between its nodes (taken as one standard uncertainty: conservative);
2. simulation: the pre-run check's time-domain threshold (app.protocols.checks
   `separation_by_simulation`: the drive's stretch through the calibrated model, bisected),
   its bracket refined here to REFINE_REL on the same stretch; F = the bracket's upper end
   (contact holds there), u_src = the bracket's width. The model's own parameter
   uncertainty is not in it (a map with samples carries that);
3. criterion: the paper's relation 6 (sim_device.model.relations.min_preload_n, through the
   model's `paper_min_preload_n` or CriterionModel.min_preload_n) for the drive's harmonic
   components, the worst one; it carries no uncertainty of its own here (u_src = 0).

The margin M (unless given): the preload you set, F_set = F + M, must cover the threshold's
uncertainty and the torque screwdriver's reading of the preload at F_set, at coverage k
(default 2):  M = k·√(u_src² + u_read(F_set)²), solved by fixed-point iteration (u_read grows
with F_set: ±25 % on the nut factor is ±14 % of it); u_read is drivers.preload's estimate
uncertainty for one reading (app.maps.torque.reading_uncertainty_n). The torque for F_set is
app.maps.torque.torque_advice (T = K·F·d, one copy in drivers/preload.py) with ±k·u_T.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from app.maps.torque import TorqueAdvice, reading_uncertainty_n, torque_advice
from app.protocols.base import CompiledProtocol
from app.protocols.campaign import Campaign
from app.protocols.checks import (
    RigLimits,
    SeparationVerdict,
    separation_by_simulation,
    simulated_stretch,
)
from app.protocols.waveforms import resolve_drive
from drivers.preload import PreloadConfig

SourceKind = Literal["map", "simulation", "criterion"]

#: Coverage factor of the default margin (about 95 % for a normal threshold and reading).
DEFAULT_COVERAGE = 2.0
#: Environment variable with map stores (or directories of them), os.pathsep separated.
MAPS_ENV = "STAGELAB_MAPS"
#: The simulated threshold's bracket is refined to this fraction of its upper end ...
REFINE_REL = 0.01
#: ... or this absolute width, N, whichever is wider; in at most REFINE_MAX_STEPS more steps.
REFINE_ABS_N = 0.005
REFINE_MAX_STEPS = 24
#: Fixed-point iterations of the margin (converges when k·u_read/F < 1).
MARGIN_MAX_STEPS = 60


def default_map_search(extra: Iterable[str | Path] = ()) -> list[Path]:
    """Where the advisor looks for maps, in order: `extra` (--map), then $STAGELAB_MAPS
    (os.pathsep separated), then the user's maps directory ($STAGELAB_CONFIG_DIR/maps, else
    $XDG_CONFIG_HOME/stagelab/maps, else ~/.config/stagelab/maps), where it exists."""
    out = [Path(p) for p in extra]
    out += [Path(p) for p in os.environ.get(MAPS_ENV, "").split(os.pathsep) if p]
    base = os.environ.get("STAGELAB_CONFIG_DIR")
    if base:
        user = Path(base) / "maps"
    else:
        xdg = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
        user = Path(xdg) / "stagelab" / "maps"
    if user.is_dir():
        out.append(user)
    return out


def map_point(compiled: CompiledProtocol, offset_mm: float) -> tuple[str, dict[str, float]] | None:
    """The drive's point in a map's axes (app.maps.spec.DRIVE_AXES, docs/maps.md), or None for
    a drive no map holds (staircase, sweep, a sine given in volts without its µm, a square or
    triangle not symmetric or not from 0 V). Extra names are harmless: a map looks up only its
    own axes."""
    try:
        return _map_point(compiled, offset_mm)
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None  # a compiled drive without the facts a map is indexed by


def _map_point(compiled: CompiledProtocol, offset_mm: float
               ) -> tuple[str, dict[str, float]] | None:
    meta = compiled.metadata
    kind = compiled.kind
    point: dict[str, float] = {"offset_mm": float(offset_mm)}
    if kind == "sine":
        conv = meta.get("drive_conversion")
        if not conv:
            return None
        point.update(drive_hz=float(meta["frequency_hz"]),
                     amplitude_um=float(conv["interface_amplitude_um"]),
                     amplitude_v=float(meta["amplitude_v"]), bias_v=float(meta["bias_v"]))
        return kind, point
    if kind in ("square", "triangle"):
        # a map holds the symmetric drive from 0 V (app.maps.spec): anything else is not in it
        rate = compiled.sample_rate_hz
        period = float(meta["period_samples"])
        high = (float(meta["rise_samples"]) if kind == "triangle" else
                float(meta["fall_starts"][0]) - float(meta["cycle_starts"][0]))
        if float(meta["low_v"]) != 0.0 or abs(high / period - 0.5) > 1.0 / period + 1e-9:
            return None
        height_v = float(meta["high_v"]) - float(meta["low_v"])
        point.update(height_v=height_v, low_v=float(meta["low_v"]),
                     high_v=float(meta["high_v"]), frequency_hz=float(meta["frequency_hz"]))
        if kind == "square":
            point["edge_ms"] = float(meta["edge_samples"]) / rate * 1e3
        else:
            # the slope of the flanks, V/s (the map's: frequency = rate / (2·height))
            point["rate_v_per_s"] = 2.0 * height_v * float(meta["frequency_hz"])
        return kind, point
    return None


@dataclass(frozen=True)
class ThresholdSource:
    """A drive's separation threshold and where it came from."""

    kind: SourceKind
    threshold_n: float  # inf: no admissible preload keeps contact
    uncertainty_n: float  # u_src, k = 1
    parts: dict[str, float]  # what u_src is made of, N
    detail: str  # which map, how simulated, which relation

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "threshold_n": self.threshold_n,
                "uncertainty_n": self.uncertainty_n, "parts": dict(self.parts),
                "detail": self.detail}


def threshold_from_map(compiled: CompiledProtocol, offset_mm: float,
                       search: Sequence[Path]) -> ThresholdSource | None:
    """Source 1: the first complete map in `search` covering the drive, or None."""
    if not search:
        return None
    where = map_point(compiled, offset_mm)
    if where is None:
        return None
    from app.maps.lookup import find_map

    try:
        hit = find_map(where[0], where[1], list(search))
    except (KeyError, OSError) as exc:  # a store with the attributes but not the arrays
        raise ValueError(f"a map in {', '.join(str(p) for p in search)} cannot be read: "
                         f"{type(exc).__name__}: {exc}") from None
    if hit is None:
        return None
    u_n = math.hypot(hit.std_n, hit.interp_error_n)
    axes = ", ".join(f"{k} = {v:g}" for k, v in where[1].items())
    return ThresholdSource("map", hit.mean_n, u_n,
                           {"map_std_n": hit.std_n, "interp_error_n": hit.interp_error_n},
                           f"map {hit.source} ({where[0]}: {axes}), interpolated")


def threshold_by_simulation(model: Any, compiled: CompiledProtocol, offset_mm: float,
                            limits: RigLimits, verdict: SeparationVerdict | None = None,
                            *, refine: bool = True) -> ThresholdSource:
    """Source 2: the pre-run check's simulated threshold (its verdict if given), the bracket
    refined on the same stretch to REFINE_REL (refine=False: as the check left it)."""
    v = verdict or separation_by_simulation(model, compiled, None, 0.0, offset_mm, limits)
    how = f"the drive's first {v.stretch_s:.2f} s through the model ({model.source}) at " \
          f"Δy = {offset_mm:g} mm"
    if v.min_preload_n is None or math.isinf(v.min_preload_n) or v.min_bracket_n is None:
        return ThresholdSource("simulation", math.inf, 0.0, {},
                               f"no preload up to {model.max_preload_n:g} N holds: {how}")
    a, b = v.min_bracket_n
    steps = 0
    if refine and b > a:
        pzt_v = simulated_stretch(compiled)
        rate = compiled.sample_rate_hz
        while b - a > max(REFINE_REL * b, REFINE_ABS_N) and steps < REFINE_MAX_STEPS:
            mid = 0.5 * (a + b)
            if model.separates(pzt_v, rate, offset_mm, mid):
                a = mid
            else:
                b = mid
            steps += 1
    detail = (f"bisected between {a:.4g} and {b:.4g} N (separates / holds), {how}"
              if b > a else f"holds at {b:g} N, {how}")
    return ThresholdSource("simulation", b, b - a, {"bracket_width_n": b - a}, detail)


def threshold_by_criterion(model: Any, components: Sequence[tuple[float, float]],
                           offset_mm: float) -> ThresholdSource:
    """Source 3: the paper's relation 6 for the drive's harmonic components (the worst)."""
    rel6 = getattr(model, "paper_min_preload_n", None) or model.min_preload_n
    need_n = max((float(rel6(f, a, offset_mm)) for f, a in components), default=0.0)
    comps = ", ".join(f"{a:g} V at {f:g} Hz" for f, a in components)
    return ThresholdSource("criterion", need_n, 0.0, {},
                           f"the paper's relation 6 (acceleration matching) for {comps} "
                           f"({getattr(model, 'source', 'criterion')}); no uncertainty of its "
                           "own")


def find_threshold(compiled: CompiledProtocol, components: Sequence[tuple[float, float]],
                   model: Any, limits: RigLimits, offset_mm: float, search: Sequence[Path],
                   verdict: SeparationVerdict | None = None) -> ThresholdSource:
    """The first source that applies: a map, the simulation, the paper's criterion."""
    hit = threshold_from_map(compiled, offset_mm, search)
    if hit is not None:
        return hit
    if callable(getattr(model, "separates", None)):
        return threshold_by_simulation(model, compiled, offset_mm, limits, verdict)
    return threshold_by_criterion(model, components, offset_mm)


@dataclass(frozen=True)
class Advice:
    """What to set for one drive: preload F + M and the torque for it."""

    protocol: str
    offset_mm: float
    source: ThresholdSource
    coverage: float
    margin_n: float  # M
    margin_given: bool  # M from --margin, not from the uncertainties
    reading_uncertainty_n: float  # u_read at F_set (k = 1)
    preload_n: float  # F_set = threshold + margin (inf: none holds)
    torque: TorqueAdvice | None  # at preload_n (None when no preload holds)
    max_preload_n: float | None = None  # the stage's admissible maximum, N
    planned_preload_n: float | None = None  # a campaign step's own preload, N

    @property
    def holds_at_any_preload(self) -> bool:
        return math.isfinite(self.source.threshold_n)

    @property
    def planned_below(self) -> bool | None:
        """Is a campaign step's own preload below the advice (expected to separate)?"""
        if self.planned_preload_n is None:
            return None
        return self.planned_preload_n < self.source.threshold_n

    def margin_text(self) -> str:
        if self.margin_given:
            return f"margin {self.margin_n:.3g} N as given"
        return (f"margin {self.margin_n:.3g} N = {self.coverage:g} × √(u_src² + u_read²), "
                f"u_src {self.source.uncertainty_n:.3g} N ({self.source.kind}"
                + "".join(f", {k} {v:.3g}" for k, v in self.source.parts.items())
                + f"), u_read {self.reading_uncertainty_n:.3g} N (the torque tool's preload "
                "reading at that preload)")

    def sentence(self) -> str:
        """The advice in one line."""
        src = f"[{self.source.kind}: {self.source.detail}]"
        if not self.holds_at_any_preload:
            return (f"no admissible preload keeps contact under this drive: it separates at "
                    f"any preload {src}")
        text = (f"set at least {self.source.threshold_n:.3g} N (+ margin {self.margin_n:.3g} N"
                f" = {self.preload_n:.3g} N)")
        if self.torque is not None:
            text += "; " + self.torque.sentence(self.coverage)
        if self.max_preload_n is not None and self.preload_n > self.max_preload_n:
            text += f"; above the stage's admissible {self.max_preload_n:g} N"
        if self.planned_preload_n is not None:
            text += (f"; the step's own {self.planned_preload_n:g} N is "
                     + ("below it: expected to separate" if self.planned_below else "enough"))
        return f"{text} {src}"

    def as_dict(self) -> dict[str, Any]:
        return {"protocol": self.protocol, "offset_mm": self.offset_mm,
                "source": self.source.as_dict(), "threshold_n": self.source.threshold_n,
                "coverage": self.coverage, "margin_n": self.margin_n,
                "margin_given": self.margin_given, "margin": self.margin_text(),
                "reading_uncertainty_n": self.reading_uncertainty_n,
                "preload_n": self.preload_n,
                "torque": self.torque.as_dict() if self.torque else None,
                "torque_nm": self.torque.torque_nm if self.torque else None,
                "torque_uncertainty_nm": (self.coverage * self.torque.uncertainty_nm
                                          if self.torque else None),
                "max_preload_n": self.max_preload_n,
                "planned_preload_n": self.planned_preload_n,
                "planned_below": self.planned_below, "advice": self.sentence()}


def recommend(source: ThresholdSource, preload_config: PreloadConfig, *, protocol: str = "",
              offset_mm: float = 0.0, coverage: float = DEFAULT_COVERAGE,
              margin_n: float | None = None, max_preload_n: float | None = None,
              planned_preload_n: float | None = None) -> Advice:
    """The preload to set (threshold + margin) and its torque (module docstring)."""
    if not math.isfinite(coverage) or coverage <= 0.0:
        raise ValueError(f"coverage: Value of {coverage:g} is not in range (0, inf)")
    if margin_n is not None and (not math.isfinite(margin_n) or margin_n < 0.0):
        raise ValueError(f"margin: Value of {margin_n:g} N is not in range [0, inf) N")
    thr = source.threshold_n
    if not math.isfinite(thr):
        return Advice(protocol, offset_mm, source, coverage, 0.0, margin_n is not None, 0.0,
                      math.inf, None, max_preload_n, planned_preload_n)
    if margin_n is not None:
        f_set = thr + margin_n
        u_read = reading_uncertainty_n(f_set, preload_config)
    else:
        # F_set = F + k·√(u_src² + u_read(F_set)²): a fixed point that exists while the
        # reading's relative uncertainty at large F (u_K/K for the nut factor) is below 1/k
        if (preload_config.method == "nut_factor" and coverage * preload_config.nut_factor_std
                >= preload_config.nut_factor):
            raise ValueError(
                "torque.preload.nut_factor_rel_scatter: the screwdriver's preload reading "
                f"scatters by {preload_config.nut_factor_std / preload_config.nut_factor:.0%} "
                f"(u_K/K), at least 1/k = {1.0 / coverage:.0%} at coverage {coverage:g}: no "
                "margin covers it; calibrate the torque tool, or give --margin")
        f_set = thr
        for _ in range(MARGIN_MAX_STEPS):
            u_read = reading_uncertainty_n(f_set, preload_config)
            nxt = thr + coverage * math.hypot(source.uncertainty_n, u_read)
            done = abs(nxt - f_set) <= 1e-6 * max(1.0, nxt)
            f_set = nxt
            if done:
                break
        else:
            raise ValueError(
                "torque.preload.nut_factor_rel_scatter: the screwdriver's preload reading "
                f"scatters too much for a margin at coverage {coverage:g} (k·u_read grows as "
                "fast as the preload): calibrate the torque tool, or give --margin")
        u_read = reading_uncertainty_n(f_set, preload_config)
    return Advice(protocol, offset_mm, source, coverage, f_set - thr, margin_n is not None,
                  u_read, f_set, torque_advice(f_set, preload_config), max_preload_n,
                  planned_preload_n)


def advise_compiled(compiled: CompiledProtocol, components: Sequence[tuple[float, float]],
                    model: Any, limits: RigLimits, offset_mm: float, *,
                    search: Sequence[Path] = (), preload_config: PreloadConfig | None = None,
                    coverage: float = DEFAULT_COVERAGE, margin_n: float | None = None,
                    verdict: SeparationVerdict | None = None,
                    planned_preload_n: float | None = None) -> Advice:
    """Advise for an already compiled drive (the pre-run check passes its own verdict)."""
    source = find_threshold(compiled, components, model, limits, offset_mm, search, verdict)
    top = getattr(model, "max_preload_n", None)
    return recommend(source, preload_config or PreloadConfig(), protocol=compiled.name,
                     offset_mm=offset_mm, coverage=coverage, margin_n=margin_n,
                     max_preload_n=float(top) if top is not None else None,
                     planned_preload_n=planned_preload_n)


def advise(protocol: Any, model: Any, limits: RigLimits, *, offset_mm: float = 0.0,
           preload_n: float | None = None, search: Sequence[Path] = (),
           preload_config: PreloadConfig | None = None, coverage: float = DEFAULT_COVERAGE,
           margin_n: float | None = None, planned_preload_n: float | None = None) -> Advice:
    """Advise for one protocol: compiled at its own rate (a sine in µm converted by the model
    at preload_n, as the pre-run check does); ValueError if it does not compile."""
    resolved = resolve_drive(protocol, model, preload_n, offset_mm)
    compiled = resolved.compile(resolved.sample_rate_hz)
    return advise_compiled(compiled, resolved.drive_components(), model, limits, offset_mm,
                           search=search, preload_config=preload_config, coverage=coverage,
                           margin_n=margin_n, planned_preload_n=planned_preload_n)


@dataclass
class CampaignAdvice:
    """A campaign's advice: each run's (with its planned preload) and the overall preload that
    keeps every run in contact (the largest)."""

    name: str
    steps: list[Advice] = field(default_factory=list)

    @property
    def overall(self) -> Advice | None:
        """The step that needs the most preload (inf first), or None for no runs."""
        return max(self.steps, key=lambda a: a.preload_n, default=None)

    def sentence(self) -> str:
        top = self.overall
        if top is None:
            return "no runs to advise"
        if not top.holds_at_any_preload:
            return f"overall: {top.protocol} separates at any preload; the others as listed"
        below = [a.protocol for a in self.steps if a.planned_below]
        text = (f"overall: at least {top.preload_n:.3g} N keeps every run in contact (its "
                f"largest need, {top.protocol})")
        if top.torque is not None:
            text += "; " + top.torque.sentence(top.coverage)
        if below:
            text += f"; planned below their threshold: {', '.join(below)}"
        return text

    def as_dict(self) -> dict[str, Any]:
        top = self.overall
        return {"protocol": self.name, "steps": [a.as_dict() for a in self.steps],
                "overall": top.as_dict() if top else None, "advice": self.sentence()}


def advise_campaign(campaign: Campaign, model: Any, limits: RigLimits, *,
                    offset_mm: float = 0.0, preload_n: float | None = None,
                    **kw: Any) -> CampaignAdvice:
    """Advise each run of a campaign at the offset and preload its preceding steps set."""
    out = CampaignAdvice(campaign.name)
    for planned_mm, planned_n, run in campaign.plan():
        off = planned_mm if planned_mm is not None else offset_mm
        pre = planned_n if planned_n is not None else preload_n
        out.steps.append(advise(run, model, limits, offset_mm=off, preload_n=pre,
                                planned_preload_n=planned_n, **kw))
    return out
