"""``SimControl``: the client of the simulated rig's sim-control endpoint and ground truth.

Sim control is the operator's hands and the fault injector: turn the NSM bolt (offset Δy),
tighten the preload screw, unplug the sensor, trip the amplifier, stall the stream. Ground truth
(true contact per sample, contact force, true displacement, true preload) arrives on its own PUB
topic; it is for tests and detector evaluation only, never for a production path.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import zmq

from drivers import wire
from drivers.config import EndpointsConfig
from drivers.daq_twin import CurveClientKeys, TwinLink
from drivers.errors import DeviceTimeout, NotConnected, ProtocolError

FaultKind = Literal["sensor_unplugged", "amplifier_trip", "stream_stall", "clear"]


@dataclass
class GroundTruthBlock:
    """The rig's truth for one block (arrays one value per sample)."""

    seq: int
    rig_sample_index: int
    first_sample_index: int  # waveform sample index, −1 when no waveform plays
    sample_rate_hz: float
    true_preload_n: float
    offset_mm: float
    playing: bool
    contact: np.ndarray  # bool
    contact_force_n: np.ndarray
    displacement_um: np.ndarray  # true output displacement
    amplifier_v: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.contact.shape[0])


class SimControl:
    """Sim control over ZeroMQ (commands take the sim-control lease; state() may be watched)."""

    def __init__(self, endpoints: EndpointsConfig, *, name: str = "sim_control",
                 timeout_s: float = 5.0, curve: CurveClientKeys | None = None,
                 session: str | None = None, context: zmq.Context[Any] | None = None) -> None:
        self.name = name
        self.endpoints = endpoints
        self._ctx = context or zmq.Context.instance()
        self._curve = curve
        self.link = TwinLink(name, f"tcp://{endpoints.host}:{endpoints.sim_control_port}",
                             session=session, timeout_s=timeout_s, curve=curve, context=self._ctx)
        self._sub: zmq.Socket[Any] | None = None
        self._truth_next_seq: int | None = None
        #: ground-truth messages missed (seq gaps: dropped by the rig's PUB at its high-water mark)
        self.truth_lost_messages = 0

    def connect(self, heartbeat_period_s: float | None = 0.1) -> None:
        """Say hello (as a watcher) and, unless heartbeat_period_s is None, heartbeat so a dead
        rig is noticed within a few periods (requests then fail fast)."""
        self.link.open(want_control=False)
        if heartbeat_period_s is not None:
            self.link.start_heartbeat(heartbeat_period_s)

    @property
    def link_lost(self) -> bool:
        """True once the heartbeat has gone unanswered (the rig is gone or hung)."""
        return self.link.link_lost

    def close(self) -> None:
        self.unsubscribe()
        self.link.close()

    def __enter__(self) -> SimControl:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the operator's hands
    def set_offset_mm(self, offset_mm: float) -> dict[str, Any]:
        """Turn the NSM bolt to offset Δy (0–7 mm; refused outside)."""
        return self.link.request(wire.SimSetOffset(id=0, offset_mm=offset_mm))

    def set_preload_n(self, preload_n: float) -> dict[str, Any]:
        """Set the true preload (the screw), N (≥ 0; refused outside the model's range)."""
        return self.link.request(wire.SimSetPreload(id=0, preload_n=preload_n))

    def tighten(self, delta_preload_n: float) -> dict[str, Any]:
        """Tighten (positive) or loosen (negative) the screw by delta_preload_n, N."""
        return self.set_preload_n(float(self.state()["preload_n"]) + delta_preload_n)

    def inject_fault(self, kind: FaultKind) -> dict[str, Any]:
        """sensor_unplugged | amplifier_trip | stream_stall | clear."""
        return self.link.request(wire.SimFault(id=0, kind=kind))

    def state(self) -> dict[str, Any]:
        """Scenario and ground-truth state: offset, preload, faults, last output, watchdog."""
        return self.link.request(wire.SimState(id=0))

    # -- ground truth
    def subscribe(self, timeout_s: float = 5.0) -> None:
        """Subscribe to ground truth and wait until the rig has seen the subscription."""
        if self._sub is not None:
            return
        before = int(self.state().get("truth_subscribers", 0))
        s = self._ctx.socket(zmq.SUB)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVHWM, 0)
        s.setsockopt(zmq.MAXMSGSIZE, wire.MAX_MESSAGE_BYTES)
        if self._curve is not None:
            self._curve.apply(s)
        s.setsockopt(zmq.SUBSCRIBE, b"truth")
        s.connect(f"tcp://{self.endpoints.host}:{self.endpoints.truth_port}")
        self._sub = s
        # the rig's XPUB counts subscriptions: wait for ours (no "sleep to give time")
        poller = zmq.Poller()
        deadline = time.monotonic() + timeout_s
        while int(self.state().get("truth_subscribers", 0)) <= before:
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.name, "subscribe", "the rig did not see the ground-truth "
                                    f"subscription within {timeout_s:g} s")
            poller.poll(5)

    def unsubscribe(self) -> None:
        if self._sub is not None:
            self._sub.close(linger=0)
            self._sub = None

    def read_truth(self, timeout_s: float = 1.0) -> GroundTruthBlock | None:
        """The next ground-truth block, or None if none arrives within timeout_s."""
        if self._sub is None:
            raise NotConnected(self.name, "read_truth", "call subscribe() first")
        if not self._sub.poll(int(timeout_s * 1000)):
            return None
        try:
            _, h, arrays = wire.decode(self._sub.recv_multipart())
        except wire.WireError as err:
            raise ProtocolError(self.name, "read_truth", str(err)) from None
        if not isinstance(h, wire.TruthHeader) or len(arrays) != 4:
            raise ProtocolError(self.name, "read_truth", "not a ground-truth message")
        if self._truth_next_seq is not None and h.seq > self._truth_next_seq:
            self.truth_lost_messages += h.seq - self._truth_next_seq
        self._truth_next_seq = h.seq + 1
        contact, force, disp, amp = (np.array(a) for a in arrays)
        return GroundTruthBlock(h.seq, h.rig_sample_index, h.first_sample_index, h.sample_rate_hz,
                                h.true_preload_n, h.offset_mm, h.playing, contact.astype(bool),
                                force, disp, amp)

    def truth(self, timeout_s: float = 1.0) -> Iterator[GroundTruthBlock]:
        """Yield ground-truth blocks until none arrives within timeout_s."""
        while (blk := self.read_truth(timeout_s)) is not None:
            yield blk
