"""The control lease under load: a healthy client keeps it, a gone or frozen one loses it.

- The rig judges a heartbeat that waited in its socket queue while its own loop was busy at the
  moment it last looked at its sockets, not at the moment it got to it (a server turn driven
  one at a time, injected clock: deterministic).
- The client's heartbeat keeps its period when the rig answers late or not at all (a bare
  ROUTER that never replies; the heartbeats counted where they arrive).
- A client whose consuming thread is blocked (holds a lock, sleeps 2 × timeout_s in its
  consumer) keeps the lease: its heartbeat thread still runs (the rig in its own process).
- A client process that is SIGSTOPped or SIGKILLed still trips the watchdog within
  timeout_s + ramp_s (+ one loop turn), output at 0 V.
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq

from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq, TwinLink
from drivers.interfaces import AcquisitionConfig
from sim_device.rig import linear_factory
from sim_device.server import RigServer, ThreadedRig, start_embedded

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[2]
AO_LSB_V = 5.0 / 4095


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _send(sock: zmq.Socket[Any], msg: wire.Request) -> None:
    sock.send_multipart(wire.encode(msg))


def _reply(sock: zmq.Socket[Any]) -> dict[str, Any]:
    assert sock.poll(5000), "no reply from the rig"
    _, header, _ = wire.decode(sock.recv_multipart())
    assert isinstance(header, wire.Ok), header
    return dict(header.result)


def _queued(server: RigServer, name: str = "daq") -> None:
    """Wait (bounded) until a message has reached the rig's socket, before the rig reads it."""
    assert server._socks[name].poll(5000, zmq.POLLIN), "the message never reached the rig"


@pytest.fixture
def stepped() -> Any:
    """A rig server driven one turn at a time by the test, with an injected clock."""
    cfg = RigConfig.model_validate({"sim": {"plant": "linear", "pace": "fast"}})
    clock = _Clock()
    server = RigServer(cfg, "fast", random_ports=True, plant_factory=linear_factory, clock=clock)
    poller = server.poller()
    assert server.endpoints is not None
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(f"tcp://127.0.0.1:{server.endpoints.daq_port}")
    try:
        yield server, poller, clock, sock, cfg
    finally:
        sock.close(linger=0)
        server.close()


def _playing(server: RigServer, poller: zmq.Poller, sock: zmq.Socket[Any], session: str) -> None:
    """Take control, load 10 s of 2.5 V and start (fast pace: nothing plays without credit)."""
    for msg, arrays in ((wire.Hello(id=1, session=session, client="t", want_control=True), []),
                        (wire.DaqConfigure(id=2, session=session, sample_rate_hz=10_000.0,
                                           ao_channels=("ao0",), ai_channels=("ai_sensor",),
                                           block_samples=500), []),
                        (wire.DaqLoadWaveform(id=3, session=session), [np.full((100_000, 1), 2.5)]),
                        (wire.DaqStart(id=4, session=session), [])):
        upd = {"arrays": tuple(wire.array_meta(a) for a in arrays)}
        sock.send_multipart(wire.encode(msg.model_copy(update=upd), arrays))
        _queued(server)
        server.turn(poller)
        _reply(sock)
    assert server.rig.playing


def test_a_heartbeat_that_waited_while_the_rig_was_busy_keeps_the_lease(stepped: Any) -> None:
    server, poller, clock, sock, cfg = stepped
    timeout_s = cfg.watchdog.timeout_s
    _playing(server, poller, sock, "s1")
    lease = server.leases["daq"]
    t0 = lease.last_seen
    clock.t = t0 + 0.5 * timeout_s
    server.turn(poller)  # the rig looks at its sockets: nothing there, the lease holds
    assert server.rig.playing and lease.holder == "s1"
    # the client's heartbeat arrives in time, but the rig's next turn comes only after
    # 1.5 × timeout_s (a long turn, the process descheduled): it must not count as late
    _send(sock, wire.Heartbeat(id=5, session="s1"))
    _queued(server)
    clock.t = t0 + 1.5 * timeout_s
    server.turn(poller)
    assert _reply(sock)["controller"] is True
    assert server.rig.watchdog.trips == 0 and server.rig.playing
    assert lease.last_seen == clock.t  # renewed from when the rig got to it
    # the safety bound is unchanged: nothing more comes, and one turn past timeout_s trips
    clock.t += timeout_s - 0.01
    server.turn(poller)
    assert server.rig.watchdog.trips == 0
    clock.t += 0.02
    server.turn(poller)
    assert server.rig.watchdog.trips == 1 and not server.rig.playing
    assert max(abs(v) for v in server.rig.ao_v().values()) <= AO_LSB_V


def test_a_heartbeat_that_arrives_after_the_lease_expired_does_not_renew_it(stepped: Any) -> None:
    server, poller, clock, sock, cfg = stepped
    timeout_s = cfg.watchdog.timeout_s
    _playing(server, poller, sock, "s1")
    t0 = server.leases["daq"].last_seen
    clock.t = t0 + timeout_s + 0.01
    server.turn(poller)  # the rig looked after the lease had run out: it trips now
    assert server.rig.watchdog.trips == 1
    _send(sock, wire.Heartbeat(id=5, session="s1"))
    _queued(server)
    server.turn(poller)
    assert _reply(sock)["controller"] is False
    assert not server.rig.playing


