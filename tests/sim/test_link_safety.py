"""The stage is at 0 V whenever the software is not deliberately driving it: the DAQ client's
side (drivers/daq_twin.py) and the rig's (sim_device/server.py), on a served rig in a thread.

- the heartbeat thread ending on an error marks the link lost and requests fail fast;
- under watch_progress a frozen control loop lets the lease lapse (the watchdog ramps the AO to
  0 V) although the heartbeat thread lives and another thread polls status;
- closing a session, and releasing the lease, ramp a driven AO to 0 V first;
- the client's memory per load is bounded by the upload chunk, not the waveform's length;
- a request that timed out against a dead rig never reaches the rig restarted on its port.
"""

from __future__ import annotations

import threading
import time
import tracemalloc
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zmq
from tests_support import wait_until

from drivers import wire
from drivers.config import EndpointsConfig, RigConfig
from drivers.daq_twin import UPLOAD_CHUNK_SAMPLES, TwinDaq, TwinLink
from drivers.errors import DeviceTimeout, LimitError, NotConnected
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig


def _watcher(tr: ThreadedRig) -> TwinLink:
    link = TwinLink("watcher", f"tcp://127.0.0.1:{tr.endpoints.daq_port}", timeout_s=3.0)
    link.open(want_control=False)
    return link


def _ao0(link: TwinLink) -> float:
    return float(link.request(wire.DaqStatus(id=0))["ao_v"]["ao0"])


@pytest.fixture
def fast_rig() -> Iterator[ThreadedRig]:
    with ThreadedRig(RigConfig(), "fast", plant_factory=linear_factory) as tr:
        yield tr


# ---------------------------------------------------------------- 2: the heartbeat thread ends


class _BrokenSocket:
    """A heartbeat socket whose sends fail, as a ZeroMQ error would make them."""

    def __init__(self, real: zmq.Socket[Any]) -> None:
        self.real = real

    def send_multipart(self, *a: object, **kw: object) -> None:
        raise zmq.ZMQError(zmq.EFSM, "injected: heartbeat socket broken")

    def poll(self, *a: Any, **kw: Any) -> int:
        return int(self.real.poll(*a, **kw))

    def recv_multipart(self, *a: Any, **kw: Any) -> Any:
        return self.real.recv_multipart(*a, **kw)

    def close(self, linger: int | None = None) -> None:
        self.real.close(linger=0)


@pytest.mark.parametrize("how", ["socket_raises", "loop_returns"])
def test_heartbeat_thread_ending_marks_the_link_lost_and_requests_fail_fast(
        fast_rig: ThreadedRig, monkeypatch: pytest.MonkeyPatch, how: str) -> None:
    link = TwinLink("daq", f"tcp://127.0.0.1:{fast_rig.endpoints.daq_port}", timeout_s=30.0)
    link.open(want_control=True)
    real_socket = link.socket
    if how == "socket_raises":
        monkeypatch.setattr(link, "socket", lambda: _BrokenSocket(real_socket()))
    else:
        monkeypatch.setattr(link, "_heartbeat_loop", lambda period_s, miss_limit: None)
    try:
        link.start_heartbeat(0.05)
        wait_until(lambda: link.link_lost, timeout_s=10.0)
        assert not link.heartbeat_alive
        assert link.heartbeat_error
        if how == "socket_raises":
            assert "injected: heartbeat socket broken" in link.heartbeat_error
        handled = fast_rig.server.requests_handled
        # the rig is alive and would answer: the request is refused before it is sent
        with pytest.raises(NotConnected, match="heartbeat stopped"):
            link.request(wire.DaqStatus(id=0))
        assert fast_rig.server.requests_handled == handled
        # reconnecting (a new hello) starts over with a heartbeat that works
        monkeypatch.undo()
        link.open(want_control=True)
        link.start_heartbeat(0.05)
        assert link.heartbeat_alive and not link.link_lost and link.heartbeat_error == ""
        assert link.request(wire.DaqStatus(id=0))["running"] is False
    finally:
        link.close()


def test_stop_heartbeat_is_not_a_lost_link(fast_rig: ThreadedRig) -> None:
    link = TwinLink("daq", f"tcp://127.0.0.1:{fast_rig.endpoints.daq_port}")
    link.open()
    link.start_heartbeat(0.05)
    wait_until(lambda: link.last_heartbeat_ok > 0, timeout_s=10.0)
    link.stop_heartbeat()
    assert not link.link_lost and link.heartbeat_error == ""
    link.close()


# ---------------------------------------------------------------- 3: lease from loop progress

