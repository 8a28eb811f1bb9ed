"""Seeded exception injection across every call site of a run, on the simulated rig.

One simulated rig in its own process (fast pace), one RigSession, one RunEngine per injection.
An injection makes the n-th call of one method at one site raise (device calls through the
session's clients; the recorder's append/flush/add_event/finish; the detector's feed/finish;
a live subscriber; the analysis' feed/result; the sim truth). A watcher on its own link (no
control lease) polls the DAQ twin's AO while the run goes, so the time from the fault to the
AO at 0 V is measured at the twin, not inferred from the engine.

Used by tests/reliability/test_chaos.py (the assertions) and benchmarks/safe_state.py (the
figures).
"""

from __future__ import annotations

import errno
import random
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from faultlib import rig_config, start_rig

from app.engine import RunEngine
from app.protocols import Square, Staircase, Sweep, Triangle
from app.recorder import RecorderError, read_run
from app.rig_session import RigSession, connect_devices
from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinLink
from drivers.errors import DeviceError, DeviceFault

#: The four protocols, short (0.1–0.3 s of drive at 20 kS/s), never at 0 V while they drive
#: (their low levels are 20 V at the PZT), so the first 0 V the watcher sees after a fault is
#: the safe state, not the waveform passing through 0 V.
PROTOCOLS: dict[str, Callable[[], Any]] = {
    "staircase": lambda: Staircase(name="chaos-staircase", v_start_v=20.0, v_max_v=60.0,
                                   step_v=20.0, dwell_s=0.02, step_ramp_s=0.002,
                                   sample_rate_hz=20_000.0),
    "square": lambda: Square(name="chaos-square", low_v=20.0, high_v=60.0, frequency_hz=20.0,
                             cycles=3, edge_s=0.002, sample_rate_hz=20_000.0),
    "triangle": lambda: Triangle(name="chaos-triangle", low_v=20.0, high_v=60.0,
                                 frequency_hz=20.0, cycles=3, sample_rate_hz=20_000.0),
    "sweep": lambda: Sweep(name="chaos-sweep", bias_v=20.0, amplitude_v=5.0, f_start_hz=50.0,
                           f_stop_hz=500.0, sweep_s=0.15, settle_s=0.01,
                           sample_rate_hz=20_000.0),
}

#: (site, method, calls to try). A site is where the engine calls another part.
SITES: list[tuple[str, str, tuple[int, ...]]] = [
    ("daq", "configure", (1,)),
    ("daq", "load_waveform", (1, 2, 3)),
    ("daq", "start", (1,)),
    ("daq", "read_block", (1, 4, 9, 15)),
    ("daq", "status", (1,)),
    ("daq", "safe_stop", (1,)),
    ("amplifier", "state", (1, 2, 3)),
    ("amplifier", "enable", (1,)),
    ("amplifier", "disable", (1,)),
    ("sensor", "volts_to_um", (1, 5, 12)),
    ("sensor", "over_range", (2, 7, 13)),
    ("recorder", "append", (1, 6, 14)),
    ("recorder", "flush", (1, 2)),
    ("recorder", "add_event", (1,)),
    ("recorder", "finish", (1,)),
    ("detector", "feed", (1, 5, 12)),
    ("detector", "finish", (1,)),
    ("live", "block", (1, 6, 14)),
    ("analysis", "feed", (1, 6, 14)),
    ("analysis", "result", (1,)),
    ("truth", "contact", (2, 8, 16)),
]
#: Seeded extra injections beyond one per protocol × site × call: a first call again, with
#: another exception type.
EXTRA = 70
#: Sinks whose failure the run survives (cut off and reported); the rest stop the run.
SURVIVABLE = {"live", "analysis", "truth", "detector"}
#: What an injection raises (cycled with a seed): another module's bugs, a full disk, a
#: device's refusal, an interrupt.
EXCEPTIONS: list[Callable[[str], BaseException]] = [
    lambda m: RuntimeError(m),
    lambda m: ValueError(m),
    lambda m: OSError(errno.ENOSPC, m),
    lambda m: DeviceFault("chaos", "call", m),
    lambda m: KeyboardInterrupt(m),
]


