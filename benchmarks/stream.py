"""AI streaming from the DAQ twin: losses, the highest lossless rate, the raw-ZeroMQ baseline and
the command round trip — all measured in one run.

    python benchmarks/stream.py --rate-hz 500000 --seconds 60 --json

- The twin runs in its own process (sim_device.server.start_embedded) at **realtime** pace:
  its sample clock is paced to wall time and blocks are sent as produced, so a consumer that
  cannot keep up loses samples (reported by the seq / first-sample-index checks, never silent).
- ``--rate-hz`` is the aggregate AI rate (samples/s over all AI channels); with ``--channels 2``
  the sample clock is rate/2 (500 kS/s = 2 × 250 kHz, the myRIO's maximum). The plant is the
  lumped model (``--plant model``), so the model's own speed is part of what is measured.
- ``max_lossless_rate_hz``: short runs at rising rates (``--search-seconds`` each) with the rig's
  benchmark mode ``sim.unlimited_rates = true`` (the myRIO's 500 kS/s limit lifted, documented in
  configs/rig.toml) and 4 AI channels; a rate is lossless if no sample is lost or duplicated and
  the stream keeps pace with the clock (finishes within 5 % + 0.5 s of its duration). Above the
  model's speed the search uses the same plant, so the figure is honest about the model.
- ``zmq_baseline_rate_hz``: raw ZeroMQ PUSH/PULL between two processes, messages of the same
  size as one AI block (uint16 codes, same block size and channel count), as fast as they go.
- ``rtt_us_p50/p99``: ``daq.status`` request → reply on loopback against the same twin.
- ``--consumer-delay-ms D``: a deliberately slow consumer; samples are lost by design and
  ``losses_all_reported`` says whether every sample the rig dropped came back as a reported gap.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.errors import StreamError
from drivers.interfaces import AcquisitionConfig
from sim_device.server import start_embedded

EXTRA_AI = {"ai_g1": {"connector": "B", "pin": 0, "source": "ground"},
            "ai_g2": {"connector": "B", "pin": 1, "source": "ground"}}


def _config(plant: str, block: int, unlimited: bool, channels: int) -> RigConfig:
    data: dict[str, Any] = {"sim": {"plant": plant, "block_samples": block, "unlimited_rates": unlimited,
                                    "fifo_blocks": 64}}
    if channels > 2:
        data["daq"] = {"ai": {"ai_sensor": {"connector": "C", "pin": 0, "source": "sensor"},
                              "ai_monitor": {"connector": "A", "pin": 0, "source": "amplifier_monitor"},
                              **dict(list(EXTRA_AI.items())[: channels - 2])}}
    return RigConfig.model_validate(data)


def _channels(n: int) -> tuple[str, ...]:
    return ("ai_sensor", "ai_monitor", *list(EXTRA_AI)[: n - 2])[:n]


def stream_run(rate_hz: float, seconds: float, channels: int, block: int, plant: str,
               unlimited: bool, rtt_requests: int = 0, consumer_delay_s: float = 0.0,
               queue_blocks: int = 1000) -> dict[str, Any]:
    """One realtime streaming run against a fresh twin process."""
    clock_hz = rate_hz / channels
    cfg = _config(plant, block, unlimited, channels)
    n = int(round(clock_hz * seconds))
    t = np.arange(n, dtype=np.float64) / clock_hz
    wave = 2.5 + 2.0 * np.sin(2.0 * np.pi * 50.0 * t)  # 50 Hz, 10–90 V at the PZT
    out: dict[str, Any] = {}
    with start_embedded(cfg, "realtime") as rig, \
            TwinDaq(rig.endpoints, cfg, timeout_s=30.0, stream_queue_blocks=queue_blocks) as daq:
        daq.configure(AcquisitionConfig(clock_hz, ("ao0",), _channels(channels), block))
        if rtt_requests:
            rtts = []
            for _ in range(rtt_requests):
                t0 = time.perf_counter()
                daq.link.request(wire.DaqStatus(id=0))
                rtts.append((time.perf_counter() - t0) * 1e6)
            out["rtt_us_p50"] = float(np.percentile(rtts, 50))
            out["rtt_us_p99"] = float(np.percentile(rtts, 99))
        daq.load_waveform(wave)
        del wave, t
        t0 = time.perf_counter()
        daq.start()
        scans = 0
        while True:
            try:
                blk = daq.read_block(timeout_s=5.0)
            except StreamError as exc:
                out["error"] = str(exc)
                break
            if blk is None:
                break
            scans += blk.n_samples
            if consumer_delay_s:
                time.sleep(consumer_delay_s)  # a deliberately slow consumer (--consumer-delay-ms)
        elapsed = time.perf_counter() - t0
        status = daq.raw_status()
    out.update({
        "rate_hz": rate_hz, "seconds": seconds, "channels": channels, "sample_clock_hz": clock_hz,
        "block_samples": block, "received_samples": scans * channels,
        "expected_samples": n * channels, "lost_samples": daq.lost_samples * channels,
        "duplicated_samples": daq.duplicated_samples * channels, "elapsed_s": elapsed,
        "server_blocks_dropped": status["stream"]["blocks_dropped"],
        "server_samples_dropped": status["stream"]["samples_dropped"] * channels,
    })
    # every sample the rig dropped must show up as a reported gap at the client
    out["losses_all_reported"] = out["server_samples_dropped"] == out["lost_samples"]
    out["lossless"] = (out["lost_samples"] == 0 and out["duplicated_samples"] == 0
                       and out["received_samples"] == out["expected_samples"]
                       and elapsed <= seconds * 1.05 + 0.5 and "error" not in out)
    return out


def _pusher(address: str, nbytes: int, count: int) -> None:
    import zmq

    ctx = zmq.Context()
    s = ctx.socket(zmq.PUSH)
    s.setsockopt(zmq.LINGER, -1)
    s.connect(address)
    payload = np.zeros(nbytes // 2, dtype=np.uint16)
    header = b'{"v":1,"seq":0}'
    for _ in range(count):
        s.send_multipart([b"ai_block", header, payload], copy=False)
    s.close()
    ctx.term()


def zmq_baseline(block: int, channels: int, seconds: float = 2.0) -> float:
    """Raw PUSH/PULL across processes, one AI block's bytes per message: samples/s."""
    import zmq

    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    nbytes = block * channels * 2
    count = 20
    # calibrate the count so the run lasts about `seconds`
    proc_ctx = mp.get_context("spawn")
    best = 0.0
    for _ in range(2):
        p = proc_ctx.Process(target=_pusher, args=(f"tcp://127.0.0.1:{port}", nbytes, count))
        p.start()
        pull.recv_multipart()
        t0 = time.perf_counter()
        for _ in range(count - 1):
            pull.recv_multipart(copy=False)
        dt = time.perf_counter() - t0
        p.join(30)
        rate = (count - 1) * block * channels / dt
        best = max(best, rate)
        count = max(20, int(rate * seconds / (block * channels)))
    pull.close()
    ctx.term()
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate-hz", type=float, default=500_000.0, help="aggregate AI rate, samples/s")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--channels", type=int, default=2, choices=(2, 3, 4))
    ap.add_argument("--block", type=int, default=5000, help="samples per channel per block")
    ap.add_argument("--plant", choices=("model", "linear"), default="model")
    ap.add_argument("--search-seconds", type=float, default=3.0)
    ap.add_argument("--search-max-hz", type=float, default=8e6)
    ap.add_argument("--no-search", action="store_true")
    ap.add_argument("--consumer-delay-ms", type=float, default=0.0,
                    help="slow consumer: sleep this long after each block (losses expected, "
                         "and every one must be reported)")
    ap.add_argument("--queue-blocks", type=int, default=1000,
                    help="client-side stream queue, blocks (small = the rig drops sooner)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    main_run = stream_run(args.rate_hz, args.seconds, args.channels, args.block, args.plant,
                          unlimited=args.rate_hz / args.channels > 250_000.0, rtt_requests=2000,
                          consumer_delay_s=args.consumer_delay_ms / 1000.0,
                          queue_blocks=args.queue_blocks)
    search = []
    max_ok = args.rate_hz if main_run["lossless"] else 0.0
    stopped = "not run"
    if not args.no_search:
        rate = 1e6
        stopped = "ceiling"
        while rate <= args.search_max_hz:
            r = stream_run(rate, args.search_seconds, 4, args.block, args.plant, unlimited=True)
            search.append({k: r[k] for k in ("rate_hz", "lossless", "lost_samples", "elapsed_s",
                                              "received_samples", "expected_samples")})
            if not r["lossless"]:
                stopped = "loss"
                break
            max_ok = max(max_ok, rate)
            rate *= 2 if rate < 4e6 else 1.25
    baseline = zmq_baseline(args.block, args.channels)
    result = {
        "received_samples": main_run["received_samples"],
        "expected_samples": main_run["expected_samples"],
        "lost_samples": main_run["lost_samples"],
        "duplicated_samples": main_run["duplicated_samples"],
        "max_lossless_rate_hz": max_ok,
        "zmq_baseline_rate_hz": baseline,
        "rtt_us_p50": main_run["rtt_us_p50"],
        "rtt_us_p99": main_run["rtt_us_p99"],
        "rate_hz": args.rate_hz, "seconds": args.seconds, "channels": args.channels,
        "sample_clock_hz": main_run["sample_clock_hz"], "block_samples": args.block,
        "plant": args.plant, "pace": "realtime", "elapsed_s": main_run["elapsed_s"],
        "lossless": main_run["lossless"],
        "server_samples_dropped": main_run["server_samples_dropped"],
        "losses_all_reported": main_run["losses_all_reported"],
        "consumer_delay_ms": args.consumer_delay_ms, "search": search,
        "search_stopped_by": stopped,
        "search_note": ("a lower bound: the search reached its ceiling (--search-max-hz; the "
                        "model's sample clock tops out at 2 MHz, i.e. 8 MS/s over 4 AI channels)"
                        if stopped == "ceiling" else "the first rate that lost samples ends it"),
        "baseline": "raw ZeroMQ PUSH/PULL across two processes, messages of one block "
                    f"({args.block} × {args.channels} uint16), same run",
    }
    if "error" in main_run:
        result["error"] = main_run["error"]
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:24s} {v}")
    if args.consumer_delay_ms:
        return 0 if main_run["losses_all_reported"] else 1
    return 0 if main_run["lossless"] else 1


if __name__ == "__main__":
    sys.exit(main())
