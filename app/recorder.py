"""One HDF5 file per run, written while the run goes (h5py, SWMR), and its reader.

Layout (NeXus-style classes; docs/data-format.md is the reference):

    /entry                      NXentry   attrs: status, protocol, protocol_kind, start_time,
                                          end_time, abort_reason, software_version, operator,
                                          sample_rate_hz, format_version, default="data"
    /entry/data                 NXdata    signal="displacement_um", axes="time_s"
        sample_index  int64     DAQ sample index of each row (gaps are visible here)
        time_s        float64   sample_index / sample_rate_hz
        <channel>     float64   one per channel (command_v, amplifier_v, displacement_um, ...)
    /entry/live                 NXcollection  the state a live reader can trust
        status        S16       incomplete -> complete | aborted (written in SWMR mode)
        samples_written int64   rows flushed so far
        last_flush_s  float64   writer clock at the last flush, s since the run started
        final_json    uint8[]   {"status", "abort_reason", "end_time"} as UTF-8 JSON bytes
    /entry/config               NXcollection  rig_json, stage_json, protocol_json (JSON strings)
    /entry/sample               NXsample  offset_mm, preload_n, preload_uncertainty_n,
                                          preload_method, torque_readings_nm
    /entry/metadata_json        the full metadata dict as a JSON string
    /entry/events/<kind>        NXcollection  start_s, end_s, severity, kind, detail (resizable)
    /entry/analysis             NXcollection  results_json (uint8[]); after finish also one
                                          dataset per numeric result
    /entry/sim                  NXcollection  (simulated rig only) contact (bool per row),
                                          true_preload_n, truth_json (uint8[])

SWMR rules this writer follows (verified with h5py 3.16 / HDF5 2.0, see tests/app/test_recorder.py):
- The file is made with libver="latest"; every group, dataset and attribute is created before
  `swmr_mode = True`. HDF5 2.0 does not refuse creating objects or modifying attributes under
  SWMR, but a concurrent SWMR reader never sees an attribute change (attributes are cached with
  the object header; `refresh()` exists only for datasets) and such changes are not covered by
  SWMR's crash-consistency guarantees. So nothing is created and no attribute is touched while
  SWMR is on.
- Live state lives in fixed-size datasets (/entry/live/*) that a reader refreshes. Variable-length
  data is never written under SWMR: JSON documents go into resizable uint8 datasets.
- On finish the writer writes the final status into /entry/live, flushes, closes, then reopens the
  file in r+ (no SWMR) to set the /entry attributes and the per-key analysis datasets.
- A writer killed at any moment leaves a file that opens with `swmr=True` (a plain "r" open is
  refused because the consistency flags are still set; `h5clear -s FILE` clears them) and holds
  every row up to the last flush, with status "incomplete".
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

FORMAT_VERSION = "1.0"
FINAL_STATUSES = ("complete", "aborted")
ALL_STATUSES = ("complete", "aborted", "incomplete")
REQUIRED_CHANNELS = ("command_v", "amplifier_v", "displacement_um")
RESERVED_NAMES = ("sample_index", "time_s")
#: Event kinds with a group of their own; any other kind goes to /entry/events/other.
EVENT_KINDS = ("separation", "fault", "gap", "operator", "other")
KIND_BYTES = 32
DETAIL_BYTES = 256
STATUS_BYTES = 16
#: Rows per HDF5 chunk (64 Ki rows x 8 B = 512 KiB per channel chunk).
CHUNK_ROWS = 65536
#: Write (and flush) once this many rows are buffered even if flush_interval_s has not passed.
MAX_BUFFER_ROWS = 262144
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class RecorderError(RuntimeError):
    """The recorder was used out of order or the file could not be written."""


class RecordUnreadable(RecorderError, OSError):
    """read_run could not open the file as a run record (also an OSError, like h5py's)."""


#: read_run retries this long while the writer holds the file's lock (it does so only while it
#: lays the file down, before SWMR starts, and while it sets the final attributes), s.
LOCK_WAIT_S = 2.0


def jsonable(value: Any) -> Any:
    """Return value with numpy scalars/arrays as plain Python and non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def _dumps(value: Any, what: str) -> str:
    try:
        return json.dumps(jsonable(value), allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not JSON-serialisable: {exc}") from exc


def _utc_now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("stagelab")
    except PackageNotFoundError:
        return "unknown"


# ----------------------------------------------------------------------------------------------
# Validated inputs
# ----------------------------------------------------------------------------------------------


class PreloadInfo(BaseModel):
    """The preload estimate recorded with a run (from the torque tool), N."""

    model_config = ConfigDict(extra="allow")
    preload_n: float = Field(ge=0.0, le=10_000.0)
    uncertainty_n: float = Field(ge=0.0, le=10_000.0)
    method: str = ""
    readings_nm: list[float] = Field(default_factory=list)


class RunMetadata(BaseModel):
    """Metadata of a run; extra JSON-able keys are kept as given."""

    model_config = ConfigDict(extra="allow")
    rig_config: dict[str, Any] = Field(default_factory=dict)
    stage_config: dict[str, Any] = Field(default_factory=dict)
    protocol_config: dict[str, Any] = Field(default_factory=dict)
    offset_mm: float | None = Field(default=None, ge=0.0, le=7.0)
    preload: PreloadInfo | None = None
    software_version: str = Field(default_factory=_software_version)
    operator: str = ""
    protocol_kind: str = ""
    segments: list[tuple[int, str]] = Field(default_factory=list)


class RecorderSettings(BaseModel):
    """The recorder's constructor arguments, validated."""

    model_config = ConfigDict(extra="forbid")
    protocol_name: str = Field(min_length=1, max_length=200)
    channels: dict[str, str]
    sample_rate_hz: float = Field(gt=0.0, le=10_000_000.0)
    sim: bool
    flush_interval_s: float = Field(ge=0.001, le=1.0)

    @field_validator("channels")
    @classmethod
    def _check_channels(cls, channels: dict[str, str]) -> dict[str, str]:
        for name in channels:
            if not _NAME_RE.match(name):
                raise ValueError(f"channel name {name!r} is not an identifier ([A-Za-z_][A-Za-z0-9_]*)")
            if name in RESERVED_NAMES:
                raise ValueError(f"channel name {name!r} is reserved ({', '.join(RESERVED_NAMES)})")
        missing = [c for c in REQUIRED_CHANNELS if c not in channels]
        if missing:
            raise ValueError(f"channels must include {', '.join(REQUIRED_CHANNELS)}; missing {missing}")
        return channels


def _validation_message(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        parts.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
    return "; ".join(parts)


# ----------------------------------------------------------------------------------------------
# The writer
# ----------------------------------------------------------------------------------------------


def _resizable(group: h5py.Group, name: str, dtype: Any, chunk: int, **attrs: Any) -> h5py.Dataset:
    ds = group.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(chunk,), dtype=dtype)
    for k, v in attrs.items():
        ds.attrs[k] = v
    return ds


def _append_rows(ds: h5py.Dataset, values: np.ndarray) -> None:
    n0 = ds.shape[0]
    ds.resize((n0 + values.shape[0],))
    ds[n0:] = values


def _write_bytes(ds: h5py.Dataset, text: str) -> None:
    """Replace a resizable uint8 dataset's content with the UTF-8 bytes of text."""
    raw = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    ds.resize((raw.shape[0],))
    if raw.shape[0]:
        ds[:] = raw


def _read_bytes(ds: h5py.Dataset) -> str:
    return bytes(np.asarray(ds[()], dtype=np.uint8)).decode("utf-8")


class RunRecorder:
    """Record one run into one HDF5 file (SWMR: a viewer may read it while it is written).

    Use as a context manager. Leaving the block with an exception finishes the record as
    "aborted" with reason repr(exc) (unless finish() was already called); leaving it normally
    without finish() finishes it as "complete".

    path: the .h5 file to create (refused if it exists).
    protocol_name: the experiment protocol's name. channels: channel name -> unit; must include
    command_v, amplifier_v and displacement_um. sample_rate_hz: the DAQ sample clock, Hz.
    metadata: see RunMetadata. sim: True on the simulated rig (adds /entry/sim). flush_interval_s:
    the longest time buffered rows wait before they are written and flushed, 0.001–1 s.
    clock: monotonic clock in s (injectable for tests).
    """

    def __init__(
        self,
        path: Path,
        *,
        protocol_name: str,
        channels: dict[str, str],
        sample_rate_hz: float,
        metadata: dict[str, Any],
        sim: bool,
        flush_interval_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        try:
            self.settings = RecorderSettings(
                protocol_name=protocol_name, channels=dict(channels),
                sample_rate_hz=sample_rate_hz, sim=sim, flush_interval_s=flush_interval_s,
            )
            self.metadata = RunMetadata.model_validate(metadata)
        except ValidationError as exc:
            raise ValueError(f"run recorder: {_validation_message(exc)}") from exc
        self._metadata_json = _dumps(self.metadata.model_dump(), "metadata")
        self.path = Path(path)
        self._clock = clock
        self._file: h5py.File | None = None
        self._finished = False
        self._status = "incomplete"
        self._t0 = 0.0
        self._last_flush = 0.0
        self._next_index = 0
        self._rows_written = 0
        # Rows wait in preallocated arrays (one copy per block) until they are written.
        self._buf = {name: np.empty(MAX_BUFFER_ROWS, dtype=np.float64)
                     for name in ("sample_index", *self.settings.channels)}
        self._buf_contact = np.empty(MAX_BUFFER_ROWS if sim else 0, dtype=np.bool_)
        self._buffered_rows = 0
        self.flush_count = 0

    # -- life cycle ---------------------------------------------------------------------------

    def __enter__(self) -> RunRecorder:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._finished:
            return
        if exc is not None:
            self.finish("aborted", abort_reason=repr(exc))
        else:
            self.finish("complete")

    @property
    def is_open(self) -> bool:
        return self._file is not None

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def status(self) -> str:
        """incomplete until finish(), then complete or aborted."""
        return self._status

    @property
    def samples_flushed(self) -> int:
        """Rows written and flushed to disk (what survives a crash)."""
        return self._rows_written

    @property
    def next_sample_index(self) -> int:
        return self._next_index

    def open(self) -> None:
        """Create the file, lay down every group, dataset and attribute, then enter SWMR mode."""
        if self._file is not None:
            return
        if self._finished:
            raise RecorderError(f"{self.path}: the run was already finished")
        if self.path.exists():
            raise RecorderError(f"{self.path}: file exists; refusing to overwrite a run record")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        s, m = self.settings, self.metadata
        f = h5py.File(self.path, "w", libver="latest")
        try:
            self._layout(f, s, m)
            f.flush()
            f.swmr_mode = True
        except BaseException:
            f.close()
            raise
        self._file = f
        self._t0 = self._clock()
        self._last_flush = self._t0

    def _layout(self, f: h5py.File, s: RecorderSettings, m: RunMetadata) -> None:
        f.attrs["default"] = "entry"
        f.attrs["creator"] = "stagelab"
        entry = f.create_group("entry")
        entry.attrs["NX_class"] = "NXentry"
        entry.attrs["default"] = "data"
        entry.attrs["status"] = "incomplete"
        entry.attrs["protocol"] = s.protocol_name
        entry.attrs["protocol_kind"] = m.protocol_kind
        entry.attrs["start_time"] = _utc_now_iso()
        entry.attrs["end_time"] = ""
        entry.attrs["abort_reason"] = ""
        entry.attrs["software_version"] = m.software_version
        entry.attrs["operator"] = m.operator
        entry.attrs["sample_rate_hz"] = float(s.sample_rate_hz)
        entry.attrs["format_version"] = FORMAT_VERSION
        entry.attrs["sim"] = bool(s.sim)
        entry.attrs["samples"] = np.int64(0)

        data = entry.create_group("data")
        data.attrs["NX_class"] = "NXdata"
        data.attrs["signal"] = "displacement_um"
        data.attrs["axes"] = "time_s"
        data.attrs["auxiliary_signals"] = [c for c in s.channels if c != "displacement_um"]
        _resizable(data, "sample_index", np.int64, CHUNK_ROWS, units="1",
                   long_name="DAQ sample index")
        _resizable(data, "time_s", np.float64, CHUNK_ROWS, units="s",
                   long_name="time since the first sample (sample_index / sample_rate_hz)")
        for name, unit in s.channels.items():
            _resizable(data, name, np.float64, CHUNK_ROWS, units=unit, long_name=name)

        live = entry.create_group("live")
        live.attrs["NX_class"] = "NXcollection"
        live.create_dataset("status", data=np.bytes_(b"incomplete"), dtype=f"S{STATUS_BYTES}")
        live.create_dataset("samples_written", data=np.int64(0))
        live["samples_written"].attrs["units"] = "1"
        live.create_dataset("last_flush_s", data=np.float64(0.0))
        live["last_flush_s"].attrs["units"] = "s"
        _resizable(live, "final_json", np.uint8, 1024)

        cfg = entry.create_group("config")
        cfg.attrs["NX_class"] = "NXcollection"
        cfg.create_dataset("rig_json", data=_dumps(m.rig_config, "rig_config"))
        cfg.create_dataset("stage_json", data=_dumps(m.stage_config, "stage_config"))
        cfg.create_dataset("protocol_json", data=_dumps(m.protocol_config, "protocol_config"))

        sample = entry.create_group("sample")
        sample.attrs["NX_class"] = "NXsample"
        off = sample.create_dataset("offset_mm", data=np.float64(
            m.offset_mm if m.offset_mm is not None else np.nan))
        off.attrs["units"] = "mm"
        pre = m.preload
        for name, value, unit in (
            ("preload_n", pre.preload_n if pre else np.nan, "N"),
            ("preload_uncertainty_n", pre.uncertainty_n if pre else np.nan, "N"),
        ):
            sample.create_dataset(name, data=np.float64(value)).attrs["units"] = unit
        sample.create_dataset("preload_method", data=pre.method if pre else "")
        sample.create_dataset("torque_readings_nm", data=np.asarray(
            pre.readings_nm if pre else [], dtype=np.float64)).attrs["units"] = "N*m"

        entry.create_dataset("metadata_json", data=self._metadata_json)
        entry.create_dataset("software_version", data=m.software_version)
        seg_dtype = np.dtype([("index", np.int64), ("label", f"S{DETAIL_BYTES}")])
        segs = np.array([(i, lab.encode("utf-8")[:DETAIL_BYTES]) for i, lab in m.segments],
                        dtype=seg_dtype)
        entry.create_dataset("segments", data=segs, dtype=seg_dtype)

        events = entry.create_group("events")
        events.attrs["NX_class"] = "NXcollection"
        for kind in EVENT_KINDS:
            g = events.create_group(kind)
            g.attrs["NX_class"] = "NXcollection"
            _resizable(g, "start_s", np.float64, 256, units="s")
            _resizable(g, "end_s", np.float64, 256, units="s")
            _resizable(g, "severity", np.float64, 256, units="1")
            _resizable(g, "kind", f"S{KIND_BYTES}", 256)
            _resizable(g, "detail", f"S{DETAIL_BYTES}", 256)

        analysis = entry.create_group("analysis")
        analysis.attrs["NX_class"] = "NXcollection"
        _resizable(analysis, "results_json", np.uint8, 4096)

        if s.sim:
            sim = entry.create_group("sim")
            sim.attrs["NX_class"] = "NXcollection"
            sim.attrs["note"] = "ground truth from the simulated rig; no production path reads it"
            _resizable(sim, "contact", np.bool_, CHUNK_ROWS, long_name="true PZT-stage contact")
            sim.create_dataset("true_preload_n", data=np.float64(np.nan)).attrs["units"] = "N"
            _resizable(sim, "truth_json", np.uint8, 1024)

    def _require_open(self, what: str) -> h5py.File:
        if self._finished:
            raise RecorderError(f"{self.path}: {what} after finish()")
        if self._file is None:
            self.open()
        assert self._file is not None
        return self._file

    # -- writing ------------------------------------------------------------------------------

    def append(self, first_sample_index: int, columns: dict[str, np.ndarray],
               sim_contact: np.ndarray | None = None) -> None:
        """Buffer a block of rows; write and flush when the buffer is due.

        first_sample_index: DAQ index of the block's first row; must not go back (an overlap is
        refused); a jump forward is recorded as a "gap" event. columns: every channel, 1-D,
        equal lengths. sim_contact: bool per row, required on the simulated rig.
        """
        self._require_open("append")
        s = self.settings
        if set(columns) != set(s.channels):
            raise ValueError(f"append: columns {sorted(columns)} do not match the recorder's "
                             f"channels {sorted(s.channels)}")
        arrays = {k: np.asarray(v, dtype=np.float64) for k, v in columns.items()}
        lengths = {k: a.shape for k, a in arrays.items()}
        n = next(iter(arrays.values())).shape[0] if arrays else 0
        if any(len(sh) != 1 or sh[0] != n for sh in lengths.values()):
            raise ValueError(f"append: every column must be 1-D with the same length; got {lengths}")
        contact: np.ndarray | None = None
        if s.sim:
            if sim_contact is None:
                raise ValueError("append: sim_contact is required on the simulated rig")
            contact = np.asarray(sim_contact, dtype=np.bool_)
            if contact.shape != (n,):
                raise ValueError(f"append: sim_contact has shape {contact.shape}, expected ({n},)")
        elif sim_contact is not None:
            raise ValueError("append: sim_contact given but the recorder is not on the simulated rig")
        first = int(first_sample_index)
        if first < self._next_index:
            raise ValueError(f"append: first_sample_index {first} overlaps rows already recorded "
                             f"(next expected {self._next_index})")
        if first > self._next_index:
            lost = first - self._next_index
            rate = s.sample_rate_hz
            self.add_event("gap", self._next_index / rate, first / rate, float(lost),
                           f"{lost} samples missing before index {first}")
        pos = 0
        while pos < n:  # a block larger than the buffer is written in pieces
            if self._buffered_rows == MAX_BUFFER_ROWS:
                self.flush()
            b0 = self._buffered_rows
            m = min(n - pos, MAX_BUFFER_ROWS - b0)
            self._buf["sample_index"][b0:b0 + m] = np.arange(first + pos, first + pos + m)
            for name, a in arrays.items():
                self._buf[name][b0:b0 + m] = a[pos:pos + m]
            if contact is not None:
                self._buf_contact[b0:b0 + m] = contact[pos:pos + m]
            self._buffered_rows += m
            pos += m
        self._next_index = first + n
        self._maybe_flush()

    def poll(self) -> None:
        """Flush buffered rows if flush_interval_s has passed (call while no blocks arrive,
        e.g. during a pause, so nothing waits in memory longer than the interval)."""
        self._require_open("poll")
        if self._buffered_rows and self._clock() - self._last_flush >= self.settings.flush_interval_s:
            self.flush()

    def _maybe_flush(self) -> None:
        due = self._clock() - self._last_flush >= self.settings.flush_interval_s
        if due or self._buffered_rows >= MAX_BUFFER_ROWS:
            self.flush()

    def flush(self) -> None:
        """Write every buffered row and flush the file (readers and crashes see it after this)."""
        f = self._require_open("flush")
        s = self.settings
        data = f["entry/data"]
        m = self._buffered_rows
        if m:
            idx = self._buf["sample_index"][:m].astype(np.int64)
            _append_rows(data["sample_index"], idx)
            # time_s = sample_index / f_s: the DAQ sample clock is the only clock.
            _append_rows(data["time_s"], self._buf["sample_index"][:m] / s.sample_rate_hz)
            for name in s.channels:
                _append_rows(data[name], self._buf[name][:m])
            if s.sim:
                _append_rows(f["entry/sim/contact"], self._buf_contact[:m])
            self._rows_written += m
            self._buffered_rows = 0
        now = self._clock()
        f["entry/live/samples_written"][()] = np.int64(self._rows_written)
        f["entry/live/last_flush_s"][()] = np.float64(now - self._t0)
        f.flush()
        self._last_flush = now
        self.flush_count += 1

    def add_event(self, kind: str, start_s: float, end_s: float, severity: float,
                  detail: str) -> None:
        """Record an event (e.g. a separation) with start and end times in s of run time.

        kind: separation, fault, gap, operator, or any other word (stored under "other").
        Refused when end_s < start_s or a time is not finite. A detail longer than 256 UTF-8
        bytes is cut and marked "[cut]".
        """
        f = self._require_open("add_event")
        if not _NAME_RE.match(kind) or len(kind.encode()) > KIND_BYTES:
            raise ValueError(f"add_event: kind {kind!r} must be an identifier of <= {KIND_BYTES} bytes")
        for name, v in (("start_s", start_s), ("end_s", end_s), ("severity", severity)):
            if not math.isfinite(float(v)):
                raise ValueError(f"add_event: {name} of {v} is not finite")
        if end_s < start_s:
            raise ValueError(f"add_event: end_s of {end_s:g} s is before start_s of {start_s:g} s")
        raw = detail.encode("utf-8")
        if len(raw) > DETAIL_BYTES:
            raw = raw[: DETAIL_BYTES - 5] + b"[cut]"
        g = f["entry/events"][kind if kind in EVENT_KINDS else "other"]
        _append_rows(g["start_s"], np.array([start_s], dtype=np.float64))
        _append_rows(g["end_s"], np.array([end_s], dtype=np.float64))
        _append_rows(g["severity"], np.array([severity], dtype=np.float64))
        _append_rows(g["kind"], np.array([kind.encode()], dtype=f"S{KIND_BYTES}"))
        _append_rows(g["detail"], np.array([raw], dtype=f"S{DETAIL_BYTES}"))

    def finish(self, status: str, abort_reason: str = "", analysis: dict[str, Any] | None = None,
               sim_truth: dict[str, Any] | None = None) -> None:
        """Write the rest, the final status, analysis and ground truth; close the file.

        status: "complete" or "aborted". abort_reason: why it stopped (aborted runs).
        analysis: JSON-able results (numpy values allowed). sim_truth: ground truth of the
        simulated rig, e.g. {"true_preload_n": 10.0}.
        """
        if status not in FINAL_STATUSES:
            raise ValueError(f"finish: status {status!r} is not one of {FINAL_STATUSES}")
        f = self._require_open("finish")
        analysis_json = _dumps(analysis or {}, "analysis")
        truth_json = _dumps(sim_truth or {}, "sim_truth")
        self.flush()
        end_time = _utc_now_iso()
        final = {"status": status, "abort_reason": abort_reason, "end_time": end_time}
        _write_bytes(f["entry/analysis/results_json"], analysis_json)
        if self.settings.sim:
            _write_bytes(f["entry/sim/truth_json"], truth_json)
            truth = sim_truth or {}
            true_preload = truth.get("true_preload_n", truth.get("preload_n"))
            if true_preload is not None:
                f["entry/sim/true_preload_n"][()] = np.float64(true_preload)
        _write_bytes(f["entry/live/final_json"], _dumps(final, "final status"))
        f["entry/live/status"][()] = np.bytes_(status.encode())
        f.flush()
        f.close()
        self._file = None
        self._finished = True
        self._status = status
        # Out of SWMR: now attributes and new datasets are safe to write.
        try:
            with h5py.File(self.path, "r+", libver="latest") as g:
                entry = g["entry"]
                entry.attrs["status"] = status
                entry.attrs["end_time"] = end_time
                entry.attrs["abort_reason"] = abort_reason
                entry.attrs["samples"] = np.int64(self._rows_written)
                _write_analysis_datasets(entry["analysis"], json.loads(analysis_json))
        except OSError as exc:
            raise RecorderError(
                f"{self.path}: the run is recorded and /entry/live/status says {status!r}, but "
                f"the final attributes could not be written: {exc}") from exc

    def close(self) -> None:
        """Flush and close without finishing: the record stays "incomplete"."""
        if self._file is not None:
            self.flush()
            self._file.close()
            self._file = None


def _write_analysis_datasets(group: h5py.Group, results: dict[str, Any], depth: int = 0) -> None:
    """One dataset per numeric result (scalars and numeric lists), one subgroup per dict."""
    for key, value in results.items():
        name = str(key).replace("/", "_")
        if not name or name in group:
            continue
        if isinstance(value, dict) and depth < 3:
            sub = group.create_group(name)
            sub.attrs["NX_class"] = "NXcollection"
            _write_analysis_datasets(sub, value, depth + 1)
        elif isinstance(value, bool):
            group.create_dataset(name, data=np.bool_(value))
        elif isinstance(value, (int, float)):
            group.create_dataset(name, data=np.float64(value))
        elif isinstance(value, str):
            group.create_dataset(name, data=value)
        elif isinstance(value, list) and value and all(
                v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))
                for v in value) and any(v is not None for v in value):
            # JSON null (a NaN result) back to NaN in the numeric dataset
            group.create_dataset(name, data=np.asarray(
                [np.nan if v is None else v for v in value], dtype=np.float64))
        elif value is None:
            group.create_dataset(name, data=np.float64(np.nan))
        if name in group:
            unit = _unit_from_name(name)
            if unit:
                group[name].attrs["units"] = unit


