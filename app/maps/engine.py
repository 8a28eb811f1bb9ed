"""Compute a map: plan its chunks, run them on an executor, write each as it arrives, finish.

    plan = plan_map(spec, text, map_dir)              # stage, samples, chunks, check points
    summary = run_map(plan, out, executor="pool", workers=2)   # or "dask" (scheduler=... or a
                                                               # LocalCluster), or "serial"

Executors (the parent is the only process that touches the store):
- "serial": in this process, one chunk after the other (the benchmark's baseline, small tests);
- "pool": concurrent.futures.ProcessPoolExecutor with `workers` spawned processes, each warmed
  up once (points.warm_up: the model's numba kernels load from their on-disk cache);
- "dask": a Dask distributed Client on `scheduler` ("tcp://HOST:PORT", workers started with
  `dask worker` elsewhere), or without one a LocalCluster of `workers` single-threaded worker
  processes.
At most IN_FLIGHT_PER_WORKER chunks per worker are queued at a time, so a huge map does not
hold every task in memory. A map resumed on the same --out computes only the chunks not done.

At completion: threshold_mean_n / threshold_std_n over the Monte-Carlo draws (samples 1..S; the
nominal alone when S = 0, std 0), the check points' interpolation error, complete = True.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.maps.grid import (
    block_points,
    chunk_grid,
    chunk_shape,
    chunk_slices,
    default_chunk_points,
)
from app.maps.grid import check_points as make_check_points
from app.maps.lookup import MapView
from app.maps.points import FAILED, NO_PRELOAD_HOLDS, ChunkResult, ChunkTask, StageSample
from app.maps.sampling import load_stage, resolve_stage_path, stage_samples, std_errors
from app.maps.spec import MapSpec
from app.maps.store import MapStore, StoreLayout

#: Chunks queued per worker at a time.
IN_FLIGHT_PER_WORKER = 4

Progress = Callable[[int, int, float, float], None]  # (done, total thresholds, elapsed, left)


@dataclass
class MapPlan:
    """A map ready to run: its stage, samples, layout and every chunk's task."""

    spec: MapSpec
    text: str
    stage_file: Path
    samples: list[StageSample]
    uncertainty: str
    layout: StoreLayout
    sample_rate_hz: float
    grid_slices: list[tuple[slice, ...]] = field(default_factory=list)

    @property
    def axes(self) -> list[np.ndarray]:
        return list(self.layout.axes.values())

    def task(self, chunk_id: int) -> ChunkTask:
        lay = self.layout
        if chunk_id < lay.n_grid_chunks:
            pts = block_points(self.axes, self.grid_slices[chunk_id])
            samples = tuple(self.samples)
        else:
            lo = (chunk_id - lay.n_grid_chunks) * lay.check_block
            pts = lay.check[lo:lo + lay.check_block]
            samples = (self.samples[0],)  # interpolation error: on the nominal stage
        return ChunkTask(chunk_id, self.spec.map.drive, self.spec.axis_names, pts, samples,
                         self.spec.map.rel_tol, self.sample_rate_hz)

    def thresholds_in(self, chunk_id: int) -> int:
        lay = self.layout
        if chunk_id < lay.n_grid_chunks:
            return math.prod(s.stop - s.start for s in self.grid_slices[chunk_id]) * \
                lay.n_samples
        lo = (chunk_id - lay.n_grid_chunks) * lay.check_block
        return min(lay.check_block, lay.check.shape[0] - lo)

    def attrs(self) -> dict[str, Any]:
        nominal = {"stage": self.samples[0].stage, "chain": self.samples[0].chain}
        key = {"spec": self.spec.model_dump(mode="json"), "nominal": nominal,
               # the draws by their digest (S stages would make a large attribute)
               "draws_sha256": hashlib.sha256(json.dumps(
                   [s.stage | {"chain": s.chain} for s in self.samples[1:]],
                   sort_keys=True).encode()).hexdigest(),
               "block": list(self.layout.block), "check_block": self.layout.check_block,
               "sample_rate_hz": self.sample_rate_hz}
        return {"drive": self.spec.map.drive, "map_toml": self.text,
                "stage_params": json.dumps(nominal, sort_keys=True),
                "stage_file": self.stage_file.name, "uncertainty": self.uncertainty,
                "criterion": "relation 6", "axes": list(self.spec.axis_names),
                "samples": self.spec.map.samples, "rel_tol": self.spec.map.rel_tol,
                "sample_rate_hz": self.sample_rate_hz, "chunk_shape": list(self.layout.block),
                "spec_key": json.dumps(key, sort_keys=True)}


