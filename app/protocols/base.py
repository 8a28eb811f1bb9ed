"""What every experiment protocol shares: validated fields with ranges, and the compiled form.

An experiment protocol is plain, validated data (a pydantic model, `extra="forbid"`) that compiles
into a `CompiledProtocol`: the PZT voltage waveform at the AO sample rate, the segment boundaries
(pause/resume happens between segments; analysis uses them), and metadata (step levels, cycle
starts, sweep frequencies). Nothing here touches a device: a protocol can be compiled, inspected
and checked before anything moves.

Voltages in a protocol are at the PZT (the amplifier's output), in V. The engine divides by the
amplifier gain to get the AO voltage.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field

#: Sample-rate bounds for a compiled protocol, Hz. The myRIO's AO aggregate limit is 345 kS/s.
SAMPLE_RATE_MIN_HZ = 1_000.0
SAMPLE_RATE_MAX_HZ = 345_000.0
#: A waveform longer than this many samples is refused (memory bound, about 0.8 GB of float64).
MAX_SAMPLES = 100_000_000


def _num(x: float) -> str:
    """A number for a message: integers in full, others with %g."""
    return f"{x:.0f}" if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _range_check(low: float, high: float, unit: str) -> Callable[[Any], Any]:
    u = f" {unit}" if unit else ""

    def check(value: Any) -> Any:
        if not (low <= value <= high):  # also rejects NaN
            raise ValueError(
                f"Value of {_num(value)}{u} is not in range [{_num(low)}, {_num(high)}]{u}"
            )
        return value

    return check


def ranged(low: float, high: float, unit: str = "") -> Any:
    """An Annotated marker: refuse values outside [low, high] with a message naming both.

    The bounds are also published in the JSON schema (`minimum`, `maximum`, `unit`) so a form
    (the console) can show them beside the field.
    """
    return (
        AfterValidator(_range_check(low, high, unit)),
        Field(json_schema_extra={"minimum": low, "maximum": high, "unit": unit}),
    )


# Common field types. Voltages at the PZT: the amplifier's range is about -30..150 V; the rig's
# actual limits are checked before a run (app.protocols.checks), not here.
VoltagePzt = Annotated[float, *ranged(-30.0, 150.0, "V")]
SampleRateHz = Annotated[float, *ranged(SAMPLE_RATE_MIN_HZ, SAMPLE_RATE_MAX_HZ, "Hz")]


class ProtocolModel(BaseModel):
    """Base of every experiment protocol model: strict, immutable, validated on assignment."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


@dataclass(frozen=True)
class Segment:
    """One segment of a compiled protocol: samples [start_index, end_index) named `label`."""

    start_index: int
    end_index: int
    label: str


@dataclass
class CompiledProtocol:
    """A protocol compiled to samples at one sample rate.

    pzt_v: the commanded PZT voltage per sample, V (shape (n,)).
    segments: contiguous, in order, covering [0, n); pause/resume happens at their boundaries.
    metadata: protocol-specific facts for analysis (step levels, cycle starts, frequencies ...);
    sample indices in it count from the start of pzt_v.
    """

    kind: str
    name: str
    sample_rate_hz: float
    pzt_v: np.ndarray
    segments: list[Segment]
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.pzt_v.shape[0])

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.sample_rate_hz

    def segment_at(self, sample_index: int) -> Segment:
        """Return the segment that holds sample_index (the last one past the end)."""
        for seg in self.segments:
            if seg.start_index <= sample_index < seg.end_index:
                return seg
        return self.segments[-1]

    def next_boundary(self, sample_index: int) -> int:
        """Return the first segment boundary >= sample_index (n_samples if none is left)."""
        for seg in self.segments:
            if seg.start_index >= sample_index:
                return seg.start_index
        return self.n_samples

    def max_slew_v_per_s(self) -> float:
        """Largest |dV/dt| of the PZT voltage between consecutive samples, V/s."""
        if self.n_samples < 2:
            return 0.0
        return float(np.max(np.abs(np.diff(self.pzt_v))) * self.sample_rate_hz)


class SegmentBuilder:
    """Assemble a waveform piece by piece, recording each piece as a labelled segment.

    Pieces that are part of one segment can be added with the same label in a row (merged).
    """

    def __init__(self, sample_rate_hz: float) -> None:
        self.sample_rate_hz = sample_rate_hz
        self._pieces: list[np.ndarray] = []
        self._segments: list[Segment] = []
        self._n = 0

    @property
    def n(self) -> int:
        return self._n

    @property
    def last_v(self) -> float:
        return float(self._pieces[-1][-1]) if self._pieces else 0.0

    def samples(self, duration_s: float) -> int:
        """Number of samples in duration_s (at least one)."""
        return max(1, int(round(duration_s * self.sample_rate_hz)))

    def add(self, values: np.ndarray, label: str, *, merge: bool = False) -> tuple[int, int]:
        """Append values as a segment; merge=True extends the previous segment if labels match."""
        values = np.asarray(values, dtype=np.float64)
        if values.size == 0:
            return self._n, self._n
        start = self._n
        self._pieces.append(values)
        self._n += int(values.size)
        if merge and self._segments and self._segments[-1].label == label:
            prev = self._segments[-1]
            self._segments[-1] = Segment(prev.start_index, self._n, label)
        else:
            self._segments.append(Segment(start, self._n, label))
        return start, self._n

    def ramp_to(self, target_v: float, slew_v_per_s: float, label: str) -> None:
        """Append a linear ramp from the last value to target_v at slew_v_per_s (if not there)."""
        start_v = self.last_v
        if abs(target_v - start_v) < 1e-12:
            return
        n = max(1, int(np.ceil(abs(target_v - start_v) / slew_v_per_s * self.sample_rate_hz)))
        ramp = start_v + (target_v - start_v) * np.arange(1, n + 1) / n
        self.add(ramp, label)

    def hold(self, value_v: float, duration_s: float, label: str, *, merge: bool = False) -> None:
        self.add(np.full(self.samples(duration_s), value_v), label, merge=merge)

    def build(self, kind: str, name: str, metadata: dict[str, Any]) -> CompiledProtocol:
        if self._n > MAX_SAMPLES:
            raise ValueError(
                f"protocol {name!r} compiles to {self._n} samples, more than {MAX_SAMPLES}; "
                "shorten it or lower the sample rate"
            )
        pzt_v = np.concatenate(self._pieces) if self._pieces else np.zeros(1)
        # Rounding in sin/ramps leaves values like -7e-15 V at 0 V levels: make them exactly 0
        # so a 0 V bound is not crossed by arithmetic noise.
        pzt_v[np.abs(pzt_v) < 1e-9] = 0.0
        segments = self._segments or [Segment(0, int(pzt_v.size), "hold")]
        return CompiledProtocol(kind, name, self.sample_rate_hz, pzt_v, segments, metadata)
