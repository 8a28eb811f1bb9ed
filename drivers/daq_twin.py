"""``TwinDaq``: the Daq interface over ZeroMQ to the DAQ twin (or to a myRIO service that speaks
the same wire protocol: swapping twin for hardware is a change of address).

Also :class:`TwinLink`, the request/reply link every twin client uses: a DEALER socket (so a lost
reply never wedges it), request ids matched to replies, bounded waits, typed errors, the
session token that identifies this client's control lease, and a background heartbeat on its own
socket. Thread-safety: a link serialises its requests with a lock; the heartbeat thread never
touches the request socket.
"""

from __future__ import annotations

import contextlib
import enum
import itertools
import logging
import math
import secrets
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import zmq
import zmq.auth

from drivers import wire
from drivers.config import EndpointsConfig, HalLimits, RigConfig
from drivers.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    LimitError,
    NotConnected,
    NotController,
    ProtocolError,
    StreamError,
    StreamStalled,
)
from drivers.interfaces import AcquisitionConfig, AiBlock, ChannelRange, DaqStatus

#: Samples per waveform upload message (chunked so no message nears MAX_MESSAGE_BYTES).
UPLOAD_CHUNK_SAMPLES = 262_144
#: Blocks of credit granted at start in fast pace (the window the rig may run ahead).
CREDIT_WINDOW_BLOCKS = 16
#: Request timeout once the heartbeat has declared the link lost (fail fast, still recover).
LOST_LINK_TIMEOUT_S = 0.5
#: Shortest ramp to 0 V when a session closes with the output driven, s (TwinDaq.close()).
CLOSE_RAMP_S = 0.05

log = logging.getLogger(__name__)


class _Lease(enum.Enum):
    TIMEOUT = "the lease timeout"


#: ``TwinDaq.watch_progress()``'s default: the rig's lease timeout (its hello's lease_timeout_s).
LEASE_TIMEOUT: Final = _Lease.TIMEOUT


@dataclass(frozen=True)
class CurveClientKeys:
    """CurveZMQ keys of a client: the server's public key and this client's key pair (z85)."""

    server_public: bytes
    public: bytes
    secret: bytes

    @classmethod
    def from_config(cls, config: RigConfig) -> CurveClientKeys | None:
        """Load keys named in [security] (None when keys_dir is empty)."""
        d = config.security.keys_path()
        if d is None:
            return None
        server_pub, _ = zmq.auth.load_certificate(str(d / f"{config.security.server_key}.key"))
        pub, sec = zmq.auth.load_certificate(str(d / f"{config.security.client_key}.key_secret"))
        if sec is None:
            raise ValueError(f"{d}: {config.security.client_key}.key_secret holds no secret key")
        return cls(server_pub, pub, sec)

    @classmethod
    def from_files(cls, keys_dir: str | Path, server: str = "server", client: str = "client") -> CurveClientKeys:
        d = Path(keys_dir)
        server_pub, _ = zmq.auth.load_certificate(str(d / f"{server}.key"))
        pub, sec = zmq.auth.load_certificate(str(d / f"{client}.key_secret"))
        assert sec is not None
        return cls(server_pub, pub, sec)

    def apply(self, s: zmq.Socket[Any]) -> None:
        s.curve_serverkey = self.server_public
        s.curve_publickey = self.public
        s.curve_secretkey = self.secret


def _error_from(device: str, request: str, code: str, message: str) -> DeviceError:
    """The typed exception for an ``error`` reply's code."""
    if code == wire.E_LIMIT:
        return LimitError(device, request, message)
    if code == wire.E_NOT_CONTROLLER:
        return NotController(device, request, message)
    if code in (wire.E_MALFORMED, wire.E_VERSION, wire.E_UNKNOWN, wire.E_OVERSIZED):
        return ProtocolError(device, request, f"{code}: {message}")
    if code == wire.E_FAULT:
        return DeviceFault(device, request, message)
    if code == "stream":
        return StreamError(device, request, message)
    return DeviceError(device, request, message, code=code)


