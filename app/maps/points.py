"""One grid point's separation threshold by time-domain simulation, and one chunk of them.

The threshold at a point is the smallest screw preload F_p at which the drive keeps contact on
the model (the stage's time-domain simulation, sim_device.model.timedomain), found by bisection:
- sine: sim_device.model.separation.separation_threshold itself (the interface amplitude A
  about the operating point, its ramped free-stroke drive; `stagelab model
  separation-threshold` is the same call), to rel_tol;
- square and triangle: the compiled protocol (app.protocols.Square / Triangle, 0 V → height_v)
  over the pre-run check's stretch (app.protocols.checks.simulated_stretch: a periodic drive's
  first 0.3 s) through app.rig_session.StageCriterion.separates — the check's own model call,
  with the rig's amplifier (rails, slew). The check's time-budgeted bisection is replaced by a
  fixed tolerance (rel_tol·F, at least ABS_TOL_N) so a map is deterministic.
A point no admissible preload holds is +inf; a point whose simulation fails is NaN with its
status FAILED (the map goes on; the summary counts them).

compute_chunk(task) runs in a worker process (pool or Dask): it rebuilds the stage samples from
plain dicts, computes every (point, sample) of the chunk and returns the values and the time.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Status of a threshold in the store's `status` variable.
OK, NO_PRELOAD_HOLDS, FAILED = 0, 1, 2
#: A square's or triangle's bisection stops at rel_tol·F or this, whichever is larger, N.
ABS_TOL_N = 0.01
#: Periodic drives are compiled with this many cycles at least (and enough to fill the check's
#: stretch, app.protocols.checks.PERIODIC_STRETCH_S).
MIN_CYCLES = 3


@dataclass(frozen=True)
class StageSample:
    """One stage the map is computed on: 0 = the nominal, 1.. = Monte-Carlo draws."""

    index: int
    stage: dict[str, Any]  # StageParams.model_dump()
    chain: dict[str, Any]  # ChainParams.model_dump() (the rig's chain)


@dataclass(frozen=True)
class ChunkTask:
    """What a worker needs for one chunk: its points, every stage sample, the settings."""

    chunk_id: int
    drive: str
    axis_names: tuple[str, ...]
    points: np.ndarray  # (n_points, n_axes) values in axis_names' order
    samples: tuple[StageSample, ...]
    rel_tol: float
    sample_rate_hz: float  # square and triangle: the compiled drive's rate


@dataclass
class ChunkResult:
    chunk_id: int
    threshold_n: np.ndarray  # (n_points, n_samples)
    status: np.ndarray  # (n_points, n_samples) int8: OK, NO_PRELOAD_HOLDS, FAILED
    elapsed_s: float  # compute time in the worker (warm-up included if it was the first)
    worker: str  # host:pid
    messages: list[str] = field(default_factory=list)  # the first failures' messages
    cpu_s: float = 0.0  # the worker process's CPU time on it (less than elapsed_s when other
    #                     load shares the cores)


_STAGES: dict[int, tuple[Any, Any]] = {}  # per worker: sample index -> (StageParams, ChainParams)


def _stage(sample: StageSample) -> tuple[Any, Any]:
    from sim_device.model.params import ChainParams, StageParams

    key = hash((sample.index, repr(sorted(sample.stage.items())),
                repr(sorted(sample.chain.items()))))
    if key not in _STAGES:
        _STAGES[key] = (StageParams.model_validate(sample.stage),
                        ChainParams.model_validate(sample.chain))
    return _STAGES[key]


def sine_threshold_n(stage: Any, chain: Any, point: dict[str, float], rel_tol: float) -> float:
    """sim_device.model.separation.separation_threshold at (offset_mm, drive_hz, amplitude_um)."""
    from sim_device.model.separation import separation_threshold

    return float(separation_threshold(stage, chain, point["offset_mm"], point["drive_hz"],
                                      point["amplitude_um"], rel_tol=rel_tol).threshold_n)


def periodic_protocol(drive: str, point: dict[str, float]) -> Any:
    """The square's or triangle's protocol at a point (0 V → height_v, duty 0.5)."""
    from app.maps.spec import triangle_frequency_hz
    from app.protocols import Square, Triangle
    from app.protocols.checks import PERIODIC_STRETCH_S

    if drive == "square":
        f_hz = point["frequency_hz"]
        cycles = max(MIN_CYCLES, math.ceil(PERIODIC_STRETCH_S * f_hz))
        return Square(low_v=0.0, high_v=point["height_v"], frequency_hz=f_hz, cycles=cycles,
                      edge_s=1e-3 * point["edge_ms"])
    f_hz = triangle_frequency_hz(point["height_v"], point["rate_v_per_s"])
    cycles = max(MIN_CYCLES, math.ceil(PERIODIC_STRETCH_S * f_hz))
    return Triangle(low_v=0.0, high_v=point["height_v"], frequency_hz=f_hz, cycles=cycles)


def periodic_threshold_n(stage: Any, chain: Any, drive: str, point: dict[str, float],
                         rel_tol: float, sample_rate_hz: float) -> float:
    """Smallest preload at which the compiled square/triangle's check stretch keeps contact."""
    from app.protocols.checks import simulated_stretch
    from app.rig_session import StageCriterion

    model = StageCriterion(stage, chain)
    pzt_v = simulated_stretch(periodic_protocol(drive, point).compile(sample_rate_hz))
    off = point["offset_mm"]
    top = float(stage.max_preload_n)

    def holds(f_n: float) -> bool:
        return not model.separates(pzt_v, sample_rate_hz, off, f_n)

    if holds(0.0):
        return 0.0
    # bracket: double from 1 N up to the screw's largest preload
    lo, hi = 0.0, min(1.0, top)
    while not holds(hi):
        if hi >= top:
            return math.inf
        lo, hi = hi, min(2.0 * hi, top)
    while hi - lo > max(rel_tol * hi, ABS_TOL_N):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if holds(mid) else (mid, hi)
    return hi


