"""Fuzz every endpoint of the simulated rig with hostile input; every server keeps serving.

Endpoints: the DAQ, sensor and sim-control request sockets (ROUTER), the AI stream socket
(ROUTER, credit), the ground-truth PUB socket (raw TCP garbage only: nothing is read from PUB),
and the amplifier's and torque tool's serial STREAM sockets (raw bytes).

The rule checked (docs/wire-protocol.md, sim_device/server.py): every message gets exactly one
``error`` reply — malformed, truncated, wrong-version, unknown-type, bad-JSON, extra-field,
bad-value, wrong-frame-count, out-of-place and oversized-header alike — except a frame beyond
ZMQ_MAXMSGSIZE, which libzmq drops with the peer's connection (no reply). After every batch a
real client runs a real request on every endpoint (and a full waveform through the stream).

Volume comes from a seeded generator (``BULK_PER_ENDPOINT`` messages per endpoint, pipelined);
shape from hypothesis. The count sent is printed and, when STAGELAB_FIGURES is set, appended to
that JSON-lines file (docs/reliability.md quotes it).
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zmq
from fuzzlib import (
    FUZZ_SESSION,
    MessageFactory,
    collect,
    dealer,
    expect_silence,
    serial_exchange,
    valid_header,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.interfaces import AcquisitionConfig
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig

#: Messages per ZeroMQ endpoint from the bulk generator (4 endpoints → ≥ 10⁴ in all).
BULK_PER_ENDPOINT = 2600
#: Messages between two health checks; pipelined in batches of BATCH (the stream socket's own
#: send queue holds sim.fifo_blocks messages, so its batches stay below that: see the flood test).
CHECK_EVERY = 400
BATCH = {"daq": 400, "sensor": 400, "sim_control": 400, "daq_stream": 32}
#: ZMQ_MAXMSGSIZE for this rig (small, so an oversized frame costs little to send).
MAX_MESSAGE_BYTES = 1 << 20
REQUEST_ENDPOINTS = ("daq", "sensor", "sim_control")
ALL_ZMQ = (*REQUEST_ENDPOINTS, "daq_stream")
SENT: Counter[str] = Counter()


@pytest.fixture(scope="module")
def rig() -> Iterator[ThreadedRig]:
    cfg = RigConfig.model_validate({
        "sim": {"plant": "linear", "pace": "fast", "block_samples": 500},
        "server": {"max_message_bytes": MAX_MESSAGE_BYTES},
    })
    r = ThreadedRig(cfg, "fast", plant_factory=linear_factory)
    yield r
    r.stop(timeout_s=5.0)
    _report()


@pytest.fixture(scope="module")
def ctx() -> Iterator[zmq.Context[Any]]:
    c: zmq.Context[Any] = zmq.Context()
    yield c
    c.destroy(linger=0)


def _port(r: ThreadedRig, endpoint: str) -> int:
    assert r.endpoints is not None
    return int(getattr(r.endpoints, f"{endpoint}_port"))


def _release_fuzz_leases(r: ThreadedRig, c: zmq.Context[Any]) -> None:
    """Give back any lease a well-formed fuzz command took (so the health check can command)."""
    for ep in REQUEST_ENDPOINTS:
        s = dealer(c, "127.0.0.1", _port(r, ep))
        try:
            s.send_multipart(wire.encode(wire.Release(id=1, session=FUZZ_SESSION)))
            (mtype, _), = collect(s, 1, 5.0)
            assert mtype == "ok"
        finally:
            s.close(linger=0)


def assert_rig_serves(r: ThreadedRig, c: zmq.Context[Any]) -> None:
    """A real client does real work on every endpoint: queries, and a waveform end to end."""
    _release_fuzz_leases(r, c)
    assert r.endpoints is not None
    ep = r.endpoints
    # queries on the request endpoints
    for name, req in (("daq", wire.DaqStatus(id=7)), ("sensor", wire.SensorState(id=7)),
                      ("sim_control", wire.SimState(id=7))):
        s = dealer(c, ep.host, _port(r, name))
        try:
            s.send_multipart(wire.encode(req))
            (mtype, header), = collect(s, 1, 5.0)
            assert mtype == "ok", f"{name}: {header}"
            assert isinstance(header, wire.Ok) and header.id == 7
        finally:
            s.close(linger=0)
    # the DAQ and its stream: a 2000-sample ramp must come back whole, in order, no loss
    daq = TwinDaq(ep, r.server.config, context=c, timeout_s=5.0)
    daq.connect()
    try:
        daq.configure(AcquisitionConfig(10_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 500))
        daq.load_waveform(np.linspace(0.0, 1.0, 2000))
        daq.start()
        got = 0
        while (blk := daq.read_block(timeout_s=5.0)) is not None:
            assert blk.first_sample_index == got and blk.lost_samples == 0
            got += blk.n_samples
        assert got == 2000
    finally:
        daq.close()
    # the serial endpoints
    amp = serial_exchange(ep.host, ep.amplifier_port, b"id?\r", b"\r", 1)
    assert amp.startswith(b"*[") and b"twin" in amp
    torque_twin = r.server.serial["torque"].twin
    req = (torque_twin.config.request or "?").encode() + torque_twin.terminator
    tq = serial_exchange(ep.host, ep.torque_port, req, torque_twin._reply_term, 1)
    assert tq[:1].isdigit() or tq[:1] in b"+-", tq
    assert r.server.rig is not None and r._thread.is_alive()


def _send_batch(r: ThreadedRig, c: zmq.Context[Any], endpoint: str,
                cases: list[tuple[str, list[bytes], str]]) -> None:
    """Send cases pipelined on one socket; every one must get exactly one error reply."""
    s = dealer(c, "127.0.0.1", _port(r, endpoint))
    try:
        for _, frames, expect in cases:
            assert expect == "error"
            s.send_multipart(frames)
        replies = collect(s, len(cases), timeout_s=10.0)
        for (cat, frames, _), (mtype, header) in zip(cases, replies, strict=True):
            assert mtype == "error", f"{endpoint} {cat} {frames[:2]!r}: got {mtype} {header}"
            assert isinstance(header, wire.Error) and header.code and header.message
            SENT[f"{endpoint}:{cat}"] += 1
        expect_silence(s, 0.0)  # exactly one reply each: nothing more is waiting
    finally:
        s.close(linger=0)


# ------------------------------------------------------------------------------------------------
# Bulk: seeded, ≥ 10⁴ messages, health check after every batch
# ------------------------------------------------------------------------------------------------


def test_bulk_fuzz_every_zmq_endpoint(rig: ThreadedRig, ctx: zmq.Context[Any]) -> None:
    """≥ 10⁴ seeded hostile messages over the four ZeroMQ endpoints, a health check per batch."""
    total = 0
    for endpoint in ALL_ZMQ:
        factory = MessageFactory(endpoint, seed=f"{endpoint}-20261213",
                                 max_frame_bytes=MAX_MESSAGE_BYTES)
        sent = 0
        while sent < BULK_PER_ENDPOINT:
            n = min(BATCH[endpoint], BULK_PER_ENDPOINT - sent)
            _send_batch(rig, ctx, endpoint, [factory.bulk() for _ in range(n)])
            sent += n
            if sent % CHECK_EVERY < n or sent == BULK_PER_ENDPOINT:
                assert_rig_serves(rig, ctx)
        total += sent
        # every category was exercised on this endpoint
        cats = {k.split(":")[1] for k in SENT if k.startswith(endpoint + ":")}
        assert {"garbage", "truncated", "wrong_version", "unknown_type", "bad_json",
                "extra_field", "bad_value", "wrong_frame_count", "out_of_order"} <= cats, cats
    assert total >= 10_000, f"only {total} hostile messages sent"


def test_flooded_stream_socket_drops_replies_counted_never_silent(rig: ThreadedRig,
                                                                 ctx: zmq.Context[Any]) -> None:
    """A client that floods the stream socket without reading: error replies beyond the socket's
    send queue (sim.fifo_blocks) are dropped by the documented rule, and every drop is counted."""
    factory = MessageFactory("daq_stream", seed="flood", max_frame_bytes=MAX_MESSAGE_BYTES)
    cases = [factory.garbage() for _ in range(600)]
    dropped0 = rig.server.replies_dropped
    errors0 = rig.server.errors_sent
    s = dealer(ctx, "127.0.0.1", _port(rig, "daq_stream"))
    try:
        for _, frames, _ in cases:
            s.send_multipart(frames)
        # wait until the server has handled all 600 (its counters say so), then read
        deadline = time.monotonic() + 10.0
        while rig.server.errors_sent - errors0 < len(cases) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rig.server.errors_sent - errors0 == len(cases)
        received = 0
        while s.poll(200):
            s.recv_multipart()
            received += 1
    finally:
        s.close(linger=0)
    dropped = rig.server.replies_dropped - dropped0
    assert received + dropped == len(cases), (received, dropped)
    SENT["daq_stream:flood"] += len(cases)
    assert_rig_serves(rig, ctx)


@pytest.mark.parametrize("endpoint", ALL_ZMQ)
def test_oversized_frame_is_dropped_and_the_server_lives(rig: ThreadedRig, ctx: zmq.Context[Any],
                                                         endpoint: str) -> None:
    """Beyond ZMQ_MAXMSGSIZE libzmq disconnects the sender (no reply); others are served."""
    factory = MessageFactory(endpoint, seed=5, max_frame_bytes=MAX_MESSAGE_BYTES)
    for _ in range(3):
        cat, frames, expect = factory.oversized_frame()
        assert expect == "drop"
        s = dealer(ctx, "127.0.0.1", _port(rig, endpoint))
        try:
            s.send_multipart(frames)
            expect_silence(s, 0.3)
        finally:
            s.close(linger=0)
        SENT[f"{endpoint}:{cat}"] += 1
    # an oversized header inside the frame limit gets an error reply with code "oversized"
    cat, frames, _ = factory.oversized_header()
    s = dealer(ctx, "127.0.0.1", _port(rig, endpoint))
    try:
        s.send_multipart(frames)
        (mtype, header), = collect(s, 1, 5.0)
        assert mtype == "error" and isinstance(header, wire.Error)
        assert header.code == wire.E_OVERSIZED, header
        SENT[f"{endpoint}:{cat}"] += 1
    finally:
        s.close(linger=0)
    assert_rig_serves(rig, ctx)


def test_error_reply_carries_the_request_id_when_it_can_be_read(rig: ThreadedRig,
                                                                ctx: zmq.Context[Any]) -> None:
    s = dealer(ctx, "127.0.0.1", _port(rig, "daq"))
    try:
        cases = []
        for rid, mtype, hdr in (
            (41, "daq.status", {**valid_header("daq.status", 41), "v": 9}),
            (42, "daq.configure", {**valid_header("daq.configure", 42), "block_samples": 0}),
            (43, "no.such", valid_header("daq.status", 43)),
            (44, "sensor.state", valid_header("sensor.state", 44)),
        ):
            s.send_multipart([mtype.encode(), json.dumps(hdr).encode()])
            cases.append(rid)
        replies = collect(s, len(cases), 5.0)
        codes = []
        for rid, (mtype, header) in zip(cases, replies, strict=True):
            assert mtype == "error" and isinstance(header, wire.Error)
            assert header.id == rid, header
            codes.append(header.code)
        assert codes == [wire.E_VERSION, wire.E_MALFORMED, wire.E_UNKNOWN, wire.E_UNKNOWN]
        SENT["daq:ids"] += len(cases)
    finally:
        s.close(linger=0)


# ------------------------------------------------------------------------------------------------
# Shape: hypothesis
# ------------------------------------------------------------------------------------------------

_type_names = st.one_of(st.sampled_from(sorted(wire.MESSAGES)), st.binary(max_size=70))
_json_scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-2**70, max_value=2**70),
                          st.floats(allow_nan=True), st.text(max_size=30))
_headers = st.one_of(
    st.binary(max_size=300),
    st.dictionaries(st.sampled_from(["v", "id", "session", "arrays", "channel", "blocks",
                                     "voltage_v", "kind", "x", "result"]),
                    st.recursive(_json_scalars, lambda c: st.lists(c, max_size=3)
                                 | st.dictionaries(st.text(max_size=5), c, max_size=3),
                                 max_leaves=6),
                    max_size=6).map(lambda d: json.dumps({**d, "zz_forbidden": 1}).encode()),
)


@settings(max_examples=150, deadline=None)
@given(endpoint=st.sampled_from(ALL_ZMQ), mtype=_type_names, header=_headers,
       tail=st.lists(st.binary(max_size=64), max_size=10))
def test_hypothesis_shapes_get_one_error_each(rig: ThreadedRig, ctx: zmq.Context[Any],
                                              endpoint: str, mtype: str | bytes, header: bytes,
                                              tail: list[bytes]) -> None:
    """Any type frame, any header (always carrying a forbidden field, or not JSON), any tail:
    exactly one error reply."""
    raw_type = mtype.encode() if isinstance(mtype, str) else mtype
    s = dealer(ctx, "127.0.0.1", _port(rig, endpoint))
    try:
        s.send_multipart([raw_type, header, *tail])
        (rtype, h), = collect(s, 1, 5.0)
        assert rtype == "error", h
        expect_silence(s, 0.0)
    finally:
        s.close(linger=0)
    SENT[f"{endpoint}:hypothesis"] += 1


def test_hypothesis_batch_then_health(rig: ThreadedRig, ctx: zmq.Context[Any]) -> None:
    """After the hypothesis run the rig still does real work on every endpoint."""
    assert_rig_serves(rig, ctx)


# ------------------------------------------------------------------------------------------------
# Raw bytes: serial STREAM endpoints, and ZMTP garbage to every ZeroMQ port
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", ["amplifier", "torque"])
def test_serial_garbage_gets_one_reply_per_line(rig: ThreadedRig, ctx: zmq.Context[Any],
                                                device: str) -> None:
    """Random bytes, split into lines by the dialect's terminator: one reply per line (an error
    for garbage), never a hang; an over-long line without terminator is discarded unanswered."""
    import random

    rng = random.Random(f"serial-{device}")
    twin = rig.server.serial[device].twin
    term: bytes = twin.terminator
    reply_term: bytes = twin._reply_term if device == "torque" else twin.terminator
    assert rig.endpoints is not None
    port = getattr(rig.endpoints, f"{device}_port")
    lines_sent = 0
    for _ in range(20):
        lines = []
        for _ in range(50):
            body = bytes(b for b in rng.randbytes(rng.randint(0, 60)) if b not in term)
            lines.append(body)
        payload = term.join(lines) + term
        buf = serial_exchange("127.0.0.1", port, payload, reply_term, len(lines))
        assert buf.count(reply_term) == len(lines)
        lines_sent += len(lines)
        # a known request still gets a real reply on a fresh connection
        assert_serial_alive(rig, device)
    # an over-long line (beyond serial_max_line_bytes, no terminator) is discarded; then a
    # real request on the same connection still gets its reply
    max_line = rig.server.config.server.serial_max_line_bytes
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as c:
        c.sendall(b"A" * (4 * max_line))
        c.sendall(term + _probe(rig, device))
        buf = b""
        while buf.count(reply_term) < 2:
            chunk = c.recv(65536)
            assert chunk, "the serial endpoint closed the connection"
            buf += chunk
        assert buf.count(reply_term) == 2
    SENT[f"{device}:serial_lines"] += lines_sent + 2


def _probe(rig: ThreadedRig, device: str) -> bytes:
    twin = rig.server.serial[device].twin
    if device == "amplifier":
        return b"id?" + twin.terminator
    return (twin.config.request or "?").encode() + twin.terminator


def assert_serial_alive(rig: ThreadedRig, device: str) -> None:
    twin = rig.server.serial[device].twin
    assert rig.endpoints is not None
    port = getattr(rig.endpoints, f"{device}_port")
    reply_term = twin._reply_term if device == "torque" else twin.terminator
    buf = serial_exchange("127.0.0.1", port, _probe(rig, device), reply_term, 1)
    assert not buf.startswith(b"!") and not buf.startswith(b"E"), buf


@pytest.mark.parametrize("endpoint", [*ALL_ZMQ, "truth"])
def test_raw_tcp_garbage_to_zmq_ports(rig: ThreadedRig, ctx: zmq.Context[Any],
                                      endpoint: str) -> None:
    """Bytes that are not ZMTP: libzmq closes that connection; the endpoint serves others."""
    import random

    rng = random.Random(f"zmtp-{endpoint}")
    for _ in range(10):
        with socket.create_connection(("127.0.0.1", _port(rig, endpoint)), timeout=5.0) as c:
            try:
                c.sendall(rng.randbytes(rng.randint(1, 2000)))
            except OSError:
                pass  # libzmq may already have closed it: that is the drop rule
        SENT[f"{endpoint}:raw_tcp"] += 1
    if endpoint == "truth":
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(f"tcp://127.0.0.1:{_port(rig, 'truth')}")
        try:
            # truth is published while a waveform plays: run one, then read the topic
            deadline = time.monotonic() + 10.0
            got = False
            while not got and time.monotonic() < deadline:
                assert_rig_serves(rig, ctx)
                got = bool(sub.poll(500))
            assert got, "no ground truth published after the garbage"
            mtype, header, _ = wire.decode(sub.recv_multipart())
            assert mtype == "truth"
        finally:
            sub.close(linger=0)
    else:
        assert_rig_serves(rig, ctx)


def _report() -> None:
    total = sum(SENT.values())
    by_endpoint: Counter[str] = Counter()
    for k, v in SENT.items():
        by_endpoint[k.split(":")[0]] += v
    line = {"figure": "fuzz_wire", "messages_sent": total, "by_endpoint": dict(by_endpoint),
            "by_category": dict(SENT), "servers_alive": True}
    print("\nFUZZ", json.dumps(line))
    out = os.environ.get("STAGELAB_FIGURES")
    if out:
        with open(out, "a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")
