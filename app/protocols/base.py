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

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field

#: Sample-rate bounds for a compiled protocol, Hz. The myRIO's AO aggregate limit is 345 kS/s.
SAMPLE_RATE_MIN_HZ = 1_000.0
SAMPLE_RATE_MAX_HZ = 345_000.0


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


#: Samples per piece of a function-defined stretch (a long sine) when it is scanned for its
#: range or slew: bounds the memory of those scans, not the waveform's length.
SCAN_CHUNK_SAMPLES = 1 << 20


@dataclass(frozen=True)
class FunctionPiece:
    """A stretch of waveform defined by a function of its local sample index (never stored).

    n: samples; fn(a, b) returns the values of local samples [a, b) as float64.
    """

    n: int
    fn: Callable[[int, int], np.ndarray]

    def values(self, a: int, b: int) -> np.ndarray:
        out = np.asarray(self.fn(a, b), dtype=np.float64)
        out[np.abs(out) < ZERO_SNAP_V] = 0.0
        return out


#: |V| below this is exactly 0 V: rounding in sin/ramps leaves values like -7e-15 V at 0 V levels,
#: and a 0 V bound must not be crossed by arithmetic noise.
ZERO_SNAP_V = 1e-9

Piece = np.ndarray | FunctionPiece


def _piece_len(piece: Piece) -> int:
    return piece.n if isinstance(piece, FunctionPiece) else int(piece.shape[0])


def _piece_values(piece: Piece, a: int, b: int) -> np.ndarray:
    return piece.values(a, b) if isinstance(piece, FunctionPiece) else piece[a:b]


