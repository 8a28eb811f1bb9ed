"""The myRIO service with a port already taken exits at once: non-zero, one line naming the
endpoint and the reason, no traceback, no hang in ZeroMQ's context termination.

In a subprocess (`python -m drivers.myrio.service --emulate`), for each of its two endpoints;
and in-process: a failed bind() leaves no socket open, the context terminated and the backend
closed. NO myRIO IS HERE: the backend is the software FPGA of drivers/myrio/emulator.py.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
from conftest import REPO_ROOT, free_tcp_port

from drivers.config import ConfigError, RigConfig
from drivers.myrio.emulator import EmulatedFpga, emulated_nifpga
from drivers.myrio.fpga import FpgaDaq, MyRioConfig
from drivers.myrio.service import DaqService

pytestmark = pytest.mark.timeout(60)
EXIT_WITHIN_S = 2.0


@pytest.fixture
def taken_port() -> Iterator[int]:
    """A loopback TCP port held by a listening socket for the test's duration."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield int(s.getsockname()[1])


@pytest.mark.parametrize("endpoint", ["daq", "daq_stream"])
def test_a_taken_port_exits_at_once_with_one_line(taken_port: int, endpoint: str) -> None:
    free = free_tcp_port()
    ports = {"daq": free, "daq_stream": free}
    ports[endpoint] = taken_port
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "drivers.myrio.service", "--emulate",
         "--set", f"endpoints.daq_port={ports['daq']}",
         "--set", f"endpoints.daq_stream_port={ports['daq_stream']}"],
        capture_output=True, text=True, timeout=30.0, cwd=REPO_ROOT)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 2, proc
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    line = lines[0]
    assert line.startswith("myrio-service: error: "), line
    assert f"endpoints.{endpoint}_port" in line and f"tcp://127.0.0.1:{taken_port}" in line, line
    assert "Address already in use" in line, line
    assert elapsed < EXIT_WITHIN_S, f"took {elapsed:.2f} s to exit"


def test_a_failed_bind_closes_everything_it_made(taken_port: int) -> None:
    fpga_mod = emulated_nifpga(EmulatedFpga(MyRioConfig()))
    config = RigConfig.model_validate({"endpoints": {"daq_port": free_tcp_port(),
                                                     "daq_stream_port": taken_port}})
    daq = FpgaDaq(MyRioConfig(), config.daq, nifpga_module=fpga_mod, sleep=lambda s: None)
    service = DaqService(daq, config)
    with pytest.raises(ConfigError, match=rf"endpoints.daq_stream_port: cannot bind "
                       rf"tcp://127.0.0.1:{taken_port}: Address already in use"):
        service.bind()
    assert service._socks == {}  # the daq socket bound first is closed too
    assert service._ctx.closed  # its own context, terminated (no socket left to block it)
    assert fpga_mod.sessions and all(s.closed for s in fpga_mod.sessions)
    service.close()  # and a later close is harmless
