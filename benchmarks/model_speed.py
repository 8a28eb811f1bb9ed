"""Speed of the time-domain model (the whole chain) against its plain-Python reference.

    python benchmarks/model_speed.py [--json] [--seconds S] [--sample-rate-hz F]

Runs the numba kernel on S simulated seconds (default 10 s at 100 kHz) in the rig's typical
1000-sample blocks and in 65536-sample blocks, best of three, and the very same equations run by
the Python interpreter (`step_block.py_func`) on a short stretch,
in the same process. The JIT's first call (compile, or load from numba's on-disk cache) is timed
separately and excluded. Prints the measurements and the baseline; --json prints one JSON object. `realtime_factor` is
simulated time over wall time (1000-sample blocks); `realtime_factor_cpu_time` divides by the
process's CPU time instead, less sensitive to other load on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_device.model import kernel as K
from sim_device.model.params import load_model_params
from sim_device.model.timedomain import TimeDomainModel


def _drive(n: int, fs: float) -> np.ndarray:
    """AO volts: a 0/5 V square at 50 Hz (separation at 1 N) plus a small sine."""
    t = np.arange(n) / fs
    return np.where(np.sin(2 * np.pi * 50 * t) >= 0, 5.0, 0.0) + 0.2 * np.sin(2 * np.pi * 333 * t)


class ReferenceModel(TimeDomainModel):
    """The same model stepped by the plain-Python kernel (numba's .py_func): the baseline."""

    def _run(self, drive: np.ndarray, mode: float):  # type: ignore[no-untyped-def]
        with K.interpreted():
            return super()._run(drive, mode)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--sample-rate-hz", type=float, default=100_000.0)
    ap.add_argument("--baseline-samples", type=int, default=4000)
    args = ap.parse_args(argv)
    stage, chain = load_model_params()
    fs = args.sample_rate_hz
    n = int(args.seconds * fs)
    drive = _drive(n, fs)

    t0 = time.perf_counter()
    TimeDomainModel(stage, chain, fs, 0.0, 1.0).advance(drive[:16])
    first_call_s = time.perf_counter() - t0

    def timed(block: int) -> tuple[float, float]:
        """Best-of-three wall time and the CPU time of that run, s."""
        best, best_cpu = float("inf"), float("inf")
        for _ in range(3):
            m = TimeDomainModel(stage, chain, fs, 0.0, 1.0)
            t, c = time.perf_counter(), time.process_time()
            for i in range(0, n, block):
                m.advance(drive[i:i + block])
            wall = time.perf_counter() - t
            if wall < best:
                best, best_cpu = wall, time.process_time() - c
        return best, best_cpu

    wall_1000, cpu_1000 = timed(1000)
    wall_65536, _ = timed(65536)

    nb = args.baseline_samples
    ref = ReferenceModel(stage, chain, fs, 0.0, 1.0)
    t = time.perf_counter()
    ref_out = ref.advance(drive[:nb])
    wall_ref = time.perf_counter() - t
    jit_out = TimeDomainModel(stage, chain, fs, 0.0, 1.0).advance(drive[:nb])
    max_diff_um = float(np.max(np.abs(ref_out.displacement_um - jit_out.displacement_um)))

    sim_s = n / fs
    result = {
        "benchmark": "model_speed",
        "sample_rate_hz": fs,
        "simulated_s": sim_s,
        "realtime_factor": sim_s / wall_1000,
        "realtime_factor_block_65536": sim_s / wall_65536,
        "realtime_factor_cpu_time": sim_s / cpu_1000,
        "ns_per_sample": 1e9 * wall_1000 / n,
        "wall_s_block_1000": wall_1000,
        "wall_s_block_65536": wall_65536,
        "baseline_realtime_factor": (nb / fs) / wall_ref,
        "baseline_ns_per_sample": 1e9 * wall_ref / nb,
        "baseline_samples": nb,
        "speedup_vs_baseline": (wall_ref / nb) / (wall_1000 / n),
        "jit_first_call_s": first_call_s,
        "substeps_per_sample": int(TimeDomainModel(stage, chain, fs, 0.0, 1.0)._p[K.P_NSUB]),
        "reference_max_abs_diff_um": max_diff_um,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:>30}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