def test_the_heartbeat_keeps_its_period_when_the_rig_does_not_answer() -> None:
    ctx = zmq.Context.instance()
    router = ctx.socket(zmq.ROUTER)  # takes heartbeats and never replies
    router.setsockopt(zmq.LINGER, 0)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    period_s = 0.05
    link = TwinLink("daq", f"tcp://127.0.0.1:{port}", timeout_s=1.0)
    arrivals: list[float] = []
    try:
        link.start_heartbeat(period_s, miss_limit=3)
        while len(arrivals) < 9:
            assert router.poll(5000), "no heartbeat within 5 s"
            router.recv_multipart()
            arrivals.append(time.monotonic())
        link.stop_heartbeat()
    finally:
        link.stop_heartbeat()
        router.close(linger=0)
    gaps = np.diff(arrivals)
    # one heartbeat per period, not one per period plus a reply wait; the median is robust to
    # a loaded machine's occasional late wake-up
    assert statistics.median(gaps) < 1.5 * period_s, gaps
    assert link.link_lost and link.heartbeat_misses >= 3


def _embedded_cfg(**watchdog: Any) -> RigConfig:
    return RigConfig.model_validate({"sim": {"plant": "linear", "pace": "realtime"},
                                     "watchdog": watchdog})


def test_a_client_whose_consumer_is_blocked_keeps_the_lease() -> None:
    cfg = _embedded_cfg()
    timeout_s = cfg.watchdog.timeout_s
    rate_hz, block = 20_000.0, 1000
    n = int(1.5 * rate_hz)  # 1.5 s of waveform, played in realtime by the rig's own process
    rig = start_embedded(cfg, pace="realtime")
    try:
        daq = TwinDaq(rig.endpoints, cfg, timeout_s=5.0)
        daq.connect()
        try:
            daq.configure(AcquisitionConfig(rate_hz, ("ao0",), ("ai_sensor", "ai_monitor"), block))
            daq.load_waveform(np.full(n, 1.0), final=True)
            daq.start()
            busy = threading.Lock()
            blocks = 0
            while daq.read_block(timeout_s=5.0) is not None:
                blocks += 1
                if blocks == 2:
                    # the consumer is stuck: it holds a lock and does nothing for 2 × timeout_s
                    with busy:
                        threading.Event().wait(2 * timeout_s)
            st = daq.raw_status()
        finally:
            daq.close()
    finally:
        rig.stop()
    assert st["watchdog"]["trips"] == 0, st["watchdog"]
    assert daq.received_samples == n and daq.lost_samples == 0
    assert st["lease"]["max_gap_s"] < timeout_s, st["lease"]


_CLIENT = r"""
import sys
import numpy as np
from drivers.config import EndpointsConfig, RigConfig
from drivers.daq_twin import TwinDaq
from drivers.interfaces import AcquisitionConfig
cfg = RigConfig.model_validate_json(sys.argv[1])
daq = TwinDaq(EndpointsConfig.model_validate_json(sys.argv[2]), cfg)
daq.connect()
daq.configure(AcquisitionConfig(10_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 500))
daq.load_waveform(np.concatenate([np.linspace(0.0, 2.5, 1000), np.full(1_000_000, 2.5)]))
daq.start()
for _ in range(4):
    assert daq.read_block(timeout_s=5.0) is not None
print("playing", flush=True)
while True:  # consume until stopped or killed
    if daq.read_block(timeout_s=5.0) is None:
        break
"""


@pytest.mark.parametrize("sig", [signal.SIGSTOP, signal.SIGKILL], ids=["SIGSTOP", "SIGKILL"])
def test_a_frozen_or_killed_client_process_trips_the_watchdog(sig: signal.Signals) -> None:
    cfg = _embedded_cfg()
    r = ThreadedRig(cfg, "realtime", plant_factory=linear_factory)
    proc: subprocess.Popen[str] | None = None
    try:
        assert r.endpoints is not None
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        proc = subprocess.Popen([sys.executable, "-c", _CLIENT, cfg.model_dump_json(),
                                 r.endpoints.model_dump_json()], stdout=subprocess.PIPE,
                                text=True, env=env)
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "playing"
        assert r.rig.playing
        os.kill(proc.pid, sig)
        watcher = TwinLink("watcher", f"tcp://127.0.0.1:{r.endpoints.daq_port}", timeout_s=5.0)
        watcher.open(want_control=False)
        try:
            t0 = time.monotonic()
            while (st := watcher.request(wire.DaqStatus(id=0)))["running"]:
                assert time.monotonic() - t0 < cfg.watchdog.safe_state_max_s + 2.0, \
                    "the watchdog did not stop the output"
                threading.Event().wait(0.01)
        finally:
            watcher.close(release=False)
        wd = st["watchdog"]
        assert wd["trips"] == 1, wd
        # the rig's own record: detected after timeout_s (+ one loop turn), then ramp_s
        assert wd["safe_after_s"] <= cfg.watchdog.safe_state_max_s + 0.05, wd
        assert max(abs(float(v)) for v in st["ao_v"].values()) <= AO_LSB_V, st["ao_v"]
    finally:
        if proc is not None:
            proc.kill()
            proc.wait(10)
            if proc.stdout is not None:
                proc.stdout.close()
        r.stop()
