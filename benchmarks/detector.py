"""How much faster than real time the separation detector runs on one core.

    python benchmarks/detector.py [--rate-hz 500000] [--seconds 4] [--block-samples 5000] [--json]

A synthetic 500 kS/s stream (a 300 Hz, 80 V peak-to-peak drive through a lightly damped 214 Hz
second-order response, 0.02 µm rms noise, quantised like the rig's 12-bit AI channels) is fed
block by block (best of --passes full passes) to `make_detector` with a full context (so the held-contact reference runs when
configs/stage.toml loads). JIT compilation happens before the clock starts and is reported.

`realtime_factor` is the block duration over the median time to process a block (the detector's
typical cost; robust to other processes' time slices on a shared machine);
`realtime_factor_wall_best_pass` is the stream duration over the best full pass's wall clock, and
the 1-minute load average is printed with them.

Printed in the same run, for comparison:
- `baseline_copy_realtime_factor`: the raw per-block cost of only copying the three input arrays
  (the floor any detector pays to look at the data);
- `baseline_python_realtime_factor`: the same detector kernel interpreted by Python (numba's
  `.py_func`, per-sample loop, reference off), timed on a short stretch and scaled — what the
  compiled kernel buys.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.detection import DetectorConfig, DetectorContext, make_detector
from app.detection import kernel as K


def synthetic_stream(rate_hz: float, seconds: float, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Command (AO V), amplifier monitor (V) and displacement (µm) arrays, rig-quantised."""
    from scipy.signal import bilinear, lfilter

    n = int(rate_hz * seconds)
    t = np.arange(n) / rate_hz
    amp_v = 50.0 - 40.0 * np.minimum(1.0, t * 300.0 / 3.0) * np.cos(2 * np.pi * 300.0 * t)
    # y'' + 2ζω y' + ω² y = ω²·g·V   (ζ = 0.02, f = 214 Hz, g = 2.1 µm/V), discretised bilinearly
    w = 2 * np.pi * 214.0
    b, a = bilinear([w * w * 2.1], [1.0, 2 * 0.02 * w, w * w], fs=rate_hz)
    y = lfilter(b, a, amp_v) + np.random.default_rng(seed).normal(0.0, 0.02, n)
    lsb_um = 25.0 * 20.0 / 4095  # sensor 25 µm/V into a ±10 V 12-bit AI
    lsb_v = 30.0 * 5.0 / 4095  # monitor 1/30 into a 0–5 V 12-bit AI
    return (np.round(amp_v / 20.0 / (5.0 / 4095)) * (5.0 / 4095),
            np.round(amp_v / lsb_v) * lsb_v, np.round(y / lsb_um) * lsb_um)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate-hz", type=float, default=500_000.0)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--block-samples", type=int, default=5000)
    ap.add_argument("--passes", type=int, default=3, help="full passes; the best is reported")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not (1_000.0 <= args.rate_hz <= 2_000_000.0) or not (0.05 <= args.seconds <= 600.0):
        print("--rate-hz must be in [1e3, 2e6] and --seconds in [0.05, 600]", file=sys.stderr)
        return 2
    fs, nb = args.rate_hz, args.block_samples
    cmd, amp, y = synthetic_stream(fs, args.seconds)
    ctx = DetectorContext(offset_mm=0.0, preload_estimate_n=10.0, preload_uncertainty_n=2.5,
                          protocol_kind="sine", drive_hz=300.0, amplitude_v=40.0, bias_v=50.0,
                          amplifier_gain_v_per_v=20.0, sensor_range_um=(-50.0, 250.0))

    # JIT compile (cached on disk after the first run) outside the timing.
    t0 = time.perf_counter()
    warm = make_detector(fs, ctx)
    warm.feed(0, cmd[:nb], y[:nb], amp[:nb])
    compile_s = time.perf_counter() - t0

    # Best of `passes` full passes (the machine is shared: the best pass is the detector's own
    # cost, the others include other processes' time). Each pass is a fresh detector.
    per_block: list[float] = []
    elapsed = float("inf")
    events = 0
    for _ in range(args.passes):
        det = make_detector(fs, ctx)
        times = []
        n_ev = 0
        t_start = time.perf_counter()
        for i in range(0, y.shape[0], nb):
            tb = time.perf_counter()
            n_ev += len(det.feed(i, cmd[i:i + nb], y[i:i + nb], amp[i:i + nb]))
            times.append(time.perf_counter() - tb)
        run_s = time.perf_counter() - t_start
        n_ev += len(det.finish())
        if run_s < elapsed:
            elapsed, per_block, events = run_s, times, n_ev

    # Baseline 1: only copying each block's three arrays (best of the same number of passes).
    copy_s = float("inf")
    for _ in range(args.passes):
        t_copy = time.perf_counter()
        for i in range(0, y.shape[0], nb):
            _ = (cmd[i:i + nb].copy(), y[i:i + nb].copy(), amp[i:i + nb].copy())
        copy_s = min(copy_s, time.perf_counter() - t_copy)

    # Baseline 2: the same kernel interpreted (numba's py_func), on a short stretch.
    short = min(y.shape[0], int(0.02 * fs))
    interp = make_detector(fs, ctx, DetectorConfig(use_reference=False))
    interp.feed(0, cmd[:1], y[:1], amp[:1])  # prime its state with one sample
    st, cfg = interp._st, interp._cfg
    d = interp.decimation
    na = int(cfg[K.C_NA])
    npar = na + int(cfg[K.C_NB]) + int(cfg[K.C_NPLAY])
    phi, pphi = np.zeros(npar), np.zeros(npar)
    out = np.zeros((short // d + 2, K.N_OUT))
    trace = np.zeros((0, 11))
    empty = np.zeros(0)
    ref_q = np.zeros(K.N_REF_STATE)
    t_py = time.perf_counter()
    n_out = 0
    for k in range(1, short // d):
        sl = slice(k * d, (k + 1) * d)
        n_out = K._step.py_func(float(y[sl].mean()), float(amp[sl].mean()), False, st, cfg,
                                interp._yh, interp._vh, interp._sh, interp.radii_v, interp._play,
                                interp._theta, interp._p, phi, pphi, out, n_out, trace, 0,
                                empty, ref_q, empty, empty, empty, 0.0)
    py_s = (time.perf_counter() - t_py) * (y.shape[0] / short)

    stream_s = y.shape[0] / fs
    result = {
        # typical cost: block duration / median block time (robust to other processes' time
        # slices on a shared machine); the best full pass by wall clock is printed beside it
        "realtime_factor": round(nb / fs / float(np.percentile(per_block, 50)), 1),
        "realtime_factor_wall_best_pass": round(stream_s / elapsed, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "passes": args.passes,
        "sample_rate_hz": fs,
        "seconds_of_stream": stream_s,
        "block_samples": nb,
        "elapsed_s": round(elapsed, 4),
        "per_block_us_p50": round(float(np.percentile(per_block, 50)) * 1e6, 1),
        "per_block_us_p99": round(float(np.percentile(per_block, 99)) * 1e6, 1),
        "compile_and_first_block_s": round(compile_s, 3),
        "decimated_rate_hz": det.decimated_rate_hz,
        "reference_used": not any("reference off" in n for n in det.notes),
        "notes": det.notes,
        "events_on_clean_stream": events,
        "baseline_copy_realtime_factor": round(stream_s / max(copy_s, 1e-9), 1),
        "baseline_python_realtime_factor": round(stream_s / py_s, 3),
        "baseline_python_note": "same kernel interpreted (numba .py_func), reference off, "
                                f"timed on {short} samples and scaled",
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
