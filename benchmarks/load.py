"""The 500 kS/s AI stream under load, a slow consumer against a fast one, and time to safe state.

    python benchmarks/load.py [--json] [--seconds S] [--slow-factor F] [--no-faults]

The simulated rig runs in its own process at realtime pace, sampling the myRIO's aggregate AI
limit: 2 AI channels × 250 kHz = 500 kS/s (configs/rig.toml [daq] ai_aggregate_max_sps), in
blocks of --block-samples, with the trivial linear plant (sim.plant = "linear": this measures the
transport, not the model). The client is the app's TwinDaq; it streams the AO waveform ahead of
playback (load_waveform(append=True)) like the engine does.

Three runs of S seconds each, in the same invocation:
- baseline: a fast consumer (reads every block as it comes);
- slow: a consumer that spends F × the block's duration on each block (F > 1: it cannot keep up),
  with the shipped TwinDaq (its stream queue: 1000 blocks);
- slow, bounded client queue: the same consumer with a client receive queue of
  --client-fifo-blocks blocks (BoundedTwinDaq below), so the rig's FIFO overflows.

For each: samples the rig played (its own count), received, lost and reported (sample-index gaps
counted by the client, and blocks flagged overflow), lost silently (played − received − reported:
must be 0), the rig's own drop counter, and the consumer's worst lag behind the rig's clock.
Then, unless --no-faults, the fault figures of tests/reliability/faultlib.py: for each injected
fault the time from injection to the engine's safe stop.

A silent loss is a failure: the exit code is 1 if any run lost a sample without reporting it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "reliability"))

from drivers.config import RigConfig  # noqa: E402
from drivers.daq_twin import TwinDaq  # noqa: E402
from drivers.errors import StreamError  # noqa: E402
from drivers.interfaces import AcquisitionConfig  # noqa: E402

AI_CHANNELS = ("ai_sensor", "ai_monitor")
#: How far ahead of the rig's clock the client keeps the AO waveform loaded, s.
LEAD_S = 2.0
#: One upload, s of waveform (chunked further by TwinDaq).
CHUNK_S = 0.5


def _config(seconds: float, rate_hz: float, block_samples: int, fifo_blocks: int,
            watchdog_timeout_s: float | None = None) -> RigConfig:
    from faultlib import free_ports

    names = ["daq_port", "daq_stream_port", "sensor_port", "sim_control_port", "truth_port",
             "amplifier_port", "torque_port"]
    total = int(seconds * rate_hz) + block_samples
    return RigConfig.model_validate({
        "endpoints": {"host": "127.0.0.1", **dict(zip(names, free_ports(len(names)), strict=True))},
        "sim": {"pace": "realtime", "plant": "linear", "sample_rate_hz": rate_hz,
                "block_samples": block_samples, "fifo_blocks": fifo_blocks},
        "daq": {"max_queued_samples": max(1000, total)},
        "watchdog": ({} if watchdog_timeout_s is None else
                     {"timeout_s": watchdog_timeout_s, "safe_state_max_s": watchdog_timeout_s + 0.2}),
    })


def _ao_chunk(first: int, n: int, rate_hz: float) -> np.ndarray:
    """A 10 Hz sine between 0.5 and 1.5 V at the AO (10–30 V at the PZT)."""
    t = (first + np.arange(n)) / rate_hz
    return 1.0 + 0.5 * np.sin(2 * np.pi * 10.0 * t)


class BoundedTwinDaq(TwinDaq):
    """TwinDaq whose stream socket holds at most `rcv_hwm` blocks on the client side (and a
    256 KiB kernel receive buffer).

    The shipped TwinDaq's queue holds `stream_queue_blocks` (1000) blocks: a slow consumer
    falls up to that far behind the rig (20 s at 5000-sample blocks and 250 kHz) before the
    rig's send queue (sim.fifo_blocks) fills and the rig drops blocks — reported by the next
    block's overflow flag and the sample-index gap. A small client queue bounds that lag.
    """

    def __init__(self, *args: Any, rcv_hwm: int, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.rcv_hwm = rcv_hwm

    def connect(self) -> None:
        import zmq

        super().connect()
        assert self._stream is not None
        self._stream.close(linger=0)
        s = self._ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVHWM, self.rcv_hwm)
        s.setsockopt(zmq.RCVBUF, 256 * 1024)
        s.connect(f"tcp://{self.endpoints.host}:{self.endpoints.daq_stream_port}")
        self._stream = s
        self._grant(0)  # registers this socket as the stream's consumer


def stream_run(cfg: RigConfig, seconds: float, slow_factor: float,
               client_fifo_blocks: int = 0) -> dict[str, Any]:
    """Play `seconds` of waveform at cfg.sim.sample_rate_hz; consume each block, slowly if asked.

    client_fifo_blocks: 0 = the shipped TwinDaq (its default queue), else BoundedTwinDaq.
    """
    from sim_device.server import start_embedded

    rate = cfg.sim.sample_rate_hz
    bs = cfg.sim.block_samples
    n_total = int(seconds * rate)
    block_s = bs / rate
    rig = start_embedded(cfg, pace="realtime", ports="config")
    try:
        daq = (BoundedTwinDaq(rig.endpoints, cfg, timeout_s=10.0, rcv_hwm=client_fifo_blocks)
               if client_fifo_blocks else TwinDaq(rig.endpoints, cfg, timeout_s=10.0))
        daq.connect()
        try:
            daq.configure(AcquisitionConfig(rate, ("ao0",), AI_CHANNELS, bs))
            loaded = min(n_total, int((LEAD_S + CHUNK_S) * rate))
            daq.load_waveform(_ao_chunk(0, loaded, rate), final=loaded >= n_total)
            daq.start()
            t0 = time.monotonic()
            blocks = overflow_blocks = 0
            max_lag_s = 0.0
            stalled = ""
            while True:
                now = time.monotonic()
                played = (now - t0) * rate
                if loaded < n_total and loaded - played < LEAD_S * rate:
                    k = min(n_total - loaded, int(CHUNK_S * rate))
                    # final on the last chunk: its end is the intended end, not an AO underflow
                    daq.load_waveform(_ao_chunk(loaded, k, rate), append=True,
                                      final=loaded + k >= n_total)
                    loaded += k
                try:
                    blk = daq.read_block(timeout_s=5.0)
                except StreamError as exc:
                    stalled = exc.message
                    break
                if blk is None:
                    break
                blocks += 1
                overflow_blocks += int(blk.overflow)
                lag = (time.monotonic() - t0) - (blk.first_sample_index + blk.n_samples) / rate
                max_lag_s = max(max_lag_s, lag)
                if slow_factor > 0:
                    time.sleep(slow_factor * block_s)  # the consumer's work on this block
            wall_s = time.monotonic() - t0
            st = daq.raw_status()
        finally:
            daq.close()
    finally:
        rig.stop()
    played = int(st["samples_played"])
    received = daq.received_samples
    reported = daq.lost_samples
    stream = st.get("stream", {})
    return {
        "seconds": seconds,
        "sample_rate_hz": rate,
        "ai_channels": len(AI_CHANNELS),
        "aggregate_sps": rate * len(AI_CHANNELS),
        "block_samples": bs,
        "slow_factor": slow_factor,
        "client_fifo_blocks": client_fifo_blocks or "shipped TwinDaq default",
        "samples_loaded": n_total,
        "samples_played": played,
        "samples_received": received,
        "samples_lost_reported": reported,
        "samples_lost_silent": played - received - reported,
        "samples_duplicated": daq.duplicated_samples,
        "blocks_received": blocks,
        "blocks_flagged_overflow": overflow_blocks,
        "rig_samples_dropped": int(stream.get("samples_dropped", -1)),
        "max_consumer_lag_s": max_lag_s,
        "wall_s": wall_s,
        "stream_error": stalled,
        "underflow": bool(st.get("underflow")),
        "ended_early": played < n_total,
        "watchdog": st.get("watchdog", {}),
        "heartbeat_misses_at_end": daq.link.heartbeat_misses,
        # the lease margin: the client's longest interval between heartbeats and round trip,
        # the longest silence of the client as the rig saw it, and the rig's longest loop turn
        "heartbeat_period_s": cfg.watchdog.heartbeat_period_s,
        "lease_timeout_s": cfg.watchdog.timeout_s,
        "heartbeat_max_interval_s": daq.link.heartbeat_max_interval_s,
        "heartbeat_max_rtt_s": daq.link.heartbeat_max_rtt_s,
        "lease_max_gap_s": float(st.get("lease", {}).get("max_gap_s", float("nan"))),
        "rig_max_turn_s": float(st.get("lease", {}).get("max_turn_s", float("nan"))),
        "lease_trips": int(st.get("watchdog", {}).get("trips", 0)),
    }


def fault_figures(out_dir: Path) -> list[dict[str, Any]]:
    from faultlib import FAULTS, run_fault

    figs = []
    for fault in FAULTS:
        fig = run_fault(fault, out_dir)
        figs.append(fig.as_dict())
    return figs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="stream time per run, s")
    ap.add_argument("--rate-hz", type=float, default=250_000.0,
                    help="sample clock per channel, Hz (2 channels: 500 kS/s aggregate)")
    ap.add_argument("--block-samples", type=int, default=5000)
    ap.add_argument("--fifo-blocks", type=int, default=64, help="the rig's send queue, blocks")
    ap.add_argument("--slow-factor", type=float, default=1.5,
                    help="slow consumer: time spent per block as a multiple of its duration")
    ap.add_argument("--client-fifo-blocks", type=int, default=16,
                    help="the bounded client's receive queue, blocks (third run)")
    ap.add_argument("--watchdog-timeout-s", type=float, default=None,
                    help="the rig's lease/watchdog timeout for the stream runs (default: the "
                         "shipped configs/rig.toml value, 0.3 s)")
    ap.add_argument("--only", choices=("baseline", "slow", "bounded"), action="append",
                    default=None, help="run only these stream runs (repeatable; default all)")
    ap.add_argument("--no-faults", action="store_true", help="skip the fault figures")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    for name, value, lo, hi in (("--seconds", args.seconds, 0.5, 3600.0),
                                ("--slow-factor", args.slow_factor, 1.0, 100.0)):
        if not lo <= value <= hi:
            ap.error(f"{name}: Value of {value:g} is not in range [{lo:g}, {hi:g}]")
    runs = {"baseline": ("baseline_fast_consumer", 0.0, 0),
            "slow": ("slow_consumer", args.slow_factor, 0),
            "bounded": ("slow_consumer_bounded_client", args.slow_factor, args.client_fifo_blocks)}
    out: dict[str, Any] = {"benchmark": "load"}
    for key in args.only or list(runs):
        label, factor, fifo = runs[key]
        cfg = _config(args.seconds, args.rate_hz, args.block_samples, args.fifo_blocks,
                      args.watchdog_timeout_s)
        out[label] = stream_run(cfg, args.seconds, factor, fifo)
    if not args.no_faults:
        with tempfile.TemporaryDirectory() as d:
            out["faults_time_to_safe_state"] = fault_figures(Path(d))
    done = [out[runs[k][0]] for k in args.only or list(runs)]
    silent = any(r["samples_lost_silent"] != 0 for r in done)
    out["silent_loss"] = silent
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in done:
            label = f"slow factor {r['slow_factor']:g}, client queue {r['client_fifo_blocks']}"
            print(f"{label}: {r['aggregate_sps'] / 1e3:.0f} kS/s for {r['seconds']:g} s: "
                  f"played {r['samples_played']}, received {r['samples_received']}, lost "
                  f"(reported) {r['samples_lost_reported']}, lost (silent) "
                  f"{r['samples_lost_silent']}, worst lag {r['max_consumer_lag_s']:.2f} s")
        for f in out.get("faults_time_to_safe_state", []):
            print(f"fault {f['fault']}: safe stop after {f['detected_s']:.3f} s, status "
                  f"{f['status']} ({f['abort_reason'][:60]}), reconnected {f['reconnected']}")
    return 1 if silent else 0


if __name__ == "__main__":
    sys.exit(main())