def plan_map(spec: MapSpec, text: str, map_dir: Path = Path(".")) -> MapPlan:
    """Resolve the stage, draw the samples, cut the grid into chunks, place the check points."""
    from drivers.config import load_rig_config

    stage, chain, stage_file = load_stage(resolve_stage_path(spec.map.stage, map_dir))
    errors = std_errors(stage_file)
    samples = stage_samples(stage, chain, errors, spec.map.samples, spec.map.seed)
    uncertainty = (f"{len(errors)} standard errors of {stage_file.name} "
                   f"({', '.join(e.name for e in errors)}), independent normal draws"
                   if errors else "none in the stage file: every sample is the nominal stage")
    axes = {k: np.asarray(spec.axes[k], dtype=np.float64) for k in spec.axis_names}
    shape = spec.shape
    n_samples = spec.map.samples + 1
    cp = spec.map.chunk_points or default_chunk_points(spec.map.drive, spec.n_points, n_samples)
    block = chunk_shape(shape, cp)
    check = make_check_points(list(axes.values()), spec.map.check_points, spec.map.seed)
    check_block = default_chunk_points(spec.map.drive, max(1, check.shape[0]), 1)
    n_grid = math.prod(chunk_grid(shape, block))
    layout = StoreLayout(spec.map.drive, axes, n_samples, block, n_grid, check, check_block)
    plan = MapPlan(spec, text, stage_file, samples, uncertainty, layout,
                   float(load_rig_config().sim.sample_rate_hz))
    plan.grid_slices = [s for _, s in chunk_slices(shape, block)]
    return plan


# ----------------------------------------------------------------------------------------------
# Executors: each gives submit(task) -> future and an iterator over finished futures.
# ----------------------------------------------------------------------------------------------
class _Serial:
    workers = 1

    def __init__(self) -> None:
        self._queue: list[ChunkTask] = []

    def submit(self, task: ChunkTask) -> ChunkTask:
        return task

    def wait_one(self, pending: list[Any]) -> list[tuple[Any, ChunkResult]]:
        from app.maps.points import compute_chunk

        task = pending[0]
        return [(task, compute_chunk(task))]


class _Pool:
    def __init__(self, workers: int) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from app.maps.points import init_pool_worker

        self.workers = workers
        # spawn: the parent holds the store's I/O threads, which a fork would copy
        self.pool = ProcessPoolExecutor(max_workers=workers,
                                        mp_context=multiprocessing.get_context("spawn"),
                                        initializer=init_pool_worker,
                                        initargs=(os.getpid(),))

    def submit(self, task: ChunkTask) -> Any:
        from app.maps.points import compute_chunk

        return self.pool.submit(compute_chunk, task)

    def wait_one(self, pending: list[Any]) -> list[tuple[Any, ChunkResult]]:
        from concurrent.futures import FIRST_COMPLETED, wait

        done, _ = wait(pending, return_when=FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Dask:
    def __init__(self, scheduler: str | None, workers: int, processes: bool = True) -> None:
        from distributed import Client, LocalCluster

        self.cluster = None
        if scheduler:
            self.client = Client(scheduler, timeout="10s")
        else:
            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1,
                                        processes=processes, dashboard_address=":0")
            self.client = Client(self.cluster)
        self.workers = max(1, len(self.client.scheduler_info(n_workers=-1)["workers"]))
        from app.maps.points import warm_up

        self.warm_up_s = self.client.run(warm_up)  # once per worker, before the first chunk

    def submit(self, task: ChunkTask) -> Any:
        from app.maps.points import compute_chunk

        return self.client.submit(compute_chunk, task, pure=False)

    def wait_one(self, pending: list[Any]) -> list[tuple[Any, ChunkResult]]:
        from distributed import wait

        done, _ = wait(pending, return_when="FIRST_COMPLETED")
        return [(f, f.result()) for f in done]

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


@contextmanager
def executor(kind: str, workers: int = 1, scheduler: str | None = None,
             processes: bool = True) -> Iterator[Any]:
    """A serial, pool or dask executor, closed on leaving (processes=False: a LocalCluster of
    threads in this process, for tests)."""
    ex: Any
    if kind == "serial":
        ex = _Serial()
    elif kind == "pool":
        ex = _Pool(workers)
    elif kind == "dask":
        ex = _Dask(scheduler, workers, processes)
    else:
        raise ValueError(f"executor: {kind!r} is not one of serial, pool, dask")
    try:
        yield ex
    finally:
        if hasattr(ex, "close"):
            ex.close()


