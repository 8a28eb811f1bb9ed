"""`stagelab sim`, `stagelab devices` and `stagelab keys` as a user runs them."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from tests_support import port_base as _port_base

STAGELAB = [sys.executable, "-m", "app.cli.main"]


def test_sim_prints_endpoints_devices_answer_and_sigint_stops_it(repo_root: Path) -> None:
    base = _port_base()
    sim = subprocess.Popen([*STAGELAB, "sim", "--pace", "fast", "--port-base", str(base), "--json"],
                           cwd=repo_root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout is not None
        first = json.loads(sim.stdout.readline())
        assert first["pace"] == "fast"
        assert first["endpoints"]["daq"] == f"tcp://127.0.0.1:{base}"
        assert first["endpoints"]["torque"] == f"socket://127.0.0.1:{base + 6}"
        out = subprocess.run([*STAGELAB, "devices", "--port-base", str(base), "--json"],
                             cwd=repo_root, capture_output=True, text=True, timeout=60)
        devices = json.loads(out.stdout)["devices"]
        assert {d["name"] for d in devices} == {"daq", "amplifier", "sensor", "torque", "sim_control"}
        assert all(d["ok"] for d in devices), devices
        assert set(devices[0]) == {"name", "kind", "backend", "address", "ok", "detail"}
        assert out.returncode == 0
    finally:
        sim.send_signal(signal.SIGINT)
        rc = sim.wait(timeout=10)
    assert rc == 0


def test_devices_reports_unreachable_devices_without_a_traceback(repo_root: Path) -> None:
    out = subprocess.run([*STAGELAB, "devices", "--port-base", str(_port_base()), "--json"],
                         cwd=repo_root, capture_output=True, text=True, timeout=60)
    devices = json.loads(out.stdout)["devices"]
    assert out.returncode == 1 and not any(d["ok"] for d in devices)
    assert "Traceback" not in out.stderr


def test_bad_rig_value_is_a_one_line_error(repo_root: Path) -> None:
    out = subprocess.run([*STAGELAB, "sim", "--set", "sim.offset_mm=9"], cwd=repo_root,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "sim.offset_mm: Value of 9 is not in range [0, 7]" in out.stderr
    assert "Traceback" not in out.stderr


def test_keys_makes_a_pair_and_refuses_to_overwrite(tmp_path: Path, repo_root: Path) -> None:
    out = subprocess.run([*STAGELAB, "keys", "--out", str(tmp_path), "--name", "bench", "--json"],
                         cwd=repo_root, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    keys = json.loads(out.stdout)["keys"]
    assert Path(keys[0]["secret"]).exists() and (Path(keys[0]["secret"]).stat().st_mode & 0o077) == 0
    again = subprocess.run([*STAGELAB, "keys", "--out", str(tmp_path), "--name", "bench"],
                           cwd=repo_root, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
