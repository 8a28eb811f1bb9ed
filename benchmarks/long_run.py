"""Runs of any length in bounded memory: a scripted run's RSS against its length, and the myRIO
service's RSS under the same stream.

    python benchmarks/long_run.py [--json] [--minutes 1,10,60] [--myrio-seconds 120]

For each run length in --minutes (minutes of drive), one `stagelab run
configs/experiments/square.toml --sim --json` in its own process, on the embedded simulated rig
(fast pace), with the square wave at 100 Hz and 100 kS/s (--set protocol.frequency_hz=100,
protocol.sample_rate_hz=100000, protocol.cycles=minutes·60·100, protocol.edge_s=0.001; low_v and
high_v as the file has them). While it runs, /proc/<pid>/status is read every 0.5 s for the
`stagelab run` process and, separately, for each of its descendants (found through
/proc/<pid>/task/*/children): the embedded sim rig (a multiprocessing 'spawn' child) and
multiprocessing's resource tracker. Per length: drive_s, samples, wall_s (the whole command,
rig start-up included), throughput (samples / wall), realtime factor, peak RSS of each process
(the larger of the highest VmRSS polled and VmHWM at the last poll), the RSS slope inside the run
(least squares over the polls from 50 % to 95 % of the wall time: start-up left out), the record's
size on disk and the run's status; then whether the engine's own streamed analysis
(runs[0]["results"]) equals app.analysis.stream.analyze_record(path) (the record read back in
chunks) on every key they share (numbers to rel 1e-9 / abs 1e-12 as in
tests/app/test_analysis_stream.py, the modal-fit keys to 1e-6; lists elementwise; None and NaN
alike: JSON prints NaN as null), and for runs of at most --in-memory-max-minutes also the
in-memory app.analysis.analyze(kind, read_run(path).data, meta_for_run(...)) of the whole
record. Each record is deleted once measured; before each run the free disk space
(shutil.disk_usage) must hold its estimated size (bytes per sample × samples) plus a margin,
else that length is skipped, with a message.

The baseline, in the same run, is "memory flat": the ratio peak RSS(longest) / peak RSS(shortest)
and the RSS growth per minute of drive, a least-squares line through (minutes, peak RSS) over the
lengths, for the `stagelab run` process and for the sim rig. (The issue's pre-change figure, 2.1 GB
at 300 s and 50 kS/s, was measured on other code and is not a measurement of this run.)

Then the myRIO service (drivers/myrio/service.py) under the same stream: `python -m
drivers.myrio.service --emulate` on free loopback ports (as tests/drivers/test_myrio_service.py
starts it), its budget line ("memory ..." the second line of its stdout) kept; a
drivers.daq_twin.TwinDaq client configures 100 kS/s (ai_sensor, ai_monitor), streams the same
square wave (app.protocols.Square(...).compile().samples(a, b), AO V = PZT V / the rig config's
amplifier gain) in chunks kept --myrio-lead-s ahead of the samples received, and reads every AI
block, for --myrio-seconds of drive; the service's VmRSS is read every --myrio-poll-s (5 s).
Reported: its RSS after the first poll, the highest, the last, the slope (MB per minute of wall
time and of drive), samples received and lost, and how the stream ended. NO myRIO IS HERE: the
backend is drivers/myrio/emulator.py's software FPGA, which is not clocked by wall time — it plays
as fast as the service reads its FIFO, never past what is loaded (ScanCount) — so the stream runs
at whatever pace the service manages (realtime_factor says which); on a real myRIO the clock is
the FPGA's and an hour of stream takes an hour.

Exit code 0 if every run completed (a length skipped for lack of disk counts as not completed,
and so does a myRIO stream that did not end complete) and the `stagelab run` peak RSS stayed
under --rss-limit-mb (500 MB), else 1.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "reliability"))  # faultlib.free_ports

from app.analysis import analyze, meta_for_run  # noqa: E402
from app.analysis.stream import analyze_record  # noqa: E402
from app.protocols import Square  # noqa: E402
from app.recorder import read_run  # noqa: E402

EXPERIMENT = "configs/experiments/square.toml"
FREQUENCY_HZ = 100.0
RATE_HZ = 100_000.0
POLL_S = 0.5
MB = 1e6
#: the record's bytes per sample before one was measured (a 100 kS/s square record: ~45 B)
BYTES_PER_SAMPLE_GUESS = 48.0
#: free disk to leave beyond the record's estimated size
DISK_MARGIN_BYTES = 2 * 2**30
#: keys from scipy's least-squares modal fit: its own tolerance bounds them (as the tests)
LOOSE = {"fit_fnf_hz": 1e-6, "fit_damping_ratio": 1e-6}
AI_CHANNELS = ("ai_sensor", "ai_monitor")


# ---------------------------------------------------------------------------------- /proc
def proc_status(pid: int) -> dict[str, int] | None:
    """VmRSS and VmHWM of pid, kB (None once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    out = {}
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(rest.split()[0])
    return out if "VmRSS" in out else None


def descendants(pid: int) -> list[int]:
    """Every descendant of pid (children of each of its threads, recursively)."""
    found: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except FileNotFoundError:
            continue
        for t in tasks:
            try:
                kids = Path(f"/proc/{p}/task/{t}/children").read_text().split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            for k in map(int, kids):
                if k not in found:
                    found.append(k)
                    todo.append(k)
    return found


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except (FileNotFoundError, ProcessLookupError):
        return ""


def role(cmd: str) -> str:
    if "resource_tracker" in cmd:
        return "resource_tracker"
    if "spawn_main" in cmd:
        return "sim_rig"
    return "other"


class Watch:
    """RSS polls of one process: (t, VmRSS kB), and VmHWM at the last poll."""

    def __init__(self, pid: int, t0: float) -> None:
        self.pid, self.t0 = pid, t0
        self.cmd = cmdline(pid)
        self.polls: list[tuple[float, int]] = []
        self.hwm_kb = 0
        self.role = ""

    def poll(self, now: float) -> bool:
        st = proc_status(self.pid)
        if st is None:
            return False
        self.polls.append((now - self.t0, st["VmRSS"]))
        self.hwm_kb = max(self.hwm_kb, st.get("VmHWM", 0))
        if not self.cmd:
            self.cmd = cmdline(self.pid)
        return True

    def summary(self, wall_s: float) -> dict[str, Any]:
        rss = [r for _, r in self.polls]
        peak_kb = max([self.hwm_kb, *rss]) if rss else 0
        return {
            "pid": self.pid,
            "role": self.role or role(self.cmd),
            "polls": len(rss),
            "peak_rss_mb": round(peak_kb * 1024 / MB, 1),
            "max_polled_rss_mb": round(max(rss) * 1024 / MB, 1) if rss else None,
            "vmhwm_at_last_poll_mb": round(self.hwm_kb * 1024 / MB, 1),
            "last_polled_rss_mb": round(rss[-1] * 1024 / MB, 1) if rss else None,
            "in_run_slope_mb_per_min": in_run_slope(self.polls, wall_s),
            "rss_trace_s_mb": trace(self.polls),
        }


def lsq_slope(x: list[float], y: list[float]) -> float | None:
    """Least-squares slope of y on x (None with fewer than two distinct x)."""
    if len(x) < 2 or len(set(x)) < 2:
        return None
    return float(np.polyfit(np.asarray(x, float), np.asarray(y, float), 1)[0])


def trace(polls: list[tuple[float, int]], points: int = 12) -> list[list[float]]:
    """At most `points` of the polls, evenly spaced: [t s, RSS MB]."""
    if not polls:
        return []
    idx = sorted({round(i * (len(polls) - 1) / max(points - 1, 1)) for i in range(points)})
    return [[round(polls[i][0], 1), round(polls[i][1] * 1024 / MB, 1)] for i in idx]


def in_run_slope(polls: list[tuple[float, int]], wall_s: float) -> float | None:
    """RSS slope, MB per minute of wall time, over the polls in [50 %, 95 %] of the run (the
    rig's start, the JIT and the buffers filling are in the first half)."""
    pts = [(t, r) for t, r in polls if 0.5 * wall_s <= t <= 0.95 * wall_s]
    s = lsq_slope([t / 60.0 for t, _ in pts], [r * 1024 / MB for _, r in pts])
    return None if s is None else round(s, 3)


# ---------------------------------------------------------------------------------- analysis
def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _nan(v: Any) -> bool:
    return v is None or (_is_num(v) and math.isnan(float(v)))


def _short(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return f"list of {len(v)}"
    if isinstance(v, dict):
        return f"dict of {len(v)}"
    return v if _is_num(v) or v is None or isinstance(v, (bool, str)) else repr(v)


def compare(got: Any, expected: Any, path: str, rel: float = 1e-9,
            out: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Differences between two results (floats to rel, abs 1e-12; None ≡ NaN; the rest exactly)."""
    out = [] if out is None else out

    def bad(why: str) -> None:
        out.append({"key": path, "why": why, "a": _short(got), "b": _short(expected)})

    if isinstance(expected, dict) or isinstance(got, dict):
        if not (isinstance(got, dict) and isinstance(expected, dict)):
            bad("type")
        else:
            if set(got) != set(expected):
                bad(f"keys differ: {sorted(set(got) ^ set(expected))[:10]}")
            for k in sorted(set(got) & set(expected)):
                compare(got[k], expected[k], f"{path}.{k}", LOOSE.get(k, rel), out)
    elif isinstance(expected, (list, tuple)) or isinstance(got, (list, tuple)):
        if not (isinstance(got, (list, tuple)) and isinstance(expected, (list, tuple))):
            bad("type")
        elif len(got) != len(expected):
            bad(f"length {len(got)} vs {len(expected)}")
        else:
            before = len(out)
            for i, (g, e) in enumerate(zip(got, expected, strict=True)):
                compare(g, e, f"{path}[{i}]", rel, out)
                if len(out) - before >= 3:  # a few elements say enough
                    break
    elif _nan(got) or _nan(expected):
        if not (_nan(got) and _nan(expected)):
            bad("None/NaN on one side only")
    elif _is_num(got) and _is_num(expected):
        g, e = float(got), float(expected)
        if not abs(g - e) <= max(rel * abs(e), 1e-12):
            bad(f"differ by {abs(g - e):.3g} (rel {abs(g - e) / max(abs(e), 1e-300):.3g})")
    elif got != expected or type(got) is not type(expected):
        bad("differ")
    return out


def compare_shared(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    shared = sorted(set(a) & set(b))
    diffs: list[dict[str, Any]] = []
    for k in shared:
        compare(a[k], b[k], k, LOOSE.get(k, 1e-9), diffs)
    # nothing shared (an aborted run's results hold no analysis): not a comparison at all
    return {"equal": (not diffs) if shared else None, "shared_keys": len(shared),
            "mismatching_keys": sorted({d["key"].split(".")[0].split("[")[0] for d in diffs}),
            "mismatches": diffs[:20]}


# ---------------------------------------------------------------------------------- stagelab run
def _square_fields() -> dict[str, float]:
    proto = tomllib.loads((ROOT / EXPERIMENT).read_text())["protocol"]
    return {"low_v": float(proto.get("low_v", 0.0)), "high_v": float(proto.get("high_v", 100.0)),
            "duty": float(proto.get("duty", 0.5))}


def _stagelab() -> list[str]:
    exe = Path(sys.executable).parent / "stagelab"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("stagelab")
    if found:
        return [found]
    return [sys.executable, "-c", "import sys; from app.cli.main import main; sys.exit(main())"]


def _dir_bytes(d: Path) -> int:
    return sum(p.stat().st_size for p in d.rglob("*") if p.is_file())


def one_run(minutes: float, edge_s: float, tmp_root: Path, bytes_per_sample: float,
            in_memory: bool, quiet: bool) -> dict[str, Any]:
    cycles = max(1, int(round(minutes * 60.0 * FREQUENCY_HZ)))
    f = _square_fields()
    proto = Square(frequency_hz=FREQUENCY_HZ, sample_rate_hz=RATE_HZ, cycles=cycles,
                   edge_s=edge_s, **f)
    n_expected = proto.compile().n_samples
    out: dict[str, Any] = {"minutes": minutes, "cycles": cycles, "expected_samples": n_expected}
    need = int(n_expected * bytes_per_sample * 1.1) + DISK_MARGIN_BYTES
    free = shutil.disk_usage(tmp_root).free
    out["disk_free_gb"] = round(free / 1e9, 1)
    out["disk_needed_gb"] = round(need / 1e9, 1)
    if free < need:
        out["status"] = "skipped"
        out["skipped"] = (f"not enough disk in {tmp_root}: {free / 1e9:.1f} GB free, the record "
                          f"needs ~{n_expected * bytes_per_sample / 1e9:.1f} GB + "
                          f"{DISK_MARGIN_BYTES / 1e9:.1f} GB margin")
        print(f"long_run: {minutes:g} min skipped: {out['skipped']}", file=sys.stderr)
        return out
    work = Path(tempfile.mkdtemp(prefix="long_run_", dir=tmp_root))
    try:
        cmd = [*_stagelab(), "run", EXPERIMENT, "--sim", "--json", "--out", str(work / "rec"),
               "--set", f"protocol.frequency_hz={FREQUENCY_HZ:g}",
               "--set", f"protocol.sample_rate_hz={RATE_HZ:g}",
               "--set", f"protocol.cycles={cycles}",
               "--set", f"protocol.edge_s={edge_s:g}",
               "--set", f"protocol.low_v={f['low_v']:g}",
               "--set", f"protocol.high_v={f['high_v']:g}"]
        out["command"] = " ".join(["stagelab", *cmd[cmd.index("run"):]])
        if not quiet:
            print(f"long_run: {minutes:g} min of drive ({n_expected} samples) ...", file=sys.stderr,
                  flush=True)
        t0 = time.monotonic()
        with open(work / "stdout.json", "w") as so, open(work / "stderr.txt", "w") as se:
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=so, stderr=se)
            main_w = Watch(proc.pid, t0)
            main_w.role = "stagelab_run"
            kids: dict[int, Watch] = {}
            while proc.poll() is None:
                now = time.monotonic()
                main_w.poll(now)
                for k in descendants(proc.pid):
                    if k not in kids:
                        kids[k] = Watch(k, t0)
                    kids[k].poll(now)
                time.sleep(POLL_S)
            rc = proc.wait()
        wall = time.monotonic() - t0
        out["exit_code"] = rc
        out["wall_s"] = round(wall, 2)
        text = (work / "stdout.json").read_text()
        try:
            run = json.loads(text)["runs"][0]
        except (ValueError, KeyError, IndexError):
            out["status"] = "failed"
            out["error"] = ((work / "stderr.txt").read_text()[-2000:] or text[-2000:]).strip()
            return out
        if rc != 0 or run.get("status") != "complete":
            out["stderr_tail"] = (work / "stderr.txt").read_text()[-2000:].strip()
        res = run.get("results") or {}
        samples = int(res.get("samples") or n_expected)
        out["status"] = run.get("status")
        out["abort_reason"] = run.get("abort_reason", "")
        out["samples"] = samples
        out["drive_s"] = round(samples / RATE_HZ, 2)
        out["throughput_samples_per_s"] = round(samples / wall)
        out["realtime_factor"] = round(samples / RATE_HZ / wall, 2)
        out["stagelab_run"] = main_w.summary(wall)
        out["peak_rss_mb"] = out["stagelab_run"]["peak_rss_mb"]
        children = [w.summary(wall) | {"cmdline": w.cmd[:120]} for w in kids.values()]
        out["children"] = children
        sims = [c for c in children if c["role"] == "sim_rig"]
        out["sim_rig_peak_rss_mb"] = max((c["peak_rss_mb"] for c in sims), default=None)
        out["sim_rig_in_run_slope_mb_per_min"] = (sims[0]["in_run_slope_mb_per_min"]
                                                  if len(sims) == 1 else None)
        path = Path(run["file"])
        out["record_mb"] = round(_dir_bytes(work / "rec") / MB, 1)
        out["record_bytes_per_sample"] = round(_dir_bytes(work / "rec") / max(samples, 1), 2)
        t1 = time.monotonic()
        rec = analyze_record(path)
        out["analyze_record_s"] = round(time.monotonic() - t1, 1)
        out["engine_vs_record"] = compare_shared(res, rec)
        if in_memory:
            data = read_run(path)
            meta = meta_for_run(data.metadata, data.sample_rate_hz, events=data.events)
            mem = analyze(data.protocol_kind, data.data, meta)
            del data
            out["record_vs_in_memory"] = compare_shared(rec, mem)
            out["engine_vs_in_memory"] = compare_shared(res, mem)
        out["results_excerpt"] = {k: res.get(k) for k in (
            "cycles", "mean_amplitude_um", "amplitude_decay_pct", "detected_separations",
            "separation_events", "gap_samples", "preload_fit_n")}
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ---------------------------------------------------------------------------------- myRIO
def myrio_stream(seconds: float, edge_s: float, lead_s: float, chunk_s: float, poll_s: float,
                 block_samples: int) -> dict[str, Any]:
    from faultlib import free_ports

    from drivers.config import EndpointsConfig, load_rig_config
    from drivers.daq_twin import TwinDaq
    from drivers.errors import DeviceError
    from drivers.interfaces import AcquisitionConfig

    d_port, s_port = free_ports(2)
    sets = [f"endpoints.daq_port={d_port}", f"endpoints.daq_stream_port={s_port}"]
    cfg = load_rig_config(None, sets)
    gain = float(cfg.amplifier.gain_v_per_v)
    cycles = max(1, int(round(seconds * FREQUENCY_HZ)))
    comp = Square(frequency_hz=FREQUENCY_HZ, sample_rate_hz=RATE_HZ, cycles=cycles,
                  edge_s=edge_s, **_square_fields()).compile()
    n_total = comp.n_samples
    out: dict[str, Any] = {"drive_s_requested": seconds, "samples_loaded_total": n_total,
                           "sample_rate_hz": RATE_HZ, "ai_channels": list(AI_CHANNELS),
                           "block_samples": block_samples, "lead_s": lead_s, "chunk_s": chunk_s,
                           "amplifier_gain_v_per_v": gain, "poll_s": poll_s}
    cmd = [sys.executable, "-m", "drivers.myrio.service", "--emulate"]
    for s in sets:
        cmd += ["--set", s]
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            assert proc.stdout is not None
            ready = proc.stdout.readline().strip()
            budget = proc.stdout.readline().strip()
            out["service_endpoints_line"] = ready
            out["service_memory_line"] = budget
            if f"tcp://127.0.0.1:{d_port}" not in ready:
                err.seek(0)
                out["status"] = "failed"
                out["error"] = (err.read()[-2000:] or ready).strip()
                return out
            t0 = time.monotonic()
            w = Watch(proc.pid, t0)
            drive_at_poll: list[float] = []
            next_poll = t0 + poll_s
            chunk = max(1, int(chunk_s * RATE_HZ))
            lead = int(lead_s * RATE_HZ)
            received = lost = blocks = overflow_blocks = 0
            ended = ""
            ep = EndpointsConfig(host="127.0.0.1", daq_port=d_port, daq_stream_port=s_port)
            with TwinDaq(ep, cfg, timeout_s=10.0) as daq:
                daq.configure(AcquisitionConfig(RATE_HZ, ("ao0",), AI_CHANNELS, block_samples))
                loaded = min(n_total, lead + chunk)
                daq.load_waveform(comp.samples(0, loaded) / gain, final=loaded >= n_total)
                daq.start()
                t_start = time.monotonic()
                at = 0  # the end of the last block received, waveform index
                while True:
                    if loaded < n_total and loaded - at < lead:
                        k = min(chunk, n_total - loaded)
                        daq.load_waveform(comp.samples(loaded, loaded + k) / gain, append=True,
                                          final=loaded + k >= n_total)
                        loaded += k
                    try:
                        blk = daq.read_block(timeout_s=10.0)
                    except DeviceError as exc:
                        ended = f"stream error: {exc}"
                        break
                    now = time.monotonic()
                    if now >= next_poll:
                        if w.poll(now):
                            drive_at_poll.append(at / RATE_HZ)
                        next_poll += poll_s
                    if blk is None:
                        break
                    blocks += 1
                    received += blk.n_samples
                    lost += blk.lost_samples
                    overflow_blocks += int(blk.overflow)
                    at = blk.first_sample_index + blk.n_samples
                wall = time.monotonic() - t_start
                w.poll(time.monotonic())
                drive_at_poll.append(at / RATE_HZ)
                st = daq.raw_status()
            out["underflow"] = bool(st.get("underflow"))
            out["samples_played"] = int(st.get("samples_played", -1))
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=10.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=5.0)
    rss_mb = [r * 1024 / MB for _, r in w.polls]
    out.update({
        "samples_received": received,
        "samples_lost_reported": int(lost),
        "blocks": blocks,
        "blocks_flagged_overflow": overflow_blocks,
        "drive_s": round(at / RATE_HZ, 2),
        "wall_s": round(wall, 2),
        "realtime_factor": round(at / RATE_HZ / wall, 2) if wall > 0 else None,
        "polls": len(rss_mb),
        "rss_at_start_mb": round(rss_mb[0], 1) if rss_mb else None,
        "rss_max_mb": round(max(rss_mb), 1) if rss_mb else None,
        "rss_last_mb": round(rss_mb[-1], 1) if rss_mb else None,
        "vmhwm_mb": round(w.hwm_kb * 1024 / MB, 1),
        "rss_slope_mb_per_min_wall": _round(lsq_slope([t / 60 for t, _ in w.polls], rss_mb)),
        "rss_slope_mb_per_min_drive": _round(lsq_slope([s / 60 for s in drive_at_poll], rss_mb)),
        "rss_polls_mb": [round(r, 1) for r in rss_mb],
        "ended": ended,
    })
    complete = (not ended and received + lost == n_total and not out["underflow"])
    out["status"] = "complete" if complete else ("underflow" if out["underflow"] else "incomplete")
    return out


def _round(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(x, nd)


# ---------------------------------------------------------------------------------- main
def _minutes(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of minutes: {text!r}"
                                         ) from None
    if not vals or any(not 0 < v <= 166 for v in vals):  # cycles ≤ 1 000 000 at 100 Hz
        raise argparse.ArgumentTypeError(f"minutes must be in (0, 166]: {text!r}")
    return sorted(vals)


def baseline(runs: list[dict[str, Any]]) -> dict[str, Any]:
    done = [r for r in runs if r.get("status") == "complete" and r.get("peak_rss_mb")]
    out: dict[str, Any] = {"lengths_measured": len(done)}
    if not done:
        return out
    lo, hi = done[0], done[-1]
    for name, key in (("stagelab_run", "peak_rss_mb"), ("sim_rig", "sim_rig_peak_rss_mb")):
        vals = [(r["minutes"], r[key]) for r in done if r.get(key) is not None]
        if not vals:
            continue
        ratio = (hi[key] / lo[key]) if hi.get(key) and lo.get(key) else None
        slope = lsq_slope([m for m, _ in vals], [v for _, v in vals])
        out[name] = {
            "peak_rss_ratio_longest_to_shortest": _round(ratio),
            "longest_minutes": hi["minutes"], "shortest_minutes": lo["minutes"],
            "rss_growth_mb_per_min_of_drive": _round(slope),
            # the same per square-wave cycle (100 per second of drive)
            "rss_growth_kb_per_cycle": _round(None if slope is None
                                              else slope * 1e3 / (60.0 * FREQUENCY_HZ)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--minutes", type=_minutes, default=_minutes("1,10,60"),
                    help="run lengths, minutes of drive, comma-separated (default 1,10,60)")
    ap.add_argument("--edge-s", type=float, default=0.001,
                    help="the square's edge, s (shorter than half the 10 ms period)")
    ap.add_argument("--in-memory-max-minutes", type=float, default=1.0,
                    help="also compare with the in-memory analysis for runs up to this long")
    ap.add_argument("--tmp-dir", default=tempfile.gettempdir(), help="where records go")
    ap.add_argument("--rss-limit-mb", type=float, default=500.0)
    ap.add_argument("--myrio-seconds", type=float, default=120.0,
                    help="seconds of drive streamed through the myRIO service (0: skip)")
    ap.add_argument("--myrio-poll-s", type=float, default=5.0)
    ap.add_argument("--myrio-lead-s", type=float, default=0.5)
    ap.add_argument("--myrio-chunk-s", type=float, default=0.25)
    ap.add_argument("--block-samples", type=int, default=2000)
    args = ap.parse_args(argv)
    tmp_root = Path(args.tmp_dir)
    result: dict[str, Any] = {
        "benchmark": "long_run",
        "experiment": EXPERIMENT,
        "frequency_hz": FREQUENCY_HZ, "sample_rate_hz": RATE_HZ, "edge_s": args.edge_s,
        "poll_s": POLL_S, "rss_limit_mb": args.rss_limit_mb,
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
    }
    runs: list[dict[str, Any]] = []
    bps = BYTES_PER_SAMPLE_GUESS
    for m in args.minutes:
        r = one_run(m, args.edge_s, tmp_root, bps, m <= args.in_memory_max_minutes, args.json)
        runs.append(r)
        if r.get("record_bytes_per_sample"):
            bps = max(bps, float(r["record_bytes_per_sample"]))
        if not args.json:
            _print_run(r)
    result["runs"] = runs
    result["baseline_memory_flat"] = baseline(runs)
    if args.myrio_seconds > 0:
        if not args.json:
            print(f"long_run: myRIO service, {args.myrio_seconds:g} s of drive ...",
                  file=sys.stderr, flush=True)
        result["myrio_service"] = myrio_stream(args.myrio_seconds, args.edge_s, args.myrio_lead_s,
                                               args.myrio_chunk_s, args.myrio_poll_s,
                                               args.block_samples)
    result["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    completed = all(r.get("status") == "complete" for r in runs) and (
        "myrio_service" not in result or result["myrio_service"].get("status") == "complete")
    under = all((r.get("peak_rss_mb") or math.inf) < args.rss_limit_mb for r in runs)
    analysis_equal = all(r.get(k, {}).get("equal") is not False for r in runs
                         for k in ("engine_vs_record", "record_vs_in_memory"))
    result["all_completed"] = completed
    result["peak_rss_under_limit"] = under
    result["analysis_equal"] = analysis_equal
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_summary(result)
    return 0 if completed and under else 1


def _print_run(r: dict[str, Any]) -> None:
    if r.get("status") == "skipped" or "samples" not in r:
        print(f"{r['minutes']:>6g} min: {r.get('status')}: {r.get('skipped') or r.get('error')}")
        return
    eq = r["engine_vs_record"]
    mem = r.get("record_vs_in_memory")
    print(f"{r['minutes']:>6g} min: {r['samples']} samples in {r['wall_s']:.1f} s "
          f"({r['throughput_samples_per_s'] / 1e6:.2f} MS/s, {r['realtime_factor']:.1f}× real "
          f"time), status {r['status']}; peak RSS stagelab run {r['peak_rss_mb']:.0f} MB, "
          f"sim rig {r['sim_rig_peak_rss_mb']} MB; record {r['record_mb']:.0f} MB; analysis "
          f"engine = record: {eq['equal']} ({eq['shared_keys']} keys"
          f"{'; differ: ' + ', '.join(eq['mismatching_keys']) if eq['mismatching_keys'] else ''})"
          + ("" if mem is None else f", record = in memory: {mem['equal']}"))


def _print_summary(res: dict[str, Any]) -> None:
    b = res["baseline_memory_flat"]
    for name in ("stagelab_run", "sim_rig"):
        if name in b:
            x = b[name]
            print(f"memory flat, {name}: peak RSS {x['longest_minutes']:g} min / "
                  f"{x['shortest_minutes']:g} min = {x['peak_rss_ratio_longest_to_shortest']}; "
                  f"growth {x['rss_growth_mb_per_min_of_drive']} MB per minute of drive")
    m = res.get("myrio_service")
    if m:
        if "samples_received" not in m:
            print(f"myRIO service: {m.get('status')}: {m.get('error')}")
        else:
            print(f"myRIO service ({m['service_memory_line']}): {m['drive_s']:g} s of drive in "
                  f"{m['wall_s']:.1f} s ({m['realtime_factor']}× real time), status "
                  f"{m['status']}; RSS start {m['rss_at_start_mb']} MB, max {m['rss_max_mb']} MB, "
                  f"slope {m['rss_slope_mb_per_min_wall']} MB/min (wall), "
                  f"{m['rss_slope_mb_per_min_drive']} MB/min (drive)")
    print(f"all completed: {res['all_completed']}; stagelab run peak RSS under "
          f"{res['rss_limit_mb']:g} MB: {res['peak_rss_under_limit']}; analyses equal: "
          f"{res['analysis_equal']}")


if __name__ == "__main__":
    sys.exit(main())
