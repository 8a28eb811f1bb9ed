"""A rig that cannot bind one of its ports says so on one line and exits (it used to print nothing
and hang in zmq_ctx_term(): the socket whose bind failed was never closed)."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from drivers.config import ConfigError, RigConfig
from sim_device.rig import linear_factory
from sim_device.server import BindError, RigServer, serve_forever, start_embedded

STAGELAB = [sys.executable, "-m", "app.cli.main"]
#: The bind order of the rig's endpoints (ZeroMQ ones, then the serial STREAM ones).
ENDPOINTS = ("daq", "daq_stream", "sensor", "sim_control", "truth", "amplifier", "torque")


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


@contextmanager
def _taken(port: int) -> Iterator[socket.socket]:
    """Hold a loopback port with a listening socket (as another rig would)."""
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", port))
        s.listen()
        yield s
    finally:
        s.close()


def _config(ports: dict[str, int]) -> RigConfig:
    return RigConfig.model_validate(
        {"endpoints": {"host": "127.0.0.1", **{f"{k}_port": v for k, v in ports.items()}}})


@pytest.mark.parametrize("taken", ["daq", "sim_control", "torque"])
def test_stagelab_sim_with_a_taken_port_exits_with_one_line(taken: str, repo_root: Path) -> None:
    ports = dict(zip(ENDPOINTS, _free_ports(len(ENDPOINTS)), strict=True))
    sets = [a for k, v in ports.items() for a in ("--set", f"endpoints.{k}_port={v}")]
    with _taken(ports[taken]):
        try:
            out = subprocess.run([*STAGELAB, "sim", "--pace", "fast", *sets], cwd=repo_root,
                                 capture_output=True, text=True, timeout=10)
        except subprocess.TimeoutExpired:
            pytest.fail("stagelab sim did not exit within 10 s with a port taken")
    address = f"tcp://127.0.0.1:{ports[taken]}"
    assert out.returncode != 0
    assert "Traceback" not in out.stderr
    lines = (out.stdout + out.stderr).strip().splitlines()
    assert lines == [f"stagelab sim: cannot bind {address}: Address already in use "
                     f"(endpoints.{taken}_port)"]


def test_serve_forever_raises_bind_error_and_leaves_nothing_open() -> None:
    ports = dict(zip(ENDPOINTS, _free_ports(len(ENDPOINTS)), strict=True))
    cfg = _config(ports)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            serve_forever(cfg, "fast")
        except BaseException as exc:
            errors.append(exc)

    with _taken(ports["truth"]):
        t = threading.Thread(target=run, daemon=True)
        t.start()
        t.join(10.0)
        assert not t.is_alive(), "serve_forever hung after a failed bind"
    assert len(errors) == 1 and isinstance(errors[0], BindError)
    err = errors[0]
    assert (err.field, err.address, err.reason) == (
        "endpoints.truth_port", f"tcp://127.0.0.1:{ports['truth']}", "Address already in use")
    # every socket it had bound was closed: the ports before the failed one are free again
    for name in ("daq", "daq_stream", "sensor", "sim_control"):
        with _taken(ports[name]):
            pass


def test_rig_server_bind_failure_then_close_does_not_hang() -> None:
    ports = dict(zip(ENDPOINTS, _free_ports(len(ENDPOINTS)), strict=True))
    server = RigServer(_config(ports), "fast", plant_factory=linear_factory)
    with _taken(ports["amplifier"]):
        with pytest.raises(BindError, match="endpoints.amplifier_port: cannot bind"):
            server.bind()
    closed = threading.Event()
    t = threading.Thread(target=lambda: (server.close(), closed.set()), daemon=True)
    t.start()
    t.join(10.0)
    assert closed.is_set(), "RigServer.close() hung in the context's term"
    server.close()  # idempotent


def test_embedded_rig_reports_a_taken_port_instead_of_waiting_out_its_start() -> None:
    ports = dict(zip(ENDPOINTS, _free_ports(len(ENDPOINTS)), strict=True))
    with _taken(ports["sensor"]):
        with pytest.raises(ConfigError, match=f"cannot bind tcp://127.0.0.1:{ports['sensor']}"):
            start_embedded(_config(ports), "fast", ports="config", start_timeout_s=30.0)
