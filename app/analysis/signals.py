"""Signal helpers shared by the analyses: index mapping, lock-in, peaks, decay, crossings."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def voltage_channel(data: dict[str, np.ndarray]) -> tuple[str, np.ndarray]:
    """The PZT voltage to analyse against: the amplifier monitor if it moves, else the command."""
    for name in ("amplifier_v", "command_v"):
        v = data.get(name)
        if v is not None and v.size and float(np.ptp(v)) > 0.0:
            return name, np.asarray(v, dtype=np.float64)
    for name in ("amplifier_v", "command_v"):
        if name in data:
            return name, np.asarray(data[name], dtype=np.float64)
    raise ValueError("data has neither amplifier_v nor command_v")


def displacement(data: dict[str, np.ndarray]) -> np.ndarray:
    if "displacement_um" not in data:
        raise ValueError(f"data has no displacement_um (channels: {sorted(data)})")
    return np.asarray(data["displacement_um"], dtype=np.float64)


class IndexMap:
    """Map protocol sample indices (from the start of the waveform) to row positions in data.

    The record's sample_index column says which DAQ sample each row is; a run that started at
    index 0 with no gaps maps one to one.
    """

    def __init__(self, data: dict[str, np.ndarray]) -> None:
        n = displacement(data).shape[0]
        idx = data.get("sample_index")
        self.n_rows = n
        self._idx = None if idx is None else np.asarray(idx, dtype=np.int64)[:n]
        self._identity = self._idx is None or (
            n == 0 or (self._idx[0] == 0 and self._idx[-1] == n - 1))

    def __call__(self, sample_index: int) -> int:
        """Row position of sample_index (clamped to [0, n_rows])."""
        if self._identity or self._idx is None:
            return int(min(max(sample_index, 0), self.n_rows))
        return int(np.searchsorted(self._idx, sample_index))


def lock_in(y: np.ndarray, frequency_hz: float, sample_rate_hz: float,
            start_index: int = 0) -> tuple[complex, float, float]:
    """Least-squares fit y ≈ c + Re(Y·e^{jωt}); return (Y, offset, fraction of variance explained).

    Y is the complex amplitude (|Y| the amplitude, arg Y the phase of a cosine) at the drive
    frequency; the third value (R², 0–1) serves as the coherence of a stepped-sine point.
    """
    y = np.asarray(y, dtype=np.float64)
    t = (np.arange(y.size) + start_index) / sample_rate_hz
    w = 2.0 * math.pi * frequency_hz
    basis = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    a, b, c = (float(x) for x in coef)
    # a·cos + b·sin = Re((a − j·b)·e^{jωt})
    fit = basis @ coef
    var = float(np.var(y))
    r2 = 1.0 - float(np.var(y - fit)) / var if var > 0 else 0.0
    return complex(a, -b), c, max(0.0, min(1.0, r2))


def parabolic_peak(x: np.ndarray, y: np.ndarray, i: int) -> tuple[float, float]:
    """Refine a discrete maximum y[i] by the parabola through (x, y) at i-1, i, i+1.

    Works on non-uniform x. Returns (x_peak, y_peak); at an edge returns the sample itself.
    """
    if i <= 0 or i >= len(y) - 1:
        return float(x[i]), float(y[i])
    x0, x1, x2 = float(x[i - 1]), float(x[i]), float(x[i + 1])
    y0, y1, y2 = float(y[i - 1]), float(y[i]), float(y[i + 1])
    coeffs = np.polyfit([x0, x1, x2], [y0, y1, y2], 2)
    a, b = float(coeffs[0]), float(coeffs[1])
    if a >= 0:  # not a maximum: keep the sample
        return x1, y1
    xp = -b / (2 * a)
    if not (x0 <= xp <= x2):
        return x1, y1
    return xp, float(np.polyval(coeffs, xp))


def crossing_time(t: np.ndarray, y: np.ndarray, level: float, rising: bool) -> float | None:
    """First time y crosses level (upward if rising), linearly interpolated; None if never."""
    above = y >= level if rising else y <= level
    hits = np.flatnonzero(above)
    if hits.size == 0:
        return None
    k = int(hits[0])
    if k == 0:
        return float(t[0])
    y0, y1 = float(y[k - 1]), float(y[k])
    frac = 0.0 if y1 == y0 else (level - y0) / (y1 - y0)
    return float(t[k - 1] + frac * (t[k] - t[k - 1]))


def dominant_frequency(y: np.ndarray, sample_rate_hz: float, f_min_hz: float,
                       f_max_hz: float) -> tuple[float, float]:
    """Frequency of the strongest spectral line in [f_min, f_max] (Hann window, zero-padded
    8x, parabolic refinement on the log magnitude). Returns (frequency_hz, amplitude), or
    (NaN, 0) when the largest value sits at a band edge (no spectral line inside the band)."""
    y = np.asarray(y, dtype=np.float64) - float(np.mean(y))
    n = y.size
    if n < 8:
        return math.nan, 0.0
    win = np.hanning(n)
    nfft = 1 << int(math.ceil(math.log2(8 * n)))
    spec = np.abs(np.fft.rfft(y * win, nfft))
    freqs = np.fft.rfftfreq(nfft, 1.0 / sample_rate_hz)
    band = np.flatnonzero((freqs >= f_min_hz) & (freqs <= f_max_hz))
    if band.size < 3:
        return math.nan, 0.0
    i = int(band[np.argmax(spec[band])])
    if i == band[0] or i == band[-1]:
        return math.nan, 0.0  # the spectrum falls across the band: no line in it
    logmag = np.log(spec + 1e-300)
    f_pk, _ = parabolic_peak(freqs, logmag, i)
    amp = 2.0 * float(spec[i]) / float(np.sum(win))
    return f_pk, amp


def schmitt_swings(y: np.ndarray, hysteresis: float) -> int:
    """Number of swings between y > +hysteresis and y < −hysteresis (a decaying exponential
    makes at most one, an oscillation two per period)."""
    state = 0
    swings = 0
    for v in y:
        if v > hysteresis and state <= 0:
            swings += state != 0
            state = 1
        elif v < -hysteresis and state >= 0:
            swings += state != 0
            state = -1
    return swings


def log_decrement(residual: np.ndarray, frequency_hz: float, sample_rate_hz: float,
                  noise_rms: float) -> tuple[float, int]:
    """Logarithmic decrement δ of a decaying oscillation from its per-period peak amplitudes.

    δ = ln(x_k / x_{k+1}) for successive peaks; here the slope of ln(peak_k) against k by least
    squares, using only peaks above 4× the noise rms. Returns (δ, number of peaks used);
    δ is NaN with fewer than 3 peaks.
    """
    if not (frequency_hz > 0) or not math.isfinite(frequency_hz):
        return math.nan, 0
    period = sample_rate_hz / frequency_hz
    peaks = []
    k = 0
    while (k + 1) * period <= residual.size:
        seg = residual[int(round(k * period)):int(round((k + 1) * period))]
        if seg.size == 0:
            break
        # Half the peak-to-peak of one period: robust to a small residual offset.
        peaks.append(0.5 * float(np.ptp(seg)))
        k += 1
    arr = np.asarray(peaks)
    floor = 4.0 * noise_rms
    good = np.flatnonzero(arr > floor)
    if good.size == 0:
        return math.nan, 0
    # Use the leading run of peaks above the floor (the tail is noise).
    run_end = good[0]
    while run_end + 1 < arr.size and arr[run_end + 1] > floor:
        run_end += 1
    sel = np.arange(good[0], run_end + 1)
    if sel.size < 3:
        return math.nan, int(sel.size)
    slope = float(np.polyfit(sel, np.log(arr[sel]), 1)[0])
    return -slope, int(sel.size)


def damping_from_log_decrement(delta: float) -> float:
    """ζ = δ / sqrt(4π² + δ²) (viscous single-mode decay)."""
    if not math.isfinite(delta):
        return math.nan
    return delta / math.sqrt(4.0 * math.pi**2 + delta**2)


def finite_or_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