# 20 ms rise to 3 V, then hold 3 V for 20 s at 100 kS/s (the run outlives the test)
HOLD_3V = np.concatenate([np.linspace(0.0, 3.0, 2000), np.full(2_000_000, 3.0)])


def _drive_and_freeze(daq: TwinDaq) -> None:
    """The control loop runs (reads blocks, reports progress) for 0.3 s of stream, then stops."""
    daq.load_waveform(HOLD_3V)
    daq.start()
    while True:
        blk = daq.read_block(timeout_s=5.0)
        assert blk is not None
        daq.progress()
        if blk.first_sample_index >= 30_000:
            return


def test_a_frozen_loop_lets_the_watchdog_ramp_to_zero_while_the_heartbeat_lives() -> None:
    cfg = RigConfig()
    with ThreadedRig(cfg, "realtime", plant_factory=linear_factory) as tr, \
            TwinDaq(tr.endpoints, cfg) as daq:
        watcher = _watcher(tr)
        try:
            daq.watch_progress()  # default: the rig's lease timeout (its hello)
            assert daq.link.progress_timeout_s == pytest.approx(cfg.watchdog.timeout_s)
            _drive_and_freeze(daq)
            assert _ao0(watcher) == pytest.approx(3.0, abs=0.002)
            frozen_at = time.monotonic()
            # a console thread polls the same client's status all the while: it must not
            # keep the frozen loop's lease alive
            stop = threading.Event()

            def poll_status() -> None:
                while not stop.is_set():
                    daq.status()
                    stop.wait(0.02)

            poller = threading.Thread(target=poll_status, daemon=True)
            poller.start()
            try:
                wd = cfg.watchdog
                bound_s = daq.link.progress_timeout_s + wd.timeout_s + wd.ramp_s + 3.0
                wait_until(lambda: _ao0(watcher) == 0.0, timeout_s=bound_s)
            finally:
                stop.set()
                poller.join(5.0)
            st = watcher.request(wire.DaqStatus(id=0))
            assert st["running"] is False
            assert st["watchdog"]["trips"] == 1
            assert daq.link.heartbeat_alive  # the process and its heartbeat thread lived
            assert daq.link.heartbeats_withheld > 0
            assert time.monotonic() - frozen_at < bound_s
        finally:
            watcher.close(release=False)


def test_without_progress_watch_the_heartbeat_keeps_the_lease() -> None:
    """The same frozen loop on an idle-style session (watch_progress(None)): the free-running
    heartbeat keeps the lease, so the output stays driven (why the watch exists)."""
    cfg = RigConfig()
    with ThreadedRig(cfg, "realtime", plant_factory=linear_factory) as tr, \
            TwinDaq(tr.endpoints, cfg) as daq:
        watcher = _watcher(tr)
        try:
            daq.watch_progress(0.2)
            daq.watch_progress(None)
            _drive_and_freeze(daq)
            played = tr.rig.samples_played
            wd = cfg.watchdog
            # one second of the rig's sample clock, far past timeout + ramp
            wait_until(lambda: tr.rig.samples_played - played >= 100_000, timeout_s=20.0)
            st = watcher.request(wire.DaqStatus(id=0))
            assert st["running"] is True and st["watchdog"]["trips"] == 0
            assert st["ao_v"]["ao0"] == pytest.approx(3.0, abs=0.002)
            assert daq.link.heartbeats_withheld == 0
            assert wd.timeout_s + wd.ramp_s < 1.0
        finally:
            watcher.close(release=False)


def test_watch_progress_refuses_a_bad_timeout(fast_rig: ThreadedRig) -> None:
    with TwinDaq(fast_rig.endpoints, fast_rig.server.config) as daq:
        for bad in (0.0, -1.0, float("nan")):
            with pytest.raises(LimitError, match="watch_progress"):
                daq.watch_progress(bad)
        assert daq.link.progress_timeout_s is None


# ---------------------------------------------------------------- 4: close and release ramp


def test_close_ramps_a_held_write_to_zero_before_releasing(fast_rig: ThreadedRig) -> None:
    daq = TwinDaq(fast_rig.endpoints, fast_rig.server.config)
    daq.connect()
    daq.write_ao_v("ao0", 3.0)
    assert fast_rig.rig.ao_v()["ao0"] == pytest.approx(3.0, abs=0.002)
    daq.close()
    assert fast_rig.rig.ao_v()["ao0"] == 0.0
    assert fast_rig.server.release_ramps == 0  # the client ramped it; the rig had nothing to do
    assert fast_rig.rig.watchdog.trips == 0


