"""How `stagelab map` scales: thresholds per second on 1 and 2 workers against a serial loop.

    python benchmarks/map_scale.py [--json] [--quick] [--large-points N] [--no-large]

In one run, on the same grid of sine points (the map's real code path: app.maps.points, i.e.
sim_device.model.separation.separation_threshold per point, written to a Zarr store chunk by
chunk by app.maps.engine):
- the baseline: a serial loop in this process (executor "serial");
- the local process pool (concurrent.futures, spawned workers) with 1 and 2 workers;
- a Dask LocalCluster (processes, one thread each) with 1 and 2 workers;
each timed after its workers have started and warmed up (their start-up and the warm-up of
each worker, the numba kernels loading from their on-disk cache, are reported apart), every
configuration once per round in a rotating order, --repeats rounds (5) interleaved, medians
(and each round's ratio: runs seconds apart see about the same load on a shared machine).
Parallel efficiency = rate on 2 workers / (2 × serial rate). The scheduler's overhead per task:
trivial tasks (a function returning its argument) through the pool and the cluster.
The large map: `stagelab map` of --large-points points (10⁴; --quick 10³) in a subprocess on 2
pool workers, SIGKILLed when half its chunks are done, restarted with the same MAP.toml and
--out: chunks recomputed among the finished ones (must be 0) and the wall times.
The machine's load average is printed beside the figures (2 shared cores), and what the
machine gives any two processes in the same run (pure-CPU work in one process, then in two at
once, before and after the rates): the map's efficiency is also given against that.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.maps.engine import executor, plan_map, run_map  # noqa: E402
from app.maps.points import warm_up  # noqa: E402
from app.maps.spec import parse_map_spec  # noqa: E402
from app.maps.store import read_progress  # noqa: E402


def _grid_toml(n_hz: int, n_amp: int, n_off: int, rel_tol: float, chunk_points: int) -> str:
    hz = np.linspace(300.0, 800.0, n_hz).round(3).tolist()
    amp = np.linspace(1.0, 15.0, n_amp).round(4).tolist()
    off = np.linspace(0.0, 7.0, n_off).round(4).tolist()
    return (f'[map]\ndrive = "sine"\nsamples = 0\nrel_tol = {rel_tol}\ncheck_points = 0\n'
            f'chunk_points = {chunk_points}\n[axes]\noffset_mm = {off}\ndrive_hz = {hz}\n'
            f'amplitude_um = {amp}\n')


def _identity(x: int) -> int:
    return x


def _burn(n: int) -> float:
    """Pure-Python CPU work (no I/O, no shared state), its wall time, s."""
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i
    return time.perf_counter() - t0


def _machine_efficiency(n: int = 10_000_000) -> dict[str, float]:
    """What the shared machine gives any two processes now: the same pure-CPU work once in
    this process, then twice at once in two spawned processes; efficiency = t1 / t2 (1.0 on
    two free cores, 0.5 when other load leaves one)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as ex:
        list(ex.map(_identity, range(2)))  # started
        t1 = _burn(n)
        t0 = time.perf_counter()
        list(ex.map(_burn, [n, n]))
        t2 = time.perf_counter() - t0
    return {"one_process_s": round(t1, 3), "two_processes_s": round(t2, 3),
            "efficiency": round(t1 / t2, 3)}


def _rate(text: str, out: Path, kind: str, ex: Any = None) -> dict[str, Any]:
    plan = plan_map(parse_map_spec(text), text)
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    s = run_map(plan, out, kind=kind, ex=ex)
    wall = time.perf_counter() - t0
    return {"thresholds": s["thresholds"], "chunks": s["chunks"], "wall_s": round(wall, 3),
            "thresholds_per_s": round(s["thresholds"] / wall, 3),
            "worker_compute_s": s["compute_s"], "worker_cpu_s": s["compute_cpu_s"]}


def _trivial_ms(kind: str, ex: Any, n: int) -> float:
    """The scheduler's own cost: n trivial tasks, all in flight, ms per task."""
    t1 = time.perf_counter()
    if kind == "pool":
        [f.result() for f in [ex.pool.submit(_identity, i) for i in range(n)]]
    else:
        ex.client.gather([ex.client.submit(_identity, i, pure=False) for i in range(n)])
    return 1e3 * (time.perf_counter() - t1) / n


CONFIGS = (("serial", 1), ("pool", 1), ("pool", 2), ("dask", 1), ("dask", 2))


