"""The digital torque screwdriver over a serial port: `TorqueToolConfig` and `SerialTorqueTool`.

No screwdriver with a documented protocol was found (rig-hardware.md), so the request strings, the
reply pattern and the unit come from config, with two presets (byte by byte in
docs/serial-dialects.md):

    mark10   request `?` CR        reply `4.285 Nm` CR LF       (value, space, unit)
             peak    `?C` CR       same reply form              (ours: clockwise peak)
    imada    request `D` CR        reply `+0.600NcmT` CR        (value, unit, mode T|P)
             peak    `P` CR        same reply form, mode P      (ours)

A reply equal to the configured `error_reply` (`E`) is a device error. Every reading is
converted to N·m; the reported unit and the raw line are kept in the TorqueReading.

Units understood (case and the separators `·`, `.`, `-`, space ignored): N·m, mN·m, N·cm, cN·m,
kgf·cm, ozf·in, lbf·in.
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from drivers.amplifier import check_baudrate, check_terminator
from drivers.errors import DeviceError, ProtocolError, check_range
from drivers.interfaces import TorqueReading
from drivers.preload import PreloadConfig
from drivers.serial_link import PortFactory, SerialDevice, SerialLink, printable

# Conversion to N·m. 1 kgf = 9.80665 N (exact, standard gravity); 1 lbf = 4.4482216152605 N;
# 1 ozf = lbf/16 = 0.27801385095378 N; 1 in = 0.0254 m (exact).
_KGF_N = 9.80665
_LBF_N = 4.4482216152605
_OZF_N = _LBF_N / 16.0
_IN_M = 0.0254
UNIT_TO_NM: dict[str, float] = {
    "nm": 1.0,
    "mnm": 1.0e-3,
    "ncm": 1.0e-2,
    "cnm": 1.0e-2,
    "kgfcm": _KGF_N * 1.0e-2,
    "ozfin": _OZF_N * _IN_M,
    "lbfin": _LBF_N * _IN_M,
}


def unit_key(unit: str) -> str:
    """Normalise a unit token: 'N·m', 'N.m', 'Nm' -> 'nm'; 'kgF-cm' -> 'kgfcm'."""
    return re.sub(r"[\s·.\-*]", "", unit).lower()


def to_nm(value: float, unit: str) -> float:
    """Convert a torque in `unit` to N·m (KeyError for an unknown unit)."""
    return value * UNIT_TO_NM[unit_key(unit)]


def from_nm(torque_nm: float, unit: str) -> float:
    """Convert a torque in N·m to `unit`."""
    return torque_nm / UNIT_TO_NM[unit_key(unit)]


PRESETS: dict[str, dict[str, Any]] = {
    "mark10": {
        "request": "?",
        "peak_request": "?C",
        "reply_regex": r"^\s*(?P<value>[-+]?\d+(?:\.\d*)?)\s*(?P<unit>[A-Za-z·.]+)\s*$",
        "unit": "Ncm",
        "decimals": 3,
        "reply_terminator": "\r\n",
        "error_reply": "E",
        "peak_modes": "",
    },
    "imada": {
        "request": "D",
        "peak_request": "P",
        "reply_regex": r"^(?P<value>[-+]\d+(?:\.\d*)?)"
                       r"(?P<unit>mNm|cNm|Ncm|Nm|kgfcm|ozfin|lbfin)(?P<mode>[TP])$",
        "unit": "Ncm",
        "decimals": 3,
        "reply_terminator": "\r",
        "error_reply": "E",
        "peak_modes": "P",
    },
}


class TorqueTwinSettings(BaseModel):
    """How the torque tool's twin behaves (ignored by the real driver)."""

    model_config = ConfigDict(extra="forbid")

    true_nut_factor: float | None = Field(
        default=None, ge=0.05, le=0.6,
        description="the screw's true K; unset: drawn once (seeded) from the preload section's "
                    "nominal K and scatter, as a real screw's K is unknown within it",
    )
    reading_rel_scatter: float = Field(
        default=0.03, ge=0.0, le=0.5, description="scatter of repeated readings, fraction (k = 1)"
    )