@dataclass
class Injection:
    protocol: str
    site: str
    method: str
    nth: int
    exc: int  # index into EXCEPTIONS

    @property
    def label(self) -> str:
        name = EXCEPTIONS[self.exc]("").__class__.__name__
        return f"{self.protocol}:{self.site}.{self.method}#{self.nth}:{name}"


def injections(seed: int = 0) -> list[Injection]:
    """Every protocol × site × call, each with a seeded exception type."""
    rnd = random.Random(seed)
    out = []
    for proto in PROTOCOLS:
        for site, method, calls in SITES:
            for nth in calls:
                out.append(Injection(proto, site, method, nth, rnd.randrange(len(EXCEPTIONS))))
    firsts = [i for i in out if i.nth == 1 and (i.site, i.method) != ("daq", "status")]
    for _ in range(EXTRA):
        base = rnd.choice(firsts)
        out.append(Injection(base.protocol, base.site, base.method, base.nth,
                             (base.exc + 1 + rnd.randrange(len(EXCEPTIONS) - 1)) % len(EXCEPTIONS)))
    return out


@dataclass
class Outcome:
    injection: Injection
    fired: bool
    t_fault: float | None  # monotonic time the injected exception was raised
    ao_zero_after_s: float | None  # fault → AO at 0 V at the twin (None: never seen nonzero)
    ao_max_after_v: float  # largest |AO| the watcher saw after the fault (before 0 V)
    ao_end_v: float  # |AO| at the twin once the run was over
    amplifier_enabled_end: bool
    status: str
    record_status: str
    reader_status: str
    abort_reason: str
    faults: list[str] = field(default_factory=list)
    threads_left: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["injection"] = self.injection.label
        return d


class _Trigger:
    """Raise the planned exception at the n-th call of one method (once)."""

    def __init__(self, inj: Injection) -> None:
        self.inj = inj
        self.calls = 0
        self.t_fault: float | None = None

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*a: Any, **kw: Any) -> Any:
            self.calls += 1
            if self.calls == self.inj.nth and self.t_fault is None:
                self.t_fault = time.monotonic()
                raise EXCEPTIONS[self.inj.exc](f"injected fault at {self.inj.label}")
            return fn(*a, **kw)
        return call

    def patch(self, obj: Any, method: str) -> Callable[[], None]:
        """Patch obj.method on the instance; return the undo."""
        had = method in vars(obj)
        original = getattr(obj, method)
        setattr(obj, method, self.wrap(original))

        def undo() -> None:
            if had:
                setattr(obj, method, original)
            else:
                delattr(obj, method)
        return undo


