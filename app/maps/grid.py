"""The grid's chunks: hyper-rectangles of grid points, each one task and one store chunk.

A chunk is a block of the grid (every sample of its points), aligned with the Zarr chunks of
the store's `threshold_n` so each chunk is written once, whole, by the parent. Its shape is
filled from the last axis backwards up to `chunk_points` points.

The default chunk size (chunk_points = 0) depends on the grid only (never on the number of
workers, so a map resumed on another cluster keeps its chunks):
- long enough that the scheduler's per-task cost is small: about TARGET_CHUNK_S of simulation
  (Dask's per-task overhead is of the order of a millisecond, benchmarks/map_scale.py);
- and enough chunks to balance the workers: at least MIN_CHUNKS when the grid allows.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np

#: Seconds of simulation a default chunk aims at.
TARGET_CHUNK_S = 2.0
#: Chunks a default grid is cut into at least (when it has that many points).
MIN_CHUNKS = 64
#: Measured cost of one threshold (one point on one stage), s, on one core of the reference
#: machine (benchmarks/map_scale.py: sine ≈ 0.075 s, 11 bisection runs; square and triangle
#: ≈ 0.02 s, 10 runs of a 0.3 s stretch).
POINT_COST_S = {"sine": 0.075, "square": 0.02, "triangle": 0.02}


def default_chunk_points(drive: str, n_points: int, n_samples: int) -> int:
    """Points per chunk for a grid of n_points × n_samples thresholds."""
    by_time = max(1, int(TARGET_CHUNK_S / (POINT_COST_S[drive] * n_samples)))
    by_count = max(1, math.ceil(n_points / MIN_CHUNKS))
    return max(1, min(by_time, by_count))


def chunk_shape(shape: tuple[int, ...], chunk_points: int) -> tuple[int, ...]:
    """A block shape of at most chunk_points points, filled from the last axis backwards."""
    out = [1] * len(shape)
    room = max(1, chunk_points)
    for k in range(len(shape) - 1, -1, -1):
        out[k] = max(1, min(shape[k], room))
        room //= out[k]
        if room <= 1:
            break
    return tuple(out)


def chunk_grid(shape: tuple[int, ...], block: tuple[int, ...]) -> tuple[int, ...]:
    """Number of chunks along each axis."""
    return tuple(math.ceil(n / b) for n, b in zip(shape, block, strict=True))


def chunk_slices(shape: tuple[int, ...], block: tuple[int, ...]
                 ) -> Iterator[tuple[int, tuple[slice, ...]]]:
    """(chunk id, its slices) in C order of the chunk grid."""
    counts = chunk_grid(shape, block)
    for cid, idx in enumerate(itertools.product(*(range(c) for c in counts))):
        yield cid, tuple(slice(i * b, min((i + 1) * b, n))
                         for i, b, n in zip(idx, block, shape, strict=True))


def block_points(axes: list[np.ndarray], slices: tuple[slice, ...]) -> np.ndarray:
    """The block's points, (n, n_axes), in C order of the block."""
    mesh = np.meshgrid(*(a[s] for a, s in zip(axes, slices, strict=True)), indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


def check_points(axes: list[np.ndarray], n: int, seed: int) -> np.ndarray:
    """n points between grid nodes (n, n_axes): the centres of n cells drawn without
    replacement (seeded), on an axis with one value that value; fewer when the grid has fewer
    cells. The interpolation error is measured there (app.maps.engine)."""
    cells = [max(1, a.size - 1) for a in axes]
    total = math.prod(cells)
    if n <= 0 or all(a.size == 1 for a in axes):
        return np.zeros((0, len(axes)))
    rng = np.random.default_rng((seed, 0xC4EC))
    picks = rng.choice(total, size=min(n, total), replace=False)
    out = np.empty((picks.size, len(axes)))
    for r, flat in enumerate(sorted(int(p) for p in picks)):
        idx = np.unravel_index(flat, cells)
        for k, a in enumerate(axes):
            i = int(idx[k])
            out[r, k] = a[0] if a.size == 1 else 0.5 * (a[i] + a[i + 1])
    return out
