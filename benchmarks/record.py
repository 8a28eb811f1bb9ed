"""Sustained HDF5 recording rate: RunRecorder (SWMR, flushed) against plain h5py block writes.

    python benchmarks/record.py [--json] [--seconds-of-data S] [--rig-rate-hz F]

Both write the same rows (sample_index, time_s and the three channels command_v, amplifier_v,
displacement_um as float64) in the same run on the same disk. The recorder gets them the way the
engine gives them, one DAQ block at a time (configs/rig.toml [sim] block_samples), and
writes/flushes every flush_interval_s; the baseline appends 262144-row blocks to chunked,
resizable datasets without SWMR and flushes once, at close. Rates are rows (samples per channel)
per second. The rig's data rate is its configured sample clock (configs/rig.toml [sim]
sample_rate_hz) in the same unit.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.recorder import CHUNK_ROWS, MAX_BUFFER_ROWS, RunRecorder  # noqa: E402

CHANNELS = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}


def _rig_defaults() -> tuple[float, int]:
    cfg = tomllib.loads((ROOT / "configs" / "rig.toml").read_text())
    sim = cfg.get("sim", {})
    return float(sim.get("sample_rate_hz", 100_000.0)), int(sim.get("block_samples", 2000))


def bench_recorder(path: Path, n_rows: int, block: int, rate_hz: float,
                   flush_interval_s: float) -> tuple[float, int]:
    base = np.arange(block, dtype=np.float64)
    t0 = time.perf_counter()
    with RunRecorder(path, protocol_name="bench", channels=CHANNELS, sample_rate_hz=rate_hz,
                     metadata={"protocol_kind": "staircase"}, sim=False,
                     flush_interval_s=flush_interval_s) as rec:
        for first in range(0, n_rows, block):
            x = base + first
            rec.append(first, {"command_v": x, "amplifier_v": x, "displacement_um": x})
        flushes = rec.flush_count
        rec.finish("complete")
    return time.perf_counter() - t0, flushes


def bench_plain(path: Path, n_rows: int, rate_hz: float) -> float:
    block = MAX_BUFFER_ROWS
    base = np.arange(block, dtype=np.float64)
    t0 = time.perf_counter()
    with h5py.File(path, "w") as f:
        names = ["sample_index", "time_s", *CHANNELS]
        ds = {n: f.create_dataset(n, shape=(0,), maxshape=(None,), chunks=(CHUNK_ROWS,),
                                  dtype=np.int64 if n == "sample_index" else np.float64)
              for n in names}
        for first in range(0, n_rows, block):
            m = min(block, n_rows - first)
            x = base[:m] + first
            for n, d in ds.items():
                d.resize((first + m,))
                d[first:] = x.astype(np.int64) if n == "sample_index" else (
                    x / rate_hz if n == "time_s" else x)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    rig_rate_hz, rig_block = _rig_defaults()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds-of-data", type=float, default=60.0,
                    help="run length to record, in seconds of rig data (default 60)")
    ap.add_argument("--rig-rate-hz", type=float, default=rig_rate_hz)
    ap.add_argument("--block", type=int, default=rig_block, help="rows per append (DAQ block)")
    ap.add_argument("--flush-interval-s", type=float, default=0.5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    n_rows = int(args.seconds_of_data * args.rig_rate_hz)
    rec_times, plain_times, flushes = [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):  # interleaved, best of N: the same disk state for both
            p1, p2 = Path(tmp) / f"rec{k}.h5", Path(tmp) / f"plain{k}.h5"
            dt, flushes = bench_recorder(p1, n_rows, args.block, args.rig_rate_hz,
                                         args.flush_interval_s)
            rec_times.append(dt)
            plain_times.append(bench_plain(p2, n_rows, args.rig_rate_hz))
            p1.unlink()
            p2.unlink()
    record_rate = n_rows / min(rec_times)
    baseline_rate = n_rows / min(plain_times)
    result: dict[str, object] = {
        "benchmark": "record",
        "rows": n_rows,
        "columns": 2 + len(CHANNELS),
        "block_rows": args.block,
        "flush_interval_s": args.flush_interval_s,
        "flushes": flushes,
        "record_rate_sps": round(record_rate),
        "baseline_rate_sps": round(baseline_rate),
        "ratio_to_baseline": round(record_rate / baseline_rate, 3),
        "rig_rate_sps": args.rig_rate_hz,
        "ratio_to_rig": round(record_rate / args.rig_rate_hz, 1),
        "goal": {"ratio_to_baseline_min": 0.5, "ratio_to_rig_min": 100.0},
        "meets_goal": bool(record_rate >= 0.5 * baseline_rate
                           and record_rate >= 100.0 * args.rig_rate_hz),
        "record_s": [round(t, 4) for t in rec_times],
        "baseline_s": [round(t, 4) for t in plain_times],
        "unit": "rows/s (one row = one sample of every channel)",
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for key, value in result.items():
            print(f"{key:>20}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