class AoWatcher:
    """Poll the DAQ twin's AO (own link, no lease) and keep (t, max |AO|) samples."""

    def __init__(self, cfg: RigConfig, period_s: float = 0.002) -> None:
        self.link = TwinLink("watcher", f"tcp://{cfg.endpoints.host}:{cfg.endpoints.daq_port}",
                             timeout_s=2.0)
        self.link.open(want_control=False)
        self.period_s = period_s
        self.samples: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def ao_v(self) -> float:
        st = self.link.request(wire.DaqStatus(id=0))
        return max((abs(float(v)) for v in st["ao_v"].values()), default=0.0)

    def start(self) -> None:
        self.samples = []
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="chaos-watcher", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.samples.append((time.monotonic(), self.ao_v()))
            except DeviceError:
                continue

    def look_after(self, t0: float, timeout_s: float = 1.0) -> None:
        """Wait until the watcher has taken a sample whose request started at or after t0 (a
        look at the twin after that moment), or timeout_s has passed."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.samples and self.samples[-1][0] >= t0:
                return
            time.sleep(self.period_s / 4)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.link.close(release=False)

    def zero_after(self, t0: float, tol_v: float = 1e-3) -> tuple[float | None, float]:
        """(time from t0 to the first AO sample at 0 V, largest |AO| before it)."""
        peak = 0.0
        for t, v in self.samples:
            if t < t0:
                continue
            if v <= tol_v:
                return t - t0, peak
            peak = max(peak, v)
        return (None if peak == 0.0 else float("inf")), peak


class ChaosRig:
    """A simulated rig, a session on it and a watcher; run injections one after the other."""

    def __init__(self, out_dir: Path, pace: str = "fast") -> None:
        self.out_dir = out_dir
        self.cfg = rig_config(pace=pace, plant="linear")
        self.rig = start_rig(self.cfg)
        self.session: RigSession = connect_devices(self.cfg, sim_control=True)
        self.watcher = AoWatcher(self.cfg)
        #: detector warm-ups done (per rate), shared by the engines made here: one per run
        self.warmed: set[float] = set()

    def close(self) -> None:
        self.watcher.close()
        try:
            self.session.close()
        finally:
            self.rig.stop()

    def run(self, inj: Injection) -> Outcome:
        trig = _Trigger(inj)
        undo: list[Callable[[], None]] = []
        s = self.session
        engine_kw: dict[str, Any] = {"stall_timeout_s": 1.0, "block_samples": 200}
        targets = {"daq": s.daq, "amplifier": s.amplifier, "sensor": s.sensor, "truth": s.truth}
        if inj.site in targets:
            undo.append(trig.patch(targets[inj.site], inj.method))
        elif inj.site == "recorder":
            from app.recorder import RunRecorder

            def recorder_factory(path: Path, **kw: Any) -> Any:
                rec = RunRecorder(path, **kw)
                trig.patch(rec, inj.method)
                return rec
            engine_kw["recorder_factory"] = recorder_factory
        elif inj.site == "detector":
            from app.engine import _default_detector_factory

            made: list[int] = []

            def detector_factory(rate: float, ctx: dict[str, Any]) -> Any:
                det = _default_detector_factory(rate, ctx)
                made.append(1)
                if len(made) == 1:  # the run's own (the second is the warm-up's throwaway)
                    trig.patch(det, inj.method)
                return det
            engine_kw["detector_factory"] = detector_factory
        elif inj.site == "analysis":
            from app.engine import _default_analysis_factory

            def analysis_factory(kind: str, meta: dict[str, Any]) -> Any:
                a = _default_analysis_factory(kind, meta)
                trig.patch(a, inj.method)
                return a
            engine_kw["analysis_factory"] = analysis_factory
        subscribers = []
        if inj.site == "live":
            subscribers.append(trig.wrap(lambda b: None))
        engine = RunEngine(s, self.out_dir, **engine_kw)
        engine._warmed_rates = self.warmed  # the compiled detector is warm after the first
        before = {t.ident for t in threading.enumerate()}
        self.watcher.start()
        try:
            handle = engine.start(PROTOCOLS[inj.protocol](), subscribers=subscribers)
            result = handle.wait(timeout_s=60.0)
        finally:
            for u in undo:
                u()
            self.watcher.look_after(time.monotonic())  # one more watcher look after the end
            self.watcher.stop()
        assert not isinstance(result, list)
        zero_s, peak = (self.watcher.zero_after(trig.t_fault) if trig.t_fault is not None
                        else (None, 0.0))
        try:
            reader_status = read_run(result.file).status if result.file else ""
        except (RecorderError, OSError) as exc:
            reader_status = f"unreadable: {exc}"
        left = [t.name for t in threading.enumerate()
                if t.ident not in before and t.is_alive() and t.name.startswith("stagelab-run")]
        return Outcome(inj, trig.t_fault is not None, trig.t_fault, zero_s, peak,
                       self.watcher.ao_v(), bool(s.amplifier.state().enabled), result.status,
                       result.record_status, reader_status, result.abort_reason,
                       list(result.results.get("faults", [])), left)


def run_all(out_dir: Path, seed: int = 0, only: Iterator[Injection] | None = None
            ) -> list[Outcome]:
    rig = ChaosRig(out_dir)
    try:
        return [rig.run(inj) for inj in (only or iter(injections(seed)))]
    finally:
        rig.close()


__all__ = ["EXCEPTIONS", "PROTOCOLS", "SITES", "SURVIVABLE", "ChaosRig", "Injection", "Outcome",
           "injections", "run_all"]
