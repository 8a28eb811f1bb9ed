"""Serial-dialect round trips: the amplifier and torque drivers against the simulated rig.

    python benchmarks/serial_rtt.py [--n 500] [--json]

Measures, in one run:
- `amplifier_rtt_us_*`: SerialAmplifier.monitor_v() (`xvoltage?` → `*[ ...]`) through pyserial
  `socket://` to the rig's ZeroMQ STREAM endpoint, the rig in its own process (start_embedded);
- `torque_rtt_us_*`: SerialTorqueTool.read_torque() the same way;
- `baseline_tcp_rtt_us_*`: the same SerialLink exchange against a bare TCP line-echo server in a
  thread (no ZeroMQ, no twin): the transport's floor on this machine;
- `inprocess_rtt_us_*`: SerialAmplifier against its twin through HandlerPort (no sockets): the
  parsing and twin logic alone.
A real MDT694B at 115 200 baud needs about 1.7 ms of wire time for `xvoltage?` + its reply
alone (20 bytes × 10 bits / 115 200 bit/s), so the twin's path is not what limits a poll rate.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.amplifier import AmplifierConfig, SerialAmplifier
from drivers.config import RigConfig
from drivers.serial_link import HandlerPort, SerialLink
from drivers.torque import SerialTorqueTool
from sim_device.twins.amplifier import AmplifierTwin


def _rtts_us(call: Callable[[], object], n: int) -> list[float]:
    for _ in range(min(20, n)):  # warm up
        call()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        call()
        out.append((time.perf_counter() - t0) * 1e6)
    return out


def _stats(name: str, rtts: list[float]) -> dict[str, float]:
    q = statistics.quantiles(rtts, n=100, method="inclusive")
    return {f"{name}_rtt_us_p50": statistics.median(rtts), f"{name}_rtt_us_p99": q[98]}


def _echo_server(stop: threading.Event) -> tuple[int, threading.Thread]:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(5.0)

    def run() -> None:
        conn, _ = srv.accept()
        conn.settimeout(0.2)
        buf = b""
        with conn, srv:
            while not stop.is_set():
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    return
                buf += data
                while b"\r" in buf:
                    line, buf = buf.split(b"\r", 1)
                    conn.sendall(b"*[" + line + b"]\r")

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return int(srv.getsockname()[1]), t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500, help="round trips per measurement")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if not (10 <= args.n <= 100_000):
        print(f"--n of {args.n} is not in range [10, 100000]", file=sys.stderr)
        return 2
    from sim_device.server import start_embedded

    results: dict[str, float | int | str] = {"n": args.n}
    # in-process: parsing + twin logic
    cfg = AmplifierConfig()
    twin = AmplifierTwin(cfg)
    port = HandlerPort(twin.handle, twin.terminator)
    amp_local = SerialAmplifier(cfg, port_factory=port.factory())
    amp_local.connect()
    results.update(_stats("inprocess", _rtts_us(amp_local.monitor_v, args.n)))
    # baseline: bare TCP line echo
    stop = threading.Event()
    echo_port, echo_thread = _echo_server(stop)
    link = SerialLink("echo", f"socket://127.0.0.1:{echo_port}", timeout_s=1.0)
    link.open()
    results.update(_stats("baseline_tcp", _rtts_us(lambda: link.exchange("x?", bytes), args.n)))
    link.close()
    stop.set()
    echo_thread.join(2.0)
    # the rig in its own process
    config = RigConfig()
    with start_embedded(config, "fast") as rig:
        ep = rig.endpoints
        amp = SerialAmplifier(config.amplifier.model_copy(
            update={"url": f"socket://127.0.0.1:{ep.amplifier_port}", "timeout_s": 2.0}))
        amp.connect()
        results.update(_stats("amplifier", _rtts_us(amp.monitor_v, args.n)))
        amp.close()
        tool = SerialTorqueTool(config.torque.model_copy(
            update={"url": f"socket://127.0.0.1:{ep.torque_port}", "timeout_s": 2.0}))
        tool.connect()
        results.update(_stats("torque", _rtts_us(tool.read_torque, args.n)))
        tool.close()
        results["retries"] = amp.link.retry_count + tool.link.retry_count
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        for k, v in results.items():
            print(f"{k:32s} {v:.1f}" if isinstance(v, float) else f"{k:32s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
