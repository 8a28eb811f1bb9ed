"""Record durability: a recording process killed with SIGKILL at random moments leaves a file
that opens, holds every row up to the last flush it reported, and reads status "incomplete".

The child writes known values (each channel a function of the sample index) and reports every
flush on its stdout pipe ("F <rows flushed>") right after the flush returned; the parent kills
it after a seeded random delay and checks the file against the last report.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from app.recorder import read_run

RUNS = 24
SEED = 20261213
FLUSH_INTERVAL_S = 0.05

CHILD = r"""
import sys, time
from pathlib import Path
import numpy as np
from app.recorder import RunRecorder

path, block = Path(sys.argv[1]), int(sys.argv[2])
channels = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}
rec = RunRecorder(path, protocol_name="kill-test", channels=channels, sample_rate_hz=10000.0,
                  metadata={"protocol_kind": "staircase", "offset_mm": 0.0}, sim=True,
                  flush_interval_s=float(sys.argv[3]))
rec.open()
print("READY", flush=True)
first, reported = 0, 0
t0 = time.monotonic()
while True:
    idx = np.arange(first, first + block, dtype=np.float64)
    rec.append(first, {"command_v": idx, "amplifier_v": 2.0 * idx, "displacement_um": -idx},
               sim_contact=(np.arange(first, first + block) % 7) != 0)
    if first % (50 * block) == 0:
        rec.add_event("separation", first / 1e4, first / 1e4 + 0.001, 1.0, f"at {first}")
    first += block
    if rec.samples_flushed != reported:
        reported = rec.samples_flushed
        print(f"F {reported}", flush=True)
    print(f"A {first} {time.monotonic() - t0:.6f}", flush=True)
    time.sleep(0.002)  # pace the producer like a DAQ stream (keeps the files small)
"""


def _run_and_kill(tmp: Path, k: int, delay_s: float, block: int
                  ) -> tuple[Path, int, int, list[tuple[int, float]]]:
    script = tmp / "child.py"
    if not script.exists():
        script.write_text(CHILD)
    path = tmp / f"run{k:02d}.h5"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    child = subprocess.Popen([sys.executable, str(script), str(path), str(block),
                              str(FLUSH_INTERVAL_S)], stdout=subprocess.PIPE, text=True, env=env)
    assert child.stdout is not None
    assert child.stdout.readline().strip() == "READY"
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(child.stdout.readline, "")))
    reader.start()
    killed = threading.Event()
    timer = threading.Timer(delay_s, lambda: (child.send_signal(signal.SIGKILL), killed.set()))
    timer.start()
    try:
        child.wait(timeout=30)
    finally:
        timer.cancel()
        if child.poll() is None:
            child.kill()
            child.wait(timeout=10)
        reader.join(timeout=10)
    assert killed.is_set() and child.returncode == -signal.SIGKILL
    flushes = [int(line.split()[1]) for line in lines if line.startswith("F ")]
    last = flushes[-1] if flushes else 0
    appended = [(int(a), float(t)) for _, a, t in
                (line.split() for line in lines if line.startswith("A ") and len(line.split()) == 3)]
    return path, last, len(flushes), appended


def test_sigkill_at_random_moments_keeps_everything_up_to_the_last_flush(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    total_flushes = 0
    max_lost_s = 0.0
    for k in range(RUNS):
        delay_s = rng.uniform(0.0, 0.35)
        block = rng.choice([200, 500, 1000, 1700])
        path, last_flushed, n_flushes, appended = _run_and_kill(tmp_path, k, delay_s, block)
        total_flushes += n_flushes
        run = read_run(path)  # every file opens (SWMR read of a killed writer's file)
        assert run.status == "incomplete", (k, run.status)
        idx = run.data["sample_index"]
        n = idx.shape[0]
        assert n >= last_flushed, f"run {k}: {n} rows on disk < {last_flushed} reported flushed"
        assert n % block == 0  # whole blocks only: a flush writes complete blocks
        np.testing.assert_array_equal(idx, np.arange(n))
        np.testing.assert_array_equal(run.data["command_v"], np.arange(n, dtype=float))
        np.testing.assert_array_equal(run.data["amplifier_v"], 2.0 * np.arange(n))
        np.testing.assert_array_equal(run.data["displacement_um"], -np.arange(n, dtype=float))
        np.testing.assert_allclose(run.data["time_s"], np.arange(n) / 1e4)
        assert run.sim is not None
        np.testing.assert_array_equal(run.sim["contact"], (np.arange(n) % 7) != 0)
        for e in run.events:
            assert e["kind"] == "separation" and e["detail"].startswith("at ")
        # An event added after the append at `first` is on disk once a later flush reported.
        must_have = {f"at {m}" for m in range(0, last_flushed, 50 * block) if m + block < last_flushed}
        assert must_have <= {e["detail"] for e in run.events}, k
        assert run.metadata["protocol_kind"] == "staircase"
        if appended and appended[-1][1] > 0:
            # At most one more block than the child last reported was appended; what is lost is
            # what was appended since the last flush: less than a second's worth of production.
            produced, elapsed_s = appended[-1]
            rows_per_s = produced / elapsed_s
            lost_s = (produced + block - n) / rows_per_s
            assert lost_s <= 1.0, f"run {k}: {lost_s:.3f} s of data lost"
            max_lost_s = max(max_lost_s, lost_s)
    if total_flushes == 0:
        pytest.fail("no child ever flushed: the kills all came too early to test anything")
    print(f"{RUNS} kills, {total_flushes} flushes reported, at most {max_lost_s:.3f} s lost")