# ----------------------------------------------------------------------------------------------
def run_map(plan: MapPlan, out: Path, *, kind: str = "pool", workers: int = 1,
            scheduler: str | None = None, overwrite: bool = False,
            progress: Progress | None = None, ex: Any = None) -> dict[str, Any]:
    """Compute every chunk of the plan not yet done in the store at `out`, then finish it.
    `ex`: an executor already open (the benchmark reuses one); else one is opened here."""
    t0 = time.perf_counter()
    store = MapStore.open_or_create(Path(out), plan.layout, plan.attrs(), overwrite)
    before = store.done_chunks()
    todo = [c for c in range(plan.layout.n_chunks) if c not in before]
    total = sum(plan.thresholds_in(c) for c in range(plan.layout.n_chunks))
    done_thr = sum(plan.thresholds_in(c) for c in before)
    todo_thr = total - done_thr
    info: dict[str, Any] = {"executor": kind, "workers": workers}
    failures: list[str] = []
    if todo:
        ctx = executor(kind, workers, scheduler) if ex is None else _as_is(ex)
        with ctx as ex_open:
            info["workers"] = ex_open.workers
            if hasattr(ex_open, "warm_up_s"):
                info["warm_up_s"] = sorted(ex_open.warm_up_s.values())
            t_run = time.perf_counter()
            now_thr = 0
            window = IN_FLIGHT_PER_WORKER * max(1, ex_open.workers)
            queue = list(reversed(todo))
            pending: list[Any] = []
            while queue or pending:
                while queue and len(pending) < window:
                    pending.append(ex_open.submit(plan.task(queue.pop())))
                for fut, res in ex_open.wait_one(pending):
                    pending.remove(fut)
                    cid = res.chunk_id
                    slices = plan.grid_slices[cid] if cid < plan.layout.n_grid_chunks else None
                    store.write_chunk(cid, slices, res.threshold_n, res.status, res.elapsed_s,
                                      res.cpu_s)
                    failures.extend(res.messages[: max(0, 5 - len(failures))])
                    now_thr += plan.thresholds_in(cid)
                    if progress is not None:
                        el = time.perf_counter() - t_run
                        left = el / now_thr * (todo_thr - now_thr) if now_thr else math.inf
                        progress(done_thr + now_thr, total, el, left)
    summary = _finish(plan, store, before, todo, info, failures, time.perf_counter() - t0)
    return summary


@contextmanager
def _as_is(ex: Any) -> Iterator[Any]:
    yield ex


def _mean_std(thr: np.ndarray, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Over the draws 1..S (nan-aware: a failed draw is left out); the nominal when S = 0."""
    if samples == 0:
        return thr[..., 0].copy(), np.zeros(thr.shape[:-1])
    draws = thr[..., 1:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN or inf points
        return np.nanmean(draws, axis=-1), np.nanstd(draws, axis=-1, ddof=1 if samples > 1
                                                     else 0)


def _finish(plan: MapPlan, store: MapStore, before: set[int], todo: list[int],
            info: dict[str, Any], failures: list[str], wall_s: float) -> dict[str, Any]:
    thr = store.threshold()
    status = store.status()
    mean, std = _mean_std(thr, plan.spec.map.samples)
    check_sim = store.check_values()
    view = MapView(store.path, plan.spec.map.drive, plan.layout.axes, thr[..., 0],
                   np.zeros(thr.shape[:-1]), 0.0)
    names = plan.spec.axis_names
    check_interp = np.array([view.threshold(dict(zip(names, p, strict=True))).mean_n
                             for p in plan.layout.check]) if plan.layout.check.size else \
        np.zeros(0)
    err = np.abs(check_interp - check_sim)
    finite = err[np.isfinite(err)]
    interp_error = float(finite.max()) if finite.size else (
        0.0 if all(a.size == 1 for a in plan.axes) else math.nan)
    computed = store.computed_counts()
    finite_std = std[np.isfinite(std)]
    summary: dict[str, Any] = {
        "out": str(store.path), "drive": plan.spec.map.drive,
        "axes": {k: v.tolist() for k, v in plan.layout.axes.items()},
        "points": plan.spec.n_points, "samples": plan.spec.map.samples,
        "thresholds": int(thr.size), "check_points": int(plan.layout.check.shape[0]),
        "chunks": plan.layout.n_chunks, "chunk_shape": list(plan.layout.block),
        "chunks_done_before": len(before), "chunks_computed_now": len(todo),
        "chunks_computed_more_than_once": int(np.count_nonzero(computed > 1)),
        **info, "wall_s": round(wall_s, 3),
        "compute_s": round(float(np.nansum(np.asarray(store.root["chunk_elapsed_s"][...]))), 3),
        "compute_cpu_s": round(float(np.nansum(np.asarray(store.root["chunk_cpu_s"][...]))), 3),
        "no_preload_holds": int(np.count_nonzero(status == NO_PRELOAD_HOLDS)),
        "failed": int(np.count_nonzero(status == FAILED)), "failures": failures,
        "interp_error_n": interp_error,
        "threshold_std_n_median": float(np.median(finite_std)) if finite_std.size else None,
        "threshold_std_n_max": float(finite_std.max()) if finite_std.size else None,
        "uncertainty": plan.uncertainty, "stage_file": str(plan.stage_file),
        "rel_tol": plan.spec.map.rel_tol,
    }
    summary["thresholds_per_s"] = (round(sum(plan.thresholds_in(c) for c in todo) / wall_s, 2)
                                   if todo and wall_s > 0 else None)
    store.finalize(mean, std, check_interp, interp_error,
                   {k: v for k, v in summary.items() if k not in ("axes", "failures")})
    return summary
