"""The myRIO service: serves a real `Daq` (the FPGA) with the DAQ twin's wire protocol.

Run ON the myRIO (NI Linux Real-Time runs Python; it needs pyzmq, numpy, pydantic and nifpga):

    python -m drivers.myrio.service --rig rig.toml --myrio myrio.toml

and point the host's rig config at the myRIO's address: the host's `TwinDaq` (drivers/daq_twin.py)
then drives the hardware exactly as it drives the simulated rig's DAQ twin — swapping twin for
hardware is a change of address.

It speaks the same messages as sim_device/server.py's DAQ endpoints (docs/wire-protocol.md):
a ROUTER `daq` for requests (hello, heartbeat, release, daq.*) and a ROUTER `daq_stream` for the
AI blocks. It cannot reuse that server's loop (drivers never import sim_device, and that loop is
built around the simulated rig), so this is a small loop of its own with the same rules:

- every request gets exactly one reply (`ok`, or `error{code, message}`); malformed, unknown or
  wrong-version messages get an error and the service lives on;
- one controlling session (a lease renewed by every request and heartbeat, lost after
  `watchdog.timeout_s`); other sessions may query, commands get `not_controller`;
- **watchdog**: when the controlling session's lease expires while the output is live, the DAQ
  is `safe_stop`ped (AO ramped to 0 V over `watchdog.ramp_s`); a release by the controlling
  session while the output is live ramps it the same way (end block reason `released`);
- **final loads** (its hello says `load_final`), as the DAQ twin: the FPGA's clock stops when
  it has played every scan loaded (`ScanCount`); if the waveform was extended while it played (a
  streamed waveform) and the last chunk was not marked `final`, that end is an AO underflow (the
  client's appends came too late): the end marker says `underflow` (reason and flag) and
  `daq.status` `underflow` until the next start. Marked `final`, or never appended to, it is
  `complete`;
- **realtime only**: the FPGA's sample clock does not wait for anyone, so blocks are forwarded as
  the FIFO delivers them; a block the consumer cannot take is dropped and counted, and the next
  block says `overflow` (the first_sample_index gap says how much). Scans the FPGA itself lost
  show the same way;
- loopback unless [security] names CurveZMQ server keys and an allow-list of client keys;
- **bounded memory**: the service keeps no copy of the waveform (the AO codes of each block come
  from the block's `ao_v`, the scans the backend says it played; only the waveform's end index
  is counted here); `FpgaDaq` holds it as a queue of chunks, played chunks dropped, within
  `daq.max_queued_samples` (the memory figure is printed at start, docs/myrio-fpga.md);
- a port it cannot bind (taken): one line on stderr naming the endpoint and the reason, every
  socket closed (linger 0) and the context terminated, exit status 2, no traceback.

The backend is any `Daq` whose blocks report the AO played (`AiBlock.ao_v`); on the myRIO it is
`FpgaDaq`. Tests serve `FpgaDaq` over a fake nifpga Session (tests/drivers/test_myrio_service.py):
no myRIO is here.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zmq
import zmq.auth
from pydantic import ValidationError

from drivers import wire
from drivers.config import (
    ConfigError,
    RigConfig,
    load_rig_config,
)
from drivers.errors import DeviceError, LimitError, StreamError
from drivers.interfaces import AcquisitionConfig, AiBlock, ChannelRange, Daq
from drivers.security import CurveServer

COMMANDS = frozenset({"daq.configure", "daq.write_ao", "daq.load_waveform", "daq.start",
                      "daq.stop", "daq.safe_stop"})
QUERIES = frozenset({"daq.range", "daq.read_ai", "daq.status"})
#: read_block wait per loop turn, s (requests are answered between turns)
READ_SLICE_S = 0.02
#: no AI data for this long while playing -> an `error` on the stream (the run should stop)
STALL_S = 1.0


@dataclass
class Watchdog:
    trips: int = 0
    detected_after_s: float = 0.0
    ramp_s: float = 0.0
    last_reason: str = ""


class DaqService:
    """The wire-protocol server around one `Daq` (see the module docstring).

    Parameters: daq (the backend, connected by the service), config (endpoints, watchdog,
    security, server bounds), host/ports (default: the config's `daq` and `daq_stream` ports;
    `random_ports=True` binds OS-chosen loopback ports for tests), clock (monotonic s).
    """

    def __init__(self, daq: Daq, config: RigConfig, *, random_ports: bool = False,
                 clock: Callable[[], float] = time.monotonic,
                 context: zmq.Context[Any] | None = None) -> None:
        self.daq = daq
        self.config = config
        self.clock = clock
        self._random = random_ports
        self._ctx = context or zmq.Context()
        self._own_ctx = context is None
        self._security: CurveServer | None = None
        self._socks: dict[str, zmq.Socket[Any]] = {}
        self._stop = threading.Event()
        self.lease = wire.Lease(config.watchdog.timeout_s)
        self.watchdog = Watchdog()
        #: releases by the controlling client while the output was driven (ramped to 0 V)
        self.release_ramps = 0
        self.acq = AcquisitionConfig(sample_rate_hz=config.sim.sample_rate_hz,
                                     ao_channels=tuple(config.daq.ao),
                                     ai_channels=tuple(config.daq.ai),
                                     block_samples=config.sim.block_samples)
        self.ports: dict[str, int] = {}
        self.stream_identity: bytes | None = None
        #: one past the last waveform index loaded since the last non-append load (the waveform
        #: itself is the backend's queue; the service keeps no copy)
        self._loaded_end = 0
        self._playing = False
        #: the waveform was extended while it played (a streamed waveform), and the client marked
        #: its last load final (wire: final): running out is then the intended end, "complete";
        #: without the mark it is an AO underflow, reported (as the DAQ twin does)
        self._streamed = False
        self._final = False
        self._underflow = False
        self._start_index = 0
        self._seq = 0
        self._last_data = 0.0
        self._last_hb = 0.0
        self._pending_overflow = False
        self._stall_reported = False
        self.blocks_sent = 0
        self.blocks_dropped = 0
        self.samples_dropped = 0
        self.requests_handled = 0
        self.errors_sent = 0
        self.replies_dropped = 0
        self._next_index = 0
        #: when the loop last finished reading its sockets: a message read later arrived after
        #: it, and the lease judges the holder there (drivers.wire.Lease); the longest turn
        self._looked_at = clock()
        self.max_turn_s = 0.0

    # ------------------------------------------------------------------ sockets
    def bind(self) -> dict[str, int]:
        """Connect the backend, bind `daq` and `daq_stream`; return the bound ports.

        On any failure (a port taken, keys missing, the backend refusing) everything made so far
        is undone — every socket closed with linger 0, the authenticator stopped, the backend
        closed, an owned context terminated — and the error is raised: nothing is left to hang
        the process's exit.
        """
        try:
            return self._bind()
        except BaseException:
            self._teardown()
            raise

    def _bind(self) -> dict[str, int]:
        cfg = self.config
        host = cfg.endpoints.host
        self._security = CurveServer(self._ctx, cfg)  # refuses non-loopback without keys
        self.daq.connect()
        self.daq.configure(self.acq)
        wanted = {"daq": cfg.endpoints.daq_port, "daq_stream": cfg.endpoints.daq_stream_port}
        for name, port in wanted.items():
            s = self._ctx.socket(zmq.ROUTER)
            self._socks[name] = s  # held at once: closed on failure like the others
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.MAXMSGSIZE, cfg.server.max_message_bytes)
            if name == "daq_stream":
                s.setsockopt(zmq.ROUTER_MANDATORY, 1)
                s.setsockopt(zmq.SNDHWM, cfg.sim.fifo_blocks)
            self._security.secure(s)
            if self._random:
                self.ports[name] = int(s.bind_to_random_port(f"tcp://{host}", min_port=20000,
                                                             max_port=60000, max_tries=200))
            else:
                try:
                    s.bind(f"tcp://{host}:{port}")
                except zmq.ZMQError as exc:
                    raise ConfigError(f"endpoints.{name}_port: cannot bind tcp://{host}:{port}: "
                                      f"{exc.strerror or exc}") from None
                self.ports[name] = port
        return dict(self.ports)

    def _teardown(self) -> None:
        """Close every socket (linger 0), stop the authenticator, close the backend, terminate
        an owned context. Safe to call on a half-made service and more than once."""
        try:
            for s in self._socks.values():
                s.close(linger=0)
            self._socks.clear()
            if self._security is not None:
                self._security.stop()
                self._security = None
            try:
                self.daq.close()
            except (DeviceError, RuntimeError, OSError):
                pass  # undoing a failed bind: the first error is the one to report
        finally:
            if self._own_ctx and not self._ctx.closed:
                self._ctx.term()

    def request_stop(self) -> None:
        """Ask the loop to return after its turn (thread- and signal-safe)."""
        self._stop.set()

    def close(self) -> None:
        """Stop the output safely, close the backend and every socket."""
        try:
            if self._playing:
                self.daq.safe_stop(self.config.watchdog.ramp_s)
        finally:
            self._playing = False
            self.daq.close()
            for s in self._socks.values():
                s.close(linger=0)
            self._socks.clear()
            if self._security is not None:
                self._security.stop()
                self._security = None
            if self._own_ctx and not self._ctx.closed:
                self._ctx.term()

    # ------------------------------------------------------------------ loop
    def serve(self) -> None:
        """Poll requests, forward AI blocks, run the watchdog, until request_stop()."""
        if not self._socks:
            self.bind()
        poller = zmq.Poller()
        for s in self._socks.values():
            poller.register(s, zmq.POLLIN)
        self._looked_at = self.clock()
        while not self._stop.is_set():
            ready = dict(poller.poll(0 if self._playing else 20))
            if self._socks["daq"] in ready:
                self._drain_requests()
            if self._socks["daq_stream"] in ready:
                self._drain_stream()
            now = self.clock()
            # the sockets were read up to now: what the next turn reads arrived after this
            self.max_turn_s = max(self.max_turn_s, now - self._looked_at)
            self._looked_at = now
            self._check_watchdog(now)
            if self._playing:
                self._forward_block(now)
            else:
                self._idle_heartbeat(now)

    def _drain_requests(self) -> None:
        s = self._socks["daq"]
        for _ in range(64):
            try:
                frames = s.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            identity = frames[0].bytes
            reply = self.handle([f.buffer for f in frames[1:]])
            try:
                s.send_multipart([identity, *reply], zmq.NOBLOCK)
            except zmq.Again:
                self.replies_dropped += 1  # drop rule: the client is not reading its replies

    def handle(self, body: list[bytes | memoryview]) -> list[bytes | memoryview]:
        """One request's frames -> the reply's frames (never raises on bad input)."""
        rid = 0
        try:
            mtype, header, arrays = wire.decode(body)
            if not isinstance(header, wire.Request):
                raise wire.WireError(wire.E_UNKNOWN, f"{mtype} is not a request")
            rid = header.id
            result = self._dispatch(mtype, header, arrays)
            self.requests_handled += 1
            return wire.ok(rid, result)
        except wire.WireError as err:
            self.errors_sent += 1
            return wire.error(err.request_id or rid, err.code, err.message)
        except DeviceError as err:
            self.errors_sent += 1
            return wire.error(rid, err.code, err.message)
        except (ValueError, TypeError, RuntimeError, OSError) as err:
            # a backend failure (e.g. an nifpga status error) must not take the service down
            self.errors_sent += 1
            return wire.error(rid, wire.E_INTERNAL, f"{type(err).__name__}: {err}")

    def _dispatch(self, mtype: str, h: wire.Request, arrays: list[np.ndarray]) -> dict[str, Any]:
        now = self.clock()
        if isinstance(h, wire.Hello):
            seen = self._looked_at
            controller = self.lease.claim(h.session, now, seen) if h.want_control \
                else self.lease.touch(h.session, now, seen)
            acq = self.acq
            wd = self.config.watchdog
            return {"device": "daq", "protocol_version": wire.PROTOCOL_VERSION,
                    "pace": "realtime", "controller": controller,
                    "lease_timeout_s": wd.timeout_s, "heartbeat_period_s": wd.heartbeat_period_s,
                    "sample_rate_hz": acq.sample_rate_hz, "block_samples": acq.block_samples,
                    "ai_channels": list(acq.ai_channels), "ao_channels": list(acq.ao_channels),
                    "backend": type(self.daq).__name__,
                    "load_final": True}  # honours daq.load_waveform's final flag
        if isinstance(h, wire.Heartbeat):
            return {"controller": self.lease.touch(h.session, now, self._looked_at),
                    "running": self._playing,
                    "rig_sample_index": 0, "lease_timeout_s": self.lease.timeout_s}
        if isinstance(h, wire.Release):
            if self.lease.holder == h.session:
                self.lease.holder = ""
                # a released lease must never leave the output driven: ramp it as a trip would
                if self._playing or any(abs(v) > 0 for v in self.daq.status().ao_v.values()):
                    self.daq.safe_stop(self.config.watchdog.ramp_s)
                    self._end_stream("released")
                    self.release_ramps += 1
            return {"controller": False}
        if mtype in COMMANDS:
            if not self.lease.claim(h.session, now, self._looked_at):
                raise DeviceError("daq", mtype, "another client holds control; this one may "
                                  "watch but not command", code=wire.E_NOT_CONTROLLER)
        elif mtype in QUERIES:
            self.lease.touch(h.session, now, self._looked_at)
        else:
            raise wire.WireError(wire.E_UNKNOWN, f"{mtype} is not a daq request", h.id)
        return self._daq_request(h, arrays)

    def _daq_request(self, h: wire.Request, arrays: list[np.ndarray]) -> dict[str, Any]:
        daq = self.daq
        if isinstance(h, wire.DaqRange):
            r = daq.ai_range(h.channel) if h.direction == "ai" else daq.ao_range(h.channel)
            return {"low_v": r.low_v, "high_v": r.high_v, "bits": r.bits}
        if isinstance(h, wire.DaqConfigure):
            acq = AcquisitionConfig(h.sample_rate_hz, h.ao_channels, h.ai_channels,
                                    h.block_samples)
            daq.configure(acq)
            self.acq = acq
            return self._config_result()
        if isinstance(h, wire.DaqReadAi):
            return {"voltage_v": daq.read_ai_v(h.channel)}
        if isinstance(h, wire.DaqWriteAo):
            daq.write_ao_v(h.channel, h.voltage_v)
            return {"ao_v": daq.status().ao_v}
        if isinstance(h, wire.DaqLoadWaveform):
            if len(arrays) != 1 or arrays[0].dtype != np.float64:
                raise LimitError("daq", "load_waveform", "expected one <f8 array frame of volts")
            arr = arrays[0] if arrays[0].ndim == 2 else arrays[0][:, None]
            daq.load_waveform(arr, append=h.append)  # refused (raises): nothing counted
            self._loaded_end = (self._loaded_end if h.append else 0) + int(arr.shape[0])
            if not h.append:
                self._streamed = False
            elif self._playing:
                self._streamed = True  # the client streams the waveform while it plays
            # a new chunk clears the mark unless it is itself the last one meant for now
            self._final = h.final
            return {"total_samples": self._loaded_end}
        if isinstance(h, wire.DaqStart):
            daq.start(h.start_sample_index)
            self._playing = True
            self._seq = 0
            self._start_index = h.start_sample_index
            self._next_index = h.start_sample_index
            self._pending_overflow = False
            self._stall_reported = False
            self._underflow = False
            self._last_data = self.clock()
            return {"total_samples": self._loaded_end - h.start_sample_index}
        if isinstance(h, wire.DaqStop):
            daq.stop()
            self._end_stream("stopped")
            return {"ao_v": daq.status().ao_v}
        if isinstance(h, wire.DaqSafeStop):
            daq.safe_stop(h.ramp_s)
            self._end_stream("safe_stop")
            return {"ao_v": daq.status().ao_v}
        if isinstance(h, wire.DaqStatus):
            st = daq.status()
            return {"running": st.running, "samples_played": st.samples_played,
                    "samples_acquired": st.samples_acquired,
                    "underflow": st.underflow or self._underflow,
                    "overflow": st.overflow or self.blocks_dropped > 0, "ao_v": st.ao_v,
                    "config": self._config_result(), "detail": st.detail,
                    "watchdog": {"trips": self.watchdog.trips,
                                 "detected_after_s": self.watchdog.detected_after_s,
                                 "ramp_s": self.watchdog.ramp_s,
                                 "safe_after_s": self.watchdog.detected_after_s
                                 + self.watchdog.ramp_s},
                    "stream": {"blocks_sent": self.blocks_sent,
                               "blocks_dropped": self.blocks_dropped,
                               "samples_dropped": self.samples_dropped},
                    "queue": self._queue_state(),
                    "lease": {"timeout_s": self.lease.timeout_s,
                              "max_gap_s": self.lease.max_gap_s,
                              "max_turn_s": self.max_turn_s}}
        raise wire.WireError(wire.E_UNKNOWN, f"{type(h).__name__} is not handled", h.id)

    def _queue_state(self) -> dict[str, int]:
        """The backend's waveform queue (FpgaDaq.queue_state), or just the end index loaded."""
        state = getattr(self.daq, "queue_state", None)
        return dict(state()) if callable(state) else {"end_sample_index": self._loaded_end}

    def memory_line(self) -> str:
        """The memory the waveform path may take on the device (FpgaDaq's budget), one line."""
        budget = getattr(self.daq, "memory_budget_bytes", None)
        if not callable(budget):
            return "memory budget: not known for this backend"
        parts = budget(stream_blocks=self.config.sim.fifo_blocks)
        mib = {k: v / 2**20 for k, v in parts.items()}
        return (f"memory budget {sum(mib.values()):.1f} MiB: waveform queue {mib['queue']:.1f} "
                f"(daq.max_queued_samples = {self.config.daq.max_queued_samples} scans), DMA "
                f"buffers {mib['dma']:.1f}, stream queue {mib['stream']:.1f}")

    def _config_result(self) -> dict[str, Any]:
        a = self.acq
        return {"sample_rate_hz": a.sample_rate_hz, "ao_channels": list(a.ao_channels),
                "ai_channels": list(a.ai_channels), "block_samples": a.block_samples}

    @staticmethod
    def _codes(volts: np.ndarray, ranges: list[ChannelRange]) -> np.ndarray:
        """Volts (n, channels) -> converter codes (n, channels), uint16: code = (V − low)/LSB."""
        return np.stack([wire.volts_to_codes(volts[:, j], r) for j, r in enumerate(ranges)],
                        axis=1) if volts.size else np.zeros((0, len(ranges)), dtype=np.uint16)

    # ------------------------------------------------------------------ the stream
    def _drain_stream(self) -> None:
        s = self._socks["daq_stream"]
        for _ in range(64):
            try:
                frames = s.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            identity = frames[0].bytes
            try:
                mtype, header, _ = wire.decode([f.buffer for f in frames[1:]])
                if not isinstance(header, wire.StreamCredit):
                    raise wire.WireError(wire.E_UNKNOWN, f"{mtype} is not accepted on the stream")
                if not self.lease.touch(header.session, self.clock(), self._looked_at):
                    raise wire.WireError(wire.E_NOT_CONTROLLER, "only the DAQ's controlling "
                                         "session may consume the AI stream")
            except wire.WireError as err:
                self.errors_sent += 1
                self._send_stream(identity, wire.error(0, err.code, err.message))
                continue
            self.stream_identity = identity  # credit is moot in realtime: it registers the consumer

    def _send_stream(self, identity: bytes, frames: list[bytes | memoryview]) -> bool:
        try:
            self._socks["daq_stream"].send_multipart([identity, *frames], zmq.NOBLOCK, copy=False)
            return True
        except zmq.Again:
            return False
        except zmq.ZMQError as exc:
            if exc.errno != zmq.EHOSTUNREACH:
                raise
            if identity == self.stream_identity:
                self.stream_identity = None
            return False

    def _forward_block(self, now: float) -> None:
        try:
            block = self.daq.read_block(timeout_s=READ_SLICE_S)
        except StreamError:
            if now - self._last_data > STALL_S and not self._stall_reported:
                self._stall_reported = True
                if self.stream_identity is not None:
                    self._send_stream(self.stream_identity, wire.error(
                        0, "stream", f"no AI data from the FPGA for {STALL_S:g} s (stalled)"))
            return
        if block is None:
            # the FPGA's clock stopped at ScanCount: the intended end, unless a streamed waveform
            # ran dry before its final chunk — an AO underflow (the client's appends came too
            # late; the DACs hold the last scan), reported, not hidden. Samples loaded but not
            # played (a chunk that came after the clock had stopped) say the same, mark or not.
            played_to = self._start_index + self.daq.status().samples_played
            short = played_to < self._loaded_end
            if short or (self._streamed and not self._final):
                self._underflow = True
                self._end_stream("underflow")
            else:
                self._end_stream("complete")
            return
        self._last_data = now
        self._stall_reported = False
        self._send_block(block, end=False, reason="")

    def _send_block(self, block: AiBlock | None, *, end: bool, reason: str) -> None:
        acq = self.acq
        ai_r = [self.daq.ai_range(c) for c in acq.ai_channels]
        ao_r = [self.daq.ao_range(c) for c in acq.ao_channels]
        if block is not None:
            first, n = block.first_sample_index, block.n_samples
            ai_codes = self._codes(block.data_v, ai_r)
            if block.ao_v is None:
                raise DeviceError("daq", "stream", f"the backend {type(self.daq).__name__} does "
                                  "not report the AO it played (AiBlock.ao_v)", code="internal")
            # the scans the backend played, back to their codes (exact: V = low + code · LSB)
            ao_codes = self._codes(np.asarray(block.ao_v, dtype=np.float64), ao_r)
            overflow = block.overflow or self._pending_overflow
            underflow = block.underflow
        else:
            first, n = self._next_index, 0
            ai_codes = np.zeros((0, len(ai_r)), dtype=np.uint16)
            ao_codes = np.zeros((0, len(ao_r)), dtype=np.uint16)
            # the end marker of a waveform that ran dry carries the underflow
            overflow, underflow = self._pending_overflow, reason == "underflow"
        hdr = wire.AiBlockHeader(
            seq=self._seq, first_sample_index=first, n_samples=n,
            ai_channels=acq.ai_channels, ao_channels=acq.ao_channels,
            ai_low_v=tuple(r.low_v for r in ai_r), ai_lsb_v=tuple(r.lsb_v for r in ai_r),
            ao_low_v=tuple(r.low_v for r in ao_r), ao_lsb_v=tuple(r.lsb_v for r in ao_r),
            overflow=overflow, underflow=underflow, end=end, reason=reason)
        self._seq += 1
        self._next_index = first + n
        arrays = [ai_codes, ao_codes]
        sent = self.stream_identity is not None and self._send_stream(
            self.stream_identity, wire.encode(wire.with_arrays(hdr, arrays), arrays))
        if sent:
            self.blocks_sent += 1
            self._pending_overflow = False
        else:  # drop rule: counted, and the next block delivered says overflow
            self.blocks_dropped += 1
            self.samples_dropped += n
            self._pending_overflow = True

    def _end_stream(self, reason: str) -> None:
        if self._playing:
            self._playing = False
            self._send_block(None, end=True, reason=reason)

    def _idle_heartbeat(self, now: float) -> None:
        if self.stream_identity is None or \
                now - self._last_hb < self.config.watchdog.heartbeat_period_s:
            return
        self._last_hb = now
        hb = wire.StreamHeartbeat(rig_sample_index=0, running=False)
        self._send_stream(self.stream_identity, wire.encode(hb))

    # ------------------------------------------------------------------ watchdog
    def _check_watchdog(self, now: float) -> None:
        """Lease expired while the output is live -> safe_stop (ramp to 0 V)."""
        lease = self.lease
        if not lease.holder or lease.active(now):
            return
        detected_after_s = now - lease.last_seen
        lease.holder = ""
        if not self._playing and not any(abs(v) > 0 for v in self.daq.status().ao_v.values()):
            return
        ramp_s = self.config.watchdog.ramp_s
        self.daq.safe_stop(ramp_s)
        self._end_stream("watchdog")
        self.watchdog.trips += 1
        self.watchdog.detected_after_s = detected_after_s
        self.watchdog.ramp_s = ramp_s
        self.watchdog.last_reason = "controller heartbeat lost"