def point_threshold_n(drive: str, stage: Any, chain: Any, point: dict[str, float],
                      rel_tol: float, sample_rate_hz: float) -> tuple[float, int, str]:
    """(threshold N, status, message) at one point on one stage."""
    try:
        if drive == "sine":
            value = sine_threshold_n(stage, chain, point, rel_tol)
        else:
            value = periodic_threshold_n(stage, chain, drive, point, rel_tol, sample_rate_hz)
    except ValueError as exc:
        if "no preload up to" in str(exc):  # separation_threshold: none admissible holds
            return math.inf, NO_PRELOAD_HOLDS, ""
        return math.nan, FAILED, str(exc)
    except ArithmeticError as exc:  # the ramp could not reach the amplitude
        return math.nan, FAILED, str(exc)
    return value, (NO_PRELOAD_HOLDS if math.isinf(value) else OK), ""


def compute_chunk(task: ChunkTask) -> ChunkResult:
    """Every (point, sample) of one chunk (runs in a worker)."""
    import socket

    t0 = time.perf_counter()
    c0 = time.process_time()
    n_p, n_s = task.points.shape[0], len(task.samples)
    values = np.full((n_p, n_s), np.nan)
    status = np.zeros((n_p, n_s), dtype=np.int8)
    messages: list[str] = []
    for j, sample in enumerate(task.samples):
        stage, chain = _stage(sample)
        for i in range(n_p):
            point = {k: float(v) for k, v in zip(task.axis_names, task.points[i], strict=True)}
            values[i, j], status[i, j], msg = point_threshold_n(
                task.drive, stage, chain, point, task.rel_tol, task.sample_rate_hz)
            if msg and len(messages) < 3:
                messages.append(f"{point}, sample {sample.index}: {msg}")
    return ChunkResult(task.chunk_id, values, status, time.perf_counter() - t0,
                       f"{socket.gethostname()}:{os.getpid()}", messages,
                       time.process_time() - c0)


def warm_up() -> float:
    """Load the model's compiled kernels in this process (numba cache=True: read from the
    on-disk cache, not re-compiled); return the seconds it took."""
    from drivers.config import load_rig_config
    from sim_device.model.params import load_model_params
    from sim_device.model.timedomain import TimeDomainModel
    from sim_device.rig import chain_from_config

    t0 = time.perf_counter()
    stage, chain = load_model_params()
    chain = chain_from_config(chain, load_rig_config())
    TimeDomainModel(stage, chain, 100_000.0, 0.0, 5.0).advance(np.zeros(16))
    return time.perf_counter() - t0


#: How often a pool worker checks that its parent (the map's writer) is alive, s.
PARENT_POLL_S = 0.5


def init_pool_worker(parent_pid: int) -> None:
    """A process-pool worker's start: warm up, then leave as soon as the parent is gone (a
    SIGKILLed `stagelab map` would otherwise leave its workers computing chunks nobody will
    write; the resumed map recomputes them)."""
    import threading

    warm_up()

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(3)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()

