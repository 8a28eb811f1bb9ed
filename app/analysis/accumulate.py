"""Streaming building blocks of the analysis: windows over the sample index, the noise estimate,
Welch spectra, growable summaries. Memory is bounded by the windows open at once (a cycle, a
dwell, a Welch segment), never by the run's length.

- `Windows`: analysis windows [start, end) in DAQ sample indices (a cycle, a dwell, a stepped-sine
  step, a sweep); a row belongs to a window when its sample_index lies in it, which is the
  in-memory analysis' row mapping (searchsorted on the sample_index column) row for row. Each
  window hands its rows to a consumer piece by piece and closes once no later row can belong.
- `Collect`: a consumer that keeps a window's rows (optionally only the last `keep_last`) and
  passes them, joined, to a callback when the window closes: the per-cycle code then runs on
  the same arrays as in memory.
- `SecondDifferenceMAD`: the noise estimate (the MAD of the second difference) exactly, from
  counts of its distinct values (few for a quantised sensor); past `CAP_DISTINCT` of them,
  from a second look at the displacement (exact order statistics by radix selection).
- `WelchAverager`: scipy.signal.csd / welch (Hann, nperseg, noverlap = nperseg // 2, detrend
  'constant', density scaling, mean average) over a stream, for every nperseg the final length
  may still choose.
"""

from __future__ import annotations

import functools
import math
import sys
import types
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import scipy.fft
from scipy import signal

# ----------------------------------------------------------------------------------------------
# Growable arrays and held memory
# ----------------------------------------------------------------------------------------------


class Grow:
    """An append-only numpy column: per-cycle / per-edge summaries, 8 B a float64 value.

    Filled in blocks of BLOCK values that are never copied or freed as it grows (the first
    block doubles from 16 up to BLOCK): at most one block is part-used. Growing by doubling the
    whole array instead left every outgrown copy behind in the allocator (a long run's RSS grew
    by about twice the final size). `values` joins the blocks into one (the blocks are then
    replaced by it)."""

    BLOCK = 1 << 16

    def __init__(self, dtype: Any = np.float64) -> None:
        self._dtype = np.dtype(dtype)
        self._full: list[np.ndarray] = []  # full blocks, in order
        self._cur = np.empty(16, dtype=self._dtype)
        self._m = 0  # values used in _cur
        self.n = 0

    def _room(self) -> None:
        """_cur is full: grow it (while small) or start a new block."""
        if self._cur.size < self.BLOCK:
            grown = np.empty(min(2 * self._cur.size, self.BLOCK), dtype=self._dtype)
            grown[:self._m] = self._cur[:self._m]
            self._cur = grown
        else:
            self._full.append(self._cur)
            self._cur = np.empty(self.BLOCK, dtype=self._dtype)
            self._m = 0

    def append(self, value: Any) -> None:
        if self._m == self._cur.size:
            self._room()
        self._cur[self._m] = value
        self._m += 1
        self.n += 1

    def extend(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=self._dtype).reshape(-1)
        i = 0
        while i < values.size:
            if self._m == self._cur.size:
                self._room()
            k = min(values.size - i, self._cur.size - self._m)
            self._cur[self._m:self._m + k] = values[i:i + k]
            self._m += k
            i += k
        self.n += values.size

    @property
    def values(self) -> np.ndarray:
        if self._full:
            joined = np.concatenate([*self._full, self._cur[:self._m]])
            self._full, self._cur, self._m = [], joined, joined.size
        return self._cur[:self._m]


