"""The detector's data types: what it is told before a run, and what it reports.

`DetectorContext` is validated at the boundary (pydantic, ranges on every field, errors name the
value and the allowed range). `SeparationEvent` is a plain dataclass handed to the engine, the
recorder and the console.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

ProtocolKind = Literal["square", "triangle", "sine", "sweep", "staircase", "unknown"]

#: Validation ranges, in one place so the docs and the error messages agree.
OFFSET_RANGE_MM = (0.0, 7.0)
PRELOAD_RANGE_N = (0.0, 200.0)
DRIVE_RANGE_HZ = (0.0, 20_000.0)
AMPLITUDE_RANGE_V = (0.0, 180.0)
GAIN_RANGE_V_PER_V = (0.1, 1000.0)


def _check(name: str, value: float, rng: tuple[float, float], unit: str) -> float:
    low, high = rng
    if not (low <= value <= high):  # also rejects NaN
        raise ValueError(f"{name}: Value of {value:g} {unit} is not in range [{low:g}, {high:g}] {unit}")
    return value


class DetectorContext(BaseModel):
    """What the detector may know about a run before it starts (never the rig's ground truth).

    Every field is optional: the detector works from the signals alone, and uses these only to
    scale its hysteresis basis and as the criterion's prior.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    offset_mm: float | None = Field(default=None, description="NSM bolt offset Δy, mm, [0, 7]")
    preload_estimate_n: float | None = Field(
        default=None, description="preload estimate from the torque tool, N, [0, 200]"
    )
    preload_uncertainty_n: float | None = Field(
        default=None, description="standard uncertainty of the preload estimate (k=1), N, [0, 200]"
    )
    protocol_kind: ProtocolKind = Field(default="unknown", description="the experiment protocol's kind")
    drive_hz: float | None = Field(default=None, description="drive (fundamental) frequency, Hz, [0, 20000]")
    amplitude_v: float | None = Field(
        default=None,
        description="half the peak-to-peak PZT voltage of the drive (at the amplifier output), V, "
        "[0, 180]",
    )
    bias_v: float | None = Field(default=None, description="mean PZT voltage of the drive, V, [-30, 150]")
    amplifier_gain_v_per_v: float | None = Field(
        default=None, description="amplifier gain: PZT volts per AO volt, [0.1, 1000]"
    )

    sensor_range_um: tuple[float, float] | None = Field(
        default=None, description="the sensor's range ends (its rails), µm: samples at a rail carry no "
        "information and are neither learned nor scored",
    )

    @field_validator("sensor_range_um")
    @classmethod
    def _range(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None and not (v[0] < v[1]):
            raise ValueError(f"sensor_range_um: low end {v[0]:g} µm must be below high end {v[1]:g} µm")
        return v

    @field_validator("offset_mm")
    @classmethod
    def _offset(cls, v: float | None) -> float | None:
        return None if v is None else _check("offset_mm", v, OFFSET_RANGE_MM, "mm")

    @field_validator("preload_estimate_n", "preload_uncertainty_n")
    @classmethod
    def _preload(cls, v: float | None) -> float | None:
        return None if v is None else _check("preload_n", v, PRELOAD_RANGE_N, "N")

    @field_validator("drive_hz")
    @classmethod
    def _drive(cls, v: float | None) -> float | None:
        return None if v is None else _check("drive_hz", v, DRIVE_RANGE_HZ, "Hz")

    @field_validator("amplitude_v")
    @classmethod
    def _amplitude(cls, v: float | None) -> float | None:
        return None if v is None else _check("amplitude_v", v, AMPLITUDE_RANGE_V, "V")

    @field_validator("bias_v")
    @classmethod
    def _bias(cls, v: float | None) -> float | None:
        return None if v is None else _check("bias_v", v, (-30.0, 150.0), "V")

    @field_validator("amplifier_gain_v_per_v")
    @classmethod
    def _gain(cls, v: float | None) -> float | None:
        return None if v is None else _check("amplifier_gain_v_per_v", v, GAIN_RANGE_V_PER_V, "V/V")


def context_error_text(err: ValidationError) -> str:
    """One line per bad field, for the CLI and the console (no traceback)."""
    return "; ".join(str(e.get("msg", "")).removeprefix("Value error, ") for e in err.errors())


@dataclass
class SeparationEvent:
    """One detected loss of contact between the PZT and the stage.

    start_s / end_s: times from the first sample of the run (sample index / sample rate), s.
    end_s is None while the event is still going (reported at onset); the completed version of
    the same event carries the same `event_id` and a float end_s. A consumer keeps the latest
    version per event_id (the recorder should store completed events only).
    severity: the largest gap between the measured displacement and the contact model's
    prediction during the event, µm (a physical size, not a probability).
    evidence: which evidence fired and by how much (residual score, ringing, impact, ...).
    detected_at_sample: index of the first sample AFTER the block whose data made the detector
    confident, i.e. the earliest moment a live consumer could know of the event.
    """

    start_s: float
    end_s: float | None
    severity: float
    evidence: dict[str, float | str] = field(default_factory=dict)
    detected_at_sample: int = 0
    event_id: int = 0
    start_sample: int = 0
    end_sample: int | None = None

    @property
    def complete(self) -> bool:
        return self.end_s is not None

    @property
    def duration_s(self) -> float | None:
        return None if self.end_s is None else self.end_s - self.start_s

    def detail(self) -> str:
        """A one-line human description for the record and the console."""
        parts = [f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.evidence.items()]
        end = "ongoing" if self.end_s is None else f"{self.end_s:.6f} s"
        return f"separation {self.start_s:.6f} s → {end}, gap {self.severity:.3g} µm; " + ", ".join(parts)


def check_block(first_sample_index: int, next_index: int | None, command_v: np.ndarray,
                displacement_um: np.ndarray, amplifier_v: np.ndarray,
                amplifier_gain_v_per_v: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The stream contract every detector keeps: returns (displacement µm, PZT voltage V).

    Blocks must be contiguous (a gap raises ValueError — the engine reports lost samples
    itself) and of one length; the displacement must be finite. The PZT voltage is the
    amplifier monitor, or the command (AO V) × the amplifier's gain when the monitor is missing
    or not finite.
    """
    y = np.asarray(displacement_um, dtype=np.float64)
    n = y.shape[0]
    if np.asarray(command_v).shape[0] != n or np.asarray(amplifier_v).shape[0] != n:
        raise ValueError("command_v, displacement_um and amplifier_v must have the same length")
    if next_index is not None and first_sample_index != next_index:
        raise ValueError(
            f"first_sample_index {first_sample_index} does not follow the previous block "
            f"(expected {next_index}): the detector needs a contiguous stream")
    if n and not np.isfinite(y).all():
        raise ValueError("displacement_um contains NaN or inf")
    amp = np.asarray(amplifier_v, dtype=np.float64)
    if amp.size and np.isfinite(amp).all():
        return y, amp
    return y, np.asarray(command_v, dtype=np.float64) * (amplifier_gain_v_per_v or 1.0)


class EventBook:
    """The reports of one detector's events: an onset, then its completion with the same id.

    Steps are the detector's own (samples_per_step raw samples each, from the run's first
    sample); end steps are exclusive. `events` holds the completed events, in order.
    """

    def __init__(self, sample_rate_hz: float, samples_per_step: int):
        self.sample_rate_hz = float(sample_rate_hz)
        self.samples_per_step = int(samples_per_step)
        self.events: list[SeparationEvent] = []
        self.open_event: SeparationEvent | None = None
        self._last_id = 0

    def time_of_step(self, k: float) -> float:
        return k * self.samples_per_step / self.sample_rate_hz

    def onset(self, start_k: float, severity: float, evidence: dict[str, float | str],
              block_end_index: int) -> SeparationEvent:
        """A new event, still going (end_s None), known from the end of this block on."""
        self._last_id += 1
        ev = SeparationEvent(
            start_s=self.time_of_step(start_k), end_s=None, severity=float(severity),
            evidence=evidence, detected_at_sample=block_end_index, event_id=self._last_id,
            start_sample=int(start_k * self.samples_per_step))
        self.open_event = ev
        return ev

    def complete(self, start_k: float, end_k: float, severity: float,
                 evidence: dict[str, float | str], block_end_index: int) -> SeparationEvent:
        """The open event's completed version (a new id if none was open)."""
        opened = self.open_event
        if opened is None:
            self._last_id += 1
        ev = SeparationEvent(
            start_s=self.time_of_step(start_k), end_s=self.time_of_step(end_k),
            severity=float(severity), evidence=evidence,
            detected_at_sample=opened.detected_at_sample if opened else block_end_index,
            event_id=opened.event_id if opened else self._last_id,
            start_sample=int(start_k * self.samples_per_step),
            end_sample=int(end_k * self.samples_per_step))
        self.open_event = None
        self.events.append(ev)
        return ev

    def close_open(self, end_k: float, severity: float) -> list[SeparationEvent]:
        """At the end of the stream: complete the open event, if any ("closed_by" says so)."""
        ev = self.open_event
        if ev is None:
            return []
        done = SeparationEvent(
            start_s=ev.start_s, end_s=self.time_of_step(end_k), severity=float(max(severity, 0.0)),
            evidence={**ev.evidence, "closed_by": "end of stream"},
            detected_at_sample=ev.detected_at_sample, event_id=ev.event_id,
            start_sample=ev.start_sample, end_sample=int(end_k * self.samples_per_step))
        self.open_event = None
        self.events.append(done)
        return [done]

