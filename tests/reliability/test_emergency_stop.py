"""Emergency stop from the command line (SIGINT) and the Python API; the DAQ twin's watchdog.

- ``stagelab run ... --sim`` interrupted with SIGINT: exit code 1, JSON status "aborted" with the
  reason, the record says "aborted", and the last command it recorded is 0 V (the ramp).
- ``RunEngine.emergency_stop()`` mid-run: aborted "emergency stop", the DAQ holds 0 V, the
  amplifier is disabled.
- Watchdog: a controlling client that stops heart-beating → the DAQ twin ramps its output to
  0 V. With an injected clock the trip threshold is exact (no trip at timeout − ε, a trip at
  timeout + ε); with the wall clock it happens within safe_state_max_s (default 0.5 s) + 1 s.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from faultlib import daq_status, rig_config, start_rig

from app.engine import RunEngine
from app.protocols import Square
from app.recorder import RecorderError, read_run
from app.rig_session import connect_devices
from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq, TwinLink
from drivers.interfaces import AcquisitionConfig
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig

REPO = Path(__file__).resolve().parents[2]
STAGELAB = [sys.executable, "-m", "app.cli.main"]
AO_LSB_V = 5.0 / 4095


def _figure(line: dict[str, Any]) -> None:
    print("\nFIGURE", json.dumps(line))
    out = os.environ.get("STAGELAB_FIGURES")
    if out:
        with open(out, "a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")


def _samples_in(path: Path) -> int:
    try:
        run = read_run(path)
    except RecorderError:
        return 0  # not yet created (or between its two phases)
    data = run.data.get("command_v")
    return 0 if data is None else int(data.shape[0])


# ------------------------------------------------------------------------------------------------
# The command line
# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_to_stagelab_run_aborts_and_records(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "runs"
    proc = subprocess.Popen(
        [*STAGELAB, "run", "square", "--sim", "--sim-preload-n", "10", "--out", str(out),
         "--json", "--set", "protocol.cycles=4000"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # wait until the run is live: its record exists and holds samples
        deadline = time.monotonic() + 90.0
        files: list[Path] = []
        while time.monotonic() < deadline and proc.poll() is None:
            files = sorted(out.glob("*.h5"))
            if files and _samples_in(files[0]) > 0:
                break
            time.sleep(0.1)  # polling a file another process writes; bounded by the deadline
        assert proc.poll() is None, f"stagelab run ended early: {proc.communicate()}"
        assert files, "no record appeared within 90 s"
        t0 = time.monotonic()
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60.0)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, (proc.returncode, stderr[-2000:])
    runs = json.loads(stdout)["runs"]
    assert runs[0]["status"] == "aborted", runs
    assert sig.name in runs[0]["abort_reason"], runs
    assert runs[0]["record_status"] == "aborted", runs
    record = read_run(runs[0]["file"])
    assert record.status == "aborted"
    assert sig.name in str(record.attrs.get("abort_reason", ""))
    assert "Traceback" not in stderr
    cmd = record.data["command_v"]
    assert cmd.size > 0 and abs(float(cmd[-1])) <= 1.0, f"last recorded command {cmd[-1]} V"
    _figure({"figure": f"estop_cli_{sig.name}", "signal_to_exit_s": stop_s,
             "last_command_v": float(cmd[-1])})


# ------------------------------------------------------------------------------------------------
# The Python API
# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_engine_emergency_stop_ramps_to_zero_and_disables_the_amplifier(tmp_path: Path) -> None:
    cfg = rig_config()
    rig = start_rig(cfg)
    try:
        session = connect_devices(cfg, sim_control=True)
        try:
            engine = RunEngine(session, tmp_path)
            midway = threading.Event()
            handle = engine.start(Square(name="estop", sample_rate_hz=10_000.0, high_v=60.0,
                                         frequency_hz=20.0, cycles=100, edge_s=0.002))
            handle.subscribe(lambda b: midway.set() if b.first_sample_index >= 3000 else None)
            assert midway.wait(20.0), "the run did not get going"
            t0 = time.monotonic()
            engine.emergency_stop()
            t_stop = time.monotonic() - t0
            result = handle.wait(timeout_s=20.0)
            assert not isinstance(result, list)
            assert result.status == "aborted" and "emergency stop" in result.abort_reason, result
            assert result.file is not None
            record = read_run(result.file)
            assert record.status == "aborted"
            st = daq_status(cfg)
            assert not st["running"]
            assert max(abs(float(v)) for v in st["ao_v"].values()) <= AO_LSB_V, st["ao_v"]
            assert session.amplifier.state().enabled is False
            _figure({"figure": "estop_api", "emergency_stop_call_s": t_stop})
        finally:
            session.close()
    finally:
        rig.stop()


# ------------------------------------------------------------------------------------------------
# The watchdog
# ------------------------------------------------------------------------------------------------


class FakeClock:
    """A monotonic clock the test sets by hand; it counts the server's reads of it."""

    def __init__(self) -> None:
        self.t = 1000.0
        self.reads = 0
        self._cond = threading.Condition()

    def __call__(self) -> float:
        with self._cond:
            self.reads += 1
            self._cond.notify_all()
            return self.t

    def set(self, t: float) -> None:
        with self._cond:
            self.t = t

    def wait_reads(self, n: int, timeout_s: float = 5.0) -> None:
        """Block until the server has read the clock n more times (no requests in flight: each
        read is one loop turn's `now`, and its lease check follows it)."""
        with self._cond:
            target = self.reads + n
            assert self._cond.wait_for(lambda: self.reads >= target, timeout_s), "server stuck"