def held_bytes(obj: Any) -> int:
    """Bytes held by obj: the buffers of the numpy arrays reachable from it (attributes,
    containers, each buffer once) plus the size of every other Python object on the way (but
    functions, classes and modules): what a streaming analysis holds."""
    seen: set[int] = set()
    bases: set[int] = set()
    total = 0
    stack = [obj]
    while stack:
        o = stack.pop()
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            base = o
            while isinstance(base.base, np.ndarray):
                base = base.base
            if id(base) not in bases:
                bases.add(id(base))
                total += base.nbytes
            continue
        if isinstance(o, (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType)):
            continue
        total += sys.getsizeof(o)
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            stack.extend(o)
        elif isinstance(o, types.MethodType):
            stack.append(o.__self__)
        elif isinstance(o, functools.partial):
            stack.extend((o.func, *o.args, *o.keywords.values()))
        elif hasattr(o, "__dict__"):
            stack.append(vars(o))
    return total


# ----------------------------------------------------------------------------------------------
# Windows over the sample index
# ----------------------------------------------------------------------------------------------


class Consumer(Protocol):
    def take(self, cols: Mapping[str, np.ndarray], row0: int, lo: int, hi: int) -> None:
        """Rows lo:hi of this block (row positions row0+lo ...) belong to the window."""

    def detach(self) -> None:
        """The window stays open past this block: keep copies, not views of it."""

    def close(self) -> None:
        """No later row can belong to the window."""


class _Group:
    """Windows i = 0 .. n-1 of one kind: start(i), end(i) (None: to the end of the run) and
    open(i) -> the consumer, made only when the window is reached."""

    def __init__(self, n: int, start: Callable[[int], int], end: Callable[[int], int | None],
                 open_: Callable[[int], Consumer]) -> None:
        self.n, self.start, self.end, self.open = n, start, end, open_
        prev = None
        self.order: np.ndarray | None = None  # only if the starts are not in order
        for i in range(n):
            s = start(i)
            if prev is not None and s < prev:
                self.order = np.argsort(np.fromiter((start(j) for j in range(n)),
                                                    dtype=np.int64, count=n), kind="stable")
                break
            prev = s
        self.next = 0

    def at(self, j: int) -> int:
        return j if self.order is None else int(self.order[j])


class Windows:
    """Windows [start, end) of DAQ sample indices, in groups (a cycle per protocol cycle, a
    dwell per step ...) described by functions of the window's number: nothing is stored per
    window until it is reached, and it is dropped once closed.

    add_group() them all, then feed() blocks in order (strictly increasing sample indices) and
    finish() at the end of the run; a window never reached closes empty.
    """

    def __init__(self) -> None:
        self._groups: list[_Group] = []
        self._open: list[tuple[int, int | None, Consumer]] = []
        self._started = False

    def add_group(self, n: int, start: Callable[[int], int], end: Callable[[int], int | None],
                  open_: Callable[[int], Consumer]) -> None:
        if self._started:
            raise RuntimeError("windows: add_group() after the first block")
        self._groups.append(_Group(int(n), start, end, open_))

    def _reach(self, last: float) -> None:
        for g in self._groups:
            while g.next < g.n:
                i = g.at(g.next)
                s = int(g.start(i))
                if s > last:
                    break
                e = g.end(i)
                self._open.append((s, None if e is None else int(e), g.open(i)))
                g.next += 1

    @property
    def open_count(self) -> int:
        return len(self._open)

    def feed(self, idx: np.ndarray, row0: int, cols: Mapping[str, np.ndarray]) -> None:
        self._started = True
        n = idx.size
        if n == 0:
            return
        first, last = int(idx[0]), int(idx[-1])
        self._reach(last)
        still: list[tuple[int, int | None, Consumer]] = []
        for w in self._open:
            start, end, cons = w
            # (integer keys: a float one would make searchsorted convert the whole block)
            lo = 0 if start <= first else int(np.searchsorted(idx, start))
            hi = n if end is None or end > last else int(np.searchsorted(idx, end))
            if hi > lo:
                cons.take(cols, row0, lo, hi)
            if end is not None and end - 1 <= last:
                cons.close()
            else:
                cons.detach()
                still.append(w)
        self._open = still

    def finish(self) -> None:
        self._started = True
        self._reach(math.inf)
        for _, _, cons in self._open:
            cons.close()
        self._open = []