def _rates(text: str, tmp: Path, trivial_tasks: int, repeats: int) -> dict[str, Any]:
    """Every configuration once per round, the rounds interleaved (a shared machine's load
    drifts: each round's ratios compare runs seconds apart); medians over the rounds. The
    pools stay open across the rounds (idle workers cost nothing); a Dask LocalCluster is
    started for its run and closed after it, since its scheduler runs in this process and would
    take CPU from the serial baseline."""
    warm_up()  # this process too (numba's cache), before the baseline
    info: dict[str, dict[str, Any]] = {}

    def start(kind: str, n: int, stack: ExitStack) -> Any:
        t0 = time.perf_counter()
        ex = stack.enter_context(executor(kind, workers=n))
        warm = ([f.result() for f in [ex.pool.submit(warm_up) for _ in range(n)]]
                if kind == "pool" else sorted(ex.warm_up_s.values()))
        info.setdefault(f"{kind}_{n}", {"workers": n,
                                        "start_s": round(time.perf_counter() - t0, 3),
                                        "warm_up_per_worker_s": [round(w, 3) for w in warm]})
        return ex

    rounds: list[dict[str, dict[str, Any]]] = []
    with ExitStack() as pools:
        exs = {f"pool_{n}": start("pool", n, pools) for n in (1, 2)}
        for k in range(repeats):
            rnd = {}
            # the order rotates from round to round: no configuration always runs first
            for kind, n in CONFIGS[k % len(CONFIGS):] + CONFIGS[:k % len(CONFIGS)]:
                key = "serial" if kind == "serial" else f"{kind}_{n}"
                with ExitStack() as own:
                    ex = exs.get(key) or (start(kind, n, own) if kind == "dask" else None)
                    r = _rate(text, tmp / f"{key}.zarr", kind, ex)
                    if k == 0 and ex is not None:
                        info[key]["overhead_per_trivial_task_ms"] = round(
                            _trivial_ms(kind, ex, trivial_tasks), 3)
                # the workers' busy fraction: their compute time over workers × wall
                # (1 = no scheduling gaps; CPU taken by other load still counts as busy)
                r["busy_fraction"] = round(r["worker_compute_s"] / (n * r["wall_s"]), 3)
                rnd[key] = r
            rounds.append(rnd)
    out: dict[str, Any] = {"repeats": repeats}
    med = statistics.median
    for kind, n in CONFIGS:
        key = "serial" if kind == "serial" else f"{kind}_{n}"
        rates = [r[key]["thresholds_per_s"] for r in rounds]
        out[key] = {"thresholds_per_s_median": round(med(rates), 3),
                    "thresholds_per_s_each": rates,
                    "busy_fraction_median": med(r[key]["busy_fraction"] for r in rounds),
                    "worker_cpu_s_median": med(r[key]["worker_cpu_s"] for r in rounds),
                    "thresholds": rounds[0][key]["thresholds"],
                    "chunks": rounds[0][key]["chunks"], **info.get(key, {})}
        if kind != "serial":
            out[key]["speedup_vs_serial_median"] = round(med(
                r[key]["thresholds_per_s"] / r["serial"]["thresholds_per_s"] for r in rounds), 3)
    for kind in ("pool", "dask"):
        k2 = f"{kind}_2"
        eff = [r[k2]["thresholds_per_s"] / (2 * r["serial"]["thresholds_per_s"])
               for r in rounds]
        out[f"{kind}_efficiency_2_workers"] = round(med(eff), 3)
        out[f"{kind}_efficiency_2_workers_each"] = [round(e, 3) for e in eff]
        # what other load on the shared cores does not decide: the CPU time per threshold of
        # the serial loop over the workers' (the work itself does not grow) times the
        # workers' busy fraction (the scheduler leaves no gaps)
        out[f"{kind}_efficiency_2_workers_cpu_time"] = round(med(
            r["serial"]["worker_cpu_s"] / r[k2]["worker_cpu_s"] * r[k2]["busy_fraction"]
            for r in rounds), 3)
    return out


