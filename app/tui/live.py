"""The live-data path of the console: a bounded, thread-safe ring buffer and min/max decimation.

The run engine calls `LiveBuffer.push(block)` from its worker thread for every acquired block.
`push` only copies the block into preallocated numpy rings under a lock (a few µs per block of
1000 samples), so drawing can never hold up acquisition. The UI thread takes a `snapshot()` of the
last `window_s` seconds at its own pace (10–20 Hz) and decimates it for the screen: per pixel
column the min and max of each channel (`minmax_columns`), so a 100 kS/s stream of 200 000 points
becomes a few hundred spans without losing a peak.

Memory is bounded by construction: the rings never grow (capacity set at creation), the
hysteresis-loop buffer keeps strided points in its own ring, and the event list is a bounded deque.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

#: Channels carried by every live block, in the engine's LiveBlock field names.
CHANNELS = ("time_s", "command_v", "amplifier_v", "displacement_um")


class LiveBlockLike(Protocol):
    """The fields of app.engine.LiveBlock the console reads (structural, so fakes fit too)."""

    first_sample_index: int
    time_s: np.ndarray
    command_v: np.ndarray
    amplifier_v: np.ndarray
    displacement_um: np.ndarray
    events: list[Any]


@dataclass(frozen=True)
class LiveEvent:
    """A separation event as the console shows it (start/end in run time, s)."""

    start_s: float
    end_s: float | None
    severity: float
    detail: str
    #: The detector reports an event at onset (end_s None) and again when complete, with the
    #: same event_id; None when the source has no ids (each report is then its own event).
    event_id: int | None = None

    @classmethod
    def from_any(cls, event: Any) -> LiveEvent:
        """Build from a detector SeparationEvent, a dict or anything with start_s/end_s."""
        if isinstance(event, dict):
            get = event.get
        else:

            def get(key: str, default: Any = None) -> Any:
                return getattr(event, key, default)

        start_s = float(get("start_s", float("nan")))
        end_raw = get("end_s", None)
        end_s = None if end_raw is None else float(end_raw)
        severity = float(get("severity", 0.0) or 0.0)
        evidence = get("evidence", get("detail", ""))
        if isinstance(evidence, dict):
            detail = ", ".join(f"{k}={_short(v)}" for k, v in list(evidence.items())[:4])
        else:
            detail = str(evidence or "")
        raw_id = get("event_id", None)
        return cls(start_s=start_s, end_s=end_s, severity=severity, detail=detail,
                   event_id=None if raw_id is None else int(raw_id))


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)[:24]


@dataclass
class LiveSnapshot:
    """A copy of the recent data for one frame (owned by the UI thread)."""

    time_s: np.ndarray
    command_v: np.ndarray
    amplifier_v: np.ndarray
    displacement_um: np.ndarray
    loop_amplifier_v: np.ndarray
    loop_displacement_um: np.ndarray
    events: list[LiveEvent]
    version: int
    samples_total: int

    @property
    def empty(self) -> bool:
        return self.time_s.size == 0

    def last(self, channel: str) -> float | None:
        """The newest sample of a channel, or None if there is none yet."""
        values: np.ndarray = getattr(self, channel)
        return float(values[-1]) if values.size else None


@dataclass
class _Ring:
    capacity: int
    n_channels: int
    data: np.ndarray = field(init=False)
    write: int = 0
    count: int = 0

    def __post_init__(self) -> None:
        self.data = np.zeros((self.n_channels, self.capacity), dtype=np.float64)

    def push(self, columns: np.ndarray) -> None:
        """Append columns (n_channels, n); keep only the newest `capacity` samples."""
        n = columns.shape[1]
        if n >= self.capacity:
            self.data[:, :] = columns[:, n - self.capacity :]
            self.write = 0
            self.count = self.capacity
            return
        end = self.write + n
        if end <= self.capacity:
            self.data[:, self.write : end] = columns
        else:
            first = self.capacity - self.write
            self.data[:, self.write :] = columns[:, :first]
            self.data[:, : n - first] = columns[:, first:]
        self.write = end % self.capacity
        self.count = min(self.capacity, self.count + n)

    def tail(self, n: int) -> np.ndarray:
        """Copy of the newest n samples (n_channels, n) in time order."""
        n = min(n, self.count)
        start = (self.write - n) % self.capacity
        if start + n <= self.capacity:
            return self.data[:, start : start + n].copy()
        return np.concatenate((self.data[:, start:], self.data[:, : (start + n) % self.capacity]),
                              axis=1)

    def clear(self) -> None:
        self.write = 0
        self.count = 0


class LiveBuffer:
    """Bounded ring buffers fed from the engine's worker thread, read by the UI thread.

    capacity_samples: samples kept for the time view (e.g. 400 000 = 4 s at 100 kS/s).
    loop_points: points kept for the displacement–voltage loop (strided to `loop_rate_hz`).
    max_events: separation events kept for the trace markers and the indicator.
    """

    def __init__(self, capacity_samples: int = 400_000, loop_points: int = 40_000,
                 loop_rate_hz: float = 4_000.0, max_events: int = 500) -> None:
        if capacity_samples < 16:
            raise ValueError(f"capacity_samples of {capacity_samples} is not in range [16, inf)")
        self._lock = threading.Lock()
        self._ring = _Ring(capacity_samples, len(CHANNELS))
        self._loop = _Ring(loop_points, 2)
        self._loop_rate_hz = loop_rate_hz
        self._loop_phase = 0
        self._events: deque[LiveEvent] = deque(maxlen=max_events)
        self._new_events: deque[LiveEvent] = deque(maxlen=max_events)
        self._event_ids: deque[int] = deque(maxlen=max_events)
        self._version = 0
        self._samples_total = 0
        self._events_total = 0

    # -- writer side (engine worker thread) ------------------------------------------------
    def push(self, block: LiveBlockLike) -> None:
        """Copy one block in; cheap and non-blocking apart from a short lock."""
        cols = np.vstack([np.asarray(getattr(block, c), dtype=np.float64) for c in CHANNELS])
        n = cols.shape[1]
        events = [LiveEvent.from_any(e) for e in (block.events or [])]
        # Stride for the loop view: keep about loop_rate_hz points per second of data.
        stride = 1
        if n >= 2:
            dt_s = float(cols[0, -1] - cols[0, 0]) / (n - 1)
            if dt_s > 0:
                stride = max(1, int(round(1.0 / (dt_s * self._loop_rate_hz))))
        with self._lock:
            self._ring.push(cols)
            if n:
                idx = np.arange(self._loop_phase, n, stride)
                if idx.size:
                    self._loop.push(cols[[2, 3]][:, idx])
                self._loop_phase = int((self._loop_phase - n) % stride)
            for ev in events:
                if ev.event_id is not None and ev.event_id in self._event_ids:
                    # The completed version of an event already shown: update it in place.
                    for i, old in enumerate(self._events):
                        if old.event_id == ev.event_id:
                            self._events[i] = ev
                            break
                    continue
                if ev.event_id is not None:
                    self._event_ids.append(ev.event_id)
                self._events.append(ev)
                self._new_events.append(ev)
                self._events_total += 1
            self._samples_total += n
            self._version += 1

    # -- reader side (UI thread) -----------------------------------------------------------
    @property
    def version(self) -> int:
        return self._version

    @property
    def events_total(self) -> int:
        return self._events_total

    def take_new_events(self) -> list[LiveEvent]:
        """Events pushed since the last call (for the event log)."""
        with self._lock:
            out = list(self._new_events)
            self._new_events.clear()
        return out

    def snapshot(self, window_s: float = 2.0) -> LiveSnapshot:
        """Copy the newest `window_s` seconds of every channel and the loop points."""
        with self._lock:
            count = self._ring.count
            if count >= 2:
                newest = self._ring.tail(2)[0]
                dt_s = float(newest[1] - newest[0]) or 1e-5
                n = int(min(count, max(2, window_s / dt_s)))
            else:
                n = count
            cols = self._ring.tail(n)
            loop = self._loop.tail(self._loop.count)
            events = list(self._events)
            version = self._version
            total = self._samples_total
        return LiveSnapshot(time_s=cols[0], command_v=cols[1], amplifier_v=cols[2],
                            displacement_um=cols[3], loop_amplifier_v=loop[0],
                            loop_displacement_um=loop[1], events=events, version=version,
                            samples_total=total)

    def clear(self) -> None:
        """Forget everything (a new run starts)."""
        with self._lock:
            self._ring.clear()
            self._loop.clear()
            self._loop_phase = 0
            self._events.clear()
            self._new_events.clear()
            self._event_ids.clear()
            self._events_total = 0
            self._samples_total = 0
            self._version += 1

    @property
    def nbytes(self) -> int:
        """Preallocated memory of the rings (constant for the buffer's life)."""
        return int(self._ring.data.nbytes + self._loop.data.nbytes)


def minmax_columns(x: np.ndarray, ys: Iterable[np.ndarray], x_lo: float, x_hi: float,
                   n_columns: int) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Decimate sorted x and its y channels to min/max per pixel column.

    Returns (columns, [(y_min, y_max), ...]) with one entry per non-empty column, so every peak
    survives however many samples fall into one column (the classic min/max envelope).
    """
    if x.size == 0 or n_columns <= 0 or not x_hi > x_lo:
        empty = np.zeros(0)
        return np.zeros(0, dtype=np.int64), [(empty, empty) for _ in ys]
    # x is sorted, so each column is one contiguous run of samples: find the runs' starts by
    # binary search on the column edges (n_columns searches, not a pass over every sample).
    edges = x_lo + (x_hi - x_lo) * (np.arange(n_columns + 1) / n_columns)
    bounds = np.searchsorted(x, edges, side="left")
    bounds[0] = 0
    bounds[-1] = x.size
    nonempty = np.flatnonzero(bounds[1:] > bounds[:-1])
    starts = bounds[nonempty]
    out = []
    for y in ys:
        out.append((np.minimum.reduceat(y, starts), np.maximum.reduceat(y, starts)))
    return nonempty.astype(np.int64), out