class CompiledProtocol:
    """A protocol compiled to samples at one sample rate, held as pieces (generated on demand).

    A long run is mostly the same cycle over and over: the waveform is kept as a list of pieces
    (arrays, often the same array repeated, or FunctionPieces) and `samples(start, end)` makes
    just the stretch the engine is about to load, so memory does not grow with the run's length.

    pzt_v: the whole commanded PZT voltage, V (materialised on first use: short runs, tests).
    segments: contiguous, in order, covering [0, n); pause/resume happens at their boundaries.
    metadata: protocol-specific facts for analysis (step levels, cycle starts, frequencies ...);
    sample indices in it count from the start of the waveform.
    """

    def __init__(self, kind: str, name: str, sample_rate_hz: float,
                 pzt_v: np.ndarray | None = None, segments: list[Segment] | None = None,
                 metadata: dict[str, Any] | None = None, *,
                 pieces: list[Piece] | None = None) -> None:
        if pieces is None:
            if pzt_v is None:
                raise ValueError("a compiled protocol needs pzt_v or pieces")
            pieces = [np.asarray(pzt_v, dtype=np.float64)]
        self.kind = kind
        self.name = name
        self.sample_rate_hz = float(sample_rate_hz)
        self.pieces = list(pieces)
        lengths = np.fromiter((_piece_len(p) for p in self.pieces), dtype=np.int64,
                              count=len(self.pieces))
        #: sample index of each piece's first sample, and the total at the end
        self._starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        n = int(self._starts[-1])
        self.segments = segments or [Segment(0, n, "hold")]
        self._seg_starts = np.fromiter((g.start_index for g in self.segments), dtype=np.int64,
                                       count=len(self.segments))
        self.metadata = metadata if metadata is not None else {}
        self._full: np.ndarray | None = None
        self._range: tuple[float, float] | None = None
        self._slew: float | None = None

    @property
    def n_samples(self) -> int:
        return int(self._starts[-1])

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.sample_rate_hz

    @property
    def pzt_v(self) -> np.ndarray:
        """The whole waveform as one array (memory ∝ length: the engine uses samples())."""
        if self._full is None:
            self._full = self.samples(0, self.n_samples)
        return self._full

    def samples(self, start: int, end: int) -> np.ndarray:
        """The PZT voltage of samples [start, end), V (a new array)."""
        start, end = max(0, int(start)), min(self.n_samples, int(end))
        if end <= start:
            return np.zeros(0)
        if self._full is not None:
            return self._full[start:end].copy()
        k = int(np.searchsorted(self._starts, start, side="right")) - 1
        parts = []
        at = start
        while at < end:
            p0 = int(self._starts[k])
            p1 = int(self._starts[k + 1])
            b = min(end, p1)
            parts.append(_piece_values(self.pieces[k], at - p0, b - p0))
            at = b
            k += 1
        return np.concatenate(parts) if len(parts) > 1 else np.array(parts[0], dtype=np.float64)

    def iter_chunks(self, chunk_samples: int = SCAN_CHUNK_SAMPLES
                    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield (start, values) over the whole waveform, chunk_samples at a time."""
        for a in range(0, self.n_samples, chunk_samples):
            yield a, self.samples(a, a + chunk_samples)

    def _scan(self) -> None:
        """Range and largest step of the waveform, each distinct piece scanned once."""
        lo, hi, step = np.inf, -np.inf, 0.0
        seen: set[int] = set()
        for p in self.pieces:
            if id(p) in seen:
                continue
            seen.add(id(p))
            n = _piece_len(p)
            for a in range(0, n, SCAN_CHUNK_SAMPLES):
                v = _piece_values(p, a, min(n, a + SCAN_CHUNK_SAMPLES + 1))
                if v.size:
                    lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
                    if v.size > 1:
                        step = max(step, float(np.max(np.abs(np.diff(v)))))
        # junctions between consecutive pieces (the lead-in's end to the first cycle, ...)
        if len(self.pieces) > 1:
            last = np.array([float(_piece_values(p, _piece_len(p) - 1, _piece_len(p))[0])
                             for p in self.pieces[:-1]])
            first = np.array([float(_piece_values(p, 0, 1)[0]) for p in self.pieces[1:]])
            step = max(step, float(np.max(np.abs(first - last))))
        if not np.isfinite(lo):
            lo = hi = 0.0
        self._range = (float(lo), float(hi))
        self._slew = step

    def voltage_range_v(self) -> tuple[float, float]:
        """(lowest, highest) PZT voltage of the waveform, V."""
        if self._range is None:
            self._scan()
        assert self._range is not None
        return self._range

    def segment_at(self, sample_index: int) -> Segment:
        """Return the segment that holds sample_index (the last one past the end)."""
        k = int(np.searchsorted(self._seg_starts, sample_index, side="right")) - 1
        if k < 0:
            return self.segments[0]
        seg = self.segments[k]
        return seg if sample_index < seg.end_index else self.segments[-1]

    def next_boundary(self, sample_index: int) -> int:
        """Return the first segment boundary >= sample_index (n_samples if none is left)."""
        k = int(np.searchsorted(self._seg_starts, sample_index, side="left"))
        return int(self._seg_starts[k]) if k < len(self.segments) else self.n_samples

    def max_slew_v_per_s(self) -> float:
        """Largest |dV/dt| of the PZT voltage between consecutive samples, V/s."""
        if self.n_samples < 2:
            return 0.0
        if self._slew is None:
            self._scan()
        assert self._slew is not None
        return self._slew * self.sample_rate_hz


class SegmentBuilder:
    """Assemble a waveform piece by piece, recording each piece as a labelled segment.

    Pieces that are part of one segment can be added with the same label in a row (merged).
    """

    def __init__(self, sample_rate_hz: float) -> None:
        self.sample_rate_hz = sample_rate_hz
        self._pieces: list[Piece] = []
        self._segments: list[Segment] = []
        self._n = 0
        #: id of a caller's array -> (that array, its zero-snapped copy): an array added many
        #: times (a cycle) is copied once and the copy shared by reference
        self._snapped: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n(self) -> int:
        return self._n

    @property
    def last_v(self) -> float:
        if not self._pieces:
            return 0.0
        p = self._pieces[-1]
        n = _piece_len(p)
        return float(_piece_values(p, n - 1, n)[0])

    def samples(self, duration_s: float) -> int:
        """Number of samples in duration_s (at least one)."""
        return max(1, int(round(duration_s * self.sample_rate_hz)))

    def _snap(self, values: np.ndarray) -> np.ndarray:
        hit = self._snapped.get(id(values))
        if hit is not None and hit[0] is values:
            return hit[1]
        arr = np.array(values, dtype=np.float64)  # a copy: the caller's array is left alone
        arr[np.abs(arr) < ZERO_SNAP_V] = 0.0
        self._snapped[id(values)] = (values, arr)
        return arr

    def add(self, values: np.ndarray | FunctionPiece, label: str, *,
            merge: bool = False) -> tuple[int, int]:
        """Append values (an array, or a FunctionPiece made on demand) as a segment.

        merge=True extends the previous segment if labels match. The same array added again
        is shared, not copied: a run of many identical cycles costs one cycle of memory.
        """
        piece: Piece
        if isinstance(values, FunctionPiece):
            piece = values
        else:
            values = np.asarray(values, dtype=np.float64)
            piece = self._snap(values)
        size = _piece_len(piece)
        if size == 0:
            return self._n, self._n
        start = self._n
        self._pieces.append(piece)
        self._n += size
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
        pieces: list[Piece] = list(self._pieces) if self._pieces else [np.zeros(1)]
        segments = self._segments or [Segment(0, sum(_piece_len(p) for p in pieces), "hold")]
        return CompiledProtocol(kind, name, self.sample_rate_hz, segments=segments,
                                metadata=metadata, pieces=pieces)