class TorqueToolConfig(BaseModel):
    """The torque section of configs/rig.toml: dialect (preset or custom), link, preload maths."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(default="torque", min_length=1, description="device name used in errors")
    preset: Literal["mark10", "imada", "custom"] = Field(
        default="mark10", description="dialect preset; unset fields take the preset's values")
    request: str | None = Field(default=None, min_length=1, max_length=16,
                                description="current-reading request (without terminator)")
    peak_request: str | None = Field(default=None, min_length=1, max_length=16,
                                     description="peak-reading request")
    reply_regex: str | None = Field(
        default=None, description="reply pattern with groups value, optionally unit and mode"
    )
    unit: str | None = Field(default=None, description="display unit; used when a reply has no unit")
    decimals: int | None = Field(default=None, ge=0, le=6, description="twin: decimals it reports")
    reply_terminator: str | None = Field(default=None, description="reply line terminator")
    request_terminator: str = Field(default="\r", description="request line terminator")
    error_reply: str | None = Field(default=None, description="the line the tool sends for an error")
    peak_modes: str | None = Field(default=None, description="mode characters that mark a peak reading")
    url: str = Field(default="/dev/ttyUSB1", min_length=1, description="pyserial URL or port name")
    baudrate: int = Field(default=9600, description="bits per second, 8N1")
    timeout_s: float = Field(default=0.5, gt=0.0, le=10.0, description="per-attempt reply timeout, s")
    retries: int = Field(default=2, ge=0, le=10, description="extra attempts after timeout/garbage")
    preload: PreloadConfig = Field(default_factory=lambda: PreloadConfig(),
                                   description="how the preload is estimated from torque")
    sim: TorqueTwinSettings = Field(default_factory=lambda: TorqueTwinSettings(),
                                    description="the twin's screw and scatter")

    @model_validator(mode="before")
    @classmethod
    def _fill_from_preset(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        preset = data.get("preset", "mark10")
        if preset == "custom":
            missing = [k for k in ("request", "reply_regex", "unit", "reply_terminator")
                       if data.get(k) is None]
            if missing:
                raise ValueError(f"preset 'custom' needs {', '.join(missing)}")
            return {"peak_request": data["request"], "decimals": 3, "error_reply": "E",
                    "peak_modes": "", **data}
        if preset in PRESETS:
            return {**PRESETS[preset], **{k: v for k, v in data.items() if v is not None}}
        return data  # Literal validation names the bad preset

    @field_validator("baudrate")
    @classmethod
    def _baud(cls, v: int) -> int:
        return check_baudrate(v)

    @field_validator("reply_terminator", "request_terminator")
    @classmethod
    def _term(cls, v: str | None) -> str | None:
        return v if v is None else check_terminator(v)

    @field_validator("unit")
    @classmethod
    def _unit(cls, v: str | None) -> str | None:
        if v is not None and unit_key(v) not in UNIT_TO_NM:
            raise PydanticCustomError(
                "unit", "not a torque unit; allowed: N·m, mN·m, N·cm, cN·m, kgf·cm, ozf·in, lbf·in")
        return v

    @field_validator("reply_regex")
    @classmethod
    def _regex(cls, v: str | None) -> str | None:
        if v is None:
            return v
        try:
            pattern = re.compile(v)
        except re.error as e:
            raise ValueError(f"reply_regex {v!r} does not compile: {e}") from e
        if "value" not in pattern.groupindex:
            raise ValueError(f"reply_regex {v!r} has no (?P<value>...) group")
        return v

    # resolved (never None after validation)
    @property
    def request_str(self) -> str:
        assert self.request is not None
        return self.request

    @property
    def peak_request_str(self) -> str:
        return self.peak_request or self.request_str

    @property
    def unit_str(self) -> str:
        assert self.unit is not None
        return self.unit

    @property
    def pattern(self) -> re.Pattern[str]:
        assert self.reply_regex is not None
        return re.compile(self.reply_regex)


class SerialTorqueTool(SerialDevice):
    """`TorqueTool` (drivers/interfaces.py) over a configurable ASCII request/reply dialect."""

    def __init__(self, config: TorqueToolConfig, port_factory: PortFactory | None = None) -> None:
        self.config = config
        self.name = config.name
        assert config.reply_terminator is not None
        self._link = SerialLink(
            config.name, config.url, baudrate=config.baudrate,
            write_terminator=config.request_terminator.encode("ascii"),
            read_terminator=config.reply_terminator.encode("ascii"),
            timeout_s=config.timeout_s, retries=config.retries, port_factory=port_factory,
        )
        self._pattern = config.pattern

    def _check(self) -> None:
        """Take one reading: the tool answers in the expected form (connect: SerialDevice)."""
        self.read_torque()

    def read_torque(self) -> TorqueReading:
        """One current reading, converted to N·m."""
        req = self.config.request_str
        return self._link.exchange(req, lambda line: self.parse(req, line, peak=False))

    def read_peak(self) -> TorqueReading:
        """The tool's peak reading (the torque the screw was tightened to), in N·m."""
        req = self.config.peak_request_str
        return self._link.exchange(req, lambda line: self.parse(req, line, peak=True))

    def stream(self, n: int) -> list[TorqueReading]:
        """`n` successive current readings (1–1000)."""
        check_range(self.name, "stream", "n", n, 1, 1000)
        return [self.read_torque() for _ in range(int(n))]

    def parse(self, request: str, line: bytes, *, peak: bool) -> TorqueReading:
        """Parse one reply line; ProtocolError for anything that is not a valid reading."""
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError as e:
            raise ProtocolError(self.name, request, f"non-ASCII reply {printable(line)}") from e
        if self.config.error_reply is not None and text.strip() == self.config.error_reply:
            raise DeviceError(self.name, request, f"tool replied error {text.strip()!r}",
                              code="device_error")
        m = self._pattern.match(text)
        if m is None:
            raise ProtocolError(self.name, request,
                                f"reply {printable(line)} does not match {self._pattern.pattern!r}")
        groups = m.groupdict()
        try:
            value = float(groups["value"])
        except ValueError as e:
            raise ProtocolError(self.name, request, f"not a number in {printable(line)}") from e
        unit = groups.get("unit") or self.config.unit_str
        key = unit_key(unit)
        if key not in UNIT_TO_NM or not math.isfinite(value):
            raise ProtocolError(self.name, request, f"unknown unit {unit!r} in {printable(line)}")
        mode = groups.get("mode")
        if mode is not None and self.config.peak_modes:
            is_peak = mode in self.config.peak_modes
            if peak and not is_peak:
                raise ProtocolError(self.name, request,
                                    f"asked for the peak, the tool sent mode {mode!r}")
        else:
            is_peak = peak
        return TorqueReading(torque_nm=value * UNIT_TO_NM[key], unit=unit, raw=text, peak=is_peak)
