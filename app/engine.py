"""The run engine: a protocol in, a recorded, analysed run out. Used by the console and the CLI.

    engine = RunEngine(session, Path("runs"))
    handle = engine.start(Staircase())          # runs in a worker thread
    handle.subscribe(lambda block: ...)         # live blocks (called from the worker thread)
    result = handle.wait()                      # RunResult (a list of them for a campaign)

A run is one loop, sinks, and a supervisor that owns the safe state (app.run):
1. check: refused while an emergency stop is latched; the pre-run checks (app.protocols.checks)
   against the rig's limits and the preload estimate; the AO range; the disk (the record's
   expected size against the free space). A refusal moves nothing (status "failed", no record).
2. open the record (app.recorder.RunRecorder), the separation detector, the analysis; these and
   the live subscribers are sinks (app.run.sinks) behind one interface; on the simulated rig its
   ground truth is one more sink, for the record only.
3. stream (app.run.loop.AcquisitionLoop): the waveform is generated from the compiled protocol's
   pieces a lead ahead of playback and loaded in chunks; the DAQ plays it hardware-timed; every
   block is converted to physical units and passed once through the sinks, then dropped. Memory
   is bounded by the lead and the block size, whatever the run's length.
4. pause/resume between segments: loading stops at the next segment boundary; the DAQ plays up to
   it and holds the output; resume loads from there and starts at that sample index.
5. every way out — the end, an abort, an emergency stop, a trip, over-range, a stall, a gap, a
   device error, any exception from any part, a required sink's failure — goes through the
   supervisor's safe state (app.run.supervisor): AO ramped to 0 V within the slew and current
   limits, the amplifier disabled (or commanded to 0 V). Then the sinks finish, and the record is
   finished with the status and reason the RunResult carries (or left "incomplete" where the disk
   would not take it, and the result says so).
6. while the loop drives, the DAQ link's lease is renewed from the loop's progress only: a loop
   that freezes lets the rig's watchdog ramp the output, though the process lives.
docs/experiments.md and docs/reliability.md describe all of this for users.
"""

from __future__ import annotations

import functools
import logging
import re
import signal
import threading
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from app.protocols import Campaign, CheckReport, CompiledProtocol, resolve_drive
from app.protocols.campaign import OperatorStep
from app.protocols.checks import CriterionModel, check, check_compiled
from app.rig_session import RigSession
from app.run import simrig
from app.run.campaign import CampaignExecutor
from app.run.loop import RUN_AHEAD_BLOCKS, AcquisitionLoop
from app.run.sinks import (
    AnalysisSink,
    DetectorSink,
    LiveSink,
    RecorderSink,
    RunContext,
    SimTruthSink,
    SinkFailed,
    SinkSet,
    describe,
    event_rows,
)
from app.run.supervisor import LatchFile, Supervisor
from app.run.types import (
    CHANNELS,
    STATES,
    Block,
    LiveBlock,
    Progress,
    RigLatched,
    RunRefused,
    RunResult,
    Stop,
    event_dict,
)
from app.run.zeroing import zero_at_rest
from drivers.errors import DeviceError, DeviceTimeout, NotConnected
from drivers.interfaces import PreloadEstimate

log = logging.getLogger(__name__)

__all__ = ["CHANNELS", "RUN_AHEAD_BLOCKS", "STATES", "LiveBlock", "Progress", "RigLatched",
           "RunEngine", "RunHandle", "RunRefused", "RunResult"]


# ----------------------------------------------------------------------------------------------
# Default collaborators (the recorder, detector and analysis modules)
# ----------------------------------------------------------------------------------------------


def _default_recorder_factory(path: Path, **kw: Any) -> Any:
    from app.recorder import RunRecorder

    return RunRecorder(path, **kw)


def _default_detector_factory(sample_rate_hz: float, context: dict[str, Any],
                              stage_path: Path | None = None) -> Any:
    from app.detection import make_detector
    from app.detection.detector import DetectorConfig
    from app.detection.events import DetectorContext

    # the software's own model ([model] stage_params), not the simulated plant's file
    config = DetectorConfig(stage_path=str(stage_path)) if stage_path else None
    return make_detector(sample_rate_hz, DetectorContext(**context), config)


