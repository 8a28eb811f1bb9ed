"""Square and triangle analyses: per-cycle amplitudes, separations, ringing, rise/fall asymmetry.

- amplitudes_um: each drive cycle's output amplitude (the paper's d1, d2, d3 ...): square, the
  settled high level minus the settled low level (means of the last 30 % of each half-cycle);
  triangle, the peak-to-peak displacement. peak_to_peak_um: every cycle's peak-to-peak (ringing
  included). amplitude_decay_pct = (first − last) / first × 100.
- separation_events: the number of separation events recorded with the run (meta["events"] of
  kind "separation", or meta["detector_events"], the detector's output), else the rising edges of a boolean `separation` channel in data, else None.
- ringing after each edge (square: the end of each rise and fall; triangle: each vertex): the
  displacement minus its settled trend (square: the mean of the last 30 % of the half-cycle;
  triangle: the straight line through the half-cycle) is a decaying oscillation x_k ∝ e^{−δk}
  (counted when it exceeds 4σ of the noise and 0.5 % of the cycle amplitude);
  ringing_hz is its dominant frequency, ringing_log_decrement δ from the per-period peaks and
  ringing_damping_ratio ζ = δ / sqrt(4π² + δ²).
- rise_time_s / fall_time_s: 10 %–90 % times of each cycle's response between its settled low
  and high levels; rise_fall_asymmetry = (fall − rise) / (fall + rise) (0 for a symmetric one).
  Triangle also gives mirror_asymmetry_pct: rms difference between the rise and the time-reversed
  fall, as % of the cycle's span.

Streaming (DriveStream, driven by app.analysis.stream): each cycle is a window over the sample
index (a triangle's ringing after its bottom vertex runs into the next cycle: a window of its
own); when it closes, the cycle's figures and each edge's ringing summary (frequency, amplitude,
per-period peaks, and the Schmitt hysteresis below which it counts as an oscillation) are kept
and its rows dropped. The noise estimate is the exact MAD of the whole run's second difference
(accumulate.SecondDifferenceMAD); the decisions that depend on it and on the median amplitude
(which edges ring, which peaks stand above the noise) are taken at the end from those summaries.
Held: one cycle's rows; per cycle 41 B (amplitude, peak-to-peak, rise, fall and, for a triangle,
mirror asymmetry: float64 columns as long as the protocol's cycle count, allocated once and
written by cycle number, plus a byte of flags); per ringing edge 32 B plus 8 B per period peak
(numpy columns in blocks, never copied as they grow); the noise estimate's counts. No Python
object per cycle: the per-cycle lists of the results are made at the end.
"""

from __future__ import annotations

import math
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from app.analysis.accumulate import Collect, Grow, SecondDifferenceMAD
from app.analysis.signals import (
    crossing_time,
    damping_from_log_decrement,
    decrement_from_peaks,
    dominant_frequency,
    period_peaks,
    schmitt_threshold,
)

if TYPE_CHECKING:
    from app.analysis.stream import StreamingAnalysis

#: Ringing smaller than this fraction of the cycle amplitude is not reported.
RINGING_MIN_FRACTION = 0.005
#: An edge rings when its residual swings at least this often across ±half the threshold.
RINGING_MIN_SWINGS = 3

# a cycle's flags: analysed, and which of its figures it has
_DONE, _HAS_RISE, _HAS_FALL, _HAS_MIRROR = 1, 2, 4, 8


def count_separations(meta: dict[str, Any], channel_edges: int | None) -> tuple[int | None, str]:
    """Separation count from the recorded events, else from a boolean `separation` channel
    (channel_edges: its rising edges, the first sample counting if set; None without one)."""
    events = meta.get("events")
    if events is not None:
        return sum(1 for e in events if str(e.get("kind", "")) == "separation"), "events"
    detector_events = meta.get("detector_events")
    if detector_events is not None:  # the engine's in-memory detector output: all separations
        return len(detector_events), "detector"
    if channel_edges is not None:
        return int(channel_edges), "data"
    return None, "none"