class TwinLink:
    """Request/reply over a DEALER socket to one twin endpoint, with an optional heartbeat."""

    def __init__(self, device: str, address: str, *, session: str | None = None,
                 timeout_s: float = 5.0, curve: CurveClientKeys | None = None,
                 context: zmq.Context[Any] | None = None, client: str = "stagelab") -> None:
        self.device = device
        self.address = address
        self.session = session or secrets.token_hex(16)
        self.timeout_s = timeout_s
        self.curve = curve
        self.client = client
        self._ctx = context or zmq.Context.instance()
        self._sock: zmq.Socket[Any] | None = None
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self.hello: dict[str, Any] = {}
        #: heartbeat state: last reply time (monotonic), consecutive misses, controller flag
        self.last_heartbeat_ok = 0.0
        self.heartbeat_misses = 0
        #: heartbeat timing: last send (monotonic), longest interval between sends, longest
        #: round trip (diagnostics for the lease margin; benchmarks/load.py reports them)
        self.last_heartbeat_sent = 0.0
        self.heartbeat_max_interval_s = 0.0
        self.heartbeat_max_rtt_s = 0.0
        self.controller = False
        self.link_lost = False
        #: why the heartbeat thread ended other than by stop_heartbeat() ("" while it runs or
        #: was stopped): the link is then lost for good until open() (reconnect)
        self.heartbeat_error = ""
        #: progress watch (watch_progress): heartbeats are sent only while progress() was
        #: called within this many seconds; None = free-running. Heartbeats withheld so far.
        self.progress_timeout_s: float | None = None
        self.last_progress = 0.0
        #: monotonic start of the holder's command now waiting on the rig (None: none)
        self._holder_request_since: float | None = None
        self.heartbeats_withheld = 0

    def socket(self) -> zmq.Socket[Any]:
        s = self._ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.MAXMSGSIZE, wire.MAX_MESSAGE_BYTES)
        if self.curve is not None:
            self.curve.apply(s)
        s.connect(self.address)
        return s

    def open(self, want_control: bool = True) -> dict[str, Any]:
        """Connect and say hello; return the hello result (device, pace, controller, ...)."""
        if self._sock is None:
            self._sock = self.socket()
        if self._hb_thread is not None and not self._hb_thread.is_alive():
            self._hb_thread = None  # ended on an error: start_heartbeat() starts a new one
        self.heartbeat_error = ""
        self.link_lost = False
        self.hello = self.request(wire.Hello(id=0, client=self.client, want_control=want_control))
        self.controller = bool(self.hello.get("controller"))
        return self.hello

    def close(self, release: bool = True) -> None:
        """Stop the heartbeat, release the lease (if asked) and close the socket."""
        self.stop_heartbeat()
        self.progress_timeout_s = None
        if self._sock is not None:
            if release and not self.link_lost:
                try:
                    self.request(wire.Release(id=0), timeout_s=0.5)
                except (DeviceTimeout, NotConnected):
                    pass  # closing anyway: the lease then expires by itself
            self._sock.close(linger=0)
            self._sock = None

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def request(self, msg: wire.Request, arrays: list[np.ndarray] | None = None,
                timeout_s: float | None = None, *, as_holder: bool = True) -> dict[str, Any]:
        """Send one request and return the ok result; raise the typed error of an error reply.

        as_holder=False sends it without this session's token, so it does not renew the lease
        (queries from any thread: only the heartbeat and the loop's own commands keep it).
        """
        return self.request_full(msg, arrays, timeout_s, as_holder=as_holder)[0]

    def request_full(self, msg: wire.Request, arrays: list[np.ndarray] | None = None,
                     timeout_s: float | None = None, *, as_holder: bool = True
                     ) -> tuple[dict[str, Any], list[np.ndarray]]:
        name = wire.TYPE_OF[type(msg)]
        if self._sock is None:
            raise NotConnected(self.device, name)
        if self.heartbeat_error:  # nothing renews the lease any more: the session is over
            raise NotConnected(self.device, name, f"heartbeat stopped ({self.heartbeat_error}); "
                               "the rig's watchdog ends the session: reconnect")
        arrs = arrays or []
        wait_s = self.timeout_s if timeout_s is None else timeout_s
        if self.link_lost:  # the heartbeat says the rig is gone: fail fast
            wait_s = min(wait_s, LOST_LINK_TIMEOUT_S)
        with self._lock, self._in_flight(as_holder):
            rid = next(self._ids)
            upd: dict[str, Any] = {"id": rid, "session": self.session if as_holder else "",
                                   "arrays": tuple(wire.array_meta(a) for a in arrs)}
            frames = wire.encode(msg.model_copy(update=upd), arrs)
            self._sock.send_multipart(frames, copy=len(frames) <= 2)
            t_sent = time.monotonic()
            deadline = t_sent + wait_s
            capped = self.link_lost
            while True:
                now = time.monotonic()
                if self.link_lost and not capped:  # lost while waiting: do not wait it all out
                    capped = True
                    deadline = min(deadline, now + LOST_LINK_TIMEOUT_S)
                left_ms = int((deadline - now) * 1000)
                if left_ms <= 0:
                    waited = f"no reply from {self.address} within {now - t_sent:.2f} s"
                    # A request that timed out must not reach a rig later: ZeroMQ keeps it
                    # queued while the peer is away and delivers it to whatever binds the
                    # address next (a restarted rig), where a stale command would be obeyed
                    # — a write or a waveform would drive the stage, any command would claim
                    # the lease from the session that reconnects. The socket and its queue
                    # are dropped; the next request goes out on a new one.
                    self._sock.close(linger=0)
                    self._sock = self.socket()
                    if self.link_lost:  # the heartbeat agrees: the rig is gone, not just slow
                        raise NotConnected(self.device, name, f"{waited}; heartbeat lost")
                    raise DeviceTimeout(self.device, name, waited)
                if not self._sock.poll(min(left_ms, 50), zmq.POLLIN):
                    continue
                reply = self._sock.recv_multipart()
                try:
                    rtype, header, rarrays = wire.decode(reply)
                except wire.WireError as err:
                    raise ProtocolError(self.device, name, str(err)) from None
                rh_id = getattr(header, "id", None)
                if rh_id != rid:
                    continue  # a late reply to an earlier, timed-out request: skip it
                if isinstance(header, wire.Error):
                    raise _error_from(self.device, name, header.code, header.message)
                if not isinstance(header, wire.Ok):
                    raise ProtocolError(self.device, name, f"unexpected reply type {rtype}")
                return dict(header.result), [np.array(a) for a in rarrays]

    # -- heartbeat
    def start_heartbeat(self, period_s: float, miss_limit: int = 3) -> None:
        """Heartbeat every period_s on a socket of its own; miss_limit misses → link_lost."""
        if self._hb_thread is not None and self._hb_thread.is_alive():
            return
        self._hb_stop.clear()
        self.heartbeat_error = ""
        self.last_heartbeat_sent = 0.0
        self._hb_thread = threading.Thread(target=self._heartbeat, args=(period_s, miss_limit),
                                           name=f"{self.device}-heartbeat", daemon=True)
        self._hb_thread.start()

    def stop_heartbeat(self) -> None:
        if self._hb_thread is not None:
            self._hb_stop.set()
            self._hb_thread.join(5.0)
            self._hb_thread = None

    @property
    def heartbeat_alive(self) -> bool:
        return self._hb_thread is not None and self._hb_thread.is_alive()

    # -- lease renewal from the control loop's progress
    def watch_progress(self, timeout_s: float | None) -> None:
        """Renew the lease only while progress() is called (timeout_s > 0), or always (None).

        While set, a heartbeat falls due but is sent only if progress() was called within the
        last timeout_s (monotonic): a control loop that freezes stops calling it, the heartbeats
        stop, and the rig's watchdog trips after its lease timeout although this process and
        its heartbeat thread live. Counts as progress itself (the window starts now).
        """
        if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
            raise LimitError(self.device, "watch_progress", f"timeout_s of {timeout_s!r} is not "
                             "a positive number of seconds (None: free-running)")
        self.last_progress = time.monotonic()
        self.progress_timeout_s = timeout_s

    def progress(self) -> None:
        """The control loop made progress (call it once per block, or more often)."""
        self.last_progress = time.monotonic()

    @contextlib.contextmanager
    def _in_flight(self, as_holder: bool) -> Iterator[None]:
        """Mark a holder's command as waiting on the rig (see _progress_stale)."""
        if not as_holder:
            yield
            return
        self._holder_request_since = time.monotonic()
        try:
            yield
        finally:
            self._holder_request_since = None
            self.last_progress = max(self.last_progress, time.monotonic())

    def _progress_stale(self, now: float) -> bool:
        """The loop made no progress within the window, and is not waiting on the rig.

        A command of the holder's in flight (a load the rig is slow to take) is the loop
        waiting on the rig, not a frozen loop: the heartbeats go on until its own request
        timeout, which then fails it (DeviceTimeout) and the engine's safe stop follows.
        """
        limit = self.progress_timeout_s
        if limit is None or now - self.last_progress <= limit:
            return False
        since = self._holder_request_since
        return since is None or now - since > self.timeout_s

    def _heartbeat(self, period_s: float, miss_limit: int) -> None:
        """The heartbeat thread: any end other than stop_heartbeat() marks the link lost.

        An exception (a ZMQ error, a bug) is recorded in heartbeat_error and logged, and every
        request then fails fast with NotConnected: nothing renews the lease any more, so the
        rig's watchdog will end the session, and no caller must wait for that unawares.
        """
        try:
            self._heartbeat_loop(period_s, miss_limit)
        except Exception as exc:  # any end of the thread must be reported, whatever it was
            self.heartbeat_error = f"{type(exc).__name__}: {exc}"
            log.error("%s heartbeat thread ended: %s", self.device, self.heartbeat_error)
        finally:
            if not self._hb_stop.is_set():
                if not self.heartbeat_error:
                    self.heartbeat_error = "the heartbeat thread ended"
                self.link_lost = True

    def _heartbeat_loop(self, period_s: float, miss_limit: int) -> None:
        """Send a heartbeat every period_s, on a fixed schedule, until stop_heartbeat().

        Runs on its own daemon thread and socket, so a consumer that is busy, blocked or slow in
        a callback does not delay it. The schedule does not wait on replies: a heartbeat is due
        period_s after the previous one was due (a reply that comes late, or not at all, only
        counts as a miss), so the rig sees one every period_s plus this thread's wake-up jitter,
        well inside its lease timeout (≥ 2 periods, configs' [watchdog]). Under watch_progress a
        heartbeat whose loop made no progress within the window is withheld (not a miss).
        """
        s = self.socket()
        try:
            rid = 0
            due = time.monotonic() + period_s
            while not self._hb_stop.wait(max(0.0, due - time.monotonic())):
                sent = time.monotonic()
                due += period_s
                if due <= sent:  # woke a whole period late: resume the schedule from now
                    due = sent + period_s
                if self._progress_stale(sent):
                    self.heartbeats_withheld += 1  # the loop is stuck: let the lease lapse
                    continue
                rid += 1
                if self.last_heartbeat_sent:
                    self.heartbeat_max_interval_s = max(self.heartbeat_max_interval_s,
                                                        sent - self.last_heartbeat_sent)
                self.last_heartbeat_sent = sent
                s.send_multipart(wire.encode(wire.Heartbeat(id=rid, session=self.session)))
                got = False
                # wait for this heartbeat's reply until the next one is due
                while (left := due - time.monotonic()) > 0 and s.poll(int(left * 1000) + 1):
                    try:
                        _, header, _ = wire.decode(s.recv_multipart())
                    except wire.WireError:
                        continue  # a garbled heartbeat reply counts as a miss
                    if isinstance(header, wire.Ok) and header.id == rid:
                        got = True
                        self.controller = bool(header.result.get("controller"))
                        break
                if got:
                    self.heartbeat_misses = 0
                    self.last_heartbeat_ok = time.monotonic()
                    self.heartbeat_max_rtt_s = max(self.heartbeat_max_rtt_s,
                                                   self.last_heartbeat_ok - sent)
                    self.link_lost = False  # the rig answers (again)
                else:
                    self.heartbeat_misses += 1
                    if self.heartbeat_misses >= miss_limit:
                        self.link_lost = True
        finally:
            s.close(linger=0)


