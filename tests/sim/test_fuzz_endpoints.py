"""Fuzz every endpoint of the running rig with ≥ 10⁴ malformed, truncated, oversized,
wrong-version and out-of-order messages; every one gets an error reply (or is dropped by a
documented rule) and every server still answers correct requests afterwards.

Deterministic: the mutations come from a seeded generator."""

from __future__ import annotations

import json
import socket

import numpy as np
import zmq

from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.sensor_twin import TwinSensor
from drivers.sim_control import SimControl
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig

VALID = {
    "daq": [("daq.status", {}), ("daq.write_ao", {"channel": "ao0", "voltage_v": 1.0}),
            ("daq.start", {"start_sample_index": 0}), ("daq.range", {"channel": "ai_sensor", "direction": "ai"})],
    "sensor": [("sensor.state", {})],
    "sim_control": [("sim.state", {}), ("sim.fault", {"kind": "clear"}), ("sim.set_preload", {"preload_n": 5.0})],
}


def _mutations(rng: np.random.Generator, endpoint: str, n: int) -> list[list[bytes]]:
    out = []
    for i in range(n):
        mtype, fields = VALID[endpoint][int(rng.integers(len(VALID[endpoint])))]
        header: dict[str, object] = {"v": 1, "id": i + 1, "session": "fuzzer", **fields}
        kind = int(rng.integers(9))
        if kind == 0:  # wrong version
            header["v"] = int(rng.integers(2, 1000))
        elif kind == 1:  # unknown field
            header["zz"] = 1
        elif kind == 2:  # wrong type of a value
            header[str(rng.choice(list(header)))] = "x" * int(rng.integers(0, 5))
        elif kind == 3:  # out of range / out of order (commands from a session without control)
            header["session"] = ""
        elif kind == 4:  # truncated JSON
            raw = json.dumps(header).encode()
            out.append([mtype.encode(), raw[: int(rng.integers(0, len(raw)))]])
            continue
        elif kind == 5:  # random bytes
            out.append([rng.bytes(int(rng.integers(0, 40))) for _ in range(int(rng.integers(1, 4)))])
            continue
        elif kind == 6:  # unknown type, or a reply sent as a request
            mtype = str(rng.choice(["ok", "error", "ai_block", "nope", "daq.status" if endpoint != "daq" else "sim.state"]))
        elif kind == 7:  # array frames that do not match their description
            header["arrays"] = [{"dtype": "<f8", "shape": [int(rng.integers(1, 9))]}]
            out.append([mtype.encode(), json.dumps(header).encode(), rng.bytes(int(rng.integers(0, 30)))])
            continue
        else:  # oversized header
            out.append([mtype.encode(), b" " * (wire.MAX_HEADER_BYTES + 1)])
            continue
        out.append([mtype.encode(), json.dumps(header).encode()])
    return out


def test_every_endpoint_survives_ten_thousand_bad_messages() -> None:
    cfg = RigConfig.model_validate({"server": {"max_message_bytes": 1 << 20}})
    rng = np.random.default_rng(1234)
    sent = replies = errors = 0
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr:
        ctx = zmq.Context.instance()
        ports = {"daq": tr.endpoints.daq_port, "sensor": tr.endpoints.sensor_port,
                 "sim_control": tr.endpoints.sim_control_port}
        for endpoint, port in ports.items():
            s = ctx.socket(zmq.DEALER)
            s.setsockopt(zmq.LINGER, 0)
            s.connect(f"tcp://127.0.0.1:{port}")
            for batch in range(34):
                msgs = _mutations(rng, endpoint, 100)
                for m in msgs:
                    s.send_multipart(m)
                sent += len(msgs)
                for _ in msgs:
                    assert s.poll(5000), f"{endpoint}: no reply (batch {batch})"
                    _, header, _ = wire.decode(s.recv_multipart())
                    replies += 1
                    errors += isinstance(header, wire.Error)
            # release whatever lease the fuzzer's session may have taken with a valid command
            s.send_multipart(wire.encode(wire.Release(id=1, session="fuzzer")))
            assert s.poll(5000)
            s.recv_multipart()
            s.close()
        # stream socket: garbage gets an error message back, never a crash
        st = ctx.socket(zmq.DEALER)
        st.setsockopt(zmq.LINGER, 0)
        st.connect(f"tcp://127.0.0.1:{tr.endpoints.daq_stream_port}")
        for _ in range(30):  # small batches, well below the stream socket's send high-water mark
            msgs = _mutations(rng, "daq", 10)
            for m in msgs:
                st.send_multipart(m)
            sent += len(msgs)
            for _ in msgs:
                assert st.poll(5000)
                _, header, _ = wire.decode(st.recv_multipart())
                assert isinstance(header, wire.Error)
        st.close()
        # oversized message: libzmq drops the peer (ZMQ_MAXMSGSIZE), the server lives on
        big = ctx.socket(zmq.DEALER)
        big.setsockopt(zmq.LINGER, 0)
        big.connect(f"tcp://127.0.0.1:{tr.endpoints.daq_port}")
        big.send_multipart([b"daq.status", b"{}", b"\x00" * (2 << 20)])
        sent += 1
        assert not big.poll(300)
        big.close()
        # serial endpoints: random bytes, over-long lines; then a correct request is answered
        for port, request in ((tr.endpoints.amplifier_port, b"id?\r"), (tr.endpoints.torque_port, None)):
            with socket.create_connection(("127.0.0.1", port), timeout=5) as c:
                for _ in range(200):
                    c.sendall(rng.bytes(int(rng.integers(1, 64))).replace(b"\r", b"").replace(b"\n", b""))
                    sent += 1
                c.sendall(b"x" * 5000)  # longer than serial_max_line_bytes: discarded unanswered
                c.sendall(b"\r")  # ends whatever garbage is buffered: one error reply
                term = tr.server.serial["amplifier" if request else "torque"].twin.terminator
                req = request or (tr.server.config.torque.request_str.encode() + term)
                c.sendall(req)
                data = b""
                while data.count(b"\r") < 2:
                    chunk = c.recv(4096)
                    assert chunk, "serial endpoint closed the connection"
                    data += chunk
        # every server still serves correct requests
        with TwinDaq(tr.endpoints, cfg) as daq, TwinSensor(tr.endpoints, cfg) as sensor, \
                SimControl(tr.endpoints) as sim:
            daq.write_ao_v("ao0", 2.0)
            assert sensor.state().connected
            assert sim.state()["preload_n"] in (5.0, cfg.sim.preload_n)
    assert sent >= 10_000
    assert replies == 3 * 3400 and errors >= 0.8 * replies
    assert tr.server.requests_handled + tr.server.errors_sent >= replies
