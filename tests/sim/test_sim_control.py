"""Sim control and ground truth over real sockets (server in a thread, linear plant)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.errors import LimitError, NotController
from drivers.sensor_twin import TwinSensor
from drivers.sim_control import SimControl
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig


def test_ground_truth_matches_the_streamed_blocks_and_faults_show() -> None:
    cfg = RigConfig()
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr, \
            TwinDaq(tr.endpoints, cfg) as daq, SimControl(tr.endpoints) as sim, \
            TwinSensor(tr.endpoints, cfg) as sensor:
        sim.subscribe()
        state = sim.set_preload_n(7.5)
        assert state["preload_n"] == 7.5
        assert sim.tighten(0.5)["preload_n"] == 8.0
        wave = np.linspace(0.0, 5.0, 10_000)
        daq.load_waveform(wave)
        daq.start()
        ai = [b for b in iter(lambda: daq.read_block(5.0), None)]
        truth = [t for t in sim.truth(timeout_s=0.5) if t.playing]
        assert [t.first_sample_index for t in truth] == [b.first_sample_index for b in ai]
        assert all(t.true_preload_n == 8.0 and t.contact.all() for t in truth)
        assert sim.truth_lost_messages == 0
        assert [t.seq for t in truth] == list(range(truth[0].seq, truth[0].seq + len(truth)))
        disp = np.concatenate([t.displacement_um for t in truth])
        sensed_um = sensor.volts_to_um(np.concatenate([b.channel("ai_sensor") for b in ai]))
        assert np.max(np.abs(sensed_um - disp)) < 0.13  # one AI LSB in µm
        assert sensor.state().connected and not sensor.state().over_range
        sim.inject_fault("sensor_unplugged")
        daq.write_ao_v("ao0", 1.0)
        st = sensor.state()
        assert not st.connected and st.over_range
        with pytest.raises(LimitError, match=r"offset_mm of 8 mm is not in range \[0, 7\]"):
            sim.set_offset_mm(8.0)
        assert sim.inject_fault("clear")["faults"]["sensor_unplugged"] is False


def test_amplifier_trip_disables_the_output() -> None:
    cfg = RigConfig()
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr, \
            TwinDaq(tr.endpoints, cfg) as daq, SimControl(tr.endpoints) as sim:
        daq.write_ao_v("ao0", 2.0)
        assert daq.read_ai_v("ai_monitor") == pytest.approx(40.0 / 30.0, abs=0.002)
        assert sim.inject_fault("amplifier_trip")["faults"]["amplifier_tripped"] is True
        daq.write_ao_v("ao0", 2.5)
        assert daq.read_ai_v("ai_monitor") == 0.0
        other = SimControl(tr.endpoints)
        other.connect()
        with pytest.raises(NotController):
            other.inject_fault("clear")
        other.close()


def test_a_dead_rig_is_noticed_and_requests_fail_fast() -> None:
    from tests_support import wait_until

    from drivers.errors import NotConnected

    cfg = RigConfig()
    tr = ThreadedRig(cfg, "fast", plant_factory=linear_factory)
    sim = SimControl(tr.endpoints, timeout_s=5.0)
    sim.connect(heartbeat_period_s=0.05)
    assert sim.state()["preload_n"] == cfg.sim.preload_n
    tr.stop()  # the rig goes away
    wait_until(lambda: sim.link_lost, timeout_s=5.0)
    with pytest.raises(NotConnected, match="heartbeat lost"):
        sim.state()  # within LOST_LINK_TIMEOUT_S, not the 5 s request timeout
    sim.link.close(release=False)
