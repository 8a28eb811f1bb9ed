"""Sine and sweep analyses: the response at the drive frequency and the frequency response.

Frequency response H(f) = displacement / PZT voltage, µm/V:
- chirp: the H1 estimate H1 = P_xy / P_xx (cross and auto spectral densities by Welch's method,
  scipy.signal.csd / welch, Hann windows, 50 % overlap) with the magnitude-squared coherence
  γ² = |P_xy|² / (P_xx·P_yy), over the sweep's band;
- stepped sine: a lock-in (least-squares sine fit) of voltage and displacement at each step's
  frequency over its measured cycles; the fit's R² stands for the coherence.
- fnf_hz: the peak of |H| over points with coherence ≥ 0.8 (for a chirp, inside the band less
  5 % at each end, where the estimate is poor), refined by a parabola through the peak and its
  two neighbours; damping_ratio from the half-power bandwidth,
  ζ = (f₂ − f₁) / (2·f_n), with f₁, f₂ where |H| = |H|max/√2 (linear interpolation).
  A single-mode fit, H(f) = A / (f_n² − f² + 2jζ·f_n·f) + C (complex least squares around the
  peak), gives fit_fnf_hz and fit_damping_ratio beside them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import optimize, signal

from app.analysis.signals import IndexMap, displacement, lock_in, parabolic_peak, voltage_channel

#: The FNF is searched only where the coherence is at least this ...
MIN_COHERENCE = 0.8
#: ... and, for a chirp, away from the sweep's ends (this fraction of the band on each side),
#: where Welch segments see the drive only partly and the estimate is poor.
CHIRP_EDGE_FRACTION = 0.05


def analyze_sine(data: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """Amplitude, gain and phase of the response at the drive frequency (lock-in)."""
    disp = displacement(data)
    vname, volts = voltage_channel(data)
    rate = float(meta.get("sample_rate_hz") or 0.0)
    f_hz = float(meta.get("frequency_hz") or 0.0)
    if rate <= 0 or f_hz <= 0:
        raise ValueError("sine analysis needs meta['sample_rate_hz'] and meta['frequency_hz'] > 0")
    rows = IndexMap(data)
    starts = [int(s) for s in meta.get("cycle_starts", [])]
    if len(starts) >= 4:
        # Skip the first 20 % of the cycles (transient), keep whole cycles to the last recorded.
        k0 = len(starts) // 5
        a = rows(starts[k0])
        period = rate / f_hz
        n_whole = int((rows.n_rows - a) / period)
        b = a + int(round(n_whole * period))
    else:
        a, b = 0, rows.n_rows
    if b - a < 8:
        raise ValueError("sine analysis: not enough recorded samples")
    y_c, y_off, y_r2 = lock_in(disp[a:b], f_hz, rate, a)
    x_c, x_off, _ = lock_in(volts[a:b], f_hz, rate, a)
    h = y_c / x_c if abs(x_c) > 0 else complex(math.nan, math.nan)
    return {
        "kind": "sine",
        "voltage_channel": vname,
        "drive_hz": f_hz,
        "amplitude_um": abs(y_c),
        "voltage_amplitude_v": abs(x_c),
        "mean_um": y_off,
        "gain_um_per_v": abs(h),
        "phase_deg": math.degrees(math.atan2(h.imag, h.real)),
        "fit_r2": y_r2,
    }


def _frf_stepped(disp: np.ndarray, volts: np.ndarray, meta: dict[str, Any], rate: float,
                 rows: IndexMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    freqs, hs, coh = [], [], []
    for st in meta["steps"]:
        a, b = rows(int(st.get("measure_start", st["start"]))), rows(int(st["end"]))
        f = float(st["frequency_hz"])
        if b - a < max(8, int(2 * rate / f)):
            continue
        y_c, _, r2 = lock_in(disp[a:b], f, rate, a)
        x_c, _, _ = lock_in(volts[a:b], f, rate, a)
        if abs(x_c) == 0:
            continue
        freqs.append(f)
        hs.append(y_c / x_c)
        coh.append(r2)
    return np.asarray(freqs), np.asarray(hs, dtype=complex), np.asarray(coh)


def _frf_chirp(disp: np.ndarray, volts: np.ndarray, meta: dict[str, Any], rate: float,
               rows: IndexMap, resolution_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    starts = [int(s) for s in meta.get("sweep_starts", [0])]
    n_sweep = int(meta.get("sweep_samples") or rows.n_rows)
    pieces_x, pieces_y = [], []
    for s in starts:
        a, b = rows(s), rows(s + n_sweep)
        if b > a:
            pieces_x.append(volts[a:b])
            pieces_y.append(disp[a:b])
    if not pieces_x:
        raise ValueError("sweep analysis: no recorded sweep")
    x = np.concatenate(pieces_x)
    y = np.concatenate(pieces_y)
    x = x - np.mean(x)
    y = y - np.mean(y)
    nperseg = 1 << int(round(math.log2(rate / resolution_hz)))
    while nperseg > x.size // 2 and nperseg > 256:
        nperseg //= 2
    f, pxy = signal.csd(x, y, fs=rate, nperseg=nperseg, window="hann")
    _, pxx = signal.welch(x, fs=rate, nperseg=nperseg, window="hann")
    _, pyy = signal.welch(y, fs=rate, nperseg=nperseg, window="hann")
    with np.errstate(divide="ignore", invalid="ignore"):
        h1 = pxy / pxx  # H1 = P_xy / P_xx: unbiased by noise on the output
        coh = np.abs(pxy) ** 2 / (pxx * pyy)
    f_lo = float(meta.get("f_start_hz", f[1]))
    f_hi = float(meta.get("f_stop_hz", f[-1]))
    band = (f >= f_lo) & (f <= f_hi) & np.isfinite(h1)
    return f[band], h1[band], np.nan_to_num(coh[band])


def _half_power(f: np.ndarray, mag: np.ndarray, i_pk: int, peak: float) -> tuple[float, float]:
    level = peak / math.sqrt(2.0)
    f1 = f2 = math.nan
    for j in range(i_pk, 0, -1):
        if mag[j - 1] < level <= mag[j]:
            f1 = float(np.interp(level, [mag[j - 1], mag[j]], [f[j - 1], f[j]]))
            break
    for j in range(i_pk, len(f) - 1):
        if mag[j + 1] < level <= mag[j]:
            f2 = float(np.interp(level, [mag[j + 1], mag[j]], [f[j + 1], f[j]]))
            break
    return f1, f2


def _modal_fit(f: np.ndarray, h: np.ndarray, fn0: float, zeta0: float) -> tuple[float, float]:
    """Fit H = A/(fn² − f² + 2jζ·fn·f) + C around the peak; return (fn, ζ) or NaNs."""
    sel = (f > 0.6 * fn0) & (f < 1.4 * fn0)
    if np.count_nonzero(sel) < 6:
        return math.nan, math.nan
    fs, hs = f[sel], h[sel]
    scale = float(np.max(np.abs(hs)))

    def model(p: np.ndarray) -> np.ndarray:
        fn, z, ar, ai, cr, ci = p
        return (ar + 1j * ai) * fn**2 / (fn**2 - fs**2 + 2j * z * fn * fs) + (cr + 1j * ci)

    def resid(p: np.ndarray) -> np.ndarray:
        r = (model(p) - hs) / scale
        return np.concatenate([r.real, r.imag])

    # Initial residue from the peak: at f = fn, H ≈ A/(2jζ).
    a0 = complex(np.interp(fn0, fs, hs.real), np.interp(fn0, fs, hs.imag)) * 2j * zeta0
    p0 = np.array([fn0, max(zeta0, 1e-3), a0.real, a0.imag, 0.0, 0.0])
    try:
        res = optimize.least_squares(resid, p0, bounds=([0.5 * fn0, 1e-4, -np.inf, -np.inf,
                                                         -np.inf, -np.inf],
                                                        [1.5 * fn0, 0.9, np.inf, np.inf,
                                                         np.inf, np.inf]))
    except ValueError:
        return math.nan, math.nan
    if not res.success:
        return math.nan, math.nan
    return float(res.x[0]), float(res.x[1])


def frf_summary(f: np.ndarray, h: np.ndarray, coh: np.ndarray,
                search_hz: tuple[float, float] | None = None) -> dict[str, Any]:
    """fnf_hz, damping_ratio and the modal fit from a frequency response.

    search_hz: the band in which the peak is looked for (default: all of f); only points with
    coherence ≥ MIN_COHERENCE count, unless fewer than 3 do.
    """
    mag = np.abs(h)
    lo, hi = search_hz if search_hz is not None else (float(f[0]), float(f[-1]))
    in_band = (f >= lo) & (f <= hi)
    good = in_band & (coh >= MIN_COHERENCE)
    if np.count_nonzero(good) < 3:
        good = in_band if np.count_nonzero(in_band) >= 3 else np.ones_like(mag, dtype=bool)
    idx = np.flatnonzero(good)
    i_pk = int(idx[np.argmax(mag[idx])])
    fn, peak = parabolic_peak(f, mag, i_pk)
    f1, f2 = _half_power(f, mag, i_pk, peak)
    zeta = (f2 - f1) / (2.0 * fn) if math.isfinite(f1) and math.isfinite(f2) else math.nan
    fit_fn, fit_zeta = _modal_fit(f, h, fn, zeta if math.isfinite(zeta) else 0.02)
    return {
        "fnf_hz": fn,
        "peak_gain_um_per_v": peak,
        "damping_ratio": zeta,
        "half_power_hz": [f1, f2],
        "fit_fnf_hz": fit_fn,
        "fit_damping_ratio": fit_zeta,
        "static_gain_um_per_v": float(mag[0]) if mag.size else math.nan,
    }


def analyze_sweep(data: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """Frequency response of a chirp or stepped-sine sweep, its FNF and damping ratio."""
    disp = displacement(data)
    vname, volts = voltage_channel(data)
    rate = float(meta.get("sample_rate_hz") or 0.0)
    if rate <= 0:
        raise ValueError("sweep analysis needs meta['sample_rate_hz'] > 0")
    rows = IndexMap(data)
    mode = str(meta.get("mode", "stepped" if meta.get("steps") else "chirp"))
    if mode == "stepped":
        if not meta.get("steps"):
            raise ValueError("stepped sweep analysis needs meta['steps']")
        f, h, coh = _frf_stepped(disp, volts, meta, rate, rows)
        method = "stepped-sine lock-in"
    else:
        f, h, coh = _frf_chirp(disp, volts, meta, rate, rows,
                               float(meta.get("resolution_hz", 1.0)))
        method = "H1 (Welch csd/psd)"
    if f.size < 3:
        raise ValueError("sweep analysis: fewer than 3 frequency points recorded")
    search: tuple[float, float] | None = None
    if mode != "stepped":
        margin = CHIRP_EDGE_FRACTION * (float(f[-1]) - float(f[0]))
        search = (float(f[0]) + margin, float(f[-1]) - margin)
    out: dict[str, Any] = {
        "kind": "sweep",
        "mode": mode,
        "method": method,
        "voltage_channel": vname,
        **frf_summary(f, h, coh, search),
        "search_hz": list(search) if search else [float(f[0]), float(f[-1])],
        "frf": {
            "frequency_hz": f.tolist(),
            "magnitude_um_per_v": np.abs(h).tolist(),
            "phase_deg": np.degrees(np.unwrap(np.angle(h))).tolist(),
            "coherence": coh.tolist(),
        },
    }
    return out
