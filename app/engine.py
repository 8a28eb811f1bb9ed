"""The run engine: a protocol in, a recorded, analysed run out. Used by the console and the CLI.

    engine = RunEngine(session, Path("runs"))
    handle = engine.start(Staircase())          # runs in a worker thread
    handle.subscribe(lambda block: ...)         # live blocks (called from the worker thread)
    result = handle.wait()                      # RunResult (a list of them for a campaign)

What a run does, in order:
1. check: the pre-run checks (app.protocols.checks) against the rig's limits and the preload
   estimate; an error refuses the run before anything moves (status "failed", no record).
2. compile the protocol at its sample rate; PZT V → AO V by dividing by the amplifier gain,
   refused outside the AO channel's range (never clipped).
3. configure the DAQ, enable the amplifier, open the record (app.recorder.RunRecorder) and the
   separation detector (app.detection.make_detector; it is told the sensor's range ends, so it
   skips clipped samples).
4. stream: the AO waveform is loaded ahead of playback by `lead_s` (load_waveform(append=True)),
   the DAQ plays it hardware-timed, and every AiBlock is converted (sensor V → µm, monitor V →
   amplifier V) and fanned out to the recorder, the detector, the live subscribers and an
   in-memory copy for the analysis at the end.
5. pause/resume between segments: on pause, loading stops at the next segment boundary; the DAQ
   plays up to it and holds the output (the recorder is polled meanwhile, so buffered rows reach
   the file); resume loads from there and starts at that sample index. A DAQ that takes it (the
   twin) gets the load that ends at the limit marked final, so its end is not an underflow.
6. stop safely on abort, emergency stop, sensor over-range, amplifier trip (polled between
   blocks at `amplifier_poll_hz`), a stalled stream (read_block timeout), any DeviceError from a
   device or sim control mid-run, or, by config, a sample-index gap or a detected separation:
   daq.safe_stop ramps the output to 0 V within the slew limit and the record says why (status
   "aborted" with the reason). With the DAQ link lost, the amplifier is disabled and the reason
   says the rig's watchdog ramps the output.
7. analysis (app.analysis.analyze) on the run's data, into the record and RunResult.results; on
   the simulated rig, the ground truth (contact per sample, the true preload sim control had in
   force when the run started) goes to the record's sim group only — never to the detector or
   the analysis. docs/experiments.md describes all of this for users.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from app.protocols import Campaign, CheckReport, CompiledProtocol, Message, SetOffset, SetPreload
from app.protocols.campaign import OperatorStep
from app.protocols.checks import CriterionModel, check
from app.rig_session import RigSession
from drivers.errors import DeviceError, DeviceTimeout, NotConnected, StreamError
from drivers.interfaces import AcquisitionConfig, AiBlock, PreloadEstimate

log = logging.getLogger(__name__)

STATES = ("idle", "checking", "running", "paused", "aborting", "complete", "aborted", "failed")
#: Blocks a DAQ may play ahead of the reader (the twin's fast-pace credit window is 16).
RUN_AHEAD_BLOCKS = 24
#: Channels (name -> unit) of every record.
CHANNELS = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}


# ----------------------------------------------------------------------------------------------
# What the engine reports
# ----------------------------------------------------------------------------------------------


@dataclass
class Progress:
    """Where a run is: fraction done, elapsed and remaining wall time, segment and state."""

    fraction: float
    elapsed_s: float
    remaining_s: float
    segment: str
    state: str  # idle|checking|running|paused|aborting|complete|aborted|failed
    run_index: int = 0  # which run of a campaign (0-based)
    run_count: int = 1


@dataclass
class LiveBlock:
    """One acquired block, converted to physical units, for the live view."""

    first_sample_index: int
    time_s: np.ndarray
    command_v: np.ndarray
    amplifier_v: np.ndarray
    displacement_um: np.ndarray
    events: list[Any]  # new separation events in this block (app.detection SeparationEvent)


@dataclass
class RunResult:
    """The outcome of one run: its record file (None if refused before anything moved)."""

    file: Path | None
    protocol: str
    status: str  # complete | aborted | failed
    abort_reason: str = ""
    results: dict[str, Any] = field(default_factory=dict)
    events: list[Any] = field(default_factory=list)
    check: CheckReport | None = None
    kind: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": str(self.file) if self.file is not None else None,
            "protocol": self.protocol,
            "kind": self.kind,
            "status": self.status,
            "abort_reason": self.abort_reason,
            "results": self.results,
            "events": [_event_dict(e) for e in self.events],
            "warnings": [i.message for i in self.check.warnings] if self.check else [],
        }


class RunRefused(RuntimeError):
    """The pre-run checks (or the AO range) refused the protocol; nothing moved."""

    def __init__(self, report: CheckReport | None, message: str):
        self.report = report
        super().__init__(message)


class _Stop(Exception):
    """Internal: end the streaming loop with a status and reason."""

    def __init__(self, status: Literal["aborted", "failed"], reason: str):
        self.status = status
        self.reason = reason
        super().__init__(reason)


def _event_dict(ev: Any) -> dict[str, Any]:
    if isinstance(ev, dict):
        return ev
    return {
        "start_s": getattr(ev, "start_s", None),
        "end_s": getattr(ev, "end_s", None),
        "severity": getattr(ev, "severity", None),
        "evidence": dict(getattr(ev, "evidence", {}) or {}),
    }


def _event_detail(ev: Any) -> str:
    detail = getattr(ev, "detail", None)
    if callable(detail):
        return str(detail())
    return str(getattr(ev, "evidence", ""))[:250]


# ----------------------------------------------------------------------------------------------
# Default collaborators (the recorder, detector and analysis engineers' modules)
# ----------------------------------------------------------------------------------------------


def _default_recorder_factory(path: Path, **kw: Any) -> Any:
    from app.recorder import RunRecorder

    return RunRecorder(path, **kw)


def _default_detector_factory(sample_rate_hz: float, context: dict[str, Any]) -> Any:
    from app.detection import make_detector
    from app.detection.events import DetectorContext

    return make_detector(sample_rate_hz, DetectorContext(**context))


def _default_analyzer(kind: str, data: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    from app.analysis import analyze

    return dict(analyze(kind, data, meta))


def _detector_context(protocol: Any, offset_mm: float | None, preload: PreloadEstimate | None,
                      gain: float, sensor_range_um: tuple[float, float] | None = None
                      ) -> dict[str, Any]:
    """What the detector may know before the run (never the sim's ground truth).

    sensor_range_um: the displacement sensor's range ends (low, high), µm, from the rig config:
    samples at a rail are clipped, carry no information, and the detector neither learns from
    nor scores them (app.detection.events.DetectorContext.sensor_range_um).
    """
    ctx: dict[str, Any] = {"protocol_kind": protocol.kind, "amplifier_gain_v_per_v": gain,
                           "offset_mm": offset_mm, "sensor_range_um": sensor_range_um}
    if preload is not None:
        ctx["preload_estimate_n"] = preload.preload_n
        ctx["preload_uncertainty_n"] = preload.uncertainty_n
    kind = protocol.kind
    if kind in ("square", "triangle"):
        ctx.update(drive_hz=protocol.frequency_hz, amplitude_v=(protocol.high_v - protocol.low_v) / 2,
                   bias_v=(protocol.high_v + protocol.low_v) / 2)
    elif kind == "sine":
        ctx.update(drive_hz=protocol.frequency_hz, amplitude_v=protocol.amplitude_v,
                   bias_v=protocol.bias_v)
    elif kind == "sweep":
        ctx.update(drive_hz=protocol.f_stop_hz, amplitude_v=protocol.amplitude_v,
                   bias_v=protocol.bias_v)
    elif kind == "staircase":
        ctx.update(amplitude_v=(protocol.v_max_v - protocol.v_start_v) / 2,
                   bias_v=(protocol.v_max_v + protocol.v_start_v) / 2)
    return ctx


def _criterion_vs_detection(report: CheckReport, preload: PreloadEstimate | None,
                            detected: int) -> dict[str, Any]:
    """The pre-run criterion's prediction beside what the detector saw in the run."""
    need_n = report.min_preload_n
    predicted: bool | None = None
    if preload is not None:
        # conservative, as in the check: the estimate minus its standard uncertainty
        predicted = preload.preload_n - preload.uncertainty_n < need_n
    return {
        "min_preload_n": need_n,
        "preload_n": preload.preload_n if preload is not None else None,
        "preload_uncertainty_n": preload.uncertainty_n if preload is not None else None,
        "predicted_separation": predicted,
        "detected_separation": detected > 0,
        "agrees": None if predicted is None else predicted == (detected > 0),
    }


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "run"


# ----------------------------------------------------------------------------------------------
# The engine
# ----------------------------------------------------------------------------------------------


class RunEngine:
    """Run protocols on a rig session; one run (or campaign) at a time.

    session: the open RigSession. out_dir: where records go (created).
    on_separation: "warn" (record and go on) or "abort" (safe stop on the first event).
    detector_factory(sample_rate_hz, context_dict) -> detector with feed()/finish();
    recorder_factory(path, **RunRecorder kwargs) -> recorder; analyzer(kind, data, meta) -> dict:
    injectable for tests; the defaults are app.detection / app.recorder / app.analysis.
    criterion_policy: "warn" or "refuse" when the preload estimate is below the criterion's
    minimum. on_stream_gap: "warn" or "abort" on sample-index gaps / FIFO flags.
    clock: monotonic wall clock in s (progress, amplifier polling), injectable.
    """

    def __init__(
        self,
        session: RigSession,
        out_dir: Path,
        *,
        on_separation: str = "warn",
        detector_factory: Callable[[float, dict[str, Any]], Any] | None = None,
        recorder_factory: Callable[..., Any] | None = None,
        analyzer: Callable[[str, dict[str, np.ndarray], dict[str, Any]], dict[str, Any]] | None = None,
        criterion_policy: str = "warn",
        on_stream_gap: str = "abort",
        criterion_model: CriterionModel | None = None,
        block_samples: int = 2000,
        stall_timeout_s: float = 2.0,
        lead_s: float = 0.25,
        safe_ramp_s: float = 0.05,
        amplifier_poll_hz: float = 10.0,
        max_memory_samples: int = 20_000_000,
        operator: str = "",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, value, allowed in (("on_separation", on_separation, ("warn", "abort")),
                                     ("criterion_policy", criterion_policy, ("warn", "refuse")),
                                     ("on_stream_gap", on_stream_gap, ("warn", "abort"))):
            if value not in allowed:
                raise ValueError(f"{name} of {value!r} is not one of {allowed}")
        self.session = session
        self.out_dir = Path(out_dir)
        self.on_separation = on_separation
        self.criterion_policy = criterion_policy
        self.on_stream_gap = on_stream_gap
        self.detector_factory = detector_factory or _default_detector_factory
        self.recorder_factory = recorder_factory or _default_recorder_factory
        self.analyzer = analyzer or _default_analyzer
        self.criterion_model = criterion_model or session.criterion_model()
        self.block_samples = int(block_samples)
        self.stall_timeout_s = float(stall_timeout_s)
        self.lead_s = float(lead_s)
        self.safe_ramp_s = float(safe_ramp_s)
        self.amplifier_poll_hz = float(amplifier_poll_hz)
        self.max_memory_samples = int(max_memory_samples)
        self.operator = operator
        self.clock = clock
        self._handle: RunHandle | None = None
        self._warmed_rates: set[float] = set()
        self._estop = threading.Event()
        self._lock = threading.Lock()

    @classmethod
    def from_settings(cls, session: RigSession, out_dir: Path, settings: Any,
                      **kw: Any) -> RunEngine:
        """Build an engine from an experiment file's [run] table (app.config.RunSettings)."""
        return cls(session, out_dir, on_separation=settings.on_separation,
                   criterion_policy=settings.criterion, on_stream_gap=settings.on_stream_gap,
                   block_samples=settings.block_samples, stall_timeout_s=settings.stall_timeout_s,
                   lead_s=settings.lead_s, safe_ramp_s=settings.safe_ramp_s,
                   amplifier_poll_hz=settings.amplifier_poll_hz, **kw)

    # -- checks ---------------------------------------------------------------------------------

    def check(self, protocol: Any, preload_estimate: PreloadEstimate | float | None = None
              ) -> CheckReport:
        """Run the pre-run checks with the rig's limits and the session's preload estimate."""
        if preload_estimate is None and not self.busy:
            # a fresh estimate: the screw may have been turned since the last run
            try:
                preload_estimate = self.session.read_preload()
            except DeviceError as exc:
                log.warning("no fresh preload estimate for the checks: %s", exc)
        if preload_estimate is None:
            preload_estimate = self.session.last_preload
        offset_mm: float | None = None
        try:
            offset_mm = self.session.offset_mm()
        except DeviceError as exc:
            log.warning("offset unknown for the checks: %s", exc)
        return check(protocol, self.session.limits(), preload_estimate, self.criterion_model,
                     criterion_policy=self.criterion_policy,  # type: ignore[arg-type]
                     offset_mm=offset_mm)

    # -- running --------------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        return self._handle is not None and not self._handle.done

    def start(self, protocol: Any, *, operator_step: Callable[[OperatorStep], bool] | None = None,
              metadata: dict[str, Any] | None = None,
              subscribers: Sequence[Callable[[LiveBlock], None]] = ()) -> RunHandle:
        """Start a protocol (or campaign) in a worker thread and return its handle.

        subscribers are attached before the worker starts, so they see every block from the
        first (RunHandle.subscribe after start may miss the first few).

        Raises RunRefused if the checks refuse it (single protocols; a campaign checks each run
        before it starts) and RuntimeError if a run is already going.
        """
        with self._lock:
            if self.busy:
                raise RuntimeError("a run is already in progress")
            if not isinstance(protocol, Campaign):
                report = self.check(protocol)
                if not report.ok:
                    raise RunRefused(report, f"{protocol.label}: refused: {report.summary()}")
            self._estop.clear()
            handle = RunHandle(self, protocol, operator_step, dict(metadata or {}))
            for callback in subscribers:
                handle.subscribe(callback)
            self._handle = handle
        handle._thread.start()
        return handle

    def run(self, protocol: Any, **kw: Any) -> RunResult | list[RunResult]:
        """Run to the end and return the result (a list for a campaign)."""
        return self.start(protocol, **kw).wait()

    def emergency_stop(self) -> None:
        """From any thread, at any moment: abort, ramp the AO to 0 V at once, disable the amp.

        The amplifier is disabled first (its own link, immediate); the DAQ's safe stop runs here
        too (the DAQ clients serialise requests), and the worker, seeing the flag, finishes the
        record as aborted with reason "emergency stop".
        """
        self._estop.set()
        handle = self._handle
        if handle is not None and not handle.done:
            handle.abort("emergency stop")
        errors: list[DeviceError] = []
        try:
            self.session.amplifier.disable()
        except DeviceError as exc:
            errors.append(exc)
        try:
            self.session.daq.safe_stop(ramp_s=self._ramp_s(self.session.limits().pzt_max_v))
        except DeviceError as exc:
            errors.append(exc)
        if errors:
            raise errors[0]

    def _ramp_s(self, from_v: float) -> float:
        """Ramp time to 0 V that respects the slew limit and the current limit (I = C·dV/dt)."""
        lim = self.session.limits()
        slew_v_per_s = min(lim.max_slew_v_per_s, lim.current_limit_a / lim.pzt_capacitance_f)
        return max(self.safe_ramp_s, abs(from_v) / slew_v_per_s)


class RunHandle:
    """A run in progress: progress, pause/resume, abort, live subscription, result."""

    def __init__(self, engine: RunEngine, protocol: Any,
                 operator_step: Callable[[OperatorStep], bool] | None,
                 metadata: dict[str, Any]) -> None:
        self.engine = engine
        self.protocol = protocol
        self.operator_step = operator_step
        self.metadata = metadata
        self._subscribers: list[Callable[[LiveBlock], None]] = []
        self._lock = threading.Lock()
        self._pause = threading.Event()
        self._abort_reason: str | None = None
        self._abort_event = threading.Event()
        self._done = threading.Event()
        self._result: RunResult | list[RunResult] | None = None
        self._progress = Progress(0.0, 0.0, 0.0, "", "idle")
        self._later_s = 0.0  # nominal duration of a campaign's runs after the current one, s
        self._t0 = engine.clock()
        self._thread = threading.Thread(target=self._main, name="stagelab-run", daemon=True)

    # -- control (any thread) -------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def progress(self) -> Progress:
        with self._lock:
            p = self._progress
            return Progress(p.fraction, p.elapsed_s, p.remaining_s, p.segment, p.state,
                            p.run_index, p.run_count)

    def pause(self) -> None:
        """Pause at the next segment boundary (the output holds the segment's last value)."""
        self._pause.set()

    def resume(self) -> None:
        self._pause.clear()

    def abort(self, reason: str = "aborted by the operator") -> None:
        """Abort now: the worker ramps the output to 0 V and records status aborted."""
        with self._lock:
            if self._abort_reason is None:
                self._abort_reason = reason or "aborted"
        self._abort_event.set()

    def subscribe(self, callback: Callable[[LiveBlock], None]) -> None:
        """Call callback(LiveBlock) for every block, from the worker thread (keep it cheap)."""
        with self._lock:
            self._subscribers.append(callback)

    def wait(self, timeout_s: float | None = None) -> RunResult | list[RunResult]:
        """Wait for the end and return the result; TimeoutError if timeout_s passes first."""
        if not self._done.wait(timeout_s):
            raise TimeoutError(f"run still going after {timeout_s} s")
        assert self._result is not None
        return self._result

    # -- worker -------------------------------------------------------------------------------

    def _set(self, **kw: Any) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self._progress, k, v)
            self._progress.elapsed_s = self.engine.clock() - self._t0

    def _aborting(self) -> str | None:
        with self._lock:
            return self._abort_reason

    def _main(self) -> None:
        try:
            if isinstance(self.protocol, Campaign):
                self._result = self._run_campaign(self.protocol)
                final = self._result[-1].status if self._result else "complete"
                statuses = {r.status for r in self._result}
                final = "complete" if statuses <= {"complete"} else final
            else:
                self._result = self._run_one(self.protocol, None, 0, 1)
                final = self._result.status
            self._set(state=final, fraction=1.0 if final == "complete" else self._progress.fraction,
                      remaining_s=0.0)
        except BaseException as exc:  # the worker must always end with a result
            log.exception("run failed")
            name = getattr(self.protocol, "label", "protocol")
            result = RunResult(None, name, "failed", f"{type(exc).__name__}: {exc}",
                               kind=getattr(self.protocol, "kind", ""))
            self._result = [result] if isinstance(self.protocol, Campaign) else result
            self._set(state="failed", remaining_s=0.0)
        finally:
            self._done.set()

    # -- campaign -------------------------------------------------------------------------------

    def _run_campaign(self, campaign: Campaign) -> list[RunResult]:
        session = self.engine.session
        results: list[RunResult] = []
        runs = campaign.runs()
        durations = [r.estimated_duration_s() for r in runs]
        offset_mm: float | None = session.offset_mm()
        k = 0
        for item in campaign.items:
            self._hold_between_runs()
            reason = self._aborting()
            if reason is not None:
                break
            if isinstance(item, SetOffset | SetPreload | Message):
                self._set(state="running", segment=item.describe())
                try:
                    if not self._operator(item):
                        self.abort(f"operator declined: {item.describe()}")
                        break
                    if session.sim and isinstance(item, SetOffset | SetPreload):
                        self._settle_sim()
                except (DeviceError, RuntimeError, ValueError) as exc:
                    # the step could not be carried out: stop here, keep what was recorded
                    msg = exc.message if isinstance(exc, DeviceError) else str(exc)
                    results.append(RunResult(None, item.describe(), "failed",
                                             f"operator step failed: {msg}", kind=item.kind))
                    break
                if isinstance(item, SetOffset):
                    offset_mm = item.offset_mm
                continue
            self._later_s = sum(durations[k + 1:])
            result = self._run_one(item, offset_mm, k, len(runs),
                                   extra={"campaign": campaign.name, "campaign_index": k})
            results.append(result)
            k += 1
            if result.status != "complete" and campaign.stop_on_failure:
                break
        reason = self._aborting()
        if reason is not None and (not results or results[-1].status == "complete"):
            # aborted between runs: say so in the result list
            results.append(RunResult(None, campaign.name, "aborted", reason, kind="campaign"))
        return results

    def _hold_between_runs(self) -> None:
        """A pause asked for between two items of a campaign holds here until resume/abort."""
        if not self._pause.is_set():
            return
        self._set(state="paused", segment="paused between campaign items")
        while self._pause.is_set() and not self._abort_event.wait(0.05):
            pass
        self._set(state="running")

    def _settle_sim(self, settle_s: float = 0.25, rate_hz: float = 20_000.0) -> None:
        """Let the simulated stage settle after sim control moved the bolt or the screw.

        The twin applies a new offset or preload at once, which rings the stage for about
        0.1 s (it does not happen on hardware, where turning a screw takes seconds). The rig's
        clock only runs while a waveform plays, so play settle_s of 0 V (not recorded).
        """
        daq = self.engine.session.daq
        s = self.engine.session
        daq.configure(AcquisitionConfig(sample_rate_hz=rate_hz, ao_channels=(s.ao_channel,),
                                        ai_channels=tuple(s.ai_channels),
                                        block_samples=self.engine.block_samples))
        n = int(settle_s * rate_hz)
        daq.load_waveform(np.zeros(n), append=False)
        daq.start(0)
        for _ in range(n // max(1, self.engine.block_samples) + 4):
            if daq.read_block(timeout_s=self.engine.stall_timeout_s) is None:
                break

    def _operator(self, step: SetOffset | SetPreload | Message) -> bool:
        """Carry out an operator step: through sim control on the sim, else ask the operator."""
        session = self.engine.session
        ctl = session.sim_control
        if ctl is not None:
            if isinstance(step, SetOffset):
                ctl.set_offset_mm(step.offset_mm)
            elif isinstance(step, SetPreload):
                ctl.set_preload_n(step.preload_n)
            if self.operator_step is not None and not self.operator_step(step):
                return False
        else:
            if self.operator_step is None:
                if isinstance(step, Message):
                    log.info("operator message: %s", step.text)
                    return True
                raise RuntimeError(f"campaign step needs an operator on hardware: "
                                   f"{step.describe()} (no operator_step callback)")
            if not self.operator_step(step):
                return False
            if isinstance(step, SetOffset):
                session.set_offset_mm(step.offset_mm)
        if isinstance(step, SetPreload):
            session.read_preload()  # the estimate from the torque tool, on sim and hardware alike
        return True

    # -- one run --------------------------------------------------------------------------------

    def _run_one(self, protocol: Any, offset_mm: float | None, run_index: int, run_count: int,
                 extra: dict[str, Any] | None = None) -> RunResult:
        eng = self.engine
        session = eng.session
        name = protocol.label
        self._set(state="checking", segment="checks", run_index=run_index, run_count=run_count,
                  fraction=0.0)
        if offset_mm is None:
            offset_mm = session.offset_mm()
        # Read the torque tool at every run: the screw may have been turned since the last one
        # (the record, the checks and the detector's prior all use this estimate).
        try:
            preload = session.read_preload()
        except DeviceError as exc:
            preload = session.last_preload  # None: the checks warn "preload unknown"
            log.warning("no fresh preload estimate (torque tool): %s; using %s", exc, preload)
        report = check(protocol, session.limits(), preload, eng.criterion_model,
                       criterion_policy=eng.criterion_policy,  # type: ignore[arg-type]
                       offset_mm=offset_mm)
        if not report.ok:
            return RunResult(None, name, "failed", f"refused: {report.summary()}",
                             check=report, kind=protocol.kind)
        if self._aborting() is not None:
            return RunResult(None, name, "aborted", self._aborting() or "", check=report,
                             kind=protocol.kind)
        compiled = protocol.compile(protocol.sample_rate_hz)
        gain = session.gain_v_per_v()
        ao_channel = session.ao_channel
        ao_rng = session.daq.ao_range(ao_channel)
        # PZT V → AO V: the amplifier multiplies its input by its gain.
        ao_v = compiled.pzt_v / gain
        lo, hi = float(ao_v.min()), float(ao_v.max())
        if lo < ao_rng.low_v - 1e-9 or hi > ao_rng.high_v + 1e-9:
            return RunResult(None, name, "failed",
                             f"refused: AO voltage [{lo:g}, {hi:g}] V is not in range "
                             f"[{ao_rng.low_v:g}, {ao_rng.high_v:g}] V of {ao_channel}",
                             check=report, kind=protocol.kind)
        ao_v = np.clip(ao_v, ao_rng.low_v, ao_rng.high_v)  # rounding only (checked just above)

        path = self._record_path(name)
        meta = session.record_metadata(protocol, compiled, offset_mm, preload)
        meta.update(self.metadata)
        meta.update(extra or {})
        meta["operator"] = eng.operator
        meta["check"] = report.as_dict()
        run_stage_config = meta.get("stage_config") or {}
        recorder = eng.recorder_factory(
            path, protocol_name=name, channels=dict(CHANNELS),
            sample_rate_hz=compiled.sample_rate_hz, metadata=meta, sim=session.sim,
            flush_interval_s=0.5)
        detector_error = ""
        sensor_cfg = session.rig_config.sensor
        det_context = _detector_context(protocol, offset_mm, preload, gain,
                                        (float(sensor_cfg.range_low_um),
                                         float(sensor_cfg.range_high_um)))
        try:
            detector = eng.detector_factory(compiled.sample_rate_hz, dict(det_context))
        except Exception as exc:  # another module: reported, and the run decides (see below)
            log.exception("separation detector could not be made")
            detector, detector_error = None, f"{type(exc).__name__}: {exc}"
            if eng.on_separation == "abort":
                # the run relies on detection to stop on separation: do not run blind
                return RunResult(None, name, "failed", "refused: on_separation = abort but the "
                                 f"separation detector failed: {detector_error}", check=report,
                                 kind=protocol.kind)
        if detector is not None:
            self._warm_detector(compiled.sample_rate_hz, dict(det_context))
        reset_truth = getattr(session.truth, "reset", None)
        if callable(reset_truth):
            reset_truth()  # a new waveform restarts the sample indices
        scenario: dict[str, Any] | None = None
        if session.sim:
            try:
                # the scenario in force while this run plays (the record's ground truth)
                scenario = session.sim_scenario()
            except DeviceError as exc:
                log.warning("sim scenario before the run unknown: %s", exc)
        run = _Streamer(self, compiled, ao_v, recorder, detector)
        run.stage_config = run_stage_config
        run.detector_error = detector_error
        with recorder:
            status, reason = run.stream()
            results = run.analyse(protocol, offset_mm, preload, status)
            results["criterion"] = _criterion_vs_detection(report, preload, run.separations)
            truth: dict[str, Any] | None = None
            if session.sim:
                try:
                    truth = None if run.link_lost else session.sim_truth(at_start=scenario)
                except DeviceError as exc:
                    truth = {**(scenario or {}),
                             "error": f"ground truth at the end unavailable: {exc.message}"}
                if truth is None:
                    truth = {**(scenario or {}),
                             "error": "ground truth at the end unavailable: the rig link was lost"}
                if "true_preload_n" not in truth and "preload_n" in truth:
                    truth["true_preload_n"] = truth["preload_n"]
            if truth is not None and run.contact_samples:
                truth["contact_fraction"] = run.contact_true / run.contact_samples
            recorder.finish("complete" if status == "complete" else "aborted", abort_reason=reason,
                            analysis=results, sim_truth=truth)
        return RunResult(path, name, status, reason, results, run.events, check=report,
                         kind=protocol.kind)

    def _warm_detector(self, rate_hz: float, context: dict[str, Any]) -> None:
        """Feed a throwaway detector one block of zeros before playback starts (once per rate).

        A compiled (numba) detector compiles or loads its kernels on the first feed, holding
        the GIL for up to seconds; during playback that would starve the DAQ link's heartbeat
        thread, the twin's watchdog would expire the lease and ramp the output to 0 V. Paying
        it here, while nothing plays, keeps the stream's first blocks on time.
        """
        eng = self.engine
        if rate_hz in eng._warmed_rates:
            return
        n = eng.block_samples
        try:
            det = eng.detector_factory(rate_hz, context)
            zeros = np.zeros(n)
            det.feed(0, zeros, zeros, zeros)
            det.finish()
        except Exception as exc:  # the run's own detector reports real failures
            log.warning("detector warm-up failed: %s", exc)
        eng._warmed_rates.add(rate_hz)

    def _record_path(self, name: str) -> Path:
        out = self.engine.out_dir
        out.mkdir(parents=True, exist_ok=True)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
        base = f"{stamp}_{_safe_name(name)}"
        path = out / f"{base}.h5"
        k = 1
        while path.exists():
            k += 1
            path = out / f"{base}_{k}.h5"
        return path


class _Streamer:
    """The streaming loop of one run (worker thread only)."""

    def __init__(self, handle: RunHandle, compiled: CompiledProtocol, ao_v: np.ndarray,
                 recorder: Any, detector: Any) -> None:
        self.h = handle
        self.eng = handle.engine
        self.s = handle.engine.session
        self.c = compiled
        self.ao_v = ao_v
        self.rec = recorder
        self.det = detector
        self.rate = compiled.sample_rate_hz
        self.n = compiled.n_samples
        self.events: list[Any] = []
        self._event_ids: set[int] = set()
        self._chunks: list[dict[str, np.ndarray]] = []
        self._memory_samples = 0
        self.memory_truncated = False
        self.contact_samples = 0
        self.contact_true = 0
        self.acquired = 0  # next sample index expected from the DAQ
        self.loaded = 0  # AO samples loaded so far (waveform index)
        self.limit = self.n  # load no further than this (a segment boundary when pausing)
        self.last_seq: int | None = None
        self.last_command_v = 0.0
        self._next_amp_poll = 0.0
        self._t_run0 = self.eng.clock()
        self._paused_s = 0.0
        self.gap_samples = 0
        self.separations = 0
        self.stage_config: dict[str, Any] = {}
        self.detector_error = ""
        self.link_lost = False
        # A DAQ that takes load_waveform(final=True) (the twin server says so in its hello)
        # ends a streamed waveform at its final load as "complete" and flags an underflow
        # only on the block that really ran dry; with any other the engine tells the two apart.
        self.final_aware = bool(getattr(self.s.daq, "load_marks_final", False))
        self._final_at = -1  # `loaded` when the last load was marked final

    # -- AO loading -------------------------------------------------------------------------

    def _lead(self) -> int:
        """AO samples kept loaded ahead of acquisition.

        At least `lead_s` of samples and more than the blocks a fast-paced twin may run ahead
        on credit (RUN_AHEAD_BLOCKS), so playback never reaches the end of the loaded part
        unless the engine means it to (a pause at a segment boundary).
        """
        return max(int(self.eng.lead_s * self.rate), RUN_AHEAD_BLOCKS * self.eng.block_samples)

    def _load(self, start: int, end: int, append: bool) -> None:
        """Load waveform samples [start, end); marked final when loading stops there (the limit:
        the end or a pause boundary) on a DAQ that takes the mark."""
        if self.final_aware:
            final = end >= self.limit
            self.s.daq.load_waveform(self.ao_v[start:end], append=append,  # type: ignore[call-arg]
                                     final=final)
            self._final_at = end if final else -1
        else:
            self.s.daq.load_waveform(self.ao_v[start:end], append=append)
        self.loaded = end

    def _load_more(self) -> None:
        target = min(self.limit, self.acquired + 2 * self._lead())
        if self.loaded < target and self.loaded - self.acquired < self._lead():
            self._load(self.loaded, target, append=True)

    def _start_at(self, index: int) -> None:
        """Load up to the lead and start playing at waveform index `index` (start or resume).

        Waveform indices count from the first (non-append) load; a resume appends the next part
        and starts there (the DAQ seeks to start_sample_index in the loaded waveform).
        """
        self.acquired = index
        self.last_seq = None  # the DAQ restarts its block sequence at every start
        self.limit = self._limit_for_pause() if self.h._pause.is_set() else self.n
        if self.limit <= index:  # pause asked right at this boundary: play the next segment
            self.limit = self.c.next_boundary(index + 1)
        end = min(self.limit, index + 2 * self._lead())
        if index == 0:
            self._load(0, end, append=False)
        elif end > self.loaded:
            self._load(self.loaded, end, append=True)
        self.s.daq.start(start_sample_index=index)

    def _limit_for_pause(self) -> int:
        at = max(self.loaded, self.acquired)
        if self.final_aware and at == self.loaded and self._final_at != self.loaded:
            # loaded up to a boundary without the final mark: pause at the next one, which the
            # next load reaches and marks (playback running dry here would be an underflow)
            at += 1
        return self.c.next_boundary(at)

    # -- the loop ---------------------------------------------------------------------------

    def stream(self) -> tuple[str, str]:
        """Play the waveform and fan out the blocks; return (status, reason)."""
        s = self.s
        try:
            s.daq.configure(AcquisitionConfig(
                sample_rate_hz=self.rate, ao_channels=(s.ao_channel,),
                ai_channels=tuple(s.ai_channels), block_samples=self.eng.block_samples))
            amp = s.amplifier.state()
            if amp.tripped:
                raise _Stop("failed", f"amplifier tripped before the run: {amp.detail}")
            if not amp.enabled:
                s.amplifier.enable()
            self.h._set(state="running")
            self._start_at(0)
            while True:
                self._poll_control()
                block = self._read()
                if block is None:
                    if self.acquired >= self.n:
                        break
                    if self.h._aborting() is not None:
                        # ended by an emergency stop from another thread (its safe stop)
                        raise _Stop("aborted", self.h._aborting() or "aborted")
                    if self.loaded >= self.limit and self.limit < self.n:
                        self._hold_paused()
                        continue
                    ds = s.daq.status()
                    raise _Stop("failed", f"the DAQ ended the waveform at sample {self.acquired} "
                                f"of {self.n} with {self.loaded} loaded (played "
                                f"{ds.samples_played}, underflow {ds.underflow}"
                                + (f", {ds.detail}" if ds.detail else "") + ")")
                self._handle_block(block)
                if self.h._pause.is_set():
                    if self.limit == self.n:
                        self.limit = self._limit_for_pause()
                elif self.limit < self.n and self.loaded < self.limit:
                    self.limit = self.n  # resumed before the boundary was reached
                self._load_more()
            st = s.amplifier.state()  # a trip in the last poll interval must not pass unseen
            if st.tripped:
                raise _Stop("aborted", "amplifier tripped during the run"
                            + (f": {st.detail}" if st.detail else ""))
            self._finish_detector()
            return "complete", ""
        except _Stop as stop:
            reason = self._root_cause(stop.reason)
            safety = self._safe_stop()
            self._finish_detector()
            return (stop.status if stop.status == "failed" else "aborted",
                    reason + (f"; {safety}" if safety else ""))
        except DeviceError as exc:
            # A device failed mid-run (a lost link, a timeout, a refused request): the run ends
            # "aborted" with the device's error as the reason, never "failed" (that is for runs
            # refused before anything moved). A lost DAQ link cannot take a safe-stop request:
            # the rig's own watchdog ramps its output to 0 V when the heartbeat stops (issue 7),
            # so the engine only tries to disable the amplifier, and the reason says so.
            self.link_lost = (isinstance(exc, NotConnected | DeviceTimeout)
                              and exc.device == s.daq.name)
            safety = self._safe_stop()
            self._finish_detector()
            reason = f"{exc.device}: {exc.request}: {exc.message}"
            return "aborted", reason + (f"; {safety}" if safety else "")

    def _root_cause(self, reason: str) -> str:
        """Name an amplifier trip as the cause when it shows up first as another symptom.

        A trip drops the PZT voltage at once; the stage then rings past the sensor's range
        before the next amplifier poll. One extra poll at the stop says which came first.
        """
        if "amplifier" in reason:
            return reason
        try:
            st = self.s.amplifier.state()
        except DeviceError as exc:
            log.warning("amplifier state at the stop: %s", exc)
            return reason
        return f"amplifier tripped ({reason})" if st.tripped else reason

    def _poll_control(self) -> None:
        reason = self.h._aborting()
        if reason is not None:
            raise _Stop("aborted", reason)
        now = self.eng.clock()
        if now >= self._next_amp_poll:
            self._next_amp_poll = now + 1.0 / self.eng.amplifier_poll_hz
            st = self.s.amplifier.state()
            if st.tripped:
                raise _Stop("aborted", f"amplifier tripped at t = {self.acquired / self.rate:.3f} s"
                            + (f": {st.detail}" if st.detail else ""))

    def _read(self) -> AiBlock | None:
        try:
            return self.s.daq.read_block(timeout_s=self.eng.stall_timeout_s)
        except StreamError as exc:
            raise _Stop("aborted", f"stream stalled or broken at t = {self.acquired / self.rate:.3f}"
                        f" s: {exc.message}") from None

    def _hold_paused(self) -> None:
        """Played up to a segment boundary: hold there until resume or abort.

        The recorder is polled while holding, so the rows buffered before the pause reach the
        file within its flush_interval_s (a live viewer sees them; a crash keeps them).
        """
        self.h._set(state="paused", segment=f"paused before sample {self.limit}")
        t_pause = self.eng.clock()
        while self.h._pause.is_set():
            self.rec.poll()
            if self.h._abort_event.wait(0.05):
                raise _Stop("aborted", self.h._aborting() or "aborted")
        self._paused_s += self.eng.clock() - t_pause
        self.h._set(state="running")
        self._start_at(self.limit)

    def _handle_block(self, b: AiBlock) -> None:
        s = self.s
        first, n = b.first_sample_index, b.n_samples
        if self.last_seq is not None and b.seq != self.last_seq + 1:
            self._gap(f"block sequence jumped from {self.last_seq} to {b.seq}", first)
        self.last_seq = b.seq
        # Playback running dry where the engine stopped loading on purpose (the end of the
        # waveform, or a pause boundary) is the intended end, not an underflow. A final-aware
        # DAQ (the twin) is told so with the last load and flags only a real underflow, on the
        # block that ran dry. Any other DAQ streaming an appended waveform cannot tell the two
        # apart: once all the engine meant to load is loaded, its flag says nothing was lost.
        underflow = b.underflow if self.final_aware else b.underflow and self.loaded < self.limit
        if first != self.acquired or b.lost_samples or b.overflow or underflow:
            lost = max(b.lost_samples, first - self.acquired)
            flags = ", ".join(f for f, on in (("overflow", b.overflow),
                                              ("underflow", underflow)) if on)
            self._gap(f"{lost} samples lost before index {first}"
                      + (f" ({flags})" if flags else ""), first)
        if n == 0:
            self.acquired = max(self.acquired, first)
            return
        idx = np.arange(first, first + n)
        sensor_v = b.channel(s.sensor_channel)
        over = np.asarray(s.sensor.over_range(sensor_v))
        displacement_um = np.asarray(s.sensor.volts_to_um(sensor_v), dtype=np.float64)
        amplifier_v = b.channel(s.monitor_channel) / s.monitor_ratio() \
            if s.monitor_channel is not None else np.full(n, np.nan)
        if b.ao_v is not None:
            command_v = np.asarray(b.ao_v, dtype=np.float64).reshape(n, -1)[:, 0] * s.gain_v_per_v()
        else:
            command_v = self.c.pzt_v[np.clip(idx, 0, self.n - 1)]
        time_s = idx / self.rate
        columns = {"time_s": time_s, "command_v": command_v, "amplifier_v": amplifier_v,
                   "displacement_um": displacement_um}
        contact = None
        if s.sim:
            contact = s.truth_contact(first, n)
            self.contact_samples += n
            self.contact_true += int(np.count_nonzero(contact))
        self.rec.append(first, {k: v for k, v in columns.items() if k != "time_s"}, contact)
        self.acquired = first + n  # recorded: a stop from here on continues after this block
        # Without a monitor channel the detector gets the commanded PZT voltage in its place.
        det_amp_v = amplifier_v if s.monitor_channel is not None else command_v
        new_events = self._feed_detector(first, command_v, displacement_um, det_amp_v)
        self._keep(columns, idx)
        self.last_command_v = float(command_v[-1])
        self._progress()
        live = LiveBlock(first, time_s, command_v, amplifier_v, displacement_um, new_events)
        with self.h._lock:
            subs = list(self.h._subscribers)
        for cb in subs:
            cb(live)
        if over.any():
            k = int(np.argmax(over))
            raise _Stop("aborted", f"sensor over range at t = {(first + k) / self.rate:.4f} s "
                        f"({sensor_v[k]:.3f} V)")
        if new_events and self.eng.on_separation == "abort":
            ev = new_events[0]
            raise _Stop("aborted", f"separation detected at t = {ev.start_s:.4f} s "
                        "(on_separation = abort)")

    def _gap(self, what: str, first: int) -> None:
        self.gap_samples += max(0, first - self.acquired)
        t = first / self.rate
        abort = self.eng.on_stream_gap == "abort"
        if abort or first <= self.acquired:
            # The recorder logs an index jump itself when the block is appended; a block that
            # will not be appended (abort) or a flag without a jump is logged here.
            self.rec.add_event("gap", self.acquired / self.rate, t,
                               float(max(0, first - self.acquired)), what)
        if abort:
            raise _Stop("aborted", f"stream gap: {what}")
        log.warning("stream gap: %s", what)

    def _feed_detector(self, first: int, command_v: np.ndarray, displacement_um: np.ndarray,
                       amplifier_v: np.ndarray) -> list[Any]:
        """Feed the detector; a detector failure is recorded, and stops the run only when the
        run relies on it (on_separation = abort). Acquisition and safety never depend on it."""
        if self.det is None:
            return []
        try:
            events = self.det.feed(first, command_v, displacement_um, amplifier_v)
        except Exception as exc:  # another module: reported, never silent
            self._detector_failed(exc, first)
            return []
        return self._record_events(events)

    def _detector_failed(self, exc: Exception, first: int) -> None:
        log.exception("separation detector failed")
        self.det = None
        self.detector_error = f"{type(exc).__name__}: {exc}"
        t = first / self.rate
        self.rec.add_event("fault", t, t, 0.0, f"detector failed: {self.detector_error}"[:250])
        if self.eng.on_separation == "abort":
            raise _Stop("aborted", f"separation detector failed: {self.detector_error}")

    def _finish_detector(self) -> None:
        if self.det is None:
            return
        try:
            events = self.det.finish()
        except Exception as exc:  # another module: reported, never silent
            self.det = None
            self.detector_error = f"{type(exc).__name__}: {exc}"
            log.exception("separation detector failed at finish")
            return
        self._record_events(events)

    def _record_events(self, events: list[Any]) -> list[Any]:
        """Keep every new event; completed events go into the record (once per event id)."""
        new = []
        for ev in events or []:
            ev_id = getattr(ev, "event_id", None)
            end_s = getattr(ev, "end_s", None)
            key = id(ev) if ev_id is None else int(ev_id)
            if key not in self._event_ids:
                self._event_ids.add(key)
                self.separations += 1
                new.append(ev)
                self.events.append(ev)
            else:  # a later version of a known event (its end): replace it
                self.events = [ev if getattr(e, "event_id", None) == ev_id else e
                               for e in self.events]
            if end_s is not None:
                self.rec.add_event("separation", float(ev.start_s), float(end_s),
                                   float(getattr(ev, "severity", 0.0)), _event_detail(ev))
        return new

    def _keep(self, columns: dict[str, np.ndarray], idx: np.ndarray) -> None:
        if self._memory_samples + idx.size > self.eng.max_memory_samples:
            self.memory_truncated = True
            return
        self._chunks.append({**columns, "sample_index": idx})
        self._memory_samples += idx.size

    def _progress(self) -> None:
        fraction = min(1.0, self.acquired / self.n)
        elapsed = self.eng.clock() - self._t_run0 - self._paused_s
        remaining = (elapsed / fraction - elapsed) if fraction > 0 else self.c.duration_s
        remaining += self.h._later_s  # the campaign's runs still to come (nominal durations)
        self.h._set(fraction=fraction, remaining_s=max(0.0, remaining),
                    segment=self.c.segment_at(min(self.acquired, self.n - 1)).label)

    def _safe_stop(self) -> str:
        """Ramp the output to 0 V within the slew limit, then drain what the DAQ still sends.

        Returns "" when the DAQ ramped the output, else what was done instead (for the abort
        reason): the amplifier disabled, or — both links gone — the rig's watchdog left to ramp
        the output to 0 V when it misses the heartbeat (issue 7). Never raises a DeviceError.
        """
        self.h._set(state="aborting")
        ramp_s = self.eng._ramp_s(self.last_command_v)
        try:
            if self.link_lost:
                raise NotConnected(self.s.daq.name, "safe_stop", "the DAQ link is lost")
            self.s.daq.safe_stop(ramp_s=ramp_s)
        except DeviceError as exc:
            log.error("safe stop failed: %s; disabling the amplifier", exc)
            # the twin's and the myRIO service's watchdog alike (docs/reliability.md)
            watchdog = "the rig's watchdog ramps the output to 0 V when the heartbeat stops"
            try:
                self.s.amplifier.disable()
            except DeviceError as exc2:
                # Both links are gone: the rig's own watchdog ramps the output (issue 7).
                log.error("amplifier disable failed too: %s", exc2)
                return (f"safe stop not possible ({exc.message}; amplifier: {exc2.message}): "
                        + watchdog)
            return f"safe stop not possible ({exc.message}): amplifier disabled; " + watchdog
        deadline = self.eng.clock() + ramp_s + 1.0
        while self.eng.clock() < deadline:
            try:
                b = self.s.daq.read_block(timeout_s=min(0.5, ramp_s + 0.2))
            except DeviceError as exc:  # the ramp was asked for; its tail is only a record
                log.warning("after the safe stop: %s", exc)
                break
            if b is None:
                break
            if b.n_samples and b.first_sample_index >= self.acquired:
                try:
                    self._record_tail(b)
                except DeviceError:
                    break
        self._record_final_state(ramp_s)
        return ""

    def _record_final_state(self, ramp_s: float) -> None:
        """Record one row of the state after the safe stop, read single-point.

        The ramp itself is played by the DAQ after the stream ends (the twin does not stream
        it), so the record would end at the last streamed sample. This row (the next sample
        index; an "other" event says it was read after the ramp) holds what the DAQ reads back
        once the ramp is over: the AO value (× gain), the amplifier monitor and the sensor — so
        the record shows the output at 0 V.
        """
        s = self.s
        try:
            ao_v = s.daq.status().ao_v.get(s.ao_channel, float("nan"))
            disp_um = float(s.sensor.volts_to_um(s.daq.read_ai_v(s.sensor_channel)))
            amp_v = (s.daq.read_ai_v(s.monitor_channel) / s.monitor_ratio()
                     if s.monitor_channel is not None else float("nan"))
            contact = None
            if s.sim:
                state = s.sim_control.state() if s.sim_control is not None else {}
                contact = np.array([bool(state.get("contact", False))])
        except DeviceError as exc:
            log.warning("final state after the safe stop not read: %s", exc)
            return
        # next index, so the recorder sees no gap; the event below says when it was read
        index = self.acquired
        self.rec.append(index, {"command_v": np.array([ao_v * s.gain_v_per_v()]),
                                "amplifier_v": np.array([amp_v]),
                                "displacement_um": np.array([disp_um])}, contact)
        t = index / self.rate
        self.rec.add_event("other", self.acquired / self.rate, t, 0.0,
                           f"safe stop: output ramped to 0 V over {ramp_s:.3f} s; the last row is "
                           "the state read back after the ramp")

    def _record_tail(self, b: AiBlock) -> None:
        """Record a block played during the safe-stop ramp (no detector, no abort checks)."""
        s = self.s
        n = b.n_samples
        sensor_v = b.channel(s.sensor_channel)
        disp = np.asarray(s.sensor.volts_to_um(sensor_v), dtype=np.float64)
        amp = b.channel(s.monitor_channel) / s.monitor_ratio() \
            if s.monitor_channel is not None else np.full(n, np.nan)
        if b.ao_v is not None:
            cmd = np.asarray(b.ao_v, dtype=np.float64).reshape(n, -1)[:, 0] * s.gain_v_per_v()
        else:
            cmd = np.full(n, np.nan)
        contact = s.truth_contact(b.first_sample_index, n) if s.sim else None
        self.rec.append(b.first_sample_index,
                        {"command_v": cmd, "amplifier_v": amp, "displacement_um": disp}, contact)
        self.acquired = b.first_sample_index + n

    # -- analysis ---------------------------------------------------------------------------

    def data(self) -> dict[str, np.ndarray]:
        keys = ("sample_index", "time_s", "command_v", "amplifier_v", "displacement_um")
        if not self._chunks:
            return {k: np.zeros(0) for k in keys}
        return {k: np.concatenate([c[k] for c in self._chunks]) for k in keys}

    def analyse(self, protocol: Any, offset_mm: float | None, preload: PreloadEstimate | None,
                status: str) -> dict[str, Any]:
        results: dict[str, Any] = {
            "status": status,
            "samples": int(self.acquired),
            "detected_separations": self.separations,
            "gap_samples": self.gap_samples,
        }
        if self.detector_error:
            results["detector_error"] = self.detector_error
        if self.det is not None:
            results["detector_evidence"] = str(getattr(self.det, "evidence", ""))
            # The model bank fits the preload on the run's own motion: a measurement of it,
            # beside the torque tool's estimate (None for the other detectors).
            fit = getattr(self.det, "preload_fit_n", None)
            if fit is not None:
                results["preload_fit_n"] = round(float(fit), 4)
                results["model_fit_rms_um"] = round(float(getattr(self.det, "fit_rms_um", 0.0)), 4)
        if self.memory_truncated:
            results["analysis_skipped"] = (f"run longer than {self.eng.max_memory_samples} "
                                           "samples; analyse the file with `stagelab analyze`")
            return results
        if status != "complete":
            return results
        meta = dict(self.c.metadata)
        meta.update(
            protocol=protocol.model_dump(), protocol_name=protocol.label, offset_mm=offset_mm,
            preload_n=preload.preload_n if preload else None,
            preload_uncertainty_n=preload.uncertainty_n if preload else None,
            segments=[(g.start_index, g.end_index, g.label) for g in self.c.segments],
            detector_events=[_event_dict(e) for e in self.events],
            # the run's events as the record holds them (the analysis counts separations)
            events=[{"kind": "separation", "start_s": getattr(e, "start_s", None),
                     "end_s": getattr(e, "end_s", None),
                     "severity": getattr(e, "severity", None), "detail": _event_detail(e)}
                    for e in self.events],
            stage=self.s.stage_summary(),
            stage_config=self.stage_config,
        )
        try:
            results.update(self.eng.analyzer(protocol.kind, self.data(), meta))
        except Exception as exc:  # the analysis is another module: report its failure, go on
            log.exception("analysis failed")
            results["analysis_error"] = f"{type(exc).__name__}: {exc}"
        return results