class Collect:
    """Keep a window's rows of some columns; on close call on_close(arrays, count, row_start).

    keep_last: hold only (at least) the last keep_last rows (count still counts them all).
    row_start: the row position of the window's first row (None if it has none).
    """

    def __init__(self, names: Sequence[str],
                 on_close: Callable[[dict[str, np.ndarray], int, int | None], None],
                 keep_last: int | None = None) -> None:
        self.names = tuple(names)
        self.on_close = on_close
        self.keep_last = keep_last
        self._pieces: list[dict[str, np.ndarray]] = []
        self._held = 0
        self.count = 0
        self.row_start: int | None = None

    def take(self, cols: Mapping[str, np.ndarray], row0: int, lo: int, hi: int) -> None:
        if self.row_start is None:
            self.row_start = row0 + lo
        self.count += hi - lo
        if self.keep_last is not None and hi - lo >= self.keep_last:
            lo = hi - self.keep_last  # this piece alone holds all that is kept
            self._pieces.clear()
            self._held = 0
        self._pieces.append({k: cols[k][lo:hi] for k in self.names if k in cols})
        self._held += hi - lo

    def detach(self) -> None:
        self._pieces = [{k: np.array(v) if v.base is not None else v for k, v in p.items()}
                        for p in self._pieces]
        if self.keep_last is not None:
            while len(self._pieces) > 1:
                n0 = next(iter(self._pieces[0].values()), np.zeros(0)).size
                if self._held - n0 < self.keep_last:
                    break
                self._pieces.pop(0)
                self._held -= n0

    def close(self) -> None:
        pieces, self._pieces = self._pieces, []
        if not pieces:
            arrays = {k: np.zeros(0) for k in self.names}
        elif len(pieces) == 1:
            arrays = pieces[0]
        else:
            arrays = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
        if self.keep_last is not None:
            arrays = {k: v[max(0, v.size - self.keep_last):] for k, v in arrays.items()}
        self.on_close(arrays, self.count, self.row_start)


# ----------------------------------------------------------------------------------------------
# The noise estimate: MAD of the second difference
# ----------------------------------------------------------------------------------------------


def _order_keys(v: np.ndarray) -> np.ndarray:
    """uint64 keys in the order of the float64 values (no NaN)."""
    b = np.ascontiguousarray(v, dtype=np.float64).view(np.uint64)
    neg = (b >> np.uint64(63)).astype(bool)
    return np.where(neg, ~b, b | np.uint64(1 << 63))


def exact_rank_value(stream: Callable[[], Iterable[np.ndarray]], rank: int, total: int,
                     collect_cap: int = 1 << 22) -> float:
    """The value of 0-based rank `rank` among `total` NaN-free float64 values that stream()
    yields (it is called once per pass): radix selection on 16-bit digits of the values' order
    keys, then a sort of the few left. Exact, in memory bounded by collect_cap values."""
    prefix, bits = np.uint64(0), 0  # keys whose top `bits` bits equal prefix are candidates
    below, count = 0, total
    while True:
        if count <= collect_cap or bits == 64:
            parts = []
            for v in stream():
                k = _order_keys(v)
                sel = (k >> np.uint64(64 - bits)) == prefix if bits else slice(None)
                parts.append(np.asarray(v, dtype=np.float64)[sel])
            cand = np.sort(np.concatenate(parts) if parts else np.zeros(0))
            return float(cand[rank - below])
        shift = np.uint64(64 - bits - 16)
        hist = np.zeros(1 << 16, dtype=np.int64)
        for v in stream():
            k = _order_keys(v)
            if bits:
                k = k[(k >> np.uint64(64 - bits)) == prefix]
            hist += np.bincount(((k >> shift) & np.uint64(0xFFFF)).astype(np.int64),
                                minlength=1 << 16)
        cum = np.cumsum(hist)
        digit = int(np.searchsorted(cum, rank - below, side="right"))
        below += int(cum[digit - 1]) if digit else 0
        count = int(hist[digit])
        prefix = (prefix << np.uint64(16)) | np.uint64(digit)
        bits += 16


