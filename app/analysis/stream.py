"""The analysis as a stream: fed block by block, in memory bounded by the protocol, not the run.

    sa = StreamingAnalysis("square", compiled.metadata)   # the protocol's metadata up front
    for block in blocks:                                   # during the run, in order
        sa.feed(block)                                     # {"sample_index", "displacement_um", ...}
    results = sa.result({"events": ..., "preload_n": ...}) # the late meta (events, preload ...)

    results = analyze_record("runs/x.h5")                  # a record, read back in chunks

This is the only implementation: app.analysis.analyze(kind, data, meta) feeds the whole data
through it as one stream. Each kind's windows (dwells, cycles, steps, sweeps: see
accumulate.Windows) hold their rows only while open and keep a summary per window; the rest
are running sums (lock-ins, Welch averages) and the noise estimate's counts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from app.analysis.accumulate import Windows, held_bytes
from app.analysis.drive import DriveStream, complete_drive_meta
from app.analysis.frequency import SineStream, SweepStream
from app.analysis.prediction import model_prediction
from app.analysis.record import read_record_info, record_chunks
from app.analysis.signals import VOLTAGE_CHANNELS, choose_voltage_channel, voltage_channel
from app.analysis.staircase import StaircaseStream, complete_staircase_meta

KINDS = ("staircase", "square", "triangle", "sine", "sweep")
#: The per-row columns the analysis reads (others in a block are ignored).
COLUMNS = ("sample_index", "displacement_um", *VOLTAGE_CHANNELS, "separation")
#: Keys every kind sets up from (a late meta may not change them).
_SETUP_KEYS = ("sample_rate_hz",)
#: A block longer than this is analysed in pieces of it (bounds the temporaries).
MAX_BLOCK_ROWS = 1 << 20

Reread = Callable[[], Iterable[Mapping[str, np.ndarray]]]


def _impl(kind: str, core: StreamingAnalysis, meta: dict[str, Any]) -> Any:
    if kind == "staircase":
        return StaircaseStream(core, meta)
    if kind in ("square", "triangle"):
        return DriveStream(core, meta, kind)
    if kind == "sine":
        return SineStream(core, meta)
    if kind == "sweep":
        return SweepStream(core, meta)
    raise ValueError(f"analysis: protocol kind {kind!r} is not one of {', '.join(KINDS)}")


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(np.array_equal(a, b)) if isinstance(a, np.ndarray) or isinstance(
            b, np.ndarray) else bool(a == b)
    except (TypeError, ValueError):
        return False


class StreamingAnalysis:
    """One run's analysis, fed block by block.

    kind: staircase, square, triangle, sine or sweep. meta: the analysis meta known before the
    run (the compiled protocol's metadata with sample_rate_hz: steps, cycle_starts,
    period_samples, sweep_starts ...; see app.analysis). The windows are set up from it; a
    meta given to result() adds what is known only at the end (events, detector_events,
    offset_mm, preload_n, stage_config ...) and may repeat, not change, the set-up keys.
    Without meta (StreamingAnalysis(kind)) nothing can be set up: the blocks are kept and
    analysed at result(meta), in memory that grows with the run — give the meta to stream.

    feed(block): a mapping of 1-D columns of equal length, in run order: displacement_um, one
    or both of amplifier_v / command_v (every block the same), optionally sample_index
    (strictly increasing across blocks; without it the rows are numbered 0, 1, ...) and a
    boolean separation channel. Other columns are ignored.

    result(meta=None, reread=None) -> the results dict, as app.analysis.analyze gives. reread:
    a callable giving the same blocks again, needed only when the displacement's second
    difference has more than a million distinct values (an unquantised sensor: square and
    triangle's noise estimate; the error says so).
    """

    def __init__(self, kind: str, meta: Mapping[str, Any] | None = None) -> None:
        if kind not in KINDS:
            raise ValueError(f"analysis: protocol kind {kind!r} is not one of {', '.join(KINDS)}")
        self.kind = kind
        #: Without a meta up front the blocks are kept until result(meta) (memory grows with
        #: the run, as an in-memory analysis): give the meta here to stream.
        self._deferred: list[dict[str, np.ndarray]] | None = [] if meta is None else None
        self.meta = dict(meta or {})
        self.windows = Windows()
        self.rows = 0
        self._last_index: int | None = None
        self._names: tuple[str, ...] | None = None  # voltage channels (fixed by the first block)
        self._has_index: bool | None = None
        self._has_sep: bool | None = None
        self._vmin: dict[str, float] = {}
        self._vmax: dict[str, float] = {}
        self._sep_edges = 0
        self._sep_rows = 0
        self._sep_last = False
        self._closed = False
        self._impl = None if self._deferred is not None else _impl(kind, self, self.meta)

    # -- feeding ------------------------------------------------------------------------------

    def feed(self, block: Mapping[str, Any]) -> None:
        """Analyse the next block of rows (see the class docstring)."""
        if self._closed:
            raise RuntimeError("streaming analysis: feed() after result()")
        if self._deferred is not None:
            self._deferred.append({k: np.array(v) for k, v in block.items() if k in COLUMNS})
            return
        if "displacement_um" not in block:
            raise ValueError(f"data has no displacement_um (channels: {sorted(block)})")
        disp = np.asarray(block["displacement_um"], dtype=np.float64)
        if disp.ndim != 1:
            raise ValueError(f"displacement_um must be 1-D; got shape {disp.shape}")
        n = disp.size
        names = tuple(k for k in VOLTAGE_CHANNELS if k in block)
        if self._names is None:
            if not names:
                raise ValueError("data has neither amplifier_v nor command_v")
            self._names, self._has_index = names, "sample_index" in block
            self._has_sep = "separation" in block
            for k in names:
                self._vmin[k], self._vmax[k] = math.inf, -math.inf
        elif (names != self._names or ("sample_index" in block) != self._has_index
              or ("separation" in block) != self._has_sep):
            raise ValueError(f"streaming analysis: a block's columns {sorted(block)} differ "
                             "from the first block's")
        cols: dict[str, np.ndarray] = {"displacement_um": disp}
        for k in names:
            cols[k] = self._column(block, k, n, np.float64)
        if self._has_index:
            idx = self._column(block, "sample_index", n, np.int64)
        else:
            idx = np.arange(self.rows, self.rows + n, dtype=np.int64)
        sep = self._column(block, "separation", n, None) if self._has_sep else None
        if n == 0:
            return
        if (self._last_index is not None and idx[0] <= self._last_index) or (
                n > 1 and bool(np.any(idx[1:] <= idx[:-1]))):
            raise ValueError("sample_index must increase strictly from row to row and block "
                             "to block")
        for a in range(0, n, MAX_BLOCK_ROWS):
            b = min(n, a + MAX_BLOCK_ROWS)
            self._rows({k: v[a:b] for k, v in cols.items()}, idx[a:b],
                       None if sep is None else sep[a:b])

    @staticmethod
    def _column(block: Mapping[str, Any], name: str, n: int, dtype: Any) -> np.ndarray:
        v = np.asarray(block[name]) if dtype is None else np.asarray(block[name], dtype=dtype)
        if v.ndim != 1 or v.size < n:
            raise ValueError(f"{name} has shape {v.shape}; displacement_um has {n} rows")
        return v[:n]

    def _rows(self, cols: dict[str, np.ndarray], idx: np.ndarray, sep: np.ndarray | None) -> None:
        row0 = self.rows
        for k in self._names or ():
            v = cols[k]
            # np.minimum / np.maximum carry a NaN through, as np.ptp over the whole would
            self._vmin[k] = float(np.minimum(self._vmin[k], np.min(v)))
            self._vmax[k] = float(np.maximum(self._vmax[k], np.max(v)))
        if sep is not None:
            s = sep.astype(bool)
            self._sep_edges += int(np.count_nonzero(s[1:] & ~s[:-1])) + int(s[0] and not
                                                                           self._sep_last)
            self._sep_last = bool(s[-1])
            self._sep_rows += s.size
        assert self._impl is not None
        self._impl.block(idx, row0, cols)
        self.windows.feed(idx, row0, cols)
        self.rows += idx.size
        self._last_index = int(idx[-1])

    # -- results ------------------------------------------------------------------------------

    @property
    def separation_edges(self) -> int | None:
        """Rising edges of the separation channel (the first row counts if set); None without
        one (or with no rows of it)."""
        return self._sep_edges if self._has_sep and self._sep_rows else None

    def voltage_channel(self) -> str:
        if self._names is None:  # nothing fed: as the engine's empty run (every column empty)
            return choose_voltage_channel({k: (0, 0.0) for k in VOLTAGE_CHANNELS})
        stats = {}
        for k in self._names:
            size = self.rows
            stats[k] = (size, self._vmax[k] - self._vmin[k] if size else 0.0)
        return choose_voltage_channel(stats)

    def held_bytes(self) -> int:
        """Bytes the analysis holds now (arrays and Python objects, the meta included)."""
        return held_bytes(self)

    def _final_meta(self, late: Mapping[str, Any] | None) -> dict[str, Any]:
        if not late:
            return self.meta
        keys = (*_SETUP_KEYS, *getattr(self._impl, "setup_keys", ()))
        for k in keys:
            if k in late and not (k in self.meta and _same(late[k], self.meta[k])):
                raise ValueError(f"streaming analysis: the late meta changes {k!r}, which the "
                                 "analysis was set up with")
        return {**self.meta, **late}

    def result(self, meta: Mapping[str, Any] | None = None, reread: Reread | None = None
               ) -> dict[str, Any]:
        """The run's results (see the class docstring); ends the stream."""
        if self._deferred is not None:  # no meta up front: the whole run, analysed now
            held, self._deferred = self._deferred, None
            self._closed = True
            keys = list(held[0]) if held else ["displacement_um", *VOLTAGE_CHANNELS]
            data = {k: np.concatenate([b[k] for b in held]) if held else np.zeros(0)
                    for k in keys}
            return analyze_stream(self.kind, data, dict(meta or {}))
        if self._impl is None:
            raise RuntimeError("streaming analysis: result() called twice on a deferred stream")
        if not self._closed:
            self.windows.finish()
            self._closed = True
        final = self._final_meta(meta)
        results = dict(self._impl.finish(self, final, self.voltage_channel(), reread))
        prediction = model_prediction(self.kind, final)
        if prediction is not None:
            results["model"] = prediction
            for key in ("max_displacement_um", "fnf_hz"):
                measured, predicted = results.get(key), prediction.get(key)
                if (isinstance(measured, float) and isinstance(predicted, float) and predicted
                        and math.isfinite(measured)):
                    results[f"{key}_vs_model_pct"] = 100.0 * (measured - predicted) / predicted
        return results


# ----------------------------------------------------------------------------------------------
# Meta the protocol did not give: found in the drive (needs the whole voltage channel)
# ----------------------------------------------------------------------------------------------


def needs_drive(kind: str, meta: Mapping[str, Any]) -> bool:
    """True when the kind's windows must be found in the drive (no protocol metadata)."""
    if kind == "staircase":
        return not meta.get("steps")
    if kind in ("square", "triangle"):
        return not (meta.get("cycle_starts") and meta.get("period_samples"))
    return False


def complete_meta(kind: str, meta: Mapping[str, Any], volts: np.ndarray) -> dict[str, Any]:
    """meta with the dwells / cycles found in the drive when the protocol does not give them
    (volts: the analysed voltage channel, whole)."""
    meta = dict(meta)
    if kind == "staircase":
        return complete_staircase_meta(meta, volts)
    if kind in ("square", "triangle"):
        return complete_drive_meta(meta, volts)
    return meta


def analyze_stream(kind: str, data: Mapping[str, np.ndarray], meta: Mapping[str, Any]
                   ) -> dict[str, Any]:
    """app.analysis.analyze: the whole data as one stream (the in-memory entry point)."""
    if kind not in KINDS:
        raise ValueError(f"analysis: protocol kind {kind!r} is not one of {', '.join(KINDS)}")
    if needs_drive(kind, meta):
        if "displacement_um" not in data:
            raise ValueError(f"data has no displacement_um (channels: {sorted(data)})")
        meta = complete_meta(kind, meta, voltage_channel(data)[1])
    sa = StreamingAnalysis(kind, meta)
    sa.feed(data)
    return sa.result(reread=lambda: [data])


# ----------------------------------------------------------------------------------------------
# A record, read back in chunks
# ----------------------------------------------------------------------------------------------


def _whole_voltage(path: Path, chunk_samples: int, n_rows: int) -> np.ndarray:
    """The analysed voltage channel of a record, whole (only for records without protocol
    metadata: the dwells or cycles are then found in the drive)."""
    stats: dict[str, list[float]] = {}
    for c in record_chunks(path, chunk_samples, VOLTAGE_CHANNELS, n_rows):
        for k, v in c.items():
            if v.size:
                s = stats.setdefault(k, [math.inf, -math.inf])
                s[0] = float(np.minimum(s[0], np.min(v)))
                s[1] = float(np.maximum(s[1], np.max(v)))
    name = choose_voltage_channel({k: (n_rows, s[1] - s[0]) for k, s in stats.items()})
    parts = [c[name] for c in record_chunks(path, chunk_samples, (name,), n_rows)]
    return np.concatenate(parts) if parts else np.zeros(0)


def analyze_record(path: Path | str, meta_overrides: Mapping[str, Any] | None = None,
                   chunk_samples: int = 1_000_000) -> dict[str, Any]:
    """Analyse a run record in chunks of chunk_samples rows (memory bounded whatever its length).

    The meta is built from the record as `stagelab analyze` does (app.analysis.meta_for_run:
    the stored or recompiled protocol metadata, offset, preload estimate, recorded events),
    then meta_overrides are applied. Gives what analyze(kind, read_run(path).data, that meta)
    gives, to rounding. A record being written is analysed up to its last flush.
    """
    from app.analysis import meta_for_run

    path = Path(path)
    info = read_record_info(path)
    kind = info.protocol_kind
    if not kind:
        raise ValueError(f"{path}: the record names no protocol kind")
    meta = meta_for_run(info.metadata, info.sample_rate_hz, events=info.events)
    meta.update(meta_overrides or {})
    if kind not in KINDS:
        raise ValueError(f"analysis: protocol kind {kind!r} is not one of {', '.join(KINDS)}")
    n = info.n_rows
    if needs_drive(kind, meta):
        meta = complete_meta(kind, meta, _whole_voltage(path, chunk_samples, n))
    sa = StreamingAnalysis(kind, meta)
    for chunk in record_chunks(path, chunk_samples, COLUMNS, n):
        sa.feed(chunk)
    return sa.result(reread=lambda: record_chunks(path, chunk_samples, ("displacement_um",), n))


__all__ = ["COLUMNS", "KINDS", "StreamingAnalysis", "analyze_record", "analyze_stream",
           "complete_meta", "needs_drive"]
