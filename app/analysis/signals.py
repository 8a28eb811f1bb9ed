"""Signal helpers shared by the analyses: voltage channel, lock-in, peaks, decay, crossings.

The lock-in is an accumulator (`LockIn`: fed piece by piece, solved at the end) so the same code
serves the in-memory and the streaming analysis; `lock_in()` is it fed once.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

#: The PZT voltage channels, in order of preference.
VOLTAGE_CHANNELS = ("amplifier_v", "command_v")


def choose_voltage_channel(stats: Mapping[str, tuple[int, float]]) -> str:
    """The PZT voltage to analyse against, from each present channel's (size, peak-to-peak):
    the amplifier monitor if it moves, else the command, else whichever is there."""
    for name in VOLTAGE_CHANNELS:
        if name in stats:
            size, ptp = stats[name]
            if size and ptp > 0.0:
                return name
    for name in VOLTAGE_CHANNELS:
        if name in stats:
            return name
    raise ValueError("data has neither amplifier_v nor command_v")


def voltage_channel(data: Mapping[str, np.ndarray]) -> tuple[str, np.ndarray]:
    """The PZT voltage to analyse against: the amplifier monitor if it moves, else the command."""
    stats = {}
    for name in VOLTAGE_CHANNELS:
        if name in data:
            v = np.asarray(data[name], dtype=np.float64)
            stats[name] = (int(v.size), float(np.ptp(v)) if v.size else 0.0)
    name = choose_voltage_channel(stats)
    return name, np.asarray(data[name], dtype=np.float64)


def displacement(data: Mapping[str, np.ndarray]) -> np.ndarray:
    if "displacement_um" not in data:
        raise ValueError(f"data has no displacement_um (channels: {sorted(data)})")
    return np.asarray(data["displacement_um"], dtype=np.float64)


class CompensatedSum:
    """A vector of running sums with Neumaier compensation: adding many block sums (one per
    streamed block) loses no more than one rounding, however long the run."""

    def __init__(self, size: int) -> None:
        self.s = np.zeros(size)
        self.c = np.zeros(size)

    def add(self, x: np.ndarray) -> None:
        t = self.s + x
        big = np.abs(self.s) >= np.abs(x)
        self.c += np.where(big, (self.s - t) + x, (x - t) + self.s)
        self.s = t

    def value(self) -> np.ndarray:
        return self.s + self.c

    def copy(self) -> CompensatedSum:
        out = CompensatedSum(0)
        out.s, out.c = self.s.copy(), self.c.copy()
        return out


class LockIn:
    """Least-squares fit y ≈ c + Re(Y·e^{jωt}), accumulated piece by piece (normal equations).

    feed(y, start_index): samples y at sample indices start_index, start_index+1, ... (t =
    index / rate). solve() -> (Y, offset, R²): Y the complex amplitude (|Y| the amplitude, arg Y
    the phase of a cosine), R² (0–1) the fraction of the variance explained. y is taken about its
    first value, so the sums keep their precision over a long run.
    """

    # sums: Σcc, Σcs, Σc, Σss, Σs, n, Σyc, Σys, Σy, Σy² (y about y0)
    def __init__(self, frequency_hz: float, sample_rate_hz: float) -> None:
        self.w = 2.0 * math.pi * float(frequency_hz)
        self.rate = float(sample_rate_hz)
        self.y0: float | None = None
        self.sums = CompensatedSum(10)
        self.n = 0

    def feed(self, y: np.ndarray, start_index: int) -> None:
        y = np.asarray(y, dtype=np.float64)
        if y.size == 0:
            return
        if self.y0 is None:
            self.y0 = float(y[0])
        t = (np.arange(y.size) + int(start_index)) / self.rate
        c, s = np.cos(self.w * t), np.sin(self.w * t)
        yy = y - self.y0
        self.sums.add(np.array([c @ c, c @ s, c.sum(), s @ s, s.sum(), float(y.size),
                                yy @ c, yy @ s, yy.sum(), yy @ yy]))
        self.n += int(y.size)

    def copy(self) -> LockIn:
        out = LockIn.__new__(LockIn)
        out.w, out.rate, out.y0, out.n = self.w, self.rate, self.y0, self.n
        out.sums = self.sums.copy()
        return out

    def solve(self) -> tuple[complex, float, float]:
        if self.n == 0:
            raise ValueError("lock-in: no samples")
        cc, cs, c1, ss, s1, n, yc, ys, y1, yy = (float(v) for v in self.sums.value())
        g = np.array([[cc, cs, c1], [cs, ss, s1], [c1, s1, n]])
        r = np.array([yc, ys, y1])
        coef, *_ = np.linalg.lstsq(g, r, rcond=None)
        a, b, c = (float(x) for x in coef)
        # residual r = y - fit: Σr² = Σy² − 2·coefᵀ(Bᵀy) + coefᵀ(BᵀB)coef
        gc = g @ coef
        rss = yy - 2.0 * float(coef @ r) + float(coef @ gc)
        mean_res = (y1 - float(gc[2])) / n
        var_res = max(0.0, rss / n - mean_res**2)
        var = yy / n - (y1 / n) ** 2
        r2 = 1.0 - var_res / var if var > 0 else 0.0
        # a·cos + b·sin = Re((a − j·b)·e^{jωt})
        return complex(a, -b), c + float(self.y0 or 0.0), max(0.0, min(1.0, r2))


def lock_in(y: np.ndarray, frequency_hz: float, sample_rate_hz: float,
            start_index: int = 0) -> tuple[complex, float, float]:
    """Least-squares fit y ≈ c + Re(Y·e^{jωt}); return (Y, offset, fraction of variance explained).

    Y is the complex amplitude (|Y| the amplitude, arg Y the phase of a cosine) at the drive
    frequency; the third value (R², 0–1) serves as the coherence of a stepped-sine point.
    """
    acc = LockIn(frequency_hz, sample_rate_hz)
    acc.feed(y, start_index)
    return acc.solve()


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
    y = np.asarray(y, dtype=np.float64)
    if not hysteresis >= 0:
        if math.isnan(hysteresis):
            return 0
        state = swings = 0  # a negative band: both tests can hold, keep the state machine
        for v in y:
            if v > hysteresis and state <= 0:
                swings += state != 0
                state = 1
            elif v < -hysteresis and state >= 0:
                swings += state != 0
                state = -1
        return swings
    up = y > hysteresis
    labels = up[up | (y < -hysteresis)]  # True above +h, False below −h
    return int(np.count_nonzero(labels[1:] != labels[:-1]))


def schmitt_threshold(y: np.ndarray, swings: int) -> float:
    """The hysteresis h* ≥ 0 such that, for every h ≥ 0, schmitt_swings(y, h) ≥ swings exactly
    when h < h* (0 if no h ≥ 0 gives that many): the swing count only falls as h grows, and
    changes only at the values |y|. Lets a caller decide later, once h is known."""
    y = np.asarray(y, dtype=np.float64)
    cand = np.unique(np.concatenate([[0.0], np.abs(y[~np.isnan(y)])]))
    lo, hi = 0, cand.size - 1  # swings(cand[hi]) < swings: nothing exceeds max |y|
    if schmitt_swings(y, float(cand[0])) < swings:
        return 0.0
    while hi - lo > 1:  # invariant: swings(cand[lo]) ≥ swings > swings(cand[hi])
        mid = (lo + hi) // 2
        if schmitt_swings(y, float(cand[mid])) >= swings:
            lo = mid
        else:
            hi = mid
    return float(cand[hi])


def period_peaks(residual: np.ndarray, frequency_hz: float, sample_rate_hz: float) -> np.ndarray:
    """Half the peak-to-peak of each whole period of a decaying oscillation (robust to a small
    residual offset): what log_decrement fits."""
    if not (frequency_hz > 0) or not math.isfinite(frequency_hz):
        return np.zeros(0)
    period = sample_rate_hz / frequency_hz
    peaks = []
    k = 0
    while (k + 1) * period <= residual.size:
        seg = residual[int(round(k * period)):int(round((k + 1) * period))]
        if seg.size == 0:
            break
        peaks.append(0.5 * float(np.ptp(seg)))
        k += 1
    return np.asarray(peaks, dtype=np.float64)


def decrement_from_peaks(peaks: np.ndarray, noise_rms: float) -> tuple[float, int]:
    """log_decrement's fit on per-period peaks (see there)."""
    arr = np.asarray(peaks, dtype=np.float64)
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


def log_decrement(residual: np.ndarray, frequency_hz: float, sample_rate_hz: float,
                  noise_rms: float) -> tuple[float, int]:
    """Logarithmic decrement δ of a decaying oscillation from its per-period peak amplitudes.

    δ = ln(x_k / x_{k+1}) for successive peaks; here the slope of ln(peak_k) against k by least
    squares, using only peaks above 4× the noise rms. Returns (δ, number of peaks used);
    δ is NaN with fewer than 3 peaks.
    """
    if not (frequency_hz > 0) or not math.isfinite(frequency_hz):
        return math.nan, 0
    return decrement_from_peaks(period_peaks(residual, frequency_hz, sample_rate_hz), noise_rms)


def damping_from_log_decrement(delta: float) -> float:
    """ζ = δ / sqrt(4π² + δ²) (viscous single-mode decay)."""
    if not math.isfinite(delta):
        return math.nan
    return delta / math.sqrt(4.0 * math.pi**2 + delta**2)


def finite_or_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
