"""A control loop that stops making progress while the process and its heartbeat thread live.

The engine renews the DAQ link's lease only from the loop's progress: a live subscriber that
blocks mid-run freezes the loop, the heartbeats stop, and the rig's watchdog ramps the output to
0 V. Measured at the DAQ twin by a watcher on its own link. When the loop wakes, the run ends
aborted in the safe state with a record that says what happened.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
from chaoslib import AoWatcher
from faultlib import rig_config, start_rig

from app.engine import RunEngine
from app.protocols import Square
from app.recorder import read_run
from app.rig_session import connect_devices

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

LEASE_S = 1.0  # generous for a loaded 2-core machine; the bound below scales with it
RAMP_S = 0.1


def test_a_frozen_loop_lets_the_watchdog_ramp_the_output(tmp_path: Path) -> None:
    cfg = rig_config(pace="realtime", plant="linear")
    cfg = cfg.model_validate({**cfg.model_dump(), "watchdog": {
        "heartbeat_period_s": 0.1, "timeout_s": LEASE_S, "ramp_s": RAMP_S,
        "safe_state_max_s": LEASE_S + RAMP_S + 0.1}})
    rig = start_rig(cfg)
    session = connect_devices(cfg, sim_control=True)
    watcher = AoWatcher(cfg)
    try:
        release = threading.Event()
        frozen: list[float] = []

        def freeze(b: Any) -> None:
            if not frozen and b.first_sample_index >= 5000 and b.command_v.max() > 30.0:
                frozen.append(time.monotonic())
                release.wait(4 * LEASE_S + 2.0)  # the loop is stuck; the heartbeat thread lives

        engine = RunEngine(session, tmp_path, stall_timeout_s=3.0)
        watcher.start()
        # never at 0 V while it drives (low 20 V): the first 0 V the watcher sees is the trip
        handle = engine.start(Square(name="frozen", low_v=20.0, high_v=60.0, frequency_hz=2.0,
                                     duty=0.9, cycles=6, sample_rate_hz=10_000.0, edge_s=0.002),
                              subscribers=[freeze])
        deadline = time.monotonic() + 30
        while not frozen and time.monotonic() < deadline:
            time.sleep(0.01)
        assert frozen, "the run never reached the freeze"
        bound_s = 2 * LEASE_S + RAMP_S + 0.5  # progress window + lease + ramp + a margin
        while time.monotonic() < frozen[0] + bound_s + 0.5:
            time.sleep(0.05)
        zero_s, peak_v = watcher.zero_after(frozen[0])
        assert peak_v > 0.5, "the output was not driven at the freeze"  # AO V (20 V PZT = 1 V)
        assert zero_s is not None and zero_s <= bound_s, (zero_s, peak_v)
        assert not handle.done  # still frozen: the rig made itself safe, not the engine
        release.set()
        result = handle.wait(timeout_s=60)
        watcher.stop()
        assert not isinstance(result, list)
        assert result.status == "aborted", result.abort_reason
        assert "watchdog" in result.abort_reason, result.abort_reason
        assert read_run(result.file).status == "aborted"
        assert watcher.ao_v() <= 1e-3
        assert session.amplifier.state().enabled is False
    finally:
        watcher.close()
        session.close()
        rig.stop()
