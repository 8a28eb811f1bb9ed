"""MAP.toml: a preload design map's grid, validated (pydantic) with field-named errors.

    [map]
    drive = "sine"          # sine | square | triangle (one drive kind per map)
    stage = ""              # a stage parameter file ('' = the rig's model: [model] stage_params
                            # of rig.toml, else configs/stage.toml), relative to this file
    samples = 16            # Monte-Carlo draws of the stage from its standard errors (0: nominal)
    seed = 0
    chunk_points = 0        # grid points per chunk (0: sized for the scheduler, app.maps.grid)
    rel_tol = 0.002         # bisection tolerance on the threshold, relative
    check_points = 16       # points between grid nodes simulated to measure interpolation error
    [axes]                  # every axis of the drive, strictly increasing values
    offset_mm = [0.0, 3.5, 7.0]
    drive_hz = [300, 500, 800]
    amplitude_um = [5, 10]

The axes of each drive (DRIVE_AXES) are the drive's own parameters with units:
- sine: offset_mm, drive_hz, amplitude_um (interface amplitude, sim_device.model.separation);
- square: offset_mm, height_v (0 V → height_v at the PZT), edge_ms (the protocol's edge),
  frequency_hz;
- triangle: offset_mm, height_v (0 V → height_v), rate_v_per_s (the slope of both flanks of the
  symmetric triangle: frequency = rate / (2·height)).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sim_device.model.criterion import (
    MAX_AMPLITUDE_UM,
    MAX_DRIVE_HZ,
    MIN_AMPLITUDE_UM,
    MIN_DRIVE_HZ,
)

Drive = Literal["sine", "square", "triangle"]

#: The axes of each drive kind, in the store's dimension order.
DRIVE_AXES: dict[str, tuple[str, ...]] = {
    "sine": ("offset_mm", "drive_hz", "amplitude_um"),
    "square": ("offset_mm", "height_v", "edge_ms", "frequency_hz"),
    "triangle": ("offset_mm", "height_v", "rate_v_per_s"),
}

#: Each axis' admissible range (low, high, unit). The sine's are the model's own drive limits
#: (sim_device.model.criterion); Δy is the NSM bolt's 0–7 mm; a square's or triangle's height is
#: the PZT voltage the amplifier can give above 0 V (150 V) and its frequency, edge the
#: protocols' (app.protocols.waveforms: 0.1–2000 Hz, edge 1 µs–100 ms).
AXIS_RANGES: dict[str, tuple[float, float, str]] = {
    "offset_mm": (0.0, 7.0, "mm"),
    "drive_hz": (MIN_DRIVE_HZ, MAX_DRIVE_HZ, "Hz"),
    "amplitude_um": (MIN_AMPLITUDE_UM, MAX_AMPLITUDE_UM, "µm"),
    "height_v": (1.0, 150.0, "V"),
    "edge_ms": (0.001, 100.0, "ms"),
    "frequency_hz": (0.1, 2000.0, "Hz"),
    "rate_v_per_s": (0.2, 600_000.0, "V/s"),
}

#: The largest grid (points × samples) a map may have.
MAX_SIMULATED_POINTS = 10_000_000


class MapSpecError(ValueError):
    """A MAP.toml that cannot be read or is not valid (one line, naming the field)."""


class MapSettings(BaseModel):
    """[map]: what to compute and how finely."""

    model_config = ConfigDict(extra="forbid")

    drive: Drive
    stage: str = Field(default="", description="stage parameter file ('' = the rig's model)")
    samples: int = Field(default=0, ge=0, le=10_000)
    seed: int = Field(default=0, ge=0)
    chunk_points: int = Field(default=0, ge=0, le=1_000_000)
    rel_tol: float = Field(default=2e-3, gt=0.0, le=0.1)
    check_points: int = Field(default=16, ge=0, le=10_000)


class MapSpec(BaseModel):
    """A whole MAP.toml."""

    model_config = ConfigDict(extra="forbid")

    map: MapSettings
    axes: dict[str, list[float]]

    @field_validator("axes")
    @classmethod
    def _axes_values(cls, axes: dict[str, list[float]]) -> dict[str, list[float]]:
        for name, values in axes.items():
            if name not in AXIS_RANGES:
                raise ValueError(f"{name}: not an axis (axes: {', '.join(AXIS_RANGES)})")
            if not values:
                raise ValueError(f"{name}: no values (give at least one)")
            low, high, unit = AXIS_RANGES[name]
            for v in values:
                if not (math.isfinite(v) and low <= v <= high):
                    raise ValueError(f"{name}: value of {v:g} {unit} is not in range "
                                     f"[{low:g}, {high:g}] {unit}")
            if any(b <= a for a, b in itertools.pairwise(values)):
                raise ValueError(f"{name}: values must be strictly increasing, got {values}")
        return {k: [float(v) for v in vs] for k, vs in axes.items()}

    @model_validator(mode="after")
    def _axes_of_drive(self) -> MapSpec:
        want = DRIVE_AXES[self.map.drive]
        extra = [k for k in self.axes if k not in want]
        if extra:
            raise ValueError(f"axes.{extra[0]}: not an axis of a {self.map.drive} map "
                             f"(its axes: {', '.join(want)})")
        missing = [k for k in want if k not in self.axes]
        if missing:
            raise ValueError(f"axes.{missing[0]}: missing (a {self.map.drive} map needs "
                             f"{', '.join(want)}; one value fixes an axis)")
        n = self.n_points * (self.map.samples + 1)
        if n > MAX_SIMULATED_POINTS:
            raise ValueError(f"the grid is {self.n_points} points × {self.map.samples + 1} "
                             f"samples = {n} thresholds, more than {MAX_SIMULATED_POINTS}")
        if self.map.drive == "square":
            _check_square_edges(self.axes)
        if self.map.drive == "triangle":
            _check_triangle_rates(self.axes)
        return self

    @property
    def axis_names(self) -> tuple[str, ...]:
        return DRIVE_AXES[self.map.drive]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(self.axes[k]) for k in self.axis_names)

    @property
    def n_points(self) -> int:
        return math.prod(len(self.axes[k]) for k in DRIVE_AXES[self.map.drive]
                         if k in self.axes)


def _check_square_edges(axes: dict[str, list[float]]) -> None:
    """Each edge shorter than half the period (app.protocols.Square's own rule, duty 0.5)."""
    from app.protocols import Square

    for edge_ms, f_hz in itertools.product(axes["edge_ms"], axes["frequency_hz"]):
        try:
            Square(low_v=0.0, high_v=100.0, frequency_hz=f_hz, edge_s=1e-3 * edge_ms)
        except ValidationError as exc:
            raise ValueError(f"axes.edge_ms: value of {edge_ms:g} ms at frequency_hz "
                             f"{f_hz:g}: {str(exc.errors()[0]['msg']).removeprefix('Value error, ')}") from None


def _check_triangle_rates(axes: dict[str, list[float]]) -> None:
    """Each (height, rate) gives a frequency rate / (2·height) the Triangle protocol accepts."""
    low, high, _ = AXIS_RANGES["frequency_hz"]
    for h, r in itertools.product(axes["height_v"], axes["rate_v_per_s"]):
        f = r / (2.0 * h)
        if not low <= f <= high:
            raise ValueError(f"axes.rate_v_per_s: value of {r:g} V/s at height_v {h:g} V gives "
                             f"{f:g} Hz, not in range [{low:g}, {high:g}] Hz")


def triangle_frequency_hz(height_v: float, rate_v_per_s: float) -> float:
    """The symmetric triangle's frequency: it rises height_v in half a period at rate_v_per_s."""
    return rate_v_per_s / (2.0 * height_v)


def _errors_line(path: Path | str, exc: ValidationError) -> str:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(x) for x in e["loc"])
        msg = str(e["msg"]).removeprefix("Value error, ")
        if e["type"] in ("value_error", "assertion_error"):
            # the axes' validator names the axis first: "axes" + "drive_hz: ..." -> axes.drive_hz
            sep = "." if loc == "axes" else ": "
            parts.append(f"{loc + sep if loc else ''}{msg}")
        else:
            parts.append(f"{loc}: value {e.get('input')!r}: {msg}")
    return f"{path}: " + "; ".join(parts)


def parse_map_spec(text: str, source: Path | str = "MAP.toml") -> MapSpec:
    """Parse and validate MAP.toml's text; MapSpecError names the file and the field."""
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MapSpecError(f"{source}: not valid TOML: {exc}") from None
    try:
        return MapSpec.model_validate(data)
    except ValidationError as exc:
        raise MapSpecError(_errors_line(source, exc)) from None


def load_map_spec(path: str | Path) -> tuple[MapSpec, str]:
    """The validated spec and the file's text (stored in the map, compared on resume)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise MapSpecError(f"{p}: cannot read the map file: {exc.strerror or exc}") from None
    return parse_map_spec(text, p), text