def complete_drive_meta(meta: dict[str, Any], volts: np.ndarray) -> dict[str, Any]:
    """meta with cycle starts and period found in the drive (volts: the analysed voltage
    channel, whole) when the protocol's are not given."""
    if float(meta.get("sample_rate_hz") or 0.0) <= 0:
        raise ValueError("square/triangle analysis needs meta['sample_rate_hz'] > 0")
    if meta.get("cycle_starts") and meta.get("period_samples"):
        return meta
    # Fallback: upward crossings of the drive's mid level.
    mid = 0.5 * (float(np.min(volts)) + float(np.max(volts)))
    up = np.flatnonzero((volts[1:] >= mid) & (volts[:-1] < mid)) + 1
    if up.size < 2:
        raise ValueError("cannot find drive cycles: give meta['cycle_starts'] and "
                         "meta['period_samples']")
    period_est = int(round(float(np.median(np.diff(up)))))
    # A cycle starts half a rise before the mid crossing; the analysis windows are per period.
    return {**meta, "cycle_starts": [int(u) for u in up], "period_samples": period_est}


class DriveStream:
    """The square / triangle analysis over a stream (see the module docstring)."""

    setup_keys = ("cycle_starts", "period_samples", "rise_starts", "fall_starts", "edge_samples",
                  "peak_indices")

    def __init__(self, core: StreamingAnalysis, meta: dict[str, Any], kind: str) -> None:
        if kind not in ("square", "triangle"):
            raise ValueError(f"analyze_drive: kind {kind!r} is not square or triangle")
        self.kind = kind
        rate = float(meta.get("sample_rate_hz") or 0.0)
        if rate <= 0:
            raise ValueError("square/triangle analysis needs meta['sample_rate_hz'] > 0")
        starts, period = meta.get("cycle_starts"), meta.get("period_samples")
        if not (starts and period):
            raise ValueError(f"a streamed {kind} analysis needs meta['cycle_starts'] and "
                             "meta['period_samples'] (the compiled protocol's); analyze() and "
                             "analyze_record() find the cycles in the drive")
        self.rate = rate
        # the meta's lists are read where needed, never copied (a long run has many cycles)
        self.starts: list[int] = starts
        self.n_cycles = len(starts)
        self.period = period = int(period)
        self.drive_hz = rate / period
        # Ringing of interest lies well above the drive: at least 5 drive harmonics up.
        self.f_min_hz = max(5.0 * self.drive_hz, 20.0)
        self.noise = SecondDifferenceMAD()
        self._rise_starts = meta.get("rise_starts")
        self._fall_starts = meta.get("fall_starts")
        self._peaks = meta.get("peak_indices")
        self.edge = int(meta.get("edge_samples", 1))
        # per cycle, indexed by the cycle's number: columns of the protocol's length, allocated
        # once (a page is only resident once a cycle in it is written), never regrown; flags
        # say which cycles were analysed and which figures they have (41 B a cycle in all)
        n = self.n_cycles
        self._amp, self._p2p = np.empty(n), np.empty(n)
        self._rise, self._fall = np.empty(n), np.empty(n)
        self._mirror = np.empty(n if kind == "triangle" else 0)
        self._flags = np.zeros(n, dtype=np.uint8)
        self._first_incomplete = n
        # per ringing edge: the cycle it belongs to, and what decides it at the end
        self._ek, self._ef, self._eamp, self._eh = Grow(np.int32), Grow(), Grow(), Grow()
        self._epk, self._epn = Grow(), Grow(np.int32)
        cols = ("displacement_um",)
        core.windows.add_group(self.n_cycles, self.start, lambda k: self.start(k) + period,
                               lambda k: Collect(cols, partial(self._cycle, k)))
        if kind == "triangle":
            # the ringing after each bottom vertex, up to the next cycle's top
            core.windows.add_group(self.n_cycles - 1, lambda k: self.start(k) + period,
                                   lambda k: self.peak(k + 1),
                                   lambda k: Collect(cols, partial(self._cross_edge, k)))

    def start(self, k: int) -> int:
        return int(self.starts[k])

    def rise_start(self, k: int) -> int:
        return self.start(k) if self._rise_starts is None else int(self._rise_starts[k])

    def fall_start(self, k: int) -> int:
        return (self.start(k) + self.period // 2 if self._fall_starts is None
                else int(self._fall_starts[k]))

    def peak(self, k: int) -> int:
        return self.start(k) + self.period // 2 if self._peaks is None else int(self._peaks[k])

    def block(self, idx: np.ndarray, row0: int, cols: dict[str, np.ndarray]) -> None:
        self.noise.feed(cols["displacement_um"])

    # -- per window ---------------------------------------------------------------------------

    def _cycle(self, k: int, arrays: dict[str, np.ndarray], count: int, row0: int | None) -> None:
        if count < self.period:  # the run stopped inside this cycle (or a gap)
            self._first_incomplete = min(self._first_incomplete, k)
            return
        if k > self._first_incomplete:
            return  # after an incomplete cycle: not analysed
        rate, s = self.rate, self.start(k)
        cyc = arrays["displacement_um"]
        p2p = float(np.ptp(cyc))
        t = np.arange(cyc.size) / rate
        mirror: float | None = None
        if self.kind == "square":
            r0, f0 = self.rise_start(k) - s, self.fall_start(k) - s
            high_tail = cyc[r0 + int(0.7 * (f0 - r0)):f0]
            low_tail = cyc[f0 + int(0.7 * (cyc.size - f0)):]
            lo, hi = float(np.mean(low_tail)), float(np.mean(high_tail))
            self._edge(k, cyc[r0 + self.edge:f0])
            self._edge(k, cyc[f0 + self.edge:])
            rise_seg, fall_seg = slice(r0, f0), slice(f0, cyc.size)
        else:
            p = self.peak(k) - s
            lo, hi = float(np.min(cyc)), float(np.max(cyc))
            self._edge(k, cyc[p + 1:])
            rise_seg, fall_seg = slice(0, p + 1), slice(p + 1, cyc.size)
            rise_v = cyc[rise_seg]
            fall_v = cyc[fall_seg][::-1]
            m = min(rise_v.size, fall_v.size)
            if m >= 4 and hi > lo:
                # Compare the rise with the time-reversed fall on a common normalised time axis.
                x = np.linspace(0.0, 1.0, m)
                r_i = np.interp(x, np.linspace(0, 1, rise_v.size), rise_v)
                f_i = np.interp(x, np.linspace(0, 1, fall_v.size), fall_v)
                mirror = 100.0 * float(np.sqrt(np.mean((r_i - f_i) ** 2))) / (hi - lo)
        rise_time: float | None = None
        fall_time: float | None = None
        if hi > lo:
            span = hi - lo
            tr = cyc[rise_seg]
            t10 = crossing_time(t[rise_seg], tr, lo + 0.1 * span, rising=True)
            t90 = crossing_time(t[rise_seg], tr, lo + 0.9 * span, rising=True)
            tf = cyc[fall_seg]
            f90 = crossing_time(t[fall_seg], tf, lo + 0.9 * span, rising=False)
            f10 = crossing_time(t[fall_seg], tf, lo + 0.1 * span, rising=False)
            if t10 is not None and t90 is not None:
                rise_time = t90 - t10
            if f90 is not None and f10 is not None:
                fall_time = f10 - f90
        self._amp[k], self._p2p[k] = hi - lo, p2p
        flags = _DONE
        if rise_time is not None:
            self._rise[k] = rise_time
            flags |= _HAS_RISE
        if fall_time is not None:
            self._fall[k] = fall_time
            flags |= _HAS_FALL
        if mirror is not None:
            self._mirror[k] = mirror
            flags |= _HAS_MIRROR
        self._flags[k] = flags

    def _cross_edge(self, k: int, arrays: dict[str, np.ndarray], count: int,
                    row0: int | None) -> None:
        self._edge(k, arrays["displacement_um"])

    def _edge(self, k: int, seg: np.ndarray) -> None:
        """Ringing after one edge, as far as it does not depend on the noise and the threshold."""
        if seg.size < 16:
            return
        if self.kind == "square":
            tail = seg[int(0.7 * seg.size):]
            resid = seg - float(np.mean(tail))
        else:
            t = np.arange(seg.size)
            resid = seg - np.polyval(np.polyfit(t, seg, 1), t)
        rate = self.rate
        f_hz, _ = dominant_frequency(resid, rate, self.f_min_hz, 0.45 * rate)
        if not math.isfinite(f_hz):
            return
        peaks = period_peaks(resid, f_hz, rate)
        self._ek.append(k)
        self._ef.append(f_hz)
        self._eamp.append(0.5 * float(np.ptp(resid[: max(2, int(rate / f_hz))])))
        self._eh.append(schmitt_threshold(resid[: int(3 * rate / f_hz)], RINGING_MIN_SWINGS))
        self._epk.extend(peaks)
        self._epn.append(peaks.size)

    # -- the end ------------------------------------------------------------------------------

    def _ringing(self, n_cycles: int, noise_rms: float, min_amp_um: float) -> dict[str, Any]:
        """Ringing over the edges of the first n_cycles cycles; an edge counts when its
        first-period amplitude exceeds min_amp_um (above the noise, and a visible fraction of
        the drive's response) and it swings (an oscillation, not a monotone settling)."""
        ek = self._ek.values
        f, amp, h = self._ef.values, self._eamp.values, self._eh.values
        offsets = np.concatenate([[0], np.cumsum(self._epn.values)])
        peaks = self._epk.values
        counted = (ek < n_cycles) & ~(amp <= min_amp_um) & (0.5 * min_amp_um < h)
        freqs, amps, deltas = [], [], []
        for e in np.flatnonzero(counted):
            freqs.append(float(f[e]))
            amps.append(float(amp[e]))
            delta, used = decrement_from_peaks(peaks[offsets[e]:offsets[e + 1]], noise_rms)
            if used >= 3 and math.isfinite(delta):
                deltas.append(delta)
        if not freqs:
            return {"ringing_hz": None, "ringing_log_decrement": None,
                    "ringing_damping_ratio": None, "ringing_amplitude_um": 0.0,
                    "ringing_edges": 0}
        delta_med = float(np.median(deltas)) if deltas else math.nan
        return {
            "ringing_hz": float(np.median(freqs)),
            "ringing_log_decrement": delta_med,
            "ringing_damping_ratio": damping_from_log_decrement(delta_med),
            "ringing_amplitude_um": float(np.median(amps)),
            "ringing_edges": len(freqs),
        }

    def finish(self, core: StreamingAnalysis, meta: dict[str, Any], vname: str,
               reread: Any) -> dict[str, Any]:
        kind = self.kind
        n_cycles = self._first_incomplete
        flags = self._flags[:n_cycles]  # every cycle before the first incomplete one is done

        def having(column: np.ndarray, bit: int) -> np.ndarray:
            """The column's values of the cycles with that figure (a view when all have it)."""
            has = (flags & bit) != 0
            return column[:n_cycles] if bool(has.all()) else column[:n_cycles][has]

        amp = having(self._amp, _DONE)
        if not amp.size:
            raise ValueError(f"{kind} analysis: no complete drive cycle in the data")
        # the medians need only arrays; the per-cycle lists are made once, for the results
        rise_times = having(self._rise, _HAS_RISE)
        fall_times = having(self._fall, _HAS_FALL)
        mirror = having(self._mirror, _HAS_MIRROR) if kind == "triangle" else self._mirror
        n_sep, sep_source = count_separations(meta, core.separation_edges)
        mad = self.noise.median_abs_deviation(
            None if reread is None else lambda: (b["displacement_um"] for b in reread()))
        # Sample-to-sample noise: the MAD of the second difference (σ·√6 for white noise).
        noise = float(1.4826 * mad / math.sqrt(6.0)) if self.noise.rows >= 4 else 0.0
        # Ringing must stand 4σ above the noise and above 0.5 % of the cycle amplitude.
        min_amp_um = max(4.0 * noise, RINGING_MIN_FRACTION * float(np.median(amp)))
        ring = self._ringing(n_cycles, noise, min_amp_um)
        rise_s = float(np.median(rise_times)) if rise_times.size else math.nan
        fall_s = float(np.median(fall_times)) if fall_times.size else math.nan
        asym = ((fall_s - rise_s) / (fall_s + rise_s) if rise_times.size and fall_times.size
                else math.nan)
        first, last = float(amp[0]), float(amp[-1])
        out: dict[str, Any] = {
            "kind": kind,
            "voltage_channel": vname,
            "drive_hz": self.drive_hz,
            "cycles": int(amp.size),
            "amplitudes_um": amp.tolist(),
            "peak_to_peak_um": having(self._p2p, _DONE).tolist(),
            "mean_amplitude_um": float(np.mean(amp)),
            "amplitude_decay_pct": 100.0 * (first - last) / first if first > 0 else math.nan,
            "separation_events": n_sep,
            "separation_source": sep_source,
            "rise_time_s": rise_s,
            "fall_time_s": fall_s,
            "rise_fall_asymmetry": asym,
            "noise_rms_um": noise,
            **ring,
        }
        if kind == "triangle":
            out["mirror_asymmetry_pct"] = float(np.median(mirror)) if mirror.size else math.nan
        return out
