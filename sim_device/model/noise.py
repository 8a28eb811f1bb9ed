"""Counter-based sensor noise: a seed's table of normal deviates, picked by a hash of the index.

numpy only (the kernel does the same lookup in its loop; kernel.py re-exports these names).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_GOLDEN = 0x9E3779B97F4A7C15
_MIX1 = 0xBF58476D1CE4E5B9
_MIX2 = 0x94D049BB133111EB

#: Size of the per-seed table of normal deviates the sensor noise is drawn from (a power of 2;
#: 2¹⁶ doubles = 512 KiB stays in cache).
NOISE_TABLE_SIZE = 1 << 16


def noise_table(seed: int) -> np.ndarray:
    """The seed's table of standard normal deviates (numpy PCG64, deterministic).

    A fresh, writeable copy of the seed's table, drawn once per process (every model a detector
    bank or an identification builds draws the same seed's: a copy is ~30× cheaper)."""
    return _drawn_table(int(seed)).copy()


@lru_cache(maxsize=64)
def _drawn_table(seed: int) -> np.ndarray:
    table = np.random.Generator(np.random.PCG64(seed)).standard_normal(NOISE_TABLE_SIZE)
    table.flags.writeable = False  # the cached original is never handed out
    return table


def noise_key(seed: int) -> int:
    """A 64-bit key mixing the seed into the sample-index hash."""
    return int(_splitmix64(np.array([seed & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64))[0])


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on uint64 arrays (numpy array arithmetic wraps modulo 2^64)."""
    x = x + np.uint64(_GOLDEN)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(_MIX1)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(_MIX2)
    return x ^ (x >> np.uint64(31))


def counter_normals_numpy(table: np.ndarray, key: int, first_index: int, n: int) -> np.ndarray:
    """Sensor-noise deviates for samples first_index … first_index+n−1 (plain numpy).

    Sample i takes table[splitmix64(i ^ key) mod size], as the kernel does: a function of
    (seed, absolute index) only, so any split of a run into blocks gives the same values.
    """
    idx = np.arange(first_index, first_index + n, dtype=np.uint64)
    h = _splitmix64(idx ^ np.uint64(key))
    return table[(h & np.uint64(len(table) - 1)).astype(np.intp)]
