"""The emergency stop latches: nothing drives until an operator re-arms explicitly.

On the simulated rig in its own process: the API (RunEngine.emergency_stop / rearm), a second
session on the same rig (another process would be the same: the latch is also a file), and
`stagelab run`, which refuses a latched rig with one line and runs after `--rearm`. The
console's latch is tested with Pilot in tests/tui/test_estop_latch_console.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from faultlib import daq_status, rig_config, start_rig

from app.engine import RigLatched, RunEngine
from app.protocols import Square, Staircase
from app.rig_session import connect_devices

REPO = Path(__file__).resolve().parents[2]
STAGELAB = [sys.executable, "-m", "app.cli.main"]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


def _short() -> Staircase:
    return Staircase(name="after-estop", v_max_v=20.0, step_v=10.0, dwell_s=0.01,
                     step_ramp_s=0.002, sample_rate_hz=10_000.0)


def _rig_args(cfg) -> list[str]:
    ep = cfg.endpoints
    return [f"--set=endpoints.{k}={getattr(ep, k)}" for k in (
        "host", "daq_port", "daq_stream_port", "sensor_port", "sim_control_port", "truth_port",
        "amplifier_port", "torque_port")] + ["--set=backends.daq=twin"]


def test_estop_latches_across_engines_sessions_and_the_command_line(tmp_path: Path) -> None:
    cfg = rig_config(pace="fast", plant="linear")
    rig = start_rig(cfg)
    try:
        session = connect_devices(cfg, sim_control=True)
        try:
            engine = RunEngine(session, tmp_path)
            midway = threading.Event()
            handle = engine.start(Square(name="estop", sample_rate_hz=10_000.0, high_v=60.0,
                                         frequency_hz=20.0, cycles=200, edge_s=0.002),
                                  subscribers=[lambda b: midway.set()
                                               if b.first_sample_index >= 3000 else None])
            assert midway.wait(20.0)
            engine.emergency_stop()
            assert handle.wait(20.0).status == "aborted"  # type: ignore[union-attr]
            assert session.amplifier.state().enabled is False
            # latched: this engine, a new engine on the session, a new session on the rig
            for eng in (engine, RunEngine(session, tmp_path)):
                with pytest.raises(RigLatched, match="re-arm"):
                    eng.start(_short())
            assert session.amplifier.state().enabled is False  # nothing enabled it
        finally:
            session.close()
        # a new session (as another process would open): the latch file holds it too
        session = connect_devices(cfg, sim_control=True)
        try:
            with pytest.raises(RigLatched):
                RunEngine(session, tmp_path).start(_short())
        finally:
            session.close()
        # `stagelab run` on the latched rig: refused with one line that says how to re-arm
        base = [*STAGELAB, "run", "staircase", "--out", str(tmp_path / "cli"),
                "--set", "protocol.dwell_s=0.01", *_rig_args(cfg)]
        env = dict(os.environ)
        refused = subprocess.run(base, cwd=REPO, capture_output=True, text=True, timeout=120,
                                 env=env)
        assert refused.returncode == 1, refused.stderr[-2000:]
        lines = [ln for ln in refused.stderr.splitlines() if ln.startswith("stagelab: error")]
        assert len(lines) == 1 and "--rearm" in lines[0] and "Traceback" not in refused.stderr
        assert not (tmp_path / "cli").exists() or not list((tmp_path / "cli").glob("*.h5"))
        ran = subprocess.run([*base, "--rearm"], cwd=REPO, capture_output=True, text=True,
                             timeout=120, env=env)
        assert ran.returncode == 0, ran.stderr[-2000:]
        assert "re-armed" in ran.stderr
        st = daq_status(cfg)
        assert max(abs(float(v)) for v in st["ao_v"].values()) <= 5.0 / 4095
    finally:
        rig.stop()


def test_rearm_lets_the_api_drive_again(tmp_path: Path) -> None:
    cfg = rig_config(pace="fast", plant="linear")
    rig = start_rig(cfg)
    try:
        session = connect_devices(cfg, sim_control=True)
        try:
            engine = RunEngine(session, tmp_path)
            engine.emergency_stop()
            assert engine.latched == "emergency stop"
            with pytest.raises(RigLatched):
                engine.start(_short())
            engine.rearm()
            assert engine.latched is None
            res = engine.run(_short())
            assert res.status == "complete", res.abort_reason  # type: ignore[union-attr]
            # every way out ends in the safe state, a normal end too
            assert session.amplifier.state().enabled is False
        finally:
            session.close()
    finally:
        rig.stop()