def load_myrio_config(path: str | Path) -> Any:
    """Read a MyRioConfig TOML (the keys of MyRioConfig at top level or under [myrio])."""
    from drivers.myrio.config import MyRioConfig

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    try:
        return MyRioConfig.model_validate(data.get("myrio", data))
    except ValidationError as exc:
        e = exc.errors()[0]
        field = ".".join(str(x) for x in e["loc"])
        raise ConfigError(f"{p}: myrio.{field}: {e['msg']} (got {e.get('input')!r})") from None


def main(argv: list[str] | None = None) -> int:
    """`python -m drivers.myrio.service --rig RIG.toml --myrio MYRIO.toml [--emulate]`."""
    ap = argparse.ArgumentParser(prog="python -m drivers.myrio.service",
                                 description="Serve the myRIO's FPGA DAQ with the DAQ twin's "
                                             "wire protocol.")
    ap.add_argument("--rig", default=None, help="rig config (endpoints, watchdog, security, daq)")
    ap.add_argument("--myrio", default=None,
                    help="MyRioConfig TOML (bitfile, resource, names); default: MyRioConfig()")
    ap.add_argument("--emulate", action="store_true",
                    help="no hardware: serve drivers/myrio/emulator.py's software FPGA with a "
                         "linear-stage plant (to exercise the host chain)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    args = ap.parse_args(argv)
    try:
        config = load_rig_config(args.rig, args.set)
        from drivers.myrio.config import MyRioConfig
        from drivers.myrio.fpga import FpgaDaq

        myrio = load_myrio_config(args.myrio) if args.myrio else MyRioConfig()
        gain = float(config.amplifier.gain_v_per_v)
        module: Any = None
        if args.emulate:
            from drivers.myrio.emulator import EmulatedFpga, emulated_nifpga, linear_stage_plant

            module = emulated_nifpga(EmulatedFpga(myrio, linear_stage_plant(
                gain_v_per_v=gain, monitor_ratio=float(config.amplifier.monitor_ratio))))
        daq = FpgaDaq(myrio, config.daq, hal=config.hal, amplifier_gain_v_per_v=gain,
                      nifpga_module=module)
        service = DaqService(daq, config)
        ports = service.bind()  # on failure it has closed what it made (no hang at exit)
    except (ConfigError, DeviceError, ValueError, zmq.ZMQError, OSError) as exc:
        print(f"myrio-service: error: {exc}", file=sys.stderr, flush=True)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: service.request_stop())
    host = config.endpoints.host
    print(f"myrio-service: daq tcp://{host}:{ports['daq']}  "
          f"daq_stream tcp://{host}:{ports['daq_stream']}", flush=True)
    print(f"myrio-service: {service.memory_line()}", flush=True)
    try:
        service.serve()
    finally:
        service.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
