"""The myRIO service end to end: the host's unchanged TwinDaq client -> ZeroMQ on loopback ->
DaqService -> FpgaDaq -> a fake nifpga Session (tests/drivers/test_fpga_daq.py's). NO myRIO IS
HERE: this shows that swapping the DAQ twin for the hardware is a change of address as far as the
wire protocol goes, not that a real bitfile behaves like the fake.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zmq
from test_fpga_daq import MONITOR_CODE, make_fpga, make_nifpga

from drivers import wire
from drivers.config import EndpointsConfig, RigConfig
from drivers.daq_twin import TwinDaq
from drivers.errors import LimitError, NotController
from drivers.myrio.fpga import FpgaDaq, MyRioConfig
from drivers.myrio.service import DaqService


class FakeClock:
    """Monotonic seconds the test moves on; the service reads it from its own thread."""

    def __init__(self) -> None:
        self.t = 1000.0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.t

    def advance(self, dt_s: float) -> None:
        with self._lock:
            self.t += dt_s


class Served:
    def __init__(self, clock: Any = time.monotonic) -> None:
        self.config = RigConfig()
        self.fpga = make_fpga(n_ai=2, n_ao=1)
        self.daq = FpgaDaq(MyRioConfig(fifo_depth_scans=8192), self.config.daq,
                           hal=self.config.hal, nifpga_module=make_nifpga(self.fpga),
                           sleep=lambda s: None)
        self.service = DaqService(self.daq, self.config, random_ports=True, clock=clock)
        ports = self.service.bind()
        self.endpoints = EndpointsConfig(daq_port=ports["daq"],
                                         daq_stream_port=ports["daq_stream"])
        self.thread = threading.Thread(target=self.service.serve, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.service.request_stop()
        self.thread.join(5.0)
        assert not self.thread.is_alive(), "the service did not stop within 5 s"
        self.service.close()


@pytest.fixture
def served() -> Iterator[Served]:
    s = Served()
    yield s
    s.stop()


def _wait_for(cond: Any, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)  # polling an event with a bound, not waiting "to give time"
    return False


def test_twin_client_plays_a_waveform_on_the_fpga_backend(served: Served) -> None:
    client = TwinDaq(served.endpoints, served.config, timeout_s=2.0)
    client.connect()
    try:
        assert client.pace == "realtime"
        ao_v = np.linspace(0.0, 5.0, 9000)  # 0 -> 100 V at the PZT through the ×20 amplifier
        client.load_waveform(ao_v)
        client.start()
        blocks = []
        while (b := client.read_block(timeout_s=2.0)) is not None:
            blocks.append(b)
        assert sum(b.n_samples for b in blocks) == 9000
        assert [b.first_sample_index for b in blocks] == list(range(0, 9000, 2000))
        assert all(b.lost_samples == 0 and not b.overflow for b in blocks)
        sensor = np.concatenate([b.channel("ai_sensor") for b in blocks])
        codes = np.rint(ao_v / (5.0 / 4095)).astype(int)
        np.testing.assert_allclose(sensor, -10.0 + codes * 20.0 / 4095, atol=1e-9)
        monitor = np.concatenate([b.channel("ai_monitor") for b in blocks])
        np.testing.assert_allclose(monitor, MONITOR_CODE * 5.0 / 4095, atol=1e-9)
        played = np.concatenate([b.ao_v[:, 0] for b in blocks if b.ao_v is not None])
        np.testing.assert_allclose(played, codes * 5.0 / 4095, atol=1e-9)
        st = client.status()
        assert st.samples_played == 9000 and not st.underflow
    finally:
        client.close()


def test_limits_refused_at_both_layers(served: Served) -> None:
    client = TwinDaq(served.endpoints, served.config, timeout_s=2.0)
    client.connect()
    try:
        with pytest.raises(LimitError):  # the host HAL refuses 5.5 V × 20 = 110 V
            client.load_waveform(np.array([0.0, 5.5]))
        # the service's backend refuses too, even if a client skipped its own checks
        link = client.link
        with pytest.raises(LimitError, match="AO voltage of 6 V is not in range"):
            link.request(wire.DaqWriteAo(id=0, channel="ao0", voltage_v=6.0))
    finally:
        client.close()


def test_second_client_may_not_take_control(served: Served) -> None:
    first = TwinDaq(served.endpoints, served.config, timeout_s=2.0)
    first.connect()
    try:
        second = TwinDaq(served.endpoints, served.config, timeout_s=2.0)
        with pytest.raises(NotController):
            second.connect()
    finally:
        first.close()


def test_malformed_messages_get_errors_and_the_service_lives_on(served: Served) -> None:
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(f"tcp://127.0.0.1:{served.endpoints.daq_port}")
    try:
        bad = [[b"garbage"], [b"hello", b"{not json"], [b"daq.start", b'{"v": 99, "id": 1}'],
               [b"daq.frobnicate", b'{"v": 1, "id": 2}']]
        for frames in bad:
            s.send_multipart(frames)
            assert s.poll(2000)
            _, header, _ = wire.decode(s.recv_multipart())
            assert isinstance(header, wire.Error)
        s.send_multipart(wire.encode(wire.Hello(id=7, session="x", want_control=False)))
        assert s.poll(2000)
        _, header, _ = wire.decode(s.recv_multipart())
        assert isinstance(header, wire.Ok) and header.id == 7
    finally:
        s.close(linger=0)
    assert served.service.errors_sent == len(bad)


def test_watchdog_ramps_the_output_to_zero_when_the_controller_goes_quiet() -> None:
    clock = FakeClock()
    served = Served(clock=clock)
    try:
        client = TwinDaq(served.endpoints, served.config, timeout_s=2.0)
        client.connect()
        client.write_ao_v("ao0", 4.0)
        assert served.daq.status().ao_v["ao0"] == pytest.approx(4.0)
        client.abandon()  # the client crashed: no heartbeat, no release
        lease = served.service.lease
        timeout_s = served.config.watchdog.timeout_s
        clock.advance(timeout_s + 0.01)

        def tripped() -> bool:
            # A heartbeat sent just before abandon() is not waited for, so on a loaded machine
            # the service may take it only after the clock moved: it renews the lease at the
            # new time. Let the lease lapse again from that renewal; the trip is then detected
            # the same timeout + 0.01 s after the last renewal, which the asserts below check.
            if (served.service.watchdog.trips == 0 and lease.holder
                    and lease.last_seen >= clock()):
                clock.advance(timeout_s + 0.01)
            return served.service.watchdog.trips == 1

        assert _wait_for(tripped)
        assert served.daq.status().ao_v["ao0"] == 0.0
        assert served.service.watchdog.detected_after_s <= served.config.watchdog.timeout_s + 0.02
        assert [w for w in served.fpga.writes if w[0] == "A_AO0"][-1] == ("A_AO0", 0)
    finally:
        served.stop()


def test_service_process_with_the_emulated_fpga_serves_a_twin_client() -> None:
    """`python -m drivers.myrio.service --emulate` in its own process, stopped by SIGTERM."""
    import signal
    import subprocess
    import sys

    from conftest import free_tcp_port

    daq_port, stream_port = free_tcp_port(), free_tcp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.myrio.service", "--emulate",
         "--set", f"endpoints.daq_port={daq_port}", "--set", f"endpoints.daq_stream_port={stream_port}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready = proc.stdout.readline()  # the service prints its endpoints once bound
        assert f"tcp://127.0.0.1:{daq_port}" in ready, proc.stderr.read() if proc.stderr else ""
        ep = EndpointsConfig(daq_port=daq_port, daq_stream_port=stream_port)
        with TwinDaq(ep, RigConfig(), timeout_s=5.0) as client:
            client.load_waveform(np.linspace(0.0, 2.5, 6000))  # 0 -> 50 V at the PZT
            client.start()
            blocks = []
            while (b := client.read_block(timeout_s=5.0)) is not None:
                blocks.append(b)
        assert sum(b.n_samples for b in blocks) == 6000
        # the linear-stage plant: monitor = PZT / 30 -> 50 V / 30 at the end
        assert blocks[-1].channel("ai_monitor")[-1] == pytest.approx(50.0 / 30.0, abs=0.002)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5.0)


def test_a_release_with_the_output_driven_ramps_it_to_zero(served: Served) -> None:
    """A released lease must never leave the output driven (as on the simulated rig): the
    service ramps it as a watchdog trip would; a release at 0 V changes nothing."""
    from drivers import wire

    client = TwinDaq(served.endpoints, served.config, timeout_s=2.0)
    client.connect()
    client.write_ao_v("ao0", 2.5)  # 50 V at the PZT, held
    assert client.status().ao_v["ao0"] == pytest.approx(2.5, abs=0.002)
    client.link.request(wire.Release(id=0))  # a raw release (TwinDaq.close would ramp itself)
    client.abandon()
    watcher = TwinDaq(served.endpoints, served.config, timeout_s=2.0)
    watcher.link.open(want_control=False)
    try:
        st = watcher.link.request(wire.DaqStatus(id=0))
        assert abs(float(st["ao_v"]["ao0"])) <= 5.0 / 4095, st["ao_v"]
        assert served.service.release_ramps == 1
    finally:
        watcher.link.close(release=False)