def _default_analysis_factory(kind: str, meta: dict[str, Any]) -> Any:
    from app.analysis.stream import StreamingAnalysis

    return StreamingAnalysis(kind, meta)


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
    sim = report.separation
    if sim is not None:
        # the simulated check's verdict; "uncertain" (the band straddles) predicts nothing
        predicted = {"separates": True, "holds": False}.get(sim.verdict)
    elif preload is not None:
        # conservative, as in the check: the estimate minus its standard uncertainty
        predicted = preload.preload_n - preload.uncertainty_n < need_n
    return {
        "verdict": sim.verdict if sim is not None else None,
        "min_preload_n": need_n,
        "preload_n": preload.preload_n if preload is not None else None,
        "preload_uncertainty_n": preload.uncertainty_n if preload is not None else None,
        "predicted_separation": predicted,
        "detected_separation": detected > 0,
        "agrees": None if predicted is None else predicted == (detected > 0),
    }


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "run"


def latch_file_for(session: RigSession) -> LatchFile | None:
    """The E-stop latch file of a rig other processes can reach (None for an embedded rig)."""
    if getattr(session, "embedded", None) is not None:
        return None
    ep = session.rig_config.endpoints
    return LatchFile(f"{ep.host}:{ep.daq_port}")


# ----------------------------------------------------------------------------------------------
# The engine
# ----------------------------------------------------------------------------------------------


