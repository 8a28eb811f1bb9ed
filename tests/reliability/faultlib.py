"""Fault scenarios against the real stack: a simulated rig in its own process (fixed loopback
ports, so a restarted rig is found at the same address), the app's RigSession and RunEngine.

Used by tests/reliability/test_faults.py (generous bounds) and benchmarks/load.py (the figures).
Times are wall-clock, monotonic, measured from the moment the fault-injection request was
answered by the rig to the moment the engine's safe stop returned (the DAQ had ramped its output
to 0 V) and to the moment the run's record was closed.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from app.engine import RunEngine
from app.protocols import Square
from app.recorder import read_run
from app.rig_session import RigSession, connect_devices
from drivers import wire
from drivers.config import RigConfig
from drivers.daq_twin import TwinLink
from drivers.errors import DeviceError
from drivers.sim_control import SimControl
from sim_device.server import EmbeddedRig, start_embedded

FAULTS = ("sensor_unplugged", "amplifier_trip", "stream_stall", "rig_killed")
#: The reason each fault must leave in the record (a substring of abort_reason).
REASON_WORDS = {
    "sensor_unplugged": "sensor over range",
    "amplifier_trip": "amplifier tripped",
    "stream_stall": "stream",
    "rig_killed": "",  # the link's error, whichever layer notices first
}


def free_ports(n: int) -> list[int]:
    """n distinct free loopback TCP ports (held open together while choosing)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def rig_config(pace: str = "realtime", plant: str = "linear", **sim: Any) -> RigConfig:
    """The shipped defaults on fixed free loopback ports (a restarted rig binds the same)."""
    names = ["daq_port", "daq_stream_port", "sensor_port", "sim_control_port", "truth_port",
             "amplifier_port", "torque_port"]
    ports = dict(zip(names, free_ports(len(names)), strict=True))
    return RigConfig.model_validate({
        "endpoints": {"host": "127.0.0.1", **ports},
        "sim": {"pace": pace, "plant": plant, **sim},
    })


def start_rig(cfg: RigConfig) -> EmbeddedRig:
    return start_embedded(cfg, pace=cfg.sim.pace, ports="config")  # type: ignore[arg-type]


def daq_status(cfg: RigConfig) -> dict[str, Any]:
    """The DAQ's status as a watcher sees it (no control lease taken)."""
    link = TwinLink("watcher", f"tcp://{cfg.endpoints.host}:{cfg.endpoints.daq_port}",
                    timeout_s=3.0)
    link.open(want_control=False)
    try:
        return link.request(wire.DaqStatus(id=0))
    finally:
        link.close(release=False)


def inject(cfg: RigConfig, kind: str) -> float:
    """Inject a fault through sim control (its own client); return when the rig answered."""
    with SimControl(cfg.endpoints) as ctl:
        ctl.inject_fault(kind)  # type: ignore[arg-type]
        return time.monotonic()


@dataclass
class FaultFigure:
    fault: str
    detected_s: float  # injection → the engine's safe stop returned (output ramped to 0 V)
    record_closed_s: float  # injection → the run's record closed with its status
    status: str
    abort_reason: str
    record_status: str
    output_v_after: float | None  # largest |AO| after the stop (None: the rig was dead)
    reconnected: bool  # a new run completed on the same session after the fault cleared

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _long_square() -> Square:
    # 40 cycles at 20 Hz = 2 s played at 10 kS/s: the fault lands mid-run
    return Square(name="fault-run", sample_rate_hz=10_000.0, low_v=0.0, high_v=60.0,
                  frequency_hz=20.0, cycles=40, edge_s=0.002)


def _short_square() -> Square:
    return Square(name="after-fault", sample_rate_hz=10_000.0, low_v=0.0, high_v=40.0,
                  frequency_hz=50.0, cycles=3, edge_s=0.001)


def run_fault(fault: str, out_dir: Path, *, stall_timeout_s: float = 0.5,
              inject_at_sample: int = 4000) -> FaultFigure:
    """Start a run, inject the fault mid-run, measure, clear it, reconnect and run again."""
    cfg = rig_config()
    rig = start_rig(cfg)
    session: RigSession | None = None
    try:
        session = connect_devices(cfg, sim_control=True)
        engine = RunEngine(session, out_dir, stall_timeout_s=stall_timeout_s,
                           amplifier_poll_hz=20.0, on_stream_gap="warn")
        stopped: list[float] = []
        real_safe_stop = session.daq.safe_stop

        def timed_safe_stop(ramp_s: float = 0.05) -> None:
            try:
                real_safe_stop(ramp_s)
            finally:
                stopped.append(time.monotonic())

        session.daq.safe_stop = timed_safe_stop  # type: ignore[method-assign]
        midway = threading.Event()
        handle = engine.start(_long_square())
        # the fault must hit a live run: inject once the stream has passed inject_at_sample
        handle.subscribe(lambda b: midway.set() if b.first_sample_index >= inject_at_sample
                         else None)
        if not midway.wait(20.0):
            raise AssertionError(f"the run did not reach sample {inject_at_sample} within 20 s")
        if fault == "rig_killed":
            rig.kill()
            t0 = time.monotonic()
        else:
            t0 = inject(cfg, fault)
        result = handle.wait(timeout_s=30.0)
        t_closed = time.monotonic()
        assert not isinstance(result, list)
        detected_s = (stopped[0] if stopped else t_closed) - t0
        record = read_run(result.file) if result.file is not None else None
        out_v: float | None = None
        if fault == "rig_killed":
            rig = start_rig(cfg)  # the same ports: the app finds it where it was
        else:
            st = daq_status(cfg)
            out_v = max(abs(float(v)) for v in st["ao_v"].values())
            inject(cfg, "clear")
            if fault == "amplifier_trip":
                session.amplifier.reset_trip()
        session.reconnect()
        again = RunEngine(session, out_dir, stall_timeout_s=2.0).run(_short_square())
        assert not isinstance(again, list)
        return FaultFigure(fault, detected_s, t_closed - t0, result.status, result.abort_reason,
                           record.status if record else "", out_v, again.status == "complete")
    finally:
        if session is not None:
            try:
                session.close()
            except DeviceError:
                pass  # the rig may be gone: the session's links are closed regardless
        rig.stop()
