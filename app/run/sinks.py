"""Where acquired blocks go: one small interface, and the run's sinks behind it.

A sink has `start(ctx)`, `block(b)` and `finish(ctx)`; the acquisition loop calls them through
a SinkSet and knows no sink by name. A sink that raises is cut off (it sees no more blocks) and
the fault is reported in the record and the results; a *required* sink's failure (the recorder;
the detector when the run stops on separation) also stops the run, which the supervisor then
brings to the safe state. A sink never takes the safe stop with it: the stop does not go through
the sinks at all.

Sinks here: RecorderSink (the HDF5 record), DetectorSink (live separation detection), LiveSink
(a console or script callback), AnalysisSink (the run's analysis), SimTruthSink (the simulated
rig's ground truth, for the record only).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from app.run.types import Block, LiveBlock, Stop, event_detail, event_dict

log = logging.getLogger(__name__)


@dataclass
class RunContext:
    """What a run's sinks share: its rate, where events go, and what the run found.

    record_event(kind, start_s, end_s, severity, detail): an event into the record (guarded:
    never raises). results: the run's results (sinks add theirs at finish). truth: the sim's
    ground truth for the record (SimTruthSink). faults: one line per sink fault.
    """

    rate_hz: float
    n_samples: int
    status: str = "running"
    reason: str = ""
    record_event: Callable[[str, float, float, float, str], None] = lambda *a: None
    results: dict[str, Any] = field(default_factory=dict)
    truth: dict[str, Any] | None = None
    events: list[Any] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    acquired: int = 0  # next sample index expected (samples recorded so far)


class Sink(Protocol):
    name: str
    #: a failure stops the run (else the sink is cut off and the run goes on)
    required: bool

    def start(self, ctx: RunContext) -> None: ...
    def block(self, b: Block) -> None: ...
    def finish(self, ctx: RunContext) -> None: ...


class SinkFailed(Exception):
    """A required sink failed: the run stops (the supervisor's safe stop follows)."""

    def __init__(self, sink: str, where: str, exc: BaseException) -> None:
        self.sink = sink
        self.where = where
        self.exc = exc
        super().__init__(f"{sink} failed ({where}): {describe(exc)}")


def _is_record_write_error(exc: BaseException) -> bool:
    from app.recorder import RecordWriteError

    return isinstance(exc, RecordWriteError)


def describe(exc: BaseException) -> str:
    """One line for an exception: a device error names the device and the request."""
    device, request = getattr(exc, "device", None), getattr(exc, "request", None)
    msg = getattr(exc, "message", None) or str(exc)
    if device and request:
        return f"{type(exc).__name__}: {device}: {request}: {msg}"
    return f"{type(exc).__name__}: {msg}"


class SinkSet:
    """Fan blocks out to sinks in order; cut off a failing sink and report it."""

    def __init__(self, sinks: list[Any], ctx: RunContext) -> None:
        self.sinks = list(sinks)
        self.active = list(sinks)
        self.ctx = ctx

    def _fault(self, sink: Any, where: str, exc: BaseException) -> None:
        line = f"{sink.name} failed ({where}): {describe(exc)}"
        # One line for the operator — a required sink's failure is the run's reason, said once
        # at the end; the traceback for a developer (debug).
        said_at_end = sink.required or _is_record_write_error(exc)
        log.log(logging.INFO if said_at_end else logging.ERROR, "%s", line)
        log.debug("%s", line, exc_info=exc)
        self.ctx.faults.append(line)
        if sink in self.active:
            self.active.remove(sink)
        t = self.ctx.acquired / self.ctx.rate_hz
        if sink.name != "recorder":
            self.ctx.record_event("fault", t, t, 0.0, line[:250])

    def _call(self, sink: Any, where: str, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Stop:
            raise
        except BaseException as exc:  # another module (or an interrupt in it): cut off, reported
            self._fault(sink, where, exc)
            if sink.required:
                raise SinkFailed(sink.name, where, exc) from exc
            if _is_record_write_error(exc):
                # another sink writing into the record (the truth) hit the disk: the record is
                # gone for the run, and the record is required
                raise SinkFailed("recorder", f"{sink.name} {where}", exc) from exc

    def start(self) -> None:
        for s in list(self.active):
            self._call(s, "start", lambda s=s: s.start(self.ctx))

    def block(self, b: Block) -> None:
        for s in list(self.active):
            self._call(s, "block", lambda s=s: s.block(b))

    def finish(self, skip: tuple[str, ...] = ()) -> None:
        """Finish every active sink but those named in skip; never raises a sink's error."""
        for s in list(self.sinks):
            if s.name in skip:
                continue
            try:
                if s in self.active:
                    s.finish(self.ctx)
                elif hasattr(s, "summarise"):  # cut off: what it found up to its fault
                    s.summarise(self.ctx)
            except BaseException as exc:  # reported; finishing goes on
                self._fault(s, "finish", exc)


# ----------------------------------------------------------------------------------------------
# The record
# ----------------------------------------------------------------------------------------------


class RecorderSink:
    """The run's HDF5 record: every block appended (required: no record, no run)."""

    name = "recorder"
    required = True

    def __init__(self, recorder: Any, sim: bool = False) -> None:
        self.rec = recorder
        #: on the simulated rig the truth comes later (SimTruthSink): rows start unknown
        self.sim = sim
        self.failed: BaseException | None = None
        #: the first event the record refused (see add_event)
        self.event_error: BaseException | None = None

    def start(self, ctx: RunContext) -> None:
        ctx.record_event = self.add_event

    def append(self, b: Block) -> None:
        """Append a block's rows (also the tail after a safe stop, outside the SinkSet)."""
        if self.sim:
            from app.recorder import CONTACT_UNKNOWN

            self.rec.append(b.first_sample_index, b.columns(), CONTACT_UNKNOWN)
        else:
            self.rec.append(b.first_sample_index, b.columns())

    def block(self, b: Block) -> None:
        try:
            if self.event_error is not None:
                # an event (a detected separation) the record could not take: a record that
                # goes on without it would say less than the run saw, so the run stops here
                raise self.event_error
            self.append(b)
            # a write that failed for another writer of this record (the truth) shows here
            earlier = getattr(self.rec, "write_error", None)
            if isinstance(earlier, BaseException):
                raise earlier
        except BaseException as exc:
            self.failed = exc
            raise

    def add_event(self, kind: str, start_s: float, end_s: float, severity: float,
                  detail: str) -> None:
        if self.failed is not None:
            return
        try:
            self.rec.add_event(kind, start_s, end_s, severity, detail)
        except Exception as exc:
            # not raised into the caller (the detector's sink, the safe stop's tail): the next
            # block raises it as the recorder's own failure, and the engine lists it in the
            # run's faults when no block follows
            log.error("event not recorded (%s %s): %s", kind, detail[:80], exc)
            if self.event_error is None:
                self.event_error = exc

    def poll(self) -> None:
        if self.failed is None:
            self.rec.poll()

    def finish(self, ctx: RunContext) -> None:
        """Not called through the SinkSet: the engine finishes the record last (see engine)."""


# ----------------------------------------------------------------------------------------------
# Separation detection
# ----------------------------------------------------------------------------------------------


class DetectorSink:
    """Live separation detection; required only when the run stops on separation."""

    name = "detector"

    def __init__(self, detector: Any, on_separation: str, error: str = "") -> None:
        self.det = detector
        self.on_separation = on_separation
        self.required = on_separation == "abort"
        self.error = error
        self._ids: set[int] = set()
        self._ctx: RunContext | None = None
        self.separations = 0

    def start(self, ctx: RunContext) -> None:
        self._ctx = ctx

    def block(self, b: Block) -> None:
        try:
            events = self.det.feed(b.first_sample_index, b.command_v, b.displacement_um,
                                   b.detector_amplifier_v)
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            raise
        new = self._record(events)
        b.events.extend(new)
        if new and self.on_separation == "abort":
            raise Stop("aborted", f"separation detected at t = {new[0].start_s:.4f} s "
                       "(on_separation = abort)")

    def _record(self, events: list[Any] | None) -> list[Any]:
        """Keep every new event; completed events go into the record (once per event id)."""
        ctx = self._ctx
        assert ctx is not None
        new = []
        for ev in events or []:
            ev_id = getattr(ev, "event_id", None)
            key = id(ev) if ev_id is None else int(ev_id)
            if key not in self._ids:
                self._ids.add(key)
                self.separations += 1
                new.append(ev)
                ctx.events.append(ev)
            else:  # a later version of a known event (its end): replace it in place
                for i in range(len(ctx.events) - 1, -1, -1):
                    if getattr(ctx.events[i], "event_id", None) == ev_id:
                        ctx.events[i] = ev
                        break
            end_s = getattr(ev, "end_s", None)
            if end_s is not None:
                ctx.record_event("separation", float(ev.start_s), float(end_s),
                                 float(getattr(ev, "severity", 0.0)), event_detail(ev))
        return new

    def finish(self, ctx: RunContext) -> None:
        self._ctx = ctx
        try:
            self._record(self.det.finish())
        finally:
            self.summarise(ctx)

    def summarise(self, ctx: RunContext) -> None:
        ctx.results["detected_separations"] = self.separations
        if self.error:
            ctx.results["detector_error"] = self.error
        ctx.results["detector_evidence"] = str(getattr(self.det, "evidence", ""))
        # The model bank fits the preload on the run's own motion: a measurement of it, beside
        # the torque tool's estimate (None for the other detectors).
        fit = getattr(self.det, "preload_fit_n", None)
        if fit is not None:
            ctx.results["preload_fit_n"] = round(float(fit), 4)
            ctx.results["model_fit_rms_um"] = round(float(getattr(self.det, "fit_rms_um", 0.0)), 4)


# ----------------------------------------------------------------------------------------------
# Live view
# ----------------------------------------------------------------------------------------------


class LiveSink:
    """One subscriber's callback(LiveBlock), from the worker thread (never required)."""

    required = False

    def __init__(self, callback: Callable[[LiveBlock], None], index: int = 0) -> None:
        self.callback = callback
        self.name = f"live view {index + 1}" if index else "live view"

    def start(self, ctx: RunContext) -> None: ...

    def block(self, b: Block) -> None:
        self.callback(LiveBlock(b.first_sample_index, b.time_s, b.command_v, b.amplifier_v,
                                b.displacement_um, list(b.events)))

    def finish(self, ctx: RunContext) -> None: ...


# ----------------------------------------------------------------------------------------------
# Analysis
# ----------------------------------------------------------------------------------------------


class AnalysisSink:
    """The run's analysis, fed block by block; results at finish for a complete run.

    make_meta(ctx) -> the analysis metadata (protocol, segments, events ...), built at the end
    when the run's events are known. analyzer: app.analysis's streaming analysis.
    """

    name = "analysis"
    required = False

    def __init__(self, kind: str, make_meta: Callable[[RunContext], dict[str, Any]],
                 factory: Callable[[str], Any]) -> None:
        self.kind = kind
        self.make_meta = make_meta
        self.factory = factory
        self.stream: Any = None

    def start(self, ctx: RunContext) -> None:
        self.stream = self.factory(self.kind)

    def block(self, b: Block) -> None:
        self.stream.feed({"sample_index": np.arange(b.first_sample_index,
                                                    b.first_sample_index + b.n),
                          "time_s": b.time_s, **b.columns()})

    def finish(self, ctx: RunContext) -> None:
        if ctx.status != "complete":
            return
        ctx.results.update(self.stream.result(self.make_meta(ctx)))


# ----------------------------------------------------------------------------------------------
# The simulated rig's ground truth
# ----------------------------------------------------------------------------------------------


class SimTruthSink:
    """The simulated rig's true contact per sample, for the record only (never the detector).

    Truth travels on its own topic and may arrive after its block: a block's truth is looked up
    without waiting, and blocks still without it are looked up again with later blocks, up to
    `lag_blocks` later; then (and for whatever is missing at the end, after one short wait) the
    samples are recorded as unknown (-1), counted, never invented. Reading truth never blocks
    acquisition.
    """

    name = "sim truth"
    required = False

    def __init__(self, truth: Any, recorder: Any, lag_blocks: int = 4,
                 end_wait_s: float = 0.2) -> None:
        self.truth = truth
        self.rec = recorder
        self.lag_blocks = lag_blocks
        self.end_wait_s = end_wait_s
        self._pending: list[tuple[int, int]] = []
        self.known = 0
        self.true_contact = 0
        self.unknown = 0

    def start(self, ctx: RunContext) -> None: ...

    def _resolve(self, deadline: float | None, force: bool) -> None:
        """Look up pending blocks' truth; wait until deadline (monotonic) at most, or not at all."""
        keep: list[tuple[int, int]] = []
        for k, (first, n) in enumerate(self._pending):
            wait_s = 0.0 if deadline is None else max(0.0, deadline - time.monotonic())
            c = np.asarray(self.truth.contact(first, n, wait_s=wait_s), dtype=np.int8)
            missing = c < 0
            late = force or len(self._pending) - k > self.lag_blocks
            if missing.any() and not late:
                keep.append((first, n))
                continue
            self.rec.append_contact(first, c)
            self.unknown += int(missing.sum())
            self.known += int(n - missing.sum())
            self.true_contact += int(np.count_nonzero(c == 1))
        self._pending = keep

    def block(self, b: Block) -> None:
        self._pending.append((b.first_sample_index, b.n))
        self._resolve(None, force=False)

    def finish(self, ctx: RunContext) -> None:
        self._resolve(time.monotonic() + self.end_wait_s, force=True)
        ctx.results["truth_unknown_samples"] = self.unknown
        if ctx.truth is not None and self.known:
            ctx.truth["contact_fraction"] = self.true_contact / self.known
        if ctx.truth is not None:
            ctx.truth["contact_unknown_samples"] = self.unknown


def event_rows(events: list[Any]) -> list[dict[str, Any]]:
    """The run's events as the analysis counts them."""
    return [{"kind": "separation", "start_s": getattr(e, "start_s", None),
             "end_s": getattr(e, "end_s", None), "severity": getattr(e, "severity", None),
             "detail": event_detail(e)} for e in events]


__all__ = ["AnalysisSink", "DetectorSink", "LiveSink", "RecorderSink", "RunContext",
           "SimTruthSink", "Sink", "SinkFailed", "SinkSet", "event_dict", "event_rows"]