class RunEngine:
    """Run protocols on a rig session; one run (or campaign) at a time.

    session: the open RigSession. out_dir: where records go (created).
    on_separation: "warn" (record and go on) or "abort" (safe stop on the first event).
    detector_factory(sample_rate_hz, context_dict) -> detector with feed()/finish();
    recorder_factory(path, **RunRecorder kwargs) -> recorder; analysis_factory(kind, meta) -> a
    streaming analysis (meta: the compiled protocol's metadata) with feed(columns) and
    result(late_meta): injectable for tests; the defaults
    are app.detection / app.recorder / app.analysis.stream.
    criterion_policy: "warn" or "refuse" when the preload estimate is below the criterion's
    minimum. on_stream_gap: "warn" or "abort" on sample-index gaps / FIFO flags.
    zero_before_run: zero the displacement sensor at rest (AO at 0 V, after settling) before
    each run (app.run.zeroing); False (`stagelab run --no-zero`) leaves the zero as it is.
    Campaign steps that turn the screw or the bolt, and sim_step(), zero it afterwards anyway.
    clock: monotonic wall clock in s (progress, amplifier polling), injectable.
    The supervisor (app.run.supervisor.Supervisor) owns the safe state and the E-stop latch.
    """

    def __init__(
        self,
        session: RigSession,
        out_dir: Path,
        *,
        on_separation: str = "warn",
        detector_factory: Callable[[float, dict[str, Any]], Any] | None = None,
        recorder_factory: Callable[..., Any] | None = None,
        analysis_factory: Callable[[str, dict[str, Any]], Any] | None = None,
        criterion_policy: str = "warn",
        on_stream_gap: str = "abort",
        criterion_model: CriterionModel | None = None,
        block_samples: int = 2000,
        stall_timeout_s: float = 2.0,
        lead_s: float = 0.25,
        safe_ramp_s: float = 0.05,
        amplifier_poll_hz: float = 10.0,
        disk_check: bool = True,
        zero_before_run: bool = True,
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
        self.detector_factory = detector_factory or functools.partial(
            _default_detector_factory, stage_path=getattr(session, "stage_params_path", None))
        self.recorder_factory = recorder_factory or _default_recorder_factory
        self.analysis_factory = analysis_factory or _default_analysis_factory
        self.criterion_model = criterion_model or session.criterion_model()
        self.block_samples = int(block_samples)
        self.stall_timeout_s = float(stall_timeout_s)
        self.lead_s = float(lead_s)
        self.safe_ramp_s = float(safe_ramp_s)
        self.amplifier_poll_hz = float(amplifier_poll_hz)
        self.disk_check = bool(disk_check)
        self.zero_before_run = bool(zero_before_run)
        #: the last sensor zero done (app.run.zeroing entry), for the record of a run without one
        self.last_sensor_zero: dict[str, Any] | None = None
        self._zero_scenario: dict[str, Any] | None = None  # the sim's scenario at that zero
        self.operator = operator
        self.clock = clock
        self.supervisor = Supervisor(session, safe_ramp_s=safe_ramp_s,
                                     latch_file=latch_file_for(session))
        self._handle: RunHandle | None = None
        self._warmed_rates: set[float] = set()
        self._lock = threading.Lock()
        self._compiled: tuple[Any, CompiledProtocol] | None = None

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
        return self._check(protocol, preload_estimate, offset_mm)

    def _check(self, protocol: Any, preload: PreloadEstimate | float | None,
               offset_mm: float | None) -> CheckReport:
        if isinstance(protocol, Campaign):
            return check(protocol, self.session.limits(), preload, self.criterion_model,
                         criterion_policy=self.criterion_policy,  # type: ignore[arg-type]
                         offset_mm=offset_mm, preload_config=self._preload_config())
        try:
            protocol = self.resolve(protocol, preload, offset_mm)
            compiled = self.compile(protocol)
        except ValueError as exc:
            report = CheckReport(protocol=protocol.label)
            report.add("compile", "error", str(exc))
            return report
        return check_compiled(compiled, protocol.drive_components(), self.session.limits(),
                              preload, self.criterion_model,
                              criterion_policy=self.criterion_policy,  # type: ignore[arg-type]
                              offset_mm=offset_mm, preload_config=self._preload_config())

    def _preload_config(self) -> Any:
        """The rig's [torque.preload] (the advice's torque), None without a rig config."""
        cfg = getattr(self.session, "rig_config", None)
        return cfg.torque.preload if cfg is not None else None

    def resolve(self, protocol: Any, preload: PreloadEstimate | float | None,
                offset_mm: float | None) -> Any:
        """The protocol as it will be driven (app.protocols.resolve_drive: a sine's amplitude
        in µm converted by the model at this preload estimate and offset); ValueError if not."""
        value = preload.preload_n if isinstance(preload, PreloadEstimate) else preload
        return resolve_drive(protocol, self.criterion_model, value, offset_mm)

    def compile(self, protocol: Any) -> CompiledProtocol:
        """Compile a protocol at its own rate, once: the checks and the run share it (a long
        run's compiled form holds one entry per cycle; compiling it twice doubled the peak)."""
        cached = self._compiled
        if cached is not None and cached[0] == protocol:
            return cached[1]
        compiled = protocol.compile(protocol.sample_rate_hz)
        self._compiled = (protocol, compiled)
        return compiled

    # -- the latch ------------------------------------------------------------------------------

    @property
    def latched(self) -> str | None:
        """Why an emergency stop holds the rig (None when armed)."""
        return self.supervisor.latched

    def rearm(self) -> None:
        """Re-arm after an emergency stop: the operator's explicit decision (console, API, CLI).

        Runs may drive again; the next run enables the amplifier. Refused while a run goes.
        """
        if self.busy:
            raise RuntimeError("a run is still stopping: wait for it before re-arming")
        self.supervisor.rearm()

    # -- the sensor's zero ------------------------------------------------------------------

    def zero_sensor(self, when: str = "asked by the operator") -> dict[str, Any]:
        """Zero the displacement sensor at rest now (app.run.zeroing.zero_at_rest).

        Refused (RuntimeError) while a run goes; DeviceError when the stage is driven or the
        sensor refuses (over range, unplugged). Returns the entry a record would carry.
        """
        if self.busy:
            raise RuntimeError("a run is going: the sensor is zeroed at rest, between runs")
        return self._zero_at_rest(when, settle=True)

    def _zero_at_rest(self, when: str, settle: bool | None = None) -> dict[str, Any]:
        """Zero at rest and remember it. settle None: on the simulated rig, let the stage settle
        first only if its scenario (preload, offset) changed since the last zero (a run ends at
        rest; the rig starts at rest)."""
        scenario = simrig.scenario_before(self.session)
        key = None if scenario is None else {k: scenario.get(k) for k in ("preload_n",
                                                                           "offset_mm")}
        if settle is None:
            settle = key is not None and self._zero_scenario is not None and \
                key != self._zero_scenario
        entry = zero_at_rest(self.session, self.block_samples, self.stall_timeout_s, when=when,
                             settle=settle)
        self.last_sensor_zero, self._zero_scenario = entry, key
        return entry

    def sim_step(self, kind: str, value: float) -> dict[str, Any]:
        """Turn the simulated rig's screw (kind "preload_n") or bolt ("offset_mm") through sim
        control, let the stage settle and zero the sensor at rest, as an operator does after
        re-tightening. Refused while a run goes (RuntimeError) and off the simulated rig."""
        ctl = self.session.sim_control
        if ctl is None:
            raise DeviceError("sim_control", kind, "not on the simulated rig",
                              code="not_available")
        if self.busy:
            raise RuntimeError("a run is going: change the scenario between runs")
        if kind == "preload_n":
            ctl.set_preload_n(value)
        elif kind == "offset_mm":
            ctl.set_offset_mm(value)
        else:
            raise ValueError(f"sim step {kind!r} is not one of ('preload_n', 'offset_mm')")
        return self.zero_sensor(when=f"after set {kind} = {value:g}")

    def _enable_amplifier(self) -> None:
        """Enable the amplifier for a run: never while an emergency stop is latched."""
        reason = self.supervisor.latched
        if reason is not None:
            raise Stop("aborted", f"{reason} is latched: re-arm before driving")
        self.session.amplifier.enable()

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

        Raises RigLatched while an emergency stop is latched, RunRefused if the checks refuse
        it (single protocols; a campaign checks each run before it starts) and RuntimeError if a
        run is already going.
        """
        with self._lock:
            if self.busy:
                raise RuntimeError("a run is already in progress")
            reason = self.supervisor.latched
            if reason is not None:
                raise RigLatched(f"{reason} is latched: nothing drives until an operator "
                                 "re-arms (console: Ctrl+R; API: engine.rearm(); "
                                 "CLI: stagelab run --rearm)")
            if not isinstance(protocol, Campaign):
                report = self.check(protocol)
                if not report.ok:
                    raise RunRefused(report, f"{protocol.label}: refused: {report.summary()}")
            handle = RunHandle(self, protocol, operator_step, dict(metadata or {}))
            for callback in subscribers:
                handle.subscribe(callback)
            self._handle = handle
        handle._thread.start()
        return handle

    def run(self, protocol: Any, **kw: Any) -> RunResult | list[RunResult]:
        """Run to the end and return the result (a list for a campaign)."""
        return self.start(protocol, **kw).wait()

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """From any thread, at any moment: latch, abort, disable the amp, ramp the AO to 0 V.

        The latch holds until rearm(). The amplifier is disabled first (its own link,
        immediate); the DAQ's safe stop runs here too (the DAQ clients serialise requests), and
        the worker, seeing the abort, finishes the record as aborted with the reason.
        Raises the first DeviceError after trying both.
        """
        self.supervisor.latch(reason)
        handle = self._handle
        if handle is not None and not handle.done:
            handle.abort(reason)
        errors: list[DeviceError] = []
        note = self.supervisor.amplifier_off()
        if note.startswith("amplifier not"):
            errors.append(DeviceError(self.session.amplifier.name, "disable", note))
        try:
            self.session.daq.safe_stop(ramp_s=self.supervisor.ramp_s(
                self.session.limits().pzt_max_v))
        except DeviceError as exc:
            errors.append(exc)
        if errors:
            raise errors[0]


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
        """Call callback(LiveBlock) for every block, from the worker thread (keep it cheap).

        A callback that raises is cut off for the rest of the run and reported (results
        "faults", a fault event in the record); the run goes on.
        """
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
        # SIGINT/SIGTERM are for the main thread (stagelab run's handler aborts the run): blocked
        # here, the kernel never delivers one to this thread, so no system call of the record's
        # writer is cut short with EINTR (HDF5 does not retry it) while the run stops.
        if hasattr(signal, "pthread_sigmask"):
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            if isinstance(self.protocol, Campaign):
                self._result = CampaignExecutor(self, self.operator_step).run(self.protocol)
                final = self._result[-1].status if self._result else "complete"
                statuses = {r.status for r in self._result}
                final = "complete" if statuses <= {"complete"} else final
            else:
                self._result = self._run_one(self.protocol, None, 0, 1)
                final = self._result.status
            self._set(state=final, fraction=1.0 if final == "complete" else self._progress.fraction,
                      remaining_s=0.0)
        except BaseException as exc:  # the worker must always end with a result
            # Only what fails before a record exists gets here (_run_one finishes every record
            # it opened); the safe state is still applied, in case anything moved.
            log.exception("run failed")
            safety = self.engine.supervisor.safe_state(None)
            name = getattr(self.protocol, "label", "protocol")
            reason = f"{type(exc).__name__}: {exc}" + (f"; {safety}" if safety else "")
            result = RunResult(None, name, "failed", reason,
                               kind=getattr(self.protocol, "kind", ""))
            self._result = [result] if isinstance(self.protocol, Campaign) else result
            self._set(state="failed", remaining_s=0.0)
        finally:
            self._done.set()

    # -- one run --------------------------------------------------------------------------------

    def _refuse(self, name: str, reason: str, report: CheckReport | None, kind: str) -> RunResult:
        return RunResult(None, name, "failed", f"refused: {reason}", check=report, kind=kind)

    def _run_one(self, protocol: Any, offset_mm: float | None, run_index: int, run_count: int,
                 extra: dict[str, Any] | None = None) -> RunResult:
        eng = self.engine
        session = eng.session
        sup = eng.supervisor
        name = protocol.label
        kind = protocol.kind
        self._set(state="checking", segment="checks", run_index=run_index, run_count=run_count,
                  fraction=0.0)
        latched = sup.latched
        if latched is not None:
            return self._refuse(name, f"{latched} is latched: re-arm before driving", None, kind)
        if offset_mm is None:
            offset_mm = session.offset_mm()
        # Read the torque tool at every run: the screw may have been turned since the last one
        # (the record, the checks and the detector's prior all use this estimate).
        try:
            preload = session.read_preload()
        except DeviceError as exc:
            preload = session.last_preload  # None: the checks warn "preload unknown"
            log.warning("no fresh preload estimate (torque tool): %s; using %s", exc, preload)
        try:
            protocol = eng.resolve(protocol, preload, offset_mm)  # a sine in µm: its volts
        except ValueError as exc:
            return self._refuse(name, str(exc), None, kind)
        report = eng._check(protocol, preload, offset_mm)
        if not report.ok:
            return self._refuse(name, report.summary(), report, kind)
        if self._aborting() is not None:
            return RunResult(None, name, "aborted", self._aborting() or "", check=report, kind=kind)
        compiled = eng.compile(protocol)
        gain = session.gain_v_per_v()
        ao_channel = session.ao_channel
        ao_rng = session.daq.ao_range(ao_channel)
        # PZT V → AO V: the amplifier multiplies its input by its gain.
        v_lo, v_hi = compiled.voltage_range_v()
        lo, hi = v_lo / gain, v_hi / gain
        if lo < ao_rng.low_v - 1e-9 or hi > ao_rng.high_v + 1e-9:
            return self._refuse(name, f"AO voltage [{lo:g}, {hi:g}] V is not in range "
                                f"[{ao_rng.low_v:g}, {ao_rng.high_v:g}] V of {ao_channel}",
                                report, kind)
        if eng.disk_check:
            from app.recorder import check_free_space

            space = check_free_space(eng.out_dir, compiled.n_samples, CHANNELS, session.sim)
            if not space.ok:
                return self._refuse(name, space.message, report, kind)
        if eng.zero_before_run:
            # at rest, before anything drives: the stage's rest may have moved since the last
            # zero (screw or bolt turned); a zero that fails would leave the run at a rail
            try:
                sensor_zero = eng._zero_at_rest("before the run")
            except DeviceError as exc:
                return self._refuse(name, f"sensor zero at rest: {exc} (zero the sensor, or "
                                    "run without the zero: stagelab run --no-zero)", report, kind)
        else:
            sensor_zero = {"zeroed": False, "when": "before the run",
                           "reason": "not asked (zero_before_run = False, --no-zero)",
                           "last_zero": eng.last_sensor_zero}

        path = self._record_path(name)
        meta = session.record_metadata(protocol, compiled, offset_mm, preload)
        meta.update(self.metadata)
        meta.update(extra or {})
        meta["operator"] = eng.operator
        meta["check"] = report.as_dict()
        meta["sensor_zero"] = sensor_zero
        if "drive_conversion" in compiled.metadata:  # a sine given in µm: how it became volts
            meta["drive_conversion"] = compiled.metadata["drive_conversion"]
        try:
            recorder = eng.recorder_factory(
                path, protocol_name=name, channels=dict(CHANNELS),
                sample_rate_hz=compiled.sample_rate_hz, metadata=meta, sim=session.sim,
                flush_interval_s=0.5)
        except OSError as exc:
            return self._refuse(name, f"the record {path} could not be created: {exc}",
                                report, kind)
        try:
            return self._drive(protocol, compiled, recorder, path, report, offset_mm, preload,
                               gain, ao_rng.low_v, ao_rng.high_v, meta)
        finally:
            _close_quietly(recorder)

    def _make_sinks(self, protocol: Any, compiled: CompiledProtocol, recorder: Any,
                    offset_mm: float | None, preload: PreloadEstimate | None, gain: float,
                    stage_config: dict[str, Any]) -> tuple[list[Any], str]:
        eng = self.engine
        session = eng.session
        sinks: list[Any] = [RecorderSink(recorder, sim=session.sim)]
        sensor_cfg = session.rig_config.sensor
        det_context = _detector_context(protocol, offset_mm, preload, gain,
                                        (float(sensor_cfg.range_low_um),
                                         float(sensor_cfg.range_high_um)))
        detector_error = ""
        try:
            detector = eng.detector_factory(compiled.sample_rate_hz, dict(det_context))
        except Exception as exc:  # another module: reported, and the run decides (see below)
            log.exception("separation detector could not be made")
            detector, detector_error = None, f"{type(exc).__name__}: {exc}"
        if detector is not None:
            self._warm_detector(compiled.sample_rate_hz, dict(det_context))
            sinks.append(DetectorSink(detector, eng.on_separation))
        if session.sim and session.truth is not None:
            sinks.append(SimTruthSink(session.truth, recorder))

        def make_meta(ctx: RunContext) -> dict[str, Any]:
            meta = dict(compiled.metadata)
            meta.update(
                protocol=protocol.model_dump(), protocol_name=protocol.label, offset_mm=offset_mm,
                preload_n=preload.preload_n if preload else None,
                preload_uncertainty_n=preload.uncertainty_n if preload else None,
                segments=[(g.start_index, g.end_index, g.label) for g in compiled.segments],
                detector_events=[event_dict(e) for e in ctx.events],
                # the run's events as the record holds them (the analysis counts separations)
                events=event_rows(ctx.events),
                stage=session.stage_summary(),
                stage_config=stage_config,
            )
            return meta

        sinks.append(AnalysisSink(protocol.kind, make_meta,
                                  lambda kind: eng.analysis_factory(kind, dict(compiled.metadata))))
        with self._lock:
            subscribers = list(self._subscribers)
        sinks.extend(LiveSink(cb, i) for i, cb in enumerate(subscribers))
        return sinks, detector_error

    def _drive(self, protocol: Any, compiled: CompiledProtocol, recorder: Any, path: Path,
               report: CheckReport, offset_mm: float | None, preload: PreloadEstimate | None,
               gain: float, ao_low_v: float, ao_high_v: float, meta: dict[str, Any]) -> RunResult:
        """Stream the run, bring the rig to the safe state whatever happens, finish the record."""
        eng = self.engine
        session = eng.session
        sup = eng.supervisor
        name = protocol.label
        ctx = RunContext(compiled.sample_rate_hz, compiled.n_samples)
        status, reason = "aborted", "interrupted before the run started"
        loop: AcquisitionLoop | None = None
        link_lost = False
        try:
            sinks, detector_error = self._make_sinks(protocol, compiled, recorder, offset_mm,
                                                     preload, gain, meta.get("stage_config") or {})
            if detector_error and eng.on_separation == "abort":
                # the run relies on detection to stop on separation: do not run blind
                return self._refuse(name, "on_separation = abort but the separation detector "
                                    f"failed: {detector_error}", report, protocol.kind)
            if detector_error:
                ctx.results["detector_error"] = detector_error
            reset_truth = getattr(session.truth, "reset", None)
            if callable(reset_truth):
                reset_truth()  # a new waveform restarts the sample indices
            scenario = simrig.scenario_before(session)
            sinkset = SinkSet(sinks, ctx)
            rec_sink = sinks[0]
            loop = AcquisitionLoop(self, compiled, sinkset, ctx, ao_low_v=ao_low_v,
                                   ao_high_v=ao_high_v, progress=sup.progress,
                                   poll_record=rec_sink.poll)
            sinkset.start()  # before the lease follows the loop: a sink may load its modules
            sup.watch()
            try:
                loop.run(enable_amplifier=eng._enable_amplifier)
                status, reason = "complete", ""
            except Stop as stop:
                status, reason = "aborted", loop.root_cause(stop.reason)
            except SinkFailed as exc:
                status, reason = "aborted", self._sink_reason(exc, ctx)
            except DeviceError as exc:
                # A device failed mid-run (a lost link, a timeout, a refused request). A lost
                # DAQ link cannot take a safe-stop request: the rig's own watchdog ramps its
                # output to 0 V when the heartbeat stops, so only the amplifier is tried.
                link_lost = (isinstance(exc, NotConnected | DeviceTimeout)
                             and exc.device == session.daq.name)
                status, reason = "aborted", f"{exc.device}: {exc.request}: {exc.message}"
            except BaseException as exc:  # any other part: still the safe state, then the record
                log.exception("run stopped by an error")
                status, reason = "aborted", f"internal error: {describe(exc)}"
            finally:
                # The safe state first, whatever happened above.
                self._set(state="aborting" if status != "complete" else "running")
                last_v = loop.last_command_v if loop.started else 0.0
                safety = sup.safe_state(last_v, link_lost=link_lost)
                ctx.faults.extend(sup.retried)  # steps that needed their second attempt
                sup.unwatch()
                if safety:
                    reason = reason + (f"; {safety}" if reason else safety)
                if status != "complete" and loop.started and not link_lost:
                    self._record_stop_tail(loop, rec_sink, sup.ramp_s(last_v))
                if rec_sink.event_error is not None and rec_sink.failed is not rec_sink.event_error:
                    # an event the record refused where no later block raised it (the tail, or
                    # the last block of a run): a fault of the run, and a record without it is
                    # not a complete one
                    lost = f"recorder: event not recorded: {describe(rec_sink.event_error)}"
                    ctx.faults.append(lost)
                    if status == "complete":
                        status, reason = "aborted", lost
            truth = simrig.truth_after(session, scenario, link_lost)
            ctx.status, ctx.reason, ctx.truth = status, reason, truth
            sinkset.finish(skip=("recorder",))
            results: dict[str, Any] = {"status": status, "samples": int(loop.acquired),
                                       "gap_samples": loop.gap_samples,
                                       "max_progress_gap_s": round(sup.max_progress_gap_s, 4)}
            results.update(ctx.results)
            results.setdefault("detected_separations", 0)
            if ctx.faults:
                results["faults"] = list(ctx.faults)
            results["criterion"] = _criterion_vs_detection(
                report, preload, int(results.get("detected_separations", 0)))
        except BaseException as exc:  # building the sinks or finishing them: never unrecorded
            log.exception("run failed outside the loop")
            if loop is None or not loop.started:
                safety = sup.safe_state(None)
                reason = f"internal error: {describe(exc)}" + (f"; {safety}" if safety else "")
            status = "aborted" if status != "complete" else status
            results = {"status": status, "error": describe(exc)}
            truth = None
        record_status, note = self._finish_record(recorder, status, reason, results, truth)
        if note:
            reason = reason + (f"; {note}" if reason else note)
        return RunResult(path, name, status, reason, results, list(ctx.events), check=report,
                         kind=protocol.kind, record_status=record_status)

    def _sink_reason(self, exc: SinkFailed, ctx: RunContext) -> str:
        """The reason for a run stopped by a required sink; a full disk in one line."""
        from app.recorder import RecordWriteError

        err = exc.exc
        if exc.sink == "recorder" and isinstance(err, RecordWriteError):
            kept_s = err.kept_samples / ctx.rate_hz
            return (f"--out {self.engine.out_dir}: {err.reason}; run stopped at "
                    f"t = {ctx.acquired / ctx.rate_hz:.3f} s, record kept up to "
                    f"t = {kept_s:.3f} s")
        return str(exc)

    def _record_stop_tail(self, loop: AcquisitionLoop, rec_sink: RecorderSink,
                          ramp_s: float) -> None:
        """After a stop: the ramp's tail the DAQ still sends, and one row read after it."""
        if rec_sink.failed is not None and rec_sink.failed is not rec_sink.event_error:
            return  # the record's writes failed (an event it refused leaves them working)
        # A sink after the recorder (the detector's abort on a separation) can stop the run
        # once the recorder has taken the block the loop has not yet counted: the tail and the
        # final row continue from what the record holds, or the recorder refuses them as an
        # overlap.
        recorded = getattr(rec_sink.rec, "next_sample_index", None)
        if isinstance(recorded, int) and recorded > loop.acquired:
            loop.acquired = recorded
            loop.ctx.acquired = recorded
        loop.drain_tail(ramp_s, rec_sink.append)
        self._record_final_state(loop, rec_sink, ramp_s)

    def _record_final_state(self, loop: AcquisitionLoop, rec_sink: RecorderSink,
                            ramp_s: float) -> None:
        """Record one row of the state after the safe stop, read single-point.

        The ramp itself is played by the DAQ after the stream ends (the twin does not stream
        it), so the record would end at the last streamed sample. This row (the next sample
        index; an "other" event says it was read after the ramp) holds what the DAQ reads back
        once the ramp is over: the AO value (× gain), the amplifier monitor and the sensor — so
        the record shows the output at 0 V.
        """
        s = self.engine.session
        try:
            ao_v = s.daq.status().ao_v.get(s.ao_channel, float("nan"))
            disp_um = float(s.sensor.volts_to_um(s.daq.read_ai_v(s.sensor_channel)))
            amp_v = (s.daq.read_ai_v(s.monitor_channel) / s.monitor_ratio()
                     if s.monitor_channel is not None else float("nan"))
        except DeviceError as exc:
            log.warning("final state after the safe stop not read: %s", exc)
            return
        # next index, so the recorder sees no gap; the event below says when it was read
        index = loop.acquired
        one = np.ones(1)
        row = Block(index, loop.rate, one * index / loop.rate, one * ao_v * s.gain_v_per_v(),
                    one * amp_v, one * disp_um, one * amp_v, one * np.nan, np.zeros(1, bool))
        try:
            rec_sink.append(row)
        except Exception as exc:  # only a record of the state
            log.warning("final state after the safe stop not recorded: %s", exc)
            return
        loop.acquired = index + 1
        t = index / loop.rate
        rec_sink.add_event("other", t, t, 0.0,
                           f"safe stop: output ramped to 0 V over {ramp_s:.3f} s; the last row is "
                           "the state read back after the ramp")

    def _finish_record(self, recorder: Any, status: str, reason: str, results: dict[str, Any],
                       truth: dict[str, Any] | None) -> tuple[str, str]:
        """Finish the record with the run's status; return (the record's status, a note)."""
        from app.recorder import RecorderError

        rec_status = "complete" if status == "complete" else "aborted"
        try:
            done = recorder.finish(rec_status, abort_reason=reason, analysis=results,
                                   sim_truth=truth)
        except RecorderError as exc:
            log.error("record not finished: %s", exc)
            written = bool(getattr(exc, "status_written", False))
            if written:  # the status is in the file; only the final attributes are missing
                return rec_status, f"record finished without its final attributes: {exc}"
            return "incomplete", f"record left incomplete: {describe(exc)}"
        except BaseException as exc:  # the result says so; the run is over anyway
            log.exception("record not finished")
            return "incomplete", f"record left incomplete: {describe(exc)}"
        file_status = getattr(done, "status", rec_status)
        if file_status != rec_status:
            # the write error itself is already in the reason (the recorder sink's failure)
            return str(file_status), f"record left {file_status}"
        return rec_status, ""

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
            # a drive that starts off 0 V and moves, so every compiled path a run takes is
            # loaded here (the model bank primes its members when the first sample is not at
            # 0 V: a run's first sample is its lead-in's first step, never exactly 0 V)
            pzt_v = np.linspace(0.5, 5.0, n)
            det.feed(0, pzt_v, 0.1 * pzt_v, pzt_v)
            det.feed(n, pzt_v[::-1].copy(), 0.1 * pzt_v[::-1], pzt_v[::-1].copy())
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


def _close_quietly(recorder: Any) -> None:
    """Close a record that was not finished (it stays "incomplete"); never raises."""
    try:
        if not getattr(recorder, "finished", True):
            recorder.close()
    except BaseException as exc:  # the result already says the record is incomplete
        log.error("record not closed: %s", exc)