def _children(pid: int) -> list[int]:
    import psutil

    try:
        return [c.pid for c in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _square_toml(points: int) -> str:
    """A square map of about `points` points: 5 Δy × 10 heights × 10 edges × N frequencies."""
    n_f = max(1, round(points / 500))
    f = np.linspace(5.0, 100.0, n_f).round(3).tolist()
    return ('[map]\ndrive = "square"\nsamples = 0\nrel_tol = 0.02\ncheck_points = 16\n'
            f'[axes]\noffset_mm = {np.linspace(0.0, 7.0, 5).round(4).tolist()}\n'
            f'height_v = {np.linspace(10.0, 100.0, 10).round(3).tolist()}\n'
            f'edge_ms = {np.linspace(0.2, 4.0, 10).round(4).tolist()}\n'
            f'frequency_hz = {f}\n')


def _large(points: int, tmp: Path) -> dict[str, Any]:
    """A square map of ~points points SIGKILLed at half its chunks, then resumed (a square
    threshold is ~14 runs of a 0.3 s stretch, ≈ 0.03 s: a 10⁴-point map takes minutes)."""
    text = _square_toml(points)
    toml = tmp / "large.toml"
    toml.write_text(text, encoding="utf-8")
    out = tmp / "large.zarr"
    cmd = [sys.executable, "-c", "from app.cli.main import main; raise SystemExit(main())",
           "map", str(toml), "--out", str(out), "--workers", "2", "--json"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        half = None
        while proc.poll() is None:
            p = read_progress(out)
            if p is not None:
                if half is None:
                    half = p["chunks"] // 2
                if p["done"] >= half:
                    break
            time.sleep(0.2)
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
        first_s = time.perf_counter() - t0
        time.sleep(2.0 + 2 * 0.5)  # the workers' parent watch polls every 0.5 s
        import psutil

        orphans = [w for w in workers if psutil.pid_exists(w)
                   and psutil.Process(w).status() != psutil.STATUS_ZOMBIE]
    finally:
        try:  # whatever is left of the session this benchmark started
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    before = read_progress(out)
    assert before is not None, "the map was killed before its store was created"
    finished = np.flatnonzero(before["done_mask"])
    t1 = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=7200)
    second_s = time.perf_counter() - t1
    summary = json.loads(res.stdout)
    after = read_progress(out)
    assert after is not None
    return {
        "points": summary["points"], "thresholds": summary["thresholds"],
        "chunks": before["chunks"], "chunk_shape": summary["chunk_shape"],
        "drive": "square", "rel_tol": 0.02, "killed_after_chunks_done": int(finished.size),
        "first_run_wall_s": round(first_s, 1),
        "workers_left_running_after_sigkill_of_the_parent": len(orphans),
        "resumed_chunks_done_before": summary["chunks_done_before"],
        "resumed_chunks_computed": summary["chunks_computed_now"],
        "finished_chunks_recomputed": int(np.count_nonzero(after["computed"][finished] > 1)),
        "chunks_computed_more_than_once": summary["chunks_computed_more_than_once"],
        "resumed_run_wall_s": round(second_s, 1),
        "total_wall_s": round(first_s + second_s, 1),
        "complete": after["complete"], "failed": summary["failed"],
        "no_preload_holds": summary["no_preload_holds"],
        "thresholds_per_s_resumed": summary["thresholds_per_s"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="a smaller rate grid and a 10³ map")
    ap.add_argument("--large-points", type=int, default=None)
    ap.add_argument("--no-large", action="store_true")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rounds of the rates")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    # the rate grid: 4 amplitudes × 24 frequencies = 96 points (quick 24), 2 per chunk; the
    # default tolerance (2e-3)
    text = _grid_toml(24 if not args.quick else 6, 4, 1, 2e-3, 2)
    tmp = Path(tempfile.mkdtemp(prefix="map_scale_"))
    try:
        t0 = time.perf_counter()
        machine = [_machine_efficiency()]
        rates = _rates(text, tmp, 200 if args.quick else 1000, args.repeats)
        machine.append(_machine_efficiency())
        rates_s = time.perf_counter() - t0
        m_eff = statistics.mean(m["efficiency"] for m in machine)
        for kind in ("pool", "dask"):
            # the map's efficiency against what the machine gave two processes in this run
            rates[f"{kind}_efficiency_2_workers_vs_machine"] = round(
                rates[f"{kind}_efficiency_2_workers"] / m_eff, 3)
        large = None
        if not args.no_large:
            large = _large(args.large_points or (1000 if args.quick else 10_000), tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = {"benchmark": "map_scale", "cpu_count": os.cpu_count(),
           "load_avg_start": [round(x, 2) for x in load0],
           "load_avg_end": [round(x, 2) for x in os.getloadavg()],
           "rate_grid": {"points": rates["serial"]["thresholds"], "drive": "sine",
                         "rel_tol": 2e-3, "chunk_points": 2,
                         "note": "a threshold is one separation_threshold bisection "
                                 "(about 11 model runs)"},
           "baseline_serial_thresholds_per_s": rates["serial"]["thresholds_per_s_median"],
           "machine_two_process_efficiency": machine,
           **rates, "rates_wall_s": round(rates_s, 1), "large_map": large}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        s = rates["serial"]["thresholds_per_s_median"]
        print(f"serial: {s:.2f} thresholds/s (median of {args.repeats})")
        for k in ("pool_1", "pool_2", "dask_1", "dask_2"):
            r = rates[k]
            print(f"{k}: {r['thresholds_per_s_median']:.2f}/s "
                  f"(×{r['speedup_vs_serial_median']:.2f}), start {r['start_s']:.2f} s, warm-up "
                  f"{r['warm_up_per_worker_s']} s, trivial task "
                  f"{r['overhead_per_trivial_task_ms']:.3f} ms")
        print(f"the machine gives two processes: {[m['efficiency'] for m in machine]}")
        print(f"efficiency on 2 workers: pool {rates['pool_efficiency_2_workers']}, dask "
              f"{rates['dask_efficiency_2_workers']} (by CPU time: "
              f"{rates['pool_efficiency_2_workers_cpu_time']}, "
              f"{rates['dask_efficiency_2_workers_cpu_time']})")
        if large:
            print(f"large map: {large['points']} points, killed after "
                  f"{large['killed_after_chunks_done']}/{large['chunks']} chunks, resumed: "
                  f"{large['resumed_chunks_computed']} computed, "
                  f"{large['finished_chunks_recomputed']} finished ones recomputed; "
                  f"{large['total_wall_s']} s wall")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
