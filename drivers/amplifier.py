"""The piezo voltage amplifier over a serial port: `AmplifierConfig` and `SerialAmplifier`.

The dialect is the Thorlabs MDT693B/694B command set (115200 baud, 8N1, CR terminator) plus a
documented extension of ours for what Thorlabs' set lacks (enable, trip, gain, current limit).
Byte by byte in docs/serial-dialects.md. In short, every request is one ASCII line ending in CR
and every reply is one line ending in CR:

    `*`            OK, nothing to report            (a set command succeeded)
    `*[  24.8]`    OK with a value                  (a query)
    `!TRIPPED`     error, with a code               (refused; never retried)

Thorlabs' commands used here: `id?`, `vlimit?`, `xvoltage?`, `xvoltage=0`, `xmin?`, `xmax?`.
Ours (same framing): `enable?`, `enable=0|1`, `trip?`, `tripreason?`, `reset`, `gain?`,
`ilimit?`. With `extensions = false` in the config (a genuine Thorlabs unit) only Thorlabs'
commands are sent. Such a unit has no output switch on its link, so `disable()` (the amplifier
layer of an emergency stop) commands its set voltage to 0 V (`xvoltage=0`) and reads the output
back (`xvoltage?`): it returns only when the output reads 0 V, and raises DeviceFault code
`not_zeroed` otherwise (the unit adds its external input, the DAQ's AO, to the set voltage).
Never a silent success: `state()` says what the driver can know (`enabled_known`,
`tripped_known` false; `can_disable` false) and `last_disable` what the last disable() did.

The same class talks to the real amplifier (`url = "/dev/ttyUSB0"`) and to its twin served over a
ZeroMQ STREAM socket (`url = "socket://127.0.0.1:PORT"`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_core import PydanticCustomError

from drivers.errors import DeviceError, DeviceFault, LimitError, ProtocolError, check_range
from drivers.interfaces import AmplifierState
from drivers.serial_link import PortFactory, SerialDevice, SerialLink, printable

#: After `xvoltage=0` a Thorlabs unit's output must read back within this of 0 V (it reports
#: 0.1 V steps): otherwise disable() raises DeviceFault "not_zeroed".
ZERO_READBACK_V = 0.5

#: Standard baud rates accepted for both serial devices.
BAUD_RATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400)
#: Terminators a config may name (TOML strings: "\r", "\n", "\r\n").
TERMINATORS = ("\r", "\n", "\r\n")


def check_baudrate(v: int) -> int:
    """Refuse a non-standard baud rate (pydantic error without the 'Value error' prefix)."""
    if v not in BAUD_RATES:
        raise PydanticCustomError("baudrate", "not a standard baud rate; allowed: {allowed}",
                                  {"allowed": ", ".join(str(b) for b in BAUD_RATES)})
    return v


def check_terminator(v: str) -> str:
    """Refuse a line terminator other than CR, LF or CR LF."""
    if v not in TERMINATORS:
        raise PydanticCustomError("terminator", "not a line terminator; allowed: {allowed}",
                                  {"allowed": '"\\r", "\\n", "\\r\\n"'})
    return v


class AmplifierConfig(BaseModel):
    """The amplifier section of configs/rig.toml: electrical facts, limits and the serial link.

    Defaults describe a PiezoDrive PDu150-class amplifier (rig-hardware.md): gain 20 V/V,
    output −30…+150 V, 300 mA peak current, driving a ~1 µF stack.
    """

    model_config = ConfigDict(extra="forbid")

    name: str = Field(default="amplifier", min_length=1, description="device name used in errors")
    # --- electrical facts (used by the HAL's checks and by the twin) ---
    gain_v_per_v: float = Field(default=20.0, gt=0.0, le=100.0, description="output V per input V")
    output_low_v: float = Field(default=-30.0, ge=-200.0, le=0.0, description="lowest output, V")
    output_high_v: float = Field(default=150.0, gt=0.0, le=1000.0, description="highest output, V")
    current_limit_a: float = Field(default=0.3, gt=0.0, le=10.0, description="peak output current, A")
    bandwidth_hz: float = Field(
        default=20_000.0, gt=0.0, le=1.0e6, description="small-signal −3 dB bandwidth, Hz"
    )
    pzt_capacitance_f: float = Field(
        default=1.0e-6, ge=1.0e-9, le=1.0e-3, description="capacitance of the driven stack, F"
    )
    monitor_ratio: float = Field(
        default=1.0 / 30.0, gt=0.0, le=1.0,
        description="monitor output V per amplifier output V (150 V -> 5 V for the myRIO MXP AI)",
    )
    vlimit_v: Literal[75, 100, 150] = Field(
        default=150, description="position of the hardware limit switch (Thorlabs: 75, 100 or 150 V)"
    )
    enabled_at_power_on: bool = Field(
        default=True, description="twin only: whether the output stage is on when the box powers up"
    )
    # --- serial link ---
    url: str = Field(default="/dev/ttyUSB0", min_length=1, description="pyserial URL or port name")
    baudrate: int = Field(default=115200, description="bits per second, 8N1")
    terminator: str = Field(default="\r", description="request and reply line terminator")
    timeout_s: float = Field(default=0.5, gt=0.0, le=10.0, description="per-attempt reply timeout, s")
    retries: int = Field(default=2, ge=0, le=10, description="extra attempts after timeout/garbage")
    extensions: bool = Field(
        default=True, description="the device knows stagelab's extension commands (the twin does)"
    )

    @field_validator("baudrate")
    @classmethod
    def _baud(cls, v: int) -> int:
        return check_baudrate(v)

    @field_validator("terminator")
    @classmethod
    def _term(cls, v: str) -> str:
        return check_terminator(v)

    @property
    def terminator_bytes(self) -> bytes:
        return self.terminator.encode("ascii")

    def max_slew_v_per_s(self, load_capacitance_f: float | None = None) -> float:
        """Slew limit into a capacitive load, V/s: dV/dt = I_max / C (i = C·dV/dt)."""
        c_f = self.pzt_capacitance_f if load_capacitance_f is None else load_capacitance_f
        return self.current_limit_a / c_f

    def max_full_swing_hz(self, peak_to_peak_v: float) -> float:
        """Highest full-amplitude sine, Hz: f_max = I_max / (π · V_pp · C).

        From i = C·dV/dt with V = (V_pp/2)·sin(2πft): peak current π·f·V_pp·C = I_max.
        """
        return self.current_limit_a / (math.pi * peak_to_peak_v * self.pzt_capacitance_f)


@dataclass
class SerialAmplifierState(AmplifierState):
    """AmplifierState plus what the driver can and cannot know (defaults: a device with
    stagelab's extensions, which reports everything and switches its output off).

    enabled_known / tripped_known: the device reported `enabled` / `tripped` (a Thorlabs unit
    does not: the driver then reports enabled = True, a live output being the safe assumption,
    and tripped = False). can_disable: disable() switches the output stage off; when False it
    only commands the output to 0 V (the output stays live and follows its external input).
    """

    enabled_known: bool = True
    tripped_known: bool = True
    can_disable: bool = True


# ----------------------------------------------------------------------------------------------
# Reply parsing (the dialect's framing)
# ----------------------------------------------------------------------------------------------

def parse_ok_reply(device: str, request: str, line: bytes) -> None:
    """`*` -> None; the device's error for `!CODE`; ProtocolError for anything else."""
    if line == b"*":
        return None
    if line.startswith(b"!"):
        raise error_reply(device, request, line)
    raise ProtocolError(device, request, f"expected '*', got {printable(line)}")


def error_reply(device: str, request: str, line: bytes) -> DeviceError:
    """Map an `!CODE` reply to a typed error (TRIPPED -> DeviceFault, ARG_OUT_OF_RANGE -> Limit)."""
    code = line[1:].decode("ascii", errors="replace").strip() or "ERROR"
    if code == "TRIPPED":
        return DeviceFault(device, request, "amplifier is tripped; reset it first", code="tripped")
    if code == "ARG_OUT_OF_RANGE":
        return LimitError(device, request, "argument out of range (the device refused it)")
    return DeviceError(device, request, f"device replied error {code}", code=code.lower())


def _value_text(device: str, request: str, line: bytes) -> str:
    """Return the text inside a `*[ ... ]` reply, raising the device's error for `!...`."""
    if line.startswith(b"!"):
        raise error_reply(device, request, line)
    if not (line.startswith(b"*[") and line.endswith(b"]")):
        raise ProtocolError(device, request, f"expected '*[value]', got {printable(line)}")
    try:
        return line[2:-1].decode("ascii").strip()
    except UnicodeDecodeError as e:
        raise ProtocolError(device, request, f"non-ASCII reply {printable(line)}") from e


def parse_float_reply(device: str, request: str, line: bytes) -> float:
    """`*[  24.8]` -> 24.8 (ProtocolError for anything else, the device's error for `!...`)."""
    text = _value_text(device, request, line)
    try:
        value = float(text)
    except ValueError as e:
        raise ProtocolError(device, request, f"not a number in {printable(line)}") from e
    if not math.isfinite(value):
        raise ProtocolError(device, request, f"non-finite value in {printable(line)}")
    return value


def parse_flag_reply(device: str, request: str, line: bytes) -> bool:
    """`*[1]` -> True, `*[0]` -> False."""
    text = _value_text(device, request, line)
    if text not in ("0", "1"):
        raise ProtocolError(device, request, f"expected 0 or 1 in {printable(line)}")
    return text == "1"


def parse_text_reply(device: str, request: str, line: bytes) -> str:
    """`*[some text]` -> 'some text'."""
    return _value_text(device, request, line)


# ----------------------------------------------------------------------------------------------
# The driver
# ----------------------------------------------------------------------------------------------


class SerialAmplifier(SerialDevice):
    """`Amplifier` (drivers/interfaces.py) over the MDT69xB-style serial dialect.

    No I/O in __init__: call connect() (or use as a context manager). connect() checks that the
    device agrees with the config (hardware voltage limit, and with extensions the gain and the
    current limit): the HAL's limits and the device's are two independent layers, and a mismatch
    is refused (DeviceFault code "config_mismatch") rather than run with the wrong numbers.
    """

    def __init__(self, config: AmplifierConfig, port_factory: PortFactory | None = None) -> None:
        self.config = config
        self.name = config.name
        term = config.terminator_bytes
        self._link = SerialLink(
            config.name, config.url, baudrate=config.baudrate, write_terminator=term,
            read_terminator=term, timeout_s=config.timeout_s, retries=config.retries,
            port_factory=port_factory,
        )
        self.identity = ""
        #: what the last disable() did ("" before any): "output stage off (enable=0)" or
        #: "set voltage 0 V (xvoltage=0), output reads 0.0 V", or why it did not
        self.last_disable = ""

    @property
    def can_disable(self) -> bool:
        """Whether disable() switches the output stage off (False: it can only command 0 V)."""
        return self.config.extensions

    # -- lifecycle (connect/close/context manager: SerialDevice)
    def _check(self) -> None:
        """Read the identity and check the device against the config."""
        self.identity = self._text("id?")
        vlimit_v = self._float("vlimit?")
        if abs(vlimit_v - self.config.vlimit_v) > 0.5:
            raise DeviceFault(
                self.name, "vlimit?",
                f"hardware limit switch at {vlimit_v:g} V, config says "
                f"{self.config.vlimit_v} V", code="config_mismatch",
            )
        if self.config.extensions:
            gain = self._float("gain?")
            if not math.isclose(gain, self.config.gain_v_per_v, rel_tol=0.01):
                raise DeviceFault(
                    self.name, "gain?",
                    f"device gain {gain:g} V/V, config says {self.config.gain_v_per_v:g} V/V",
                    code="config_mismatch",
                )
            ilimit_a = self._float("ilimit?")
            if not math.isclose(ilimit_a, self.config.current_limit_a, rel_tol=0.01):
                raise DeviceFault(
                    self.name, "ilimit?",
                    f"device current limit {ilimit_a:g} A, config says "
                    f"{self.config.current_limit_a:g} A", code="config_mismatch",
                )

    # -- Amplifier protocol
    def state(self) -> SerialAmplifierState:
        """Query settings and live state (one exchange per field)."""
        output_v = self._float("xvoltage?")
        low_v = self._float("xmin?")
        high_v = self._float("xmax?")
        if not self.config.extensions:
            return SerialAmplifierState(
                gain_v_per_v=self.config.gain_v_per_v, output_low_v=low_v, output_high_v=high_v,
                current_limit_a=self.config.current_limit_a, enabled=True, tripped=False,
                output_v=output_v, enabled_known=False, tripped_known=False, can_disable=False,
                detail="Thorlabs command set only: gain and current limit from config, "
                       "enable/trip not reported by the device (enabled assumed, the output "
                       "cannot be switched off over the link: disable() sets 0 V)",
            )
        tripped = self._flag("trip?")
        return SerialAmplifierState(
            gain_v_per_v=self._float("gain?"), output_low_v=low_v, output_high_v=high_v,
            current_limit_a=self._float("ilimit?"), enabled=self._flag("enable?"),
            tripped=tripped, output_v=output_v,
            detail=f"tripped: {self._text('tripreason?')}" if tripped else self.identity,
        )

    def enable(self) -> None:
        """Switch the output stage on (DeviceFault 'tripped' while tripped; DeviceError
        'unsupported' with the Thorlabs command set, whose output is on while powered)."""
        self._require_extensions("enable")
        self._ok("enable=1")

    def disable(self) -> None:
        """Switch the output stage off (the output falls to 0 V); never a silent no-op.

        With the Thorlabs command set only (extensions = false) there is no output switch on
        the link: the set voltage is commanded to 0 V (`xvoltage=0`) and the output read back
        (`xvoltage?`). It returns only when the output reads within ZERO_READBACK_V of 0 V;
        otherwise DeviceFault code "not_zeroed" (a Thorlabs unit adds its external input, the
        DAQ's AO, to the set voltage: ramp the AO to 0 V). `last_disable` says what was done;
        the state's can_disable is False for such a unit.
        """
        if self.config.extensions:
            self.last_disable = "disable failed (enable=0 not acknowledged)"
            self._ok("enable=0")
            self.last_disable = "output stage off (enable=0)"
            return
        self.last_disable = "disable failed (xvoltage=0 not acknowledged)"
        self._ok("xvoltage=0")
        self.last_disable = "set voltage 0 V (xvoltage=0), output not read back"
        output_v = self._float("xvoltage?")
        self.last_disable = f"set voltage 0 V (xvoltage=0), output reads {output_v:.1f} V"
        if abs(output_v) > ZERO_READBACK_V:
            raise DeviceFault(
                self.name, "disable",
                f"output still reads {output_v:.1f} V after xvoltage=0: this unit cannot be "
                "switched off over its link and adds its external input (the DAQ's AO) to the "
                "set voltage; ramp the AO to 0 V or switch it off at the front panel",
                code="not_zeroed",
            )

    def reset_trip(self) -> None:
        """Clear a trip; the output stays disabled until enable()."""
        self._require_extensions("reset_trip")
        self._ok("reset")

    def monitor_v(self) -> float:
        """The output voltage as the amplifier reports it, V (0.1 V resolution)."""
        return self._float("xvoltage?")

    def max_slew_v_per_s(self, load_capacitance_f: float) -> float:
        """Slew limit into a capacitive load, V/s: I_max / C (i = C·dV/dt)."""
        check_range(self.name, "max_slew_v_per_s", "load_capacitance_f", load_capacitance_f,
                    1.0e-12, 1.0, "F")
        return self.config.max_slew_v_per_s(load_capacitance_f)

    # -- exchanges
    def _require_extensions(self, request: str) -> None:
        if not self.config.extensions:
            raise DeviceError(
                self.name, request,
                "not available with the Thorlabs command set (extensions = false): "
                "use the amplifier's front panel", code="unsupported",
            )

    def _ok(self, request: str) -> None:
        self._link.exchange(request, lambda line: parse_ok_reply(self.name, request, line))

    def _float(self, request: str) -> float:
        return self._link.exchange(
            request, lambda line: parse_float_reply(self.name, request, line))

    def _flag(self, request: str) -> bool:
        return self._link.exchange(
            request, lambda line: parse_flag_reply(self.name, request, line))

    def _text(self, request: str) -> str:
        return self._link.exchange(
            request, lambda line: parse_text_reply(self.name, request, line))
