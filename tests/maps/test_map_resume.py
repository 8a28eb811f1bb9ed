"""A `stagelab map` process SIGKILLed after some chunks resumes without recomputing them, and
ends with the values of an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from app.maps.engine import plan_map, run_map
from app.maps.spec import parse_map_spec
from app.maps.store import read_progress

MAP = """[map]
drive = "sine"
rel_tol = 0.05
chunk_points = 1
check_points = 1
[axes]
offset_mm = [0.0, 3.5]
drive_hz = [400.0, 500.0, 600.0]
amplitude_um = [2.0, 5.0]
"""


@pytest.mark.timeout(90)
def test_killed_map_resumes_without_recomputing(tmp_path: Path, repo_root: Path) -> None:
    toml = tmp_path / "m.toml"
    toml.write_text(MAP, encoding="utf-8")
    out = tmp_path / "m.zarr"
    cmd = [sys.executable, "-c", "from app.cli.main import main; raise SystemExit(main())",
           "map", str(toml), "--out", str(out), "--workers", "1", "--json"]
    proc = subprocess.Popen(cmd, cwd=repo_root, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            p = read_progress(out)
            if p is not None and p["done"] >= 3:
                break
            time.sleep(0.01)
        assert proc.poll() is None, f"the map ended (status {proc.returncode}) before the kill"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        try:  # the pool's worker, in the session this test started
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    before = read_progress(out)
    assert before is not None and not before["complete"] and 3 <= before["done"] < before["chunks"]
    finished = np.flatnonzero(before["done_mask"])  # the chunks done before the kill
    stamps = before["finished_unix_s"][finished]

    plan = plan_map(parse_map_spec(MAP), MAP)
    s = run_map(plan, out, kind="serial")
    assert s["chunks_done_before"] >= before["done"]
    after = read_progress(out)
    assert after is not None and after["complete"] and after["done"] == after["chunks"]
    # the chunks finished before the kill: computed once, their time stamps untouched
    assert finished.size >= 3 and (after["computed"][finished] == 1).all()
    np.testing.assert_array_equal(after["finished_unix_s"][finished], stamps)
    fresh = run_map(plan_map(parse_map_spec(MAP), MAP), tmp_path / "fresh.zarr", kind="serial")
    assert fresh["chunks_done_before"] == 0
    a, b = xr.open_zarr(out), xr.open_zarr(tmp_path / "fresh.zarr")
    np.testing.assert_array_equal(a.threshold_n.values, b.threshold_n.values)
    np.testing.assert_array_equal(a.check_threshold_n.values, b.check_threshold_n.values)
    np.testing.assert_array_equal(a.threshold_std_n.values, b.threshold_std_n.values)
