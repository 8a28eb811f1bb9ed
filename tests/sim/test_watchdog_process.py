"""Watchdog across processes: a client in its own process takes control, drives 100 V and dies
without a word (os._exit); the rig (in another process, realtime pace) ramps the output to 0 V
and reports the time to the safe state, bounded by watchdog.safe_state_max_s."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from tests_support import wait_until

from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.sim_control import SimControl
from sim_device.server import start_embedded

CLIENT = """
import json, os, sys
import numpy as np
from drivers.config import EndpointsConfig, RigConfig
from drivers.daq_twin import TwinDaq
ep = EndpointsConfig.model_validate(json.loads(sys.argv[1]))
daq = TwinDaq(ep, RigConfig())
daq.connect()
daq.load_waveform(np.concatenate([np.linspace(0, 5, 5000), np.full(2_000_000, 5.0)]))
daq.start()
for _ in range(20):
    daq.read_block(timeout_s=5.0)   # 0.4 s of samples: well into the 100 V plateau
print("crashing", flush=True)
os._exit(3)                          # no close, no release, no more heartbeats
"""


def test_output_ramps_to_zero_when_the_controlling_process_dies(repo_root: Path) -> None:
    cfg = RigConfig()
    with start_embedded(cfg, "realtime") as rig, SimControl(rig.endpoints) as sim:
        client = subprocess.run([sys.executable, "-c", CLIENT, rig.endpoints.model_dump_json()],
                                cwd=repo_root, capture_output=True, text=True, timeout=60)
        assert client.returncode == 3 and "crashing" in client.stdout, client.stderr
        wait_until(lambda: sim.state()["watchdog"]["trips"] == 1, timeout_s=5.0)
        st = sim.state()
        assert st["playing"] is False
        assert abs(st["amplifier_v"]) < 0.5  # the model's amplifier output at the end of the ramp
        wd = st["watchdog"]
        assert wd["ramp_s"] == cfg.watchdog.ramp_s
        assert wd["detected_after_s"] >= cfg.watchdog.timeout_s
        assert wd["safe_after_s"] <= cfg.watchdog.safe_state_max_s
        # the lease was freed by the trip: a new client takes control and finds 0 V held
        with TwinDaq(rig.endpoints, cfg) as daq:
            assert daq.link.controller and daq.status().ao_v["ao0"] == 0.0
            assert daq.read_ai_v("ai_monitor") == pytest.approx(0.0, abs=0.01)
