"""The streaming analysis' parts against their in-memory definitions, blocks cut anywhere, and
its memory: what it holds grows with the protocol's cycles and steps, not with the samples."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator

import numpy as np
import pytest
from scipy import signal
from test_analysis_stream import assert_same

from app.analysis import StreamingAnalysis, analyze
from app.analysis.accumulate import SecondDifferenceMAD, WelchAverager
from app.analysis.signals import lock_in, schmitt_swings, schmitt_threshold
from app.protocols import Sine, Square, Staircase, Sweep, Triangle

RATE_HZ = 10_000.0


def _blocks(v: np.ndarray, block: int, seed: int = 0) -> Iterator[dict[str, np.ndarray]]:
    """A stage ringing at 210 Hz (ζ = 0.05) behind the drive v, sensor noise and quantisation,
    made block by block (the test holds no more of the run than the analysis may)."""
    th = 2 * math.pi * 210.0 / RATE_HZ
    r = math.exp(-0.05 * th)
    a = [1.0, -2 * r * math.cos(th), r * r]
    zi = np.zeros(2)
    rng = np.random.default_rng(seed)
    for s in range(0, v.size, block):
        x = v[s:s + block]
        y, zi = signal.lfilter([sum(a)], a, 1.9 * x, zi=zi)
        d = np.round((y + rng.normal(0.0, 0.05, x.size)) / 0.122) * 0.122
        yield {"sample_index": np.arange(s, s + x.size), "command_v": x / 20.0,
               "amplifier_v": x.copy(), "displacement_um": d}


def _whole(v: np.ndarray) -> dict[str, np.ndarray]:
    parts = list(_blocks(v, 50_000))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# -- blocks cut anywhere ------------------------------------------------------------------------


@pytest.mark.parametrize("proto", [
    Staircase(v_max_v=40.0, step_v=10.0, dwell_s=0.02, step_ramp_s=0.002),
    Square(frequency_hz=20.0, cycles=3, edge_s=0.0005),
    Triangle(frequency_hz=25.0, cycles=3),
    Sine(frequency_hz=50.0, cycles=12),
    Sweep(mode="stepped", f_start_hz=100.0, f_stop_hz=300.0, n_frequencies=5, cycles_per_step=6,
          settle_cycles=2),
    Sweep(mode="chirp", f_start_hz=50.0, f_stop_hz=900.0, sweep_s=0.3, repeats=2),
], ids=["staircase", "square", "triangle", "sine", "stepped", "chirp"])
def test_any_block_sizes_give_the_in_memory_results(proto) -> None:
    comp = proto.compile(RATE_HZ)
    data = _whole(comp.pzt_v)
    meta = dict(comp.metadata)
    expected = analyze(proto.kind, data, meta)
    period = int(meta.get("period_samples") or 500)
    n = data["sample_index"].size
    rng = np.random.default_rng(1)
    random_cuts = np.cumsum(rng.integers(1, 3 * period, size=n))
    for cuts in ([*range(0, n, 1)] if n < 6000 else [*range(0, n, 7)],
                 [*range(0, n, period - 1)], [*range(0, n, period + 1)],
                 [0, *random_cuts[random_cuts < n].tolist()]):
        sa = StreamingAnalysis(proto.kind, meta)
        bounds = [*cuts, n]
        for a, b in zip(bounds, bounds[1:], strict=False):
            sa.feed({k: v[a:b] for k, v in data.items()})
        assert_same(sa.result(), expected)


# -- the parts ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [180, 300, 700, 5000, 40_000])
def test_welch_averages_equal_scipy_on_the_concatenation(n: int) -> None:
    rng = np.random.default_rng(n)
    x = np.cumsum(rng.normal(size=n)) + 5.0
    y = signal.lfilter([0.2], [1.0, -0.8], x) + rng.normal(0.0, 0.1, n)
    w = WelchAverager(RATE_HZ, ["amplifier_v"], nperseg0=4096)
    cuts = np.unique(np.r_[0, rng.integers(0, n, size=n // 97 + 3), n])
    for a, b in zip(cuts, cuts[1:], strict=False):
        w.feed({"amplifier_v": x[a:b]}, y[a:b])
    nperseg = 4096  # the in-memory rule
    while nperseg > n // 2 and nperseg > 256:
        nperseg //= 2
    assert w.choose_nperseg(w.size) == nperseg
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy: nperseg above the length (n = 180)
        xm, ym = x - np.mean(x), y - np.mean(y)
        f0, pxy0 = signal.csd(xm, ym, fs=RATE_HZ, nperseg=nperseg, window="hann")
        _, pxx0 = signal.welch(xm, fs=RATE_HZ, nperseg=nperseg, window="hann")
        _, pyy0 = signal.welch(ym, fs=RATE_HZ, nperseg=nperseg, window="hann")
        f, pxy, pxx, pyy = w.spectra()  # (scipy itself on so short a stream: it warns too)
    np.testing.assert_array_equal(f, f0)
    for got, ref in ((pxy["amplifier_v"], pxy0), (pxx["amplifier_v"], pxx0), (pyy, pyy0)):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(ref))))


def _mad_in_memory(d: np.ndarray) -> float:
    d2 = np.diff(d, 2)
    return float(np.median(np.abs(d2 - np.median(d2))))


@pytest.mark.parametrize("quantised", [True, False])
def test_noise_mad_is_exact(quantised: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    for n in (4, 5, 1000, 20_001):
        d = np.cumsum(rng.normal(0.0, 0.3, n)) + 40.0
        if quantised:
            d = np.round(d / 0.122) * 0.122
        monkeypatch.setattr(SecondDifferenceMAD, "CAP_DISTINCT", 1 << 20 if quantised else 300)
        monkeypatch.setattr(SecondDifferenceMAD, "PENDING", 257)
        est = SecondDifferenceMAD()
        for a in range(0, n, 333):
            est.feed(d[a:a + 333])
        blocks = [d[a:a + 1000] for a in range(0, n, 1000)]
        got = est.median_abs_deviation(blocks.copy)  # the same rows again, in other blocks
        assert got == _mad_in_memory(d), n  # exactly
        assert est.overflow == (not quantised and n > 300)
    tiny, with_nan = SecondDifferenceMAD(), SecondDifferenceMAD()
    tiny.feed(np.arange(3.0))
    with_nan.feed(np.array([1.0, 2.0, np.nan, 4.0, 5.0]))
    assert tiny.median_abs_deviation() == 0.0 and math.isnan(with_nan.median_abs_deviation())


def test_schmitt_threshold_decides_as_the_swing_count() -> None:
    rng = np.random.default_rng(5)
    for _ in range(40):
        n = int(rng.integers(5, 200))
        y = np.round(rng.normal(0.0, 1.0, n) * np.exp(-np.arange(n) / 40.0), 2)
        h_star = schmitt_threshold(y, 3)
        for h in np.r_[0.0, np.abs(y), np.abs(y) + 1e-3, np.abs(y) - 1e-3, 10.0]:
            if h >= 0:
                assert (schmitt_swings(y, float(h)) >= 3) == (h < h_star), (h, h_star)


def test_lock_in_matches_least_squares() -> None:
    rng = np.random.default_rng(7)
    for start in (0, 12_345, 3_600 * 100_000):
        n, f, rate = 4000, 123.4, 50_000.0
        t = (np.arange(n) + start) / rate
        y = 80.0 + 3.0 * np.cos(2 * np.pi * f * t + 0.3) + rng.normal(0.0, 0.05, n)
        basis = np.column_stack([np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t),
                                 np.ones(n)])
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        r2 = 1.0 - float(np.var(y - basis @ coef)) / float(np.var(y))
        yc, off, fit_r2 = lock_in(y, f, rate, start)
        assert yc.real == pytest.approx(coef[0], rel=1e-9)
        assert yc.imag == pytest.approx(-coef[1], rel=1e-9)
        assert off == pytest.approx(coef[2], rel=1e-12) and fit_r2 == pytest.approx(r2, rel=1e-9)


# -- memory -------------------------------------------------------------------------------------


@pytest.mark.parametrize("proto,per_unit", [
    (Square(frequency_hz=20.0, cycles=2000, edge_s=0.0005), 400),
    (Triangle(frequency_hz=20.0, cycles=2000), 400),
    (Staircase(v_max_v=100.0, step_v=0.5, dwell_s=0.25), 400),
    (Sine(frequency_hz=20.0, cycles=2000), 0),
    (Sweep(mode="chirp", f_start_hz=50.0, f_stop_hz=900.0, sweep_s=100.0), 0),
    (Sweep(mode="stepped", f_start_hz=50.0, f_stop_hz=900.0, n_frequencies=250,
           cycles_per_step=100, settle_cycles=20), 400),
], ids=["square", "triangle", "staircase", "sine", "chirp", "stepped"])
def test_held_memory_grows_with_cycles_not_samples(proto, per_unit: int) -> None:
    """After N blocks and after 10 N: the arrays and objects held grow by at most a few hundred
    bytes per cycle / step / edge added (the per-cycle results), against ~30 MB of samples."""
    comp = proto.compile(RATE_HZ)
    meta = comp.metadata
    units = meta.get("cycle_starts") or meta.get("steps") or []
    period = comp.n_samples / max(1, len(units))
    block, n_blocks = 1000, 100
    sa = StreamingAnalysis(proto.kind, meta)
    held: dict[int, int] = {}
    fed = {}
    rows = 0
    for i, b in enumerate(_blocks(comp.pzt_v, block), start=1):
        sa.feed(b)
        rows += b["sample_index"].size
        assert sa.windows.open_count <= 3
        if i in (n_blocks, 10 * n_blocks):
            held[i], fed[i] = sa.held_bytes(), rows
        if i == 10 * n_blocks:
            break
    assert len(held) == 2, "the protocol is shorter than 10 N blocks"
    units_added = (fed[10 * n_blocks] - fed[n_blocks]) / period
    bytes_fed = (fed[10 * n_blocks] - fed[n_blocks]) * 4 * 8  # four float64/int64 columns
    growth = held[10 * n_blocks] - held[n_blocks]
    assert growth <= per_unit * units_added + 64 * 1024, (held, units_added)
    assert held[10 * n_blocks] < 0.05 * bytes_fed, held