def test_close_ramps_the_end_of_a_waveform_within_the_slew_limit() -> None:
    # a slow slew limit: 60 V (3 V AO x 20) to 0 V at 300 V/s takes 0.2 s
    cfg = RigConfig.model_validate({"hal": {"max_slew_v_per_s": 300.0}})
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr:
        daq = TwinDaq(tr.endpoints, cfg)
        daq.connect()
        rise = np.linspace(0.0, 3.0, 30_000)  # 0.3 s at 100 kS/s: 200 V/s
        daq.load_waveform(rise)
        daq.start()
        while daq.read_block(timeout_s=5.0) is not None:
            pass
        st = daq.status()
        assert not st.running and st.ao_v["ao0"] == pytest.approx(3.0, abs=0.002)
        ramps: list[float] = []
        real_safe_stop = daq.safe_stop

        def recorded(ramp_s: float = 0.05) -> None:
            ramps.append(ramp_s)
            real_safe_stop(ramp_s)

        daq.safe_stop = recorded  # type: ignore[method-assign]
        daq.close()
        assert ramps == [pytest.approx(60.0 / 300.0, rel=0.01)]
        assert tr.rig.ao_v()["ao0"] == 0.0
        assert tr.server.release_ramps == 0


def test_close_at_zero_sends_no_safe_stop(fast_rig: ThreadedRig) -> None:
    daq = TwinDaq(fast_rig.endpoints, fast_rig.server.config)
    daq.connect()
    calls: list[float] = []
    daq.safe_stop = lambda ramp_s=0.05: calls.append(ramp_s)  # type: ignore[method-assign]
    daq.close()
    assert calls == []


def _raw_controller(tr: ThreadedRig) -> TwinLink:
    """A controlling client without TwinDaq's close logic (or one that forgot it); it
    heartbeats, so only its release can end its lease here."""
    link = TwinLink("raw", f"tcp://127.0.0.1:{tr.endpoints.daq_port}", timeout_s=3.0)
    assert link.open(want_control=True)["controller"] is True
    link.start_heartbeat(tr.server.config.watchdog.heartbeat_period_s)
    return link


def test_releasing_the_lease_with_the_output_driven_ramps_it_to_zero(
        fast_rig: ThreadedRig) -> None:
    link = _raw_controller(fast_rig)
    link.request(wire.DaqWriteAo(id=0, channel="ao0", voltage_v=3.0))
    watcher = _watcher(fast_rig)
    try:
        assert _ao0(watcher) == pytest.approx(3.0, abs=0.002)
        watcher.request(wire.Release(id=0))  # a watcher's release changes nothing
        assert _ao0(watcher) == pytest.approx(3.0, abs=0.002)
        assert fast_rig.server.release_ramps == 0
        link.request(wire.Release(id=0))
        assert _ao0(watcher) == 0.0
        assert fast_rig.server.release_ramps == 1
        assert watcher.request(wire.DaqStatus(id=0))["watchdog"]["trips"] == 0
    finally:
        watcher.close(release=False)
        link.close(release=False)


def test_releasing_the_lease_while_a_waveform_plays_stops_it_at_zero() -> None:
    cfg = RigConfig()
    with ThreadedRig(cfg, "realtime", plant_factory=linear_factory) as tr:
        link = _raw_controller(tr)
        try:
            link.request(wire.DaqLoadWaveform(id=0), [HOLD_3V[:, None].copy()])
            link.request(wire.DaqStart(id=0))
            wait_until(lambda: tr.rig.ao_v()["ao0"] > 2.9, timeout_s=10.0)
            link.request(wire.Release(id=0))
            st = link.request(wire.DaqStatus(id=0))
            assert st["running"] is False and st["ao_v"]["ao0"] == 0.0
            assert tr.server.release_ramps == 1
        finally:
            link.close(release=False)


def test_releasing_an_idle_lease_at_zero_simulates_nothing(fast_rig: ThreadedRig) -> None:
    link = _raw_controller(fast_rig)
    index = fast_rig.rig.rig_sample_index
    link.request(wire.Release(id=0))
    assert fast_rig.server.release_ramps == 0
    assert fast_rig.rig.rig_sample_index == index  # no ramp simulated: runs stay bit-exact
    link.close(release=False)


# ---------------------------------------------------------------- 6: bounded client memory


class _Recorder:
    """Stands in for the link: counts uploads, keeps nothing of them."""

    def __init__(self) -> None:
        self.uploads: list[tuple[bool, int]] = []

    def __call__(self, msg: wire.Request, arrays: list[np.ndarray] | None = None,
                 timeout_s: float | None = None, *, as_holder: bool = True) -> dict[str, Any]:
        assert isinstance(msg, wire.DaqLoadWaveform) and arrays is not None
        self.uploads.append((msg.append, int(arrays[0].shape[0])))
        return {"total_samples": 0}