def _unit_from_name(name: str) -> str:
    for suffix, unit in (("_um", "um"), ("_hz", "Hz"), ("_v", "V"), ("_s", "s"), ("_n", "N"),
                         ("_pct", "%"), ("_mm", "mm")):
        if name.endswith(suffix):
            return unit
    return ""


# ----------------------------------------------------------------------------------------------
# The reader
# ----------------------------------------------------------------------------------------------


@dataclass
class RunData:
    """A run record as read back."""

    path: Path
    status: str
    protocol: str
    attrs: dict[str, Any]
    data: dict[str, np.ndarray]
    units: dict[str, str]
    events: list[dict[str, Any]]
    analysis: dict[str, Any]
    metadata: dict[str, Any]
    sim: dict[str, Any] | None
    live: bool = False  # True if the writer had not finished when read
    final: dict[str, Any] = field(default_factory=dict)

    @property
    def sample_rate_hz(self) -> float:
        return float(self.attrs["sample_rate_hz"])

    @property
    def protocol_kind(self) -> str:
        return str(self.metadata.get("protocol_kind") or self.attrs.get("protocol_kind", ""))


def _attr_value(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.ndarray):
        return [_attr_value(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_str(ds: h5py.Dataset) -> str:
    v = ds[()]
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def read_run(path: Path | str, lock_wait_s: float = LOCK_WAIT_S) -> RunData:
    """Read a run record, also one still being written or left by a killed writer (SWMR read).

    While the writer holds the file's lock (laying it down, or setting the final attributes),
    the open is retried for up to lock_wait_s; RecordUnreadable (an OSError) if it still fails.

    Rows are read up to the shortest channel (a live writer may be between two resizes).
    The status is the /entry attribute once the writer finished; while /entry/live says a final
    status the attributes do not (the writer died between its two phases), the live one is used.
    """
    path = Path(path)
    deadline = time.monotonic() + lock_wait_s
    while True:
        try:
            f = h5py.File(path, "r", libver="latest", swmr=True)
            break
        except OSError as exc:
            # errno 11: the writer holds the lock for a moment (layout or final attributes).
            if "unable to lock file" in str(exc) and time.monotonic() < deadline:
                time.sleep(0.02)
                continue
            raise RecordUnreadable(f"{path}: cannot open as a run record: {exc}") from exc
    with f:
        missing = [g for g in ("entry", "entry/live", "entry/data", "entry/events",
                               "entry/analysis", "entry/metadata_json") if g not in f]
        if missing:
            raise RecordUnreadable(f"{path}: not a stagelab run record (no {', '.join(missing)})")
        entry = f["entry"]
        attrs = {k: _attr_value(v) for k, v in entry.attrs.items()}
        live_g = entry["live"]
        for name in ("status", "samples_written", "final_json"):
            live_g[name].refresh()
        live_status = live_g["status"][()].decode("utf-8").rstrip("\x00")
        final_text = _read_bytes(live_g["final_json"])
        final = json.loads(final_text) if final_text else {}
        status = str(attrs.get("status", "incomplete"))
        if status == "incomplete" and live_status in FINAL_STATUSES:
            status = live_status
            attrs["abort_reason"] = final.get("abort_reason", "")
            attrs["end_time"] = final.get("end_time", "")
        dg = entry["data"]
        names = list(dg.keys())
        for name in names:
            dg[name].refresh()
        n = min(dg[name].shape[0] for name in names) if names else 0
        data = {name: np.asarray(dg[name][:n]) for name in names}
        units = {name: _attr_value(dg[name].attrs.get("units", "")) for name in names}
        events: list[dict[str, Any]] = []
        for kind in entry["events"]:
            g = entry["events"][kind]
            for name in g:
                g[name].refresh()
            m = min(g[name].shape[0] for name in g)
            for i in range(m):
                events.append({
                    "kind": g["kind"][i].decode("utf-8"),
                    "start_s": float(g["start_s"][i]),
                    "end_s": float(g["end_s"][i]),
                    "severity": float(g["severity"][i]),
                    "detail": g["detail"][i].decode("utf-8", errors="replace"),
                })
        events.sort(key=lambda e: (e["start_s"], e["kind"]))
        ag = entry["analysis"]
        ag["results_json"].refresh()
        analysis_text = _read_bytes(ag["results_json"])
        analysis = json.loads(analysis_text) if analysis_text else {}
        metadata = json.loads(_read_str(entry["metadata_json"]))
        sim: dict[str, Any] | None = None
        if "sim" in entry:
            sg = entry["sim"]
            for name in ("contact", "true_preload_n", "truth_json"):
                sg[name].refresh()
            truth_text = _read_bytes(sg["truth_json"])
            sim = {
                "contact": np.asarray(sg["contact"][:n], dtype=bool),
                "true_preload_n": float(sg["true_preload_n"][()]),
                "truth": json.loads(truth_text) if truth_text else {},
            }
        return RunData(
            path=path, status=status, protocol=str(attrs.get("protocol", "")), attrs=attrs,
            data=data, units=units, events=events, analysis=analysis, metadata=metadata, sim=sim,
            live=status == "incomplete", final=final,
        )
