"""What the run engine reports and the small types its parts pass each other."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from app.protocols import CheckReport

#: Run states as Progress.state reports them.
STATES = ("idle", "checking", "running", "paused", "aborting", "complete", "aborted", "failed")
#: Channels (name -> unit) of every record.
CHANNELS = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}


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
class Block:
    """One acquired block in physical units, as every sink sees it.

    detector_amplifier_v: the amplifier monitor, or the commanded PZT voltage where the rig has
    no monitor channel. over_range: per sample, the sensor at or past a rail. events: the new
    separation events of this block (the detector sink fills it; later sinks read it).
    """

    first_sample_index: int
    rate_hz: float
    time_s: np.ndarray
    command_v: np.ndarray
    amplifier_v: np.ndarray
    displacement_um: np.ndarray
    detector_amplifier_v: np.ndarray
    sensor_v: np.ndarray
    over_range: np.ndarray
    events: list[Any] = field(default_factory=list)

    @property
    def n(self) -> int:
        return int(self.time_s.shape[0])

    def columns(self) -> dict[str, np.ndarray]:
        """The recorded channels of this block (CHANNELS)."""
        return {"command_v": self.command_v, "amplifier_v": self.amplifier_v,
                "displacement_um": self.displacement_um}


@dataclass
class RunResult:
    """The outcome of one run: its record file (None if refused before anything moved).

    status: complete | aborted | failed (refused before anything moved, no record).
    record_status: what the record's own status says (complete, aborted, or incomplete where
    the disk would not take it); "" without a record.
    """

    file: Any
    protocol: str
    status: str
    abort_reason: str = ""
    results: dict[str, Any] = field(default_factory=dict)
    events: list[Any] = field(default_factory=list)
    check: CheckReport | None = None
    kind: str = ""
    record_status: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": str(self.file) if self.file is not None else None,
            "protocol": self.protocol,
            "kind": self.kind,
            "status": self.status,
            "record_status": self.record_status,
            "abort_reason": self.abort_reason,
            "results": self.results,
            "events": [event_dict(e) for e in self.events],
            "warnings": [i.message for i in self.check.warnings] if self.check else [],
        }


class RunRefused(RuntimeError):
    """The pre-run checks (or the AO range, or the disk) refused the protocol; nothing moved."""

    def __init__(self, report: CheckReport | None, message: str):
        self.report = report
        super().__init__(message)


class RigLatched(RuntimeError):
    """An emergency stop is latched: nothing drives until an operator re-arms."""


class Stop(Exception):
    """End the acquisition loop with a status and reason (a decision, not a failure)."""

    def __init__(self, status: Literal["aborted", "failed"], reason: str):
        self.status = status
        self.reason = reason
        super().__init__(reason)


def event_dict(ev: Any) -> dict[str, Any]:
    if isinstance(ev, dict):
        return ev
    return {
        "start_s": getattr(ev, "start_s", None),
        "end_s": getattr(ev, "end_s", None),
        "severity": getattr(ev, "severity", None),
        "evidence": dict(getattr(ev, "evidence", {}) or {}),
    }


def event_detail(ev: Any) -> str:
    detail = getattr(ev, "detail", None)
    if callable(detail):
        return str(detail())
    return str(getattr(ev, "evidence", ""))[:250]