def _watch(r: ThreadedRig) -> dict[str, Any]:
    """DAQ status as a watcher; two requests, so the loop turn after the first has run."""
    assert r.endpoints is not None
    link = TwinLink("watcher", f"tcp://127.0.0.1:{r.endpoints.daq_port}", timeout_s=5.0)
    link.open(want_control=False)
    try:
        link.request(wire.DaqStatus(id=0))
        return link.request(wire.DaqStatus(id=0))
    finally:
        link.close(release=False)


def _playing_client(r: ThreadedRig, cfg: RigConfig) -> TwinDaq:
    assert r.endpoints is not None
    daq = TwinDaq(r.endpoints, cfg, timeout_s=5.0)
    daq.connect()
    daq.configure(AcquisitionConfig(10_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 500))
    # hold 2.5 V (50 V at the PZT) for 100 s: only the watchdog will end it
    daq.load_waveform(np.concatenate([np.linspace(0.0, 2.5, 1000), np.full(1_000_000, 2.5)]))
    daq.start()
    for _ in range(4):
        assert daq.read_block(timeout_s=5.0) is not None
    return daq


def test_watchdog_threshold_is_exact_with_an_injected_clock() -> None:
    cfg = RigConfig.model_validate({"sim": {"plant": "linear", "pace": "fast"}})
    clock = FakeClock()
    r = ThreadedRig(cfg, "fast", plant_factory=linear_factory, clock=clock)
    try:
        # a controlling client without a heartbeat thread: every message it sent was answered,
        # so nothing of it can reach the rig late; then it "crashes" (stops, no release)
        assert r.endpoints is not None
        link = TwinLink("crashy", f"tcp://127.0.0.1:{r.endpoints.daq_port}", timeout_s=5.0)
        link.open(want_control=True)
        assert link.controller
        link.request(wire.DaqConfigure(id=0, sample_rate_hz=10_000.0, ao_channels=("ao0",),
                                       ai_channels=("ai_sensor",), block_samples=500))
        link.request(wire.DaqLoadWaveform(id=0), [np.full((100_000, 1), 2.5)])
        link.request(wire.DaqStart(id=0))
        link.close(release=False)
        assert _watch(r)["running"]
        lease = r.server.leases["daq"]
        assert lease.holder == link.session
        timeout_s = cfg.watchdog.timeout_s
        last_seen = lease.last_seen
        clock.set(last_seen + timeout_s - 0.01)
        clock.wait_reads(2)  # at least one whole loop turn (and its lease check) at this time
        assert r.rig.watchdog.trips == 0 and r.rig.playing
        assert lease.last_seen == last_seen  # nothing renewed it meanwhile
        clock.set(last_seen + timeout_s + 0.01)
        clock.wait_reads(2)
        st = _watch(r)
        assert not st["running"], st
        assert st["watchdog"]["trips"] == 1, st
        assert max(abs(float(v)) for v in st["ao_v"].values()) <= AO_LSB_V, st["ao_v"]
        wd = st["watchdog"]
        assert wd["safe_after_s"] <= cfg.watchdog.safe_state_max_s, wd
        assert wd["ramp_s"] == cfg.watchdog.ramp_s
    finally:
        r.stop()


def test_watchdog_with_the_wall_clock_is_within_half_a_second() -> None:
    cfg = RigConfig.model_validate({"sim": {"plant": "linear", "pace": "realtime"}})
    r = ThreadedRig(cfg, "realtime", plant_factory=linear_factory)
    try:
        daq = _playing_client(r, cfg)
        t0 = time.monotonic()
        daq.abandon()
        st = _watch(r)
        while st["running"] and time.monotonic() - t0 < cfg.watchdog.safe_state_max_s + 1.0:
            st = _watch(r)
        elapsed_s = time.monotonic() - t0
        assert not st["running"], "the watchdog did not stop the output"
        assert max(abs(float(v)) for v in st["ao_v"].values()) <= AO_LSB_V, st["ao_v"]
        wd = st["watchdog"]
        # the rig's own record: heartbeat loss detected after timeout_s (+ one loop turn), then
        # the ramp over ramp_s in sample-clock time
        assert wd["trips"] == 1
        assert wd["safe_after_s"] <= cfg.watchdog.safe_state_max_s + 0.05, wd
        assert elapsed_s <= cfg.watchdog.safe_state_max_s + 1.0
        _figure({"figure": "watchdog", "client_silent_to_stopped_s": elapsed_s,
                 "rig_detected_after_s": wd["detected_after_s"], "ramp_s": wd["ramp_s"],
                 "safe_after_s": wd["safe_after_s"],
                 "configured_bound_s": cfg.watchdog.safe_state_max_s})
    finally:
        r.stop()