def _offline_daq(monkeypatch: pytest.MonkeyPatch, **hal: float) -> tuple[TwinDaq, _Recorder]:
    cfg = RigConfig.model_validate({"hal": hal}) if hal else RigConfig()
    daq = TwinDaq(EndpointsConfig(), cfg)
    rec = _Recorder()
    monkeypatch.setattr(daq.link, "request", rec)
    return daq, rec


def test_load_memory_is_bounded_by_the_chunk_not_the_waveform(
        monkeypatch: pytest.MonkeyPatch) -> None:
    daq, rec = _offline_daq(monkeypatch)
    chunk_bytes = UPLOAD_CHUNK_SAMPLES * 8
    peaks = {}
    for n_chunks in (4, 16):
        t = np.arange(n_chunks * UPLOAD_CHUNK_SAMPLES) / 1e5
        wave = 2.0 + np.sin(2 * np.pi * 10.0 * t)  # 4 and 16 chunks of float64 (8 and 32 MiB)
        tracemalloc.start()
        try:
            daq.load_waveform(wave)
            peaks[n_chunks] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert [n for _, n in rec.uploads] == [UPLOAD_CHUNK_SAMPLES] * n_chunks
        rec.uploads.clear()
        del wave, t
    # a few chunks' worth of temporaries, whatever the length (was several whole waveforms)
    assert peaks[4] < 6 * chunk_bytes and peaks[16] < 6 * chunk_bytes, peaks
    assert daq._last_ao_v is not None and daq._last_ao_v.shape == (1,)


def test_slew_is_checked_across_chunk_junctions_and_a_refusal_sends_nothing(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # 1e6 V/s at 100 kS/s: 10 V of PZT (0.5 V AO) per sample at most
    daq, rec = _offline_daq(monkeypatch, max_slew_v_per_s=1e6)
    n = 2 * UPLOAD_CHUNK_SAMPLES + 10
    wave = np.zeros(n)
    wave[UPLOAD_CHUNK_SAMPLES:] = 1.0  # a 20 V step exactly at the first chunk boundary
    with pytest.raises(LimitError, match="slew"):
        daq.load_waveform(wave)
    assert rec.uploads == []  # checked in full before anything was sent
    # streamed: the junction to the previous load is checked against its last sample only
    daq.load_waveform(np.zeros(1000))
    with pytest.raises(LimitError, match="slew"):
        daq.load_waveform(np.ones(1000), append=True)
    daq.load_waveform(np.linspace(0.0, 0.4, 1000), append=True)  # 8 mV of PZT a sample
    assert rec.uploads == [(False, 1000), (True, 1000)]


# ------------------------------------------------- a timed-out request stays out of a later rig


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_timed_out_command_never_reaches_a_rig_that_binds_the_address_later() -> None:
    """A command sent while the rig is away times out, and is then dropped with its socket:
    a rig that binds the address afterwards (restarted on the same port) never receives it —
    ZeroMQ would otherwise deliver it there, and a stale write would drive the stage. The link
    goes on working on a new socket."""
    port = _free_port()
    link = TwinLink("daq", f"tcp://127.0.0.1:{port}", timeout_s=0.3)
    link._sock = link.socket()  # opened by hand: no rig is there to answer a hello
    with pytest.raises(DeviceTimeout):
        link.request(wire.DaqWriteAo(id=0, channel="ao0", voltage_v=1.0))
    ctx = zmq.Context.instance()
    rig = ctx.socket(zmq.ROUTER)
    rig.setsockopt(zmq.LINGER, 0)
    rig.bind(f"tcp://127.0.0.1:{port}")
    try:
        # ZeroMQ reconnects every 0.1 s: a queued message would arrive well within this
        assert not rig.poll(1000, zmq.POLLIN), "the timed-out command reached the new rig"
        got: list[str] = []

        def answer() -> None:
            if rig.poll(3000, zmq.POLLIN):
                identity, *frames = rig.recv_multipart()
                mtype, header, _ = wire.decode(frames)
                got.append(mtype)
                rig.send_multipart([identity, *wire.ok(header.id, {"pong": True})])

        th = threading.Thread(target=answer)
        th.start()
        assert link.request(wire.DaqStatus(id=0), timeout_s=3.0) == {"pong": True}
        th.join(5.0)
        assert got == [wire.TYPE_OF[wire.DaqStatus]]
    finally:
        rig.close(linger=0)
        link.close(release=False)
