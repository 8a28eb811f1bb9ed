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
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.analysis.signals import (
    IndexMap,
    crossing_time,
    damping_from_log_decrement,
    displacement,
    dominant_frequency,
    log_decrement,
    schmitt_swings,
    voltage_channel,
)

#: Ringing smaller than this fraction of the cycle amplitude is not reported.
RINGING_MIN_FRACTION = 0.005


def count_separations(data: dict[str, np.ndarray], meta: dict[str, Any]) -> tuple[int | None, str]:
    """Separation count from the recorded events, else from a boolean `separation` channel."""
    events = meta.get("events")
    if events is not None:
        return sum(1 for e in events if str(e.get("kind", "")) == "separation"), "events"
    detector_events = meta.get("detector_events")
    if detector_events is not None:  # the engine's in-memory detector output: all separations
        return len(detector_events), "detector"
    sep = data.get("separation")
    if sep is not None and np.asarray(sep).size:
        s = np.asarray(sep).astype(bool)
        return int(np.count_nonzero(s[1:] & ~s[:-1]) + int(s[0])), "data"
    return None, "none"


def _cycles(meta: dict[str, Any], volts: np.ndarray, rate: float) -> tuple[list[int], int]:
    """Cycle start sample indices and the period in samples (from meta, else from the drive)."""
    starts = meta.get("cycle_starts")
    period = meta.get("period_samples")
    if starts and period:
        return [int(s) for s in starts], int(period)
    # Fallback: upward crossings of the drive's mid level.
    mid = 0.5 * (float(np.min(volts)) + float(np.max(volts)))
    up = np.flatnonzero((volts[1:] >= mid) & (volts[:-1] < mid)) + 1
    if up.size < 2:
        raise ValueError("cannot find drive cycles: give meta['cycle_starts'] and "
                         "meta['period_samples']")
    period_est = int(round(float(np.median(np.diff(up)))))
    # A cycle starts half a rise before the mid crossing; the analysis windows are per period.
    return [int(u) for u in up], period_est


def _ringing(disp: np.ndarray, edges: list[tuple[int, int]], rate: float, f_min_hz: float,
             detrend: str, noise_rms: float, min_amp_um: float) -> dict[str, Any]:
    """Ringing after each edge; an edge counts when its first-period amplitude exceeds
    min_amp_um (above the noise, and a visible fraction of the drive's response)."""
    freqs, deltas, amps = [], [], []
    for a, b in edges:
        seg = disp[a:b]
        if seg.size < 16:
            continue
        if detrend == "mean":
            tail = seg[int(0.7 * seg.size):]
            resid = seg - float(np.mean(tail))
        else:
            t = np.arange(seg.size)
            resid = seg - np.polyval(np.polyfit(t, seg, 1), t)
        f_hz, _ = dominant_frequency(resid, rate, f_min_hz, 0.45 * rate)
        if not math.isfinite(f_hz):
            continue
        delta, used = log_decrement(resid, f_hz, rate, noise_rms)
        amp = 0.5 * float(np.ptp(resid[: max(2, int(rate / f_hz))]))
        if amp <= min_amp_um:
            continue  # no ringing above the noise floor
        if schmitt_swings(resid[: int(3 * rate / f_hz)], 0.5 * min_amp_um) < 3:
            continue  # a monotone settling, not an oscillation
        freqs.append(f_hz)
        amps.append(amp)
        if used >= 3 and math.isfinite(delta):
            deltas.append(delta)
    if not freqs:
        return {"ringing_hz": None, "ringing_log_decrement": None, "ringing_damping_ratio": None,
                "ringing_amplitude_um": 0.0, "ringing_edges": 0}
    delta_med = float(np.median(deltas)) if deltas else math.nan
    return {
        "ringing_hz": float(np.median(freqs)),
        "ringing_log_decrement": delta_med,
        "ringing_damping_ratio": damping_from_log_decrement(delta_med),
        "ringing_amplitude_um": float(np.median(amps)),
        "ringing_edges": len(freqs),
    }