def _median_from_ranks(value_at: Callable[[int], float], n: int) -> float:
    """np.median's value from a rank lookup: the middle value, or the mean of the two."""
    lo, hi = (n - 1) // 2, n // 2
    if lo == hi:
        return float(value_at(lo))
    return float(np.mean(np.array([value_at(lo), value_at(hi)])))


def _counted_value_at(values: np.ndarray, counts: np.ndarray) -> Callable[[int], float]:
    cum = np.cumsum(counts)
    return lambda rank: float(values[int(np.searchsorted(cum, rank, side="right"))])


class SecondDifferenceMAD:
    """median(|d2 − median(d2)|) of d2 = np.diff(displacement, 2) over the whole run, exactly.

    feed() the displacement block by block. The distinct values of d2 are counted (a quantised
    sensor gives a few hundred); if there are more than CAP_DISTINCT, result() needs `reread`
    (a callable giving the displacement again, in blocks) for an exact selection in a few passes.
    """

    CAP_DISTINCT = 1 << 20
    #: values waiting to be counted: at least this many, at most as many as already counted
    #: (amortised: each is sorted a few times), never more than CAP_DISTINCT
    PENDING = 1 << 16

    def __init__(self) -> None:
        self.rows = 0
        self._carry = np.zeros(0)
        self._values = np.zeros(0)
        self._counts = np.zeros(0, dtype=np.int64)
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self.has_nan = False
        self.overflow = False

    def feed(self, disp: np.ndarray) -> None:
        self.rows += disp.size
        if disp.size == 0:
            return
        x = np.concatenate([self._carry, disp]) if self._carry.size else disp
        self._carry = np.array(x[-2:])
        if x.size < 3 or self.has_nan or self.overflow:
            return
        d2 = np.diff(x, 2)
        if np.isnan(d2).any():
            self.has_nan = True  # np.median gives NaN: nothing more to count
            self._drop()
            return
        self._pending.append(d2)
        self._pending_n += d2.size
        if self._pending_n >= max(self.PENDING, self._values.size):
            self._compact()

    def _drop(self) -> None:
        self._values, self._counts, self._pending, self._pending_n = \
            np.zeros(0), np.zeros(0, dtype=np.int64), [], 0

    def _compact(self) -> None:
        if not self._pending:
            return
        new = np.concatenate(self._pending)
        self._pending, self._pending_n = [], 0
        u_new, c_new = np.unique(new, return_counts=True)
        allv = np.concatenate([self._values, u_new])
        allc = np.concatenate([self._counts, c_new])
        u, inv = np.unique(allv, return_inverse=True)
        counts = np.bincount(inv.ravel(), weights=allc, minlength=u.size)
        if u.size > self.CAP_DISTINCT:
            self.overflow = True
            self._drop()
            return
        self._values, self._counts = u, np.rint(counts).astype(np.int64)

    def median_abs_deviation(self, reread: Callable[[], Iterable[np.ndarray]] | None = None
                             ) -> float:
        """The MAD of d2 (NaN if d2 has a NaN; 0 with fewer than 4 rows, as the in-memory
        estimate). reread() must yield the same displacement rows again (only if overflowed)."""
        if self.rows < 4:
            return 0.0
        if self.has_nan:
            return math.nan
        n = self.rows - 2
        if not self.overflow:
            self._compact()
            med = _median_from_ranks(_counted_value_at(self._values, self._counts), n)
            dev = np.abs(self._values - med)
            order = np.argsort(dev, kind="stable")
            return _median_from_ranks(_counted_value_at(dev[order], self._counts[order]), n)
        if reread is None:
            raise ValueError(f"noise estimate: the displacement's second difference has more "
                             f"than {self.CAP_DISTINCT} distinct values; an exact median needs "
                             "a second look at the displacement (result(reread=...))")
        rows = self.rows

        def d2_stream() -> Iterator[np.ndarray]:
            carry = np.zeros(0)
            left = rows
            for block in reread():
                disp = np.asarray(block, dtype=np.float64)[:left]
                left -= disp.size
                x = np.concatenate([carry, disp]) if carry.size else disp
                if x.size >= 3:
                    yield np.diff(x, 2)
                carry = np.array(x[-2:])
                if left <= 0:
                    break

        med = _median_from_ranks(lambda r: exact_rank_value(d2_stream, r, n), n)
        return _median_from_ranks(
            lambda r: exact_rank_value(lambda: (np.abs(d - med) for d in d2_stream()), r, n), n)


