"""The server in a thread, over real loopback sockets, with the trivial linear plant: both paces,
bad messages, the control lease and the watchdog (with an injected clock: no sleeps)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zmq
from tests_support import wait_until

from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq, TwinLink
from drivers.errors import NotController, StreamError
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig

WAVE = np.concatenate([np.linspace(0.0, 5.0, 20_000), np.full(10_000, 5.0)])


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 1000.0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.t

    def advance(self, dt_s: float) -> None:
        with self._lock:
            self.t += dt_s


@pytest.fixture(params=["fast", "realtime"])
def rig(request: pytest.FixtureRequest) -> Iterator[ThreadedRig]:
    with ThreadedRig(RigConfig(), request.param, plant_factory=linear_factory) as tr:
        yield tr


def _collect(daq: TwinDaq) -> tuple[np.ndarray, list[int]]:
    data, seqs = [], []
    while (blk := daq.read_block(timeout_s=5.0)) is not None:
        data.append(blk.data_v)
        seqs.append(blk.seq)
        assert blk.lost_samples == 0
    return np.concatenate(data), seqs


def test_stream_delivers_every_sample_in_order(rig: ThreadedRig) -> None:
    with TwinDaq(rig.endpoints, rig.server.config) as daq:
        daq.load_waveform(WAVE)
        daq.start()
        data, seqs = _collect(daq)
        assert data.shape == (WAVE.size, 2)
        assert seqs == list(range(len(seqs)))
        assert daq.lost_samples == 0 and daq.duplicated_samples == 0
        # last samples: 5 V AO → 100 V → 212.35 µm → 8.494 V on the sensor channel
        assert data[-1, 0] == pytest.approx(2.1235 * 100 / 25.0, abs=0.01)


def test_bad_messages_get_error_replies_and_the_server_lives_on(rig: ThreadedRig) -> None:
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(f"tcp://127.0.0.1:{rig.endpoints.daq_port}")
    bad = [[b"x"], [b"daq.status", b"{"], [b"nope", b'{"v":1,"id":5}'],
           [b"daq.status", b'{"v":9,"id":6}'], [b"ok", b'{"v":1,"id":7}'],
           [b"daq.write_ao", b'{"v":1,"id":8,"session":"s1","channel":"ao0","voltage_v":99}'],
           [b"daq.load_waveform", b'{"v":1,"id":9,"arrays":[{"dtype":"<f8","shape":[3]}]}', b"12"]]
    codes = []
    for frames in bad:
        s.send_multipart(frames)
        assert s.poll(2000)
        name, header, _ = wire.decode(s.recv_multipart())
        assert isinstance(header, wire.Error)
        codes.append(header.code)
    assert codes == ["malformed", "malformed", "unknown_type", "version", "unknown_type",
                     "limit", "malformed"]
    s.send_multipart([b"release", b'{"v":1,"id":10,"session":"s1"}'])  # s1 took the lease above
    assert s.poll(2000) and isinstance(wire.decode(s.recv_multipart())[1], wire.Ok)
    s.close()
    with TwinDaq(rig.endpoints, rig.server.config) as daq:  # still serving correct requests
        assert daq.status().running is False


def test_second_client_may_watch_but_not_command(rig: ThreadedRig) -> None:
    with TwinDaq(rig.endpoints, rig.server.config) as first:
        second = TwinDaq(rig.endpoints, rig.server.config)
        with pytest.raises(NotController):
            second.connect()
        watcher = TwinLink("daq", f"tcp://127.0.0.1:{rig.endpoints.daq_port}")
        assert watcher.open(want_control=False)["controller"] is False
        assert watcher.request(wire.DaqStatus(id=0))["running"] is False
        with pytest.raises(NotController):
            watcher.request(wire.DaqWriteAo(id=0, channel="ao0", voltage_v=1.0))
        watcher.close()
        first.write_ao_v("ao0", 1.0)  # the controller still commands


def test_stalled_stream_raises_stream_error() -> None:
    cfg = RigConfig()
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr, TwinDaq(tr.endpoints, cfg) as daq:
        tr.rig.inject_fault("stream_stall")
        daq.load_waveform(WAVE)
        daq.start()
        with pytest.raises(StreamError, match="stalled"):
            daq.read_block(timeout_s=0.3)


def test_watchdog_ramps_to_zero_when_heartbeats_stop() -> None:
    clock = FakeClock()
    cfg = RigConfig()
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory, clock=clock) as tr:
        daq = TwinDaq(tr.endpoints, cfg)
        daq.connect()
        daq.link.stop_heartbeat()
        daq.write_ao_v("ao0", 5.0)
        assert tr.rig.ao_v()["ao0"] == 5.0
        daq.abandon()  # the client "crashes": no heartbeat, no release
        lease = tr.server.leases["daq"]
        clock.advance(cfg.watchdog.timeout_s + 0.01)

        def tripped() -> bool:
            # A heartbeat sent just before stop_heartbeat() is not waited for (the schedule
            # does not wait on replies), so on a loaded machine the rig may take it only after
            # the clock moved: it renews the lease at the new time. Let the lease lapse again
            # from that renewal; the trip is then detected the same timeout + 0.01 s after the
            # last renewal, which the asserts below check.
            if tr.rig.watchdog.trips == 0 and lease.holder and lease.last_seen >= clock():
                clock.advance(cfg.watchdog.timeout_s + 0.01)
            return bool(tr.rig.watchdog.trips == 1)

        wait_until(tripped)
        assert tr.rig.ao_v()["ao0"] == 0.0
        assert tr.rig.state()["amplifier_v"] == pytest.approx(0.0, abs=1e-9)
        wd = tr.rig.watchdog
        assert wd.safe_after_s == pytest.approx(cfg.watchdog.timeout_s + 0.01 + cfg.watchdog.ramp_s)
        assert wd.safe_after_s <= cfg.watchdog.safe_state_max_s
        # the lease is free again: a new client takes control
        with TwinDaq(tr.endpoints, cfg) as again:
            assert again.link.controller


def test_heartbeat_keeps_the_lease_across_the_timeout() -> None:
    cfg = RigConfig()
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr, TwinDaq(tr.endpoints, cfg) as daq:
        t_end = time.monotonic() + 3 * cfg.watchdog.timeout_s
        wait_until(lambda: time.monotonic() > t_end, timeout_s=5.0)
        assert tr.rig.watchdog.trips == 0 and daq.status().controller


def _realtime_rig(clock: FakeClock, block: int, fifo_blocks: int) -> ThreadedRig:
    # a long lease, so the fake clock's jumps do not trip the watchdog between heartbeats
    cfg = RigConfig.model_validate({"sim": {"block_samples": block, "fifo_blocks": fifo_blocks},
                                    "watchdog": {"timeout_s": 5.0, "safe_state_max_s": 5.1}})
    return ThreadedRig(cfg, "realtime", plant_factory=linear_factory, clock=clock)


def _advance(tr: ThreadedRig, clock: FakeClock, dt_s: float, step_s: float = 2.0) -> None:
    """Move the fake clock in steps, each followed by a heartbeat seen at the new time."""
    while dt_s > 0:
        clock.advance(min(step_s, dt_s))
        dt_s -= step_s
        wait_until(lambda: tr.server.leases["daq"].last_seen >= clock())


def test_slow_consumer_loses_samples_and_every_loss_is_reported() -> None:
    clock = FakeClock()
    block, n_blocks = 65_536, 40
    with _realtime_rig(clock, block, 2) as tr, \
            TwinDaq(tr.endpoints, tr.server.config, stream_queue_blocks=2) as daq:
        daq.load_waveform(np.full(block * n_blocks, 1.0))
        daq.start()
        _advance(tr, clock, block * n_blocks / 100_000.0 + 1.0)  # all due while nobody reads
        wait_until(lambda: not tr.rig.playing, timeout_s=30.0)  # produced while nobody reads
        blocks = list(iter(lambda: daq.read_block(timeout_s=5.0), None))
        dropped = daq.raw_status()["stream"]["samples_dropped"]
    received = sum(b.n_samples for b in blocks)
    lost = sum(b.lost_samples for b in blocks)
    assert dropped > 0, "the test did not overflow the consumer"
    assert lost == dropped and received + lost == block * n_blocks
    assert all(b.overflow for b in blocks if b.lost_samples)
    assert daq.lost_samples == lost and daq.duplicated_samples == 0


def test_stream_stall_in_realtime_is_a_reported_gap() -> None:
    clock = FakeClock()
    with _realtime_rig(clock, 1000, 64) as tr, TwinDaq(tr.endpoints, tr.server.config) as daq:
        daq.load_waveform(np.full(20_000, 1.0))
        daq.start()
        _advance(tr, clock, 0.0505)  # 5 blocks due
        first = [daq.read_block(timeout_s=5.0) for _ in range(5)]
        tr.rig.inject_fault("stream_stall")
        _advance(tr, clock, 0.05)  # 5 more, dropped
        wait_until(lambda: tr.rig.samples_played >= 10_000)
        with pytest.raises(StreamError, match="stalled"):
            daq.read_block(timeout_s=0.2)
        tr.rig.inject_fault("clear")
        _advance(tr, clock, 1.0)
        rest = list(iter(lambda: daq.read_block(timeout_s=5.0), None))
    assert all(b is not None and b.lost_samples == 0 for b in first)
    assert rest[0].lost_samples == 5_000 and rest[0].overflow and rest[0].first_sample_index == 10_000
    assert sum(b.n_samples for b in rest) == 10_000