def _noise_rms(disp: np.ndarray) -> float:
    """Sample-to-sample noise estimate: the MAD of the second difference (σ·√6 for white)."""
    if disp.size < 4:
        return 0.0
    d2 = np.diff(disp, 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def analyze_drive(kind: str, data: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """Analyse a square or triangle run; see the module docstring for the definitions."""
    if kind not in ("square", "triangle"):
        raise ValueError(f"analyze_drive: kind {kind!r} is not square or triangle")
    disp = displacement(data)
    vname, volts = voltage_channel(data)
    rate = float(meta.get("sample_rate_hz") or 0.0)
    if rate <= 0:
        raise ValueError("square/triangle analysis needs meta['sample_rate_hz'] > 0")
    rows = IndexMap(data)
    starts, period = _cycles(meta, volts, rate)
    drive_hz = rate / period
    noise = _noise_rms(disp)
    amplitudes: list[float] = []
    p2p: list[float] = []
    rise_times: list[float] = []
    fall_times: list[float] = []
    mirror: list[float] = []
    ring_edges: list[tuple[int, int]] = []
    if kind == "square":
        rise_starts = [int(x) for x in meta.get("rise_starts", starts)]
        fall_starts = [int(x) for x in meta.get("fall_starts", [s + period // 2 for s in starts])]
        edge = int(meta.get("edge_samples", 1))
    else:
        peaks = [int(x) for x in meta.get("peak_indices", [s + period // 2 for s in starts])]
    for k, s in enumerate(starts):
        a, b = rows(s), rows(s + period)
        if b - a < period:  # the run stopped inside this cycle
            break
        cyc = disp[a:b]
        p2p.append(float(np.ptp(cyc)))
        t = np.arange(cyc.size) / rate
        if kind == "square":
            r0, f0 = rows(rise_starts[k]) - a, rows(fall_starts[k]) - a
            high_tail = cyc[r0 + int(0.7 * (f0 - r0)):f0]
            low_tail = cyc[f0 + int(0.7 * (cyc.size - f0)):]
            lo, hi = float(np.mean(low_tail)), float(np.mean(high_tail))
            amplitudes.append(hi - lo)
            ring_edges.append((a + r0 + edge, a + f0))
            ring_edges.append((a + f0 + edge, b))
            rise_seg, fall_seg = slice(r0, f0), slice(f0, cyc.size)
        else:
            p = rows(peaks[k]) - a
            lo, hi = float(np.min(cyc)), float(np.max(cyc))
            amplitudes.append(hi - lo)
            ring_edges.append((a + p + 1, b))
            if k + 1 < len(starts):
                ring_edges.append((b, min(rows(peaks[k + 1]), rows.n_rows)))
            rise_seg, fall_seg = slice(0, p + 1), slice(p + 1, cyc.size)
            rise_v = cyc[rise_seg]
            fall_v = cyc[fall_seg][::-1]
            m = min(rise_v.size, fall_v.size)
            if m >= 4 and hi > lo:
                # Compare the rise with the time-reversed fall on a common normalised time axis.
                x = np.linspace(0.0, 1.0, m)
                r_i = np.interp(x, np.linspace(0, 1, rise_v.size), rise_v)
                f_i = np.interp(x, np.linspace(0, 1, fall_v.size), fall_v)
                mirror.append(100.0 * float(np.sqrt(np.mean((r_i - f_i) ** 2))) / (hi - lo))
        if hi > lo:
            span = hi - lo
            tr = cyc[rise_seg]
            t10 = crossing_time(t[rise_seg], tr, lo + 0.1 * span, rising=True)
            t90 = crossing_time(t[rise_seg], tr, lo + 0.9 * span, rising=True)
            tf = cyc[fall_seg]
            f90 = crossing_time(t[fall_seg], tf, lo + 0.9 * span, rising=False)
            f10 = crossing_time(t[fall_seg], tf, lo + 0.1 * span, rising=False)
            if t10 is not None and t90 is not None:
                rise_times.append(t90 - t10)
            if f90 is not None and f10 is not None:
                fall_times.append(f10 - f90)
    if not amplitudes:
        raise ValueError(f"{kind} analysis: no complete drive cycle in the data")
    n_sep, sep_source = count_separations(data, meta)
    # Ringing of interest lies well above the drive: at least 5 drive harmonics up.
    # Ringing must stand 4σ above the noise and above 0.5 % of the cycle amplitude.
    min_amp_um = max(4.0 * noise, RINGING_MIN_FRACTION * float(np.median(amplitudes)))
    ring = _ringing(disp, ring_edges, rate, max(5.0 * drive_hz, 20.0),
                    "mean" if kind == "square" else "line", noise, min_amp_um)
    rise_s = float(np.median(rise_times)) if rise_times else math.nan
    fall_s = float(np.median(fall_times)) if fall_times else math.nan
    asym = (fall_s - rise_s) / (fall_s + rise_s) if rise_times and fall_times else math.nan
    out: dict[str, Any] = {
        "kind": kind,
        "voltage_channel": vname,
        "drive_hz": drive_hz,
        "cycles": len(amplitudes),
        "amplitudes_um": amplitudes,
        "peak_to_peak_um": p2p,
        "mean_amplitude_um": float(np.mean(amplitudes)),
        "amplitude_decay_pct": 100.0 * (amplitudes[0] - amplitudes[-1]) / amplitudes[0]
        if amplitudes[0] > 0 else math.nan,
        "separation_events": n_sep,
        "separation_source": sep_source,
        "rise_time_s": rise_s,
        "fall_time_s": fall_s,
        "rise_fall_asymmetry": asym,
        "noise_rms_um": noise,
        **ring,
    }
    if kind == "triangle":
        out["mirror_asymmetry_pct"] = float(np.median(mirror)) if mirror else math.nan
    return out