# ----------------------------------------------------------------------------------------------
# Welch averages
# ----------------------------------------------------------------------------------------------

#: Segments transformed at once (bounds the temporary arrays): this many samples in all.
_BATCH_SAMPLES = 1 << 22


class _Segments:
    """Averaged segment periodograms for one nperseg (scipy's csd/welch, fed in pieces)."""

    def __init__(self, nperseg: int, x_names: Sequence[str]) -> None:
        self.n = int(nperseg)
        self.step = self.n - self.n // 2
        self.win = signal.get_window("hann", self.n)
        self.names = tuple(x_names)
        self.buf: dict[str, np.ndarray] = {k: np.zeros(0) for k in (*self.names, "y")}
        self.sxy = {k: np.zeros(self.n // 2 + 1, dtype=complex) for k in self.names}
        self.sxx = {k: np.zeros(self.n // 2 + 1) for k in self.names}
        self.syy = np.zeros(self.n // 2 + 1)
        self.segments = 0

    def _spectra(self, segs: np.ndarray) -> np.ndarray:
        segs = segs - np.mean(segs, axis=-1, keepdims=True)  # detrend="constant"
        return scipy.fft.rfft(self.win * segs, axis=-1)

    def _add(self, segs: dict[str, np.ndarray]) -> None:
        y = self._spectra(segs["y"])
        self.syy += np.sum((np.conjugate(y) * y).real, axis=0)
        for k in self.names:
            x = self._spectra(segs[k])
            self.sxy[k] += np.sum(np.conjugate(x) * y, axis=0)
            self.sxx[k] += np.sum((np.conjugate(x) * x).real, axis=0)
        self.segments += next(iter(segs.values())).shape[0]

    def feed(self, piece: dict[str, np.ndarray]) -> None:
        n, step = self.n, self.step
        L = self.buf["y"].size
        m = piece["y"].size
        total = L + m
        if total < n:
            self.buf = {k: np.concatenate([self.buf[k], piece[k]]) for k in self.buf}
            return
        starts_count = (total - n) // step + 1  # segments at 0, step, ... (start + n ≤ total)
        # segments that begin in the buffer: from the buffer joined to the piece's head
        n_head = min(starts_count, -(-L // step)) if L else 0
        if n_head:
            head = {k: np.concatenate([self.buf[k], piece[k][:n - 1]]) for k in self.buf}
            s = np.arange(n_head) * step
            self._add({k: v[s[:, None] + np.arange(n)] for k, v in head.items()})
        # the rest straight from the piece (strided views, transformed in batches)
        first = n_head * step - L  # offset in the piece of the next segment start
        rest = starts_count - n_head
        per = max(1, _BATCH_SAMPLES // n)
        for b0 in range(0, rest, per):
            k_b = min(per, rest - b0)
            o0 = first + b0 * step
            self._add({k: np.lib.stride_tricks.sliding_window_view(v, n)[o0:o0 + k_b * step:step]
                       for k, v in piece.items()})
        nxt = starts_count * step  # the next segment's start, in the joined stream
        if nxt >= L:
            self.buf = {k: np.array(piece[k][nxt - L:]) for k in self.buf}
        else:
            self.buf = {k: np.concatenate([self.buf[k][nxt:], piece[k]]) for k in self.buf}

    def averages(self, rate: float) -> tuple[np.ndarray, dict[str, np.ndarray],
                                             dict[str, np.ndarray], np.ndarray]:
        scale = 1.0 / (rate * float((self.win * self.win).sum()))
        cnt = max(1, self.segments)

        def finish(p: np.ndarray) -> np.ndarray:
            p = p / cnt * scale
            p[1:-1 if self.n % 2 == 0 else None] *= 2  # one-sided
            return p

        f = scipy.fft.rfftfreq(self.n, 1.0 / rate)
        return (f, {k: finish(v) for k, v in self.sxy.items()},
                {k: finish(v) for k, v in self.sxx.items()}, finish(self.syy))


class WelchAverager:
    """Welch's csd(x, y), psd(x) for each x channel and psd(y) over the concatenation of the
    pieces fed, with nperseg = choose_nperseg(total length) — as scipy.signal.csd / welch
    (window "hann", noverlap = nperseg // 2, detrend "constant", density scaling, mean
    average) would give on the whole concatenation.

    Every nperseg the final length may still choose is accumulated (the halving sequence from
    nperseg0 down to 256); those the length already rules out are dropped as it grows (after
    2·nperseg0 samples only nperseg0 is left). Below the smallest nperseg the few samples are
    kept and scipy is called on them at the end, as in memory.
    """

    MIN_NPERSEG = 256

    def __init__(self, sample_rate_hz: float, x_names: Sequence[str], nperseg0: int) -> None:
        self.rate = float(sample_rate_hz)
        self.names = tuple(x_names)
        self._nperseg0 = int(nperseg0)
        cands = [int(nperseg0)]
        while cands[-1] > self.MIN_NPERSEG:
            cands.append(cands[-1] // 2)
        self._cands = {c: _Segments(c, self.names) for c in cands}
        self._smallest = cands[-1]
        self._raw: dict[str, list[np.ndarray]] | None = {k: [] for k in (*self.names, "y")}
        self.size = 0

    def choose_nperseg(self, size: int) -> int:
        """nperseg for a concatenation of `size` samples: nperseg0 halved while it is above
        size // 2 and above 256 (the in-memory rule)."""
        n = self._nperseg0
        while n > size // 2 and n > self.MIN_NPERSEG:
            n //= 2
        return n

    def feed(self, x: Mapping[str, np.ndarray], y: np.ndarray) -> None:
        m = int(y.size)
        if m == 0:
            return
        piece = {**{k: np.asarray(x[k], dtype=np.float64) for k in self.names},
                 "y": np.asarray(y, dtype=np.float64)}
        self.size += m
        if self._raw is not None:
            if self.size < self._smallest:
                for k, v in piece.items():
                    self._raw[k].append(np.array(v))
            else:
                self._raw = None
        chosen = self.choose_nperseg(self.size)
        for c in [c for c in self._cands if c < chosen]:
            del self._cands[c]  # the length can only grow: these are ruled out
        for seg in self._cands.values():
            seg.feed(piece)

    def spectra(self) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray],
                               np.ndarray]:
        """(f, P_xy per x channel, P_xx per x channel, P_yy), each averaged over segments."""
        nperseg = self.choose_nperseg(self.size)
        if self.size < nperseg:  # scipy shortens nperseg to the length (and warns)
            assert self._raw is not None
            raw = {k: np.concatenate(v) for k, v in self._raw.items()}
            y = raw["y"] - np.mean(raw["y"])
            pxy, pxx = {}, {}
            f = np.zeros(0)
            for k in self.names:
                xk = raw[k] - np.mean(raw[k])
                f, pxy[k] = signal.csd(xk, y, fs=self.rate, nperseg=nperseg, window="hann")
                _, pxx[k] = signal.welch(xk, fs=self.rate, nperseg=nperseg, window="hann")
            _, pyy = signal.welch(y, fs=self.rate, nperseg=nperseg, window="hann")
            return f, pxy, pxx, pyy
        return self._cands[nperseg].averages(self.rate)