class TwinDaq:
    """The Daq interface (drivers/interfaces.py) over ZeroMQ to the DAQ twin.

    Parameters: endpoints (the rig's), config (for the HAL limits, the amplifier gain and the
    heartbeat period; default configs' values), name, timeout_s (request timeout), curve keys.
    The HAL checks every AO command against [hal] (PZT voltage = AO × gain, slew) before it is
    sent; the twin then checks it again against the DAQ's own ranges.
    """

    def __init__(self, endpoints: EndpointsConfig, config: RigConfig | None = None, *,
                 name: str = "daq", timeout_s: float = 5.0, curve: CurveClientKeys | None = None,
                 session: str | None = None, context: zmq.Context[Any] | None = None,
                 stream_queue_blocks: int = 1000) -> None:
        self.name = name
        #: AI blocks this client queues before the rig's sends back up (realtime: then drops)
        self.stream_queue_blocks = stream_queue_blocks
        self.config = config or RigConfig()
        self.endpoints = endpoints
        self._ctx = context or zmq.Context.instance()
        self.link = TwinLink(name, f"tcp://{endpoints.host}:{endpoints.daq_port}", session=session,
                             timeout_s=timeout_s, curve=curve, context=self._ctx)
        self._stream: zmq.Socket[Any] | None = None
        self.acq = AcquisitionConfig(sample_rate_hz=self.config.sim.sample_rate_hz,
                                     block_samples=self.config.sim.block_samples)
        self.pace = "realtime"
        #: the server honours load_waveform(final=True) (its hello says load_final)
        self.load_marks_final = False
        self._ranges: dict[tuple[str, str], ChannelRange] = {}
        self._expect_seq = 0
        self._expect_index = 0
        self._ended = True
        #: the reason of the last waveform's end block (complete, underflow, watchdog, ...)
        self.end_reason = ""
        self._last_ao_v: np.ndarray | None = None
        #: stream counters since connect: samples received, lost (gaps), duplicated
        self.received_samples = 0
        self.lost_samples = 0
        self.duplicated_samples = 0

    # ------------------------------------------------------------ lifecycle -------------------
    def connect(self) -> None:
        hello = self.link.open(want_control=True)
        self.pace = str(hello.get("pace", "realtime"))
        self.load_marks_final = bool(hello.get("load_final", False))
        if not self.link.controller:
            self.link.close(release=False)
            raise NotController(self.name, "connect")
        self.acq = AcquisitionConfig(float(hello["sample_rate_hz"]), tuple(hello["ao_channels"]),
                                     tuple(hello["ai_channels"]), int(hello["block_samples"]))
        if self._stream is not None:  # a reconnect: the old stream socket goes first
            self._stream.close(linger=0)
            self._stream = None
        s = self._ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVHWM, self.stream_queue_blocks)
        s.setsockopt(zmq.MAXMSGSIZE, wire.MAX_MESSAGE_BYTES)
        if self.link.curve is not None:
            self.link.curve.apply(s)
        s.connect(f"tcp://{self.endpoints.host}:{self.endpoints.daq_stream_port}")
        self._stream = s
        self._grant(0)  # registers this socket as the stream's consumer
        self.link.progress_timeout_s = None  # an idle session: the heartbeat runs free
        self.link.start_heartbeat(self.config.watchdog.heartbeat_period_s)

    def close(self) -> None:
        """Bring the output to 0 V, release control and close the sockets.

        A waveform still playing, or an AO channel held away from 0 V (a waveform that ended
        high, a write_ao_v), is safe-stopped first: ramped to 0 V within the slew and current
        limits (close_ramp_s). Releasing the lease disarms the rig's watchdog, so a released
        session must never leave the output driven (the rig ramps on release too, as a second
        layer). With the link lost nothing is sent: the watchdog ramps the output.
        """
        if self.link.connected and not self.link.link_lost:
            try:
                st = self.link.request(wire.DaqStatus(id=0), timeout_s=1.0, as_holder=False)
                ao_v = {str(k): float(v) for k, v in st["ao_v"].items()}
                if st["running"] or self._driven(ao_v):
                    self.safe_stop(ramp_s=self.close_ramp_s(ao_v))
            except DeviceError as exc:
                # the rig is gone or refuses: its watchdog ramps the output anyway
                log.warning("%s: no safe stop at close: %s", self.name, exc)
        self.link.close()
        if self._stream is not None:
            self._stream.close(linger=0)
            self._stream = None

    def __enter__(self) -> TwinDaq:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _driven(self, ao_v: dict[str, float]) -> bool:
        """Any AO channel away from 0 V by more than one converter step (the code nearest 0 V of
        a ±10 V channel is half a step off)."""
        for ch, v in ao_v.items():
            try:
                lsb = self.config.daq.ao_range(ch).lsb_v
            except (KeyError, ValueError):
                lsb = 0.0  # a channel this config does not know: any offset counts
            if abs(v) > lsb:
                return True
        return False

    def close_ramp_s(self, ao_v: dict[str, float]) -> float:
        """Ramp time from these AO values to 0 V within the HAL's slew limit and the amplifier's
        current limit into the stack (dV/dt ≤ I / C), at least CLOSE_RAMP_S, at most 10 s."""
        amp = self.config.amplifier
        gain = float(getattr(amp, "gain_v_per_v", 20.0))
        current_a = min(self.config.hal.max_current_a, float(getattr(amp, "current_limit_a", 1e9)))
        slew = min(self.config.hal.max_slew_v_per_s,
                   current_a / float(getattr(amp, "pzt_capacitance_f", 1e-6)))
        pzt_v = max((abs(v) * gain for v in ao_v.values()), default=0.0)
        return min(10.0, max(CLOSE_RAMP_S, pzt_v / slew))

    # ------------------------------------------------------------ progress (ProgressWatched) --
    def watch_progress(self, timeout_s: float | None | _Lease = LEASE_TIMEOUT) -> None:
        """While a run drives: keep the rig's lease alive only while the loop calls progress().

        timeout_s: seconds without progress() after which heartbeats stop (the rig's watchdog
        then trips after its own lease timeout: a frozen loop reaches 0 V within about
        timeout_s + lease timeout + ramp); LEASE_TIMEOUT (the default) = the lease timeout the
        rig's hello gave; None = free-running (an idle session, as after connect()).
        Queries (status, read_ai_v, ranges) never renew the lease, from whichever thread, so
        a console polling status cannot keep a frozen loop's lease alive.
        """
        if timeout_s is LEASE_TIMEOUT:
            timeout_s = float(self.link.hello.get("lease_timeout_s",
                                                  self.config.watchdog.timeout_s))
        assert not isinstance(timeout_s, _Lease)
        self.link.watch_progress(timeout_s)

    def progress(self) -> None:
        """The control loop made progress: the next heartbeat may go (see watch_progress)."""
        self.link.progress()

    def abandon(self) -> None:
        """Drop the link without releasing control (tests: a client that crashed)."""
        self.link.close(release=False)
        if self._stream is not None:
            self._stream.close(linger=0)
            self._stream = None

    # ------------------------------------------------------------ ranges and config -----------
    def _range(self, direction: str, channel: str) -> ChannelRange:
        key = (direction, channel)
        if key not in self._ranges:
            r = self.link.request(wire.DaqRange(id=0, channel=channel, direction=direction),  # type: ignore[arg-type]
                                  as_holder=False)
            self._ranges[key] = ChannelRange(float(r["low_v"]), float(r["high_v"]), int(r["bits"]))
        return self._ranges[key]

    def ai_range(self, channel: str) -> ChannelRange:
        return self._range("ai", channel)

    def ao_range(self, channel: str) -> ChannelRange:
        return self._range("ao", channel)

    def configure(self, config: AcquisitionConfig) -> None:
        self.link.request(wire.DaqConfigure(id=0, sample_rate_hz=config.sample_rate_hz,
                                            ao_channels=config.ao_channels,
                                            ai_channels=config.ai_channels,
                                            block_samples=config.block_samples))
        self.acq = config

    # ------------------------------------------------------------ HAL limits ------------------
    def _hal_check(self, request: str, ao_v: np.ndarray, prev: np.ndarray | None) -> None:
        """PZT voltage = AO × gain must stay in [pzt_min_v, pzt_max_v]; slew ≤ max_slew_v_per_s.

        prev: the AO sample played just before ao_v (the previous chunk's last), or None: the
        slew across the junction needs only that one sample, so a long waveform is checked one
        chunk at a time with bounded memory.
        """
        hal: HalLimits = self.config.hal
        amp_col = (self.acq.ao_channels.index(self.config.daq.amplifier_ao_channel)
                   if self.config.daq.amplifier_ao_channel in self.acq.ao_channels else -1)
        if amp_col < 0:
            return
        gain = float(getattr(self.config.amplifier, "gain_v_per_v", 20.0))
        pzt_v = ao_v[:, amp_col] * gain
        if not np.all(np.isfinite(pzt_v)):
            raise LimitError(self.name, request, "waveform holds non-finite samples")
        lo, hi = float(pzt_v.min()), float(pzt_v.max())
        if lo < hal.pzt_min_v or hi > hal.pzt_max_v:
            bad = lo if lo < hal.pzt_min_v else hi
            raise LimitError(self.name, request, f"PZT voltage of {bad:g} V (AO × {gain:g}) is not "
                             f"in range [{hal.pzt_min_v:g}, {hal.pzt_max_v:g}] V (hal limits)")
        steps = np.abs(np.diff(pzt_v)) if pzt_v.shape[0] > 1 else np.empty(0)
        if prev is not None:
            steps = np.append(steps, abs(pzt_v[0] - float(prev[amp_col]) * gain))
        if steps.shape[0]:
            slew = float(np.max(steps)) * self.acq.sample_rate_hz
            if slew > hal.max_slew_v_per_s:
                raise LimitError(self.name, request, f"PZT slew of {slew:.3g} V/s is not in range "
                                 f"[0, {hal.max_slew_v_per_s:.3g}] V/s (hal limits)")

    # ------------------------------------------------------------ single point ----------------
    def read_ai_v(self, channel: str) -> float:
        return float(self.link.request(wire.DaqReadAi(id=0, channel=channel),
                                       as_holder=False)["voltage_v"])

    def write_ao_v(self, channel: str, voltage_v: float) -> None:
        if channel in self.acq.ao_channels:
            row = np.zeros((1, len(self.acq.ao_channels)))
            row[0, self.acq.ao_channels.index(channel)] = voltage_v
            self._hal_check("write_ao", row, self._last_ao_v)
        self.link.request(wire.DaqWriteAo(id=0, channel=channel, voltage_v=voltage_v))

    # ------------------------------------------------------------ waveform --------------------
    def load_waveform(self, ao_v: np.ndarray, append: bool = False, final: bool = False) -> None:
        """Load (or append) an AO waveform, in chunks of UPLOAD_CHUNK_SAMPLES.

        final: nothing more is loaded after this for now (the end, or a pause boundary): the
        DAQ then ends the stream there as "complete" rather than flagging an underflow. Only
        sent to a server that honours it (`load_marks_final`, from its hello); refused with
        another, which would flag the intended end as an underflow regardless.

        Memory: the caller's array is read chunk by chunk (no whole-waveform copy, and the HAL
        check's temporaries are one chunk's); the only state kept between loads is the last AO
        sample (for the slew across the junction to the next chunk), so a client's memory does
        not grow with the length of a run. The whole load is checked before anything is sent:
        a refused waveform loads nothing.
        """
        if final and not self.load_marks_final:
            raise DeviceError(self.name, "load_waveform", "this DAQ server does not take a "
                              "final flag (no load_final in its hello)", code="not_available")
        src = np.asarray(ao_v)
        if src.ndim == 1:
            src = src[:, None]
        if src.ndim != 2 or src.shape[1] != len(self.acq.ao_channels):
            raise LimitError(self.name, "load_waveform", f"waveform of shape {np.shape(ao_v)} does "
                             f"not match (n, {len(self.acq.ao_channels)} AO channels)")
        n = int(src.shape[0])
        if n == 0:
            raise LimitError(self.name, "load_waveform", "the waveform holds no samples")
        if not append:
            self._last_ao_v = None
        prev = self._last_ao_v
        for i in range(0, n, UPLOAD_CHUNK_SAMPLES):  # check it all first, a chunk at a time
            chunk = np.ascontiguousarray(src[i:i + UPLOAD_CHUNK_SAMPLES], dtype=np.float64)
            self._hal_check("load_waveform", chunk, prev)
            prev = chunk[-1].copy()
        for i in range(0, n, UPLOAD_CHUNK_SAMPLES):
            chunk = np.ascontiguousarray(src[i:i + UPLOAD_CHUNK_SAMPLES], dtype=np.float64)
            last = i + UPLOAD_CHUNK_SAMPLES >= n
            self.link.request(wire.DaqLoadWaveform(id=0, append=append or i > 0,
                                                   final=final and last), [chunk])
            self._last_ao_v = chunk[-1].copy()

    def start(self, start_sample_index: int = 0) -> None:
        self._drain_stream()
        self.link.request(wire.DaqStart(id=0, start_sample_index=start_sample_index))
        self._expect_seq = 0
        self._expect_index = start_sample_index
        self._ended = False
        self.end_reason = ""
        if self.pace == "fast":
            self._grant(CREDIT_WINDOW_BLOCKS)

    def _grant(self, blocks: int) -> None:
        if self._stream is None:
            raise NotConnected(self.name, "credit")
        self._stream.send_multipart(wire.encode(wire.StreamCredit(session=self.link.session,
                                                                  blocks=blocks)))

    def _drain_stream(self) -> None:
        """Discard what is left of a previous waveform's stream (and idle heartbeats)."""
        if self._stream is None:
            raise NotConnected(self.name, "start")
        while self._stream.poll(0):
            self._stream.recv_multipart()

    def read_block(self, timeout_s: float = 1.0) -> AiBlock | None:
        """The next AI block; None once the waveform has ended. Gaps → lost_samples; duplicates
        or out-of-order blocks → StreamError; no block within timeout_s → StreamError."""
        if self._stream is None:
            raise NotConnected(self.name, "read_block")
        if self._ended:
            return None
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            # wait in slices, so a rig that died is reported within a heartbeat or two
            if left <= 0 or not self._stream.poll(int(min(left, 0.05) * 1000) + 1):
                if self.link.link_lost:
                    raise NotConnected(self.name, "read_block", "heartbeat lost: the rig does not answer")
                if left <= 0:
                    raise StreamStalled(self.name, "read_block", f"no AI block within "
                                        f"{timeout_s:g} s (stream stalled)")
                continue
            frames = self._stream.recv_multipart(copy=False)
            try:
                mtype, header, arrays = wire.decode([f.buffer for f in frames])
            except wire.WireError as err:
                raise ProtocolError(self.name, "read_block", str(err)) from None
            if isinstance(header, wire.StreamHeartbeat):
                continue
            if isinstance(header, wire.Error):
                raise _error_from(self.name, "read_block", header.code, header.message)
            if not isinstance(header, wire.AiBlockHeader):
                raise ProtocolError(self.name, "read_block", f"unexpected {mtype} on the stream")
            return self._accept(header, arrays)

    def _accept(self, h: wire.AiBlockHeader, arrays: list[np.ndarray]) -> AiBlock | None:
        if h.seq < self._expect_seq or h.first_sample_index < self._expect_index:
            self.duplicated_samples += h.n_samples
            raise StreamError(self.name, "read_block", f"duplicate or out-of-order block: seq "
                              f"{h.seq} (expected {self._expect_seq}), index {h.first_sample_index} "
                              f"(expected {self._expect_index})")
        lost = h.first_sample_index - self._expect_index
        self.lost_samples += lost
        self.received_samples += h.n_samples
        self._expect_seq = h.seq + 1
        self._expect_index = h.first_sample_index + h.n_samples
        if self.pace == "fast" and not h.end:
            self._grant(1)
        if h.end:
            self._ended = True
            self.end_reason = h.reason
            if h.n_samples == 0 and lost == 0 and not h.underflow:
                return None  # an end marker with nothing to report
            # (one that says underflow comes back as an empty block carrying the flag, so the
            # reader sees where the waveform ran dry, as with a last block of data)
        ai_codes, ao_codes = arrays
        data_v = wire.codes_to_volts_2d(ai_codes, h.ai_low_v, h.ai_lsb_v)
        ao_v = wire.codes_to_volts_2d(ao_codes, h.ao_low_v, h.ao_lsb_v)
        return AiBlock(first_sample_index=h.first_sample_index, seq=h.seq, data_v=data_v,
                       channels=h.ai_channels, lost_samples=lost, overflow=h.overflow or lost > 0,
                       underflow=h.underflow, ao_v=ao_v)

    def stop(self) -> None:
        self.link.request(wire.DaqStop(id=0))
        self._ended = True

    def safe_stop(self, ramp_s: float = 0.05) -> None:
        self.link.request(wire.DaqSafeStop(id=0, ramp_s=ramp_s))
        self._ended = True
        self._last_ao_v = None

    def status(self) -> DaqStatus:
        r = self.link.request(wire.DaqStatus(id=0), as_holder=False)
        detail = "link lost" if self.link.link_lost else ""
        wd = r.get("watchdog", {})
        if wd.get("trips"):
            detail = (detail + "; " if detail else "") + f"watchdog tripped {wd['trips']}×"
        return DaqStatus(running=bool(r["running"]), samples_played=int(r["samples_played"]),
                         samples_acquired=int(r["samples_acquired"]),
                         underflow=bool(r["underflow"]), overflow=bool(r["overflow"]),
                         ao_v={k: float(v) for k, v in r["ao_v"].items()},
                         controller=self.link.controller, detail=detail)

    def raw_status(self) -> dict[str, Any]:
        """The twin's full status reply (includes the watchdog record)."""
        return self.link.request(wire.DaqStatus(id=0), as_holder=False)
