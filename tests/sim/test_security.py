"""Security: loopback by default; a non-loopback bind without CurveZMQ is refused; with CURVE
keys and an allow-list, only listed client keys get in (ThreadAuthenticator)."""

from __future__ import annotations

from pathlib import Path

import pytest
import zmq.auth

from drivers.config import ConfigError, RigConfig
from drivers.daq_twin import CurveClientKeys, TwinDaq
from drivers.errors import DeviceTimeout, NotConnected
from sim_device.rig import linear_factory
from sim_device.server import RigServer, ThreadedRig


def test_non_loopback_bind_without_keys_is_refused_and_says_why() -> None:
    cfg = RigConfig.model_validate({"endpoints": {"host": "0.0.0.0"}})
    server = RigServer(cfg, "fast", plant_factory=linear_factory, random_ports=True)
    try:
        with pytest.raises(ConfigError, match="not a loopback address.*CurveZMQ"):
            server.bind()
    finally:
        server.close()


def test_keys_without_allow_list_are_refused(tmp_path: Path) -> None:
    zmq.auth.create_certificates(str(tmp_path), "server")
    cfg = RigConfig.model_validate({"security": {"keys_dir": str(tmp_path)}})
    server = RigServer(cfg, "fast", plant_factory=linear_factory, random_ports=True)
    try:
        with pytest.raises(ConfigError, match="allowed_clients"):
            server.bind()
    finally:
        server.close()


def test_only_allowed_client_keys_get_in(tmp_path: Path) -> None:
    for name in ("server", "client", "intruder"):
        zmq.auth.create_certificates(str(tmp_path), name)
    cfg = RigConfig.model_validate({"security": {"keys_dir": str(tmp_path),
                                                 "allowed_clients": ["client"]}})
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr:
        good = CurveClientKeys.from_config(cfg)
        owner = TwinDaq(tr.endpoints, cfg, curve=good, timeout_s=2.0)
        owner.connect()  # holds the lease (heartbeat) while the intruders try
        owner.write_ao_v("ao0", 1.0)
        assert owner.status().ao_v["ao0"] == pytest.approx(1.0, abs=0.002)
        intruder = CurveClientKeys.from_files(tmp_path, client="intruder")
        for keys in (intruder, None):
            daq = TwinDaq(tr.endpoints, cfg, curve=keys, timeout_s=0.5)
            with pytest.raises((DeviceTimeout, NotConnected)):
                daq.connect()
            daq.abandon()
        assert tr.rig.ao_v()["ao0"] == pytest.approx(1.0, abs=0.002)  # nobody else commanded
        owner.close()  # and closing ramps the output to 0 V first
        assert tr.rig.ao_v()["ao0"] == pytest.approx(0.0, abs=0.002)
