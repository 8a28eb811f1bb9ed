"""The amplifier twin: the device logic of an MDT69xB-style serial piezo amplifier, no sockets.

It speaks byte for byte the dialect drivers/amplifier.py speaks (docs/serial-dialects.md), so the
real driver runs unchanged against it when sim_device/server.py serves `handle()` through a ZeroMQ
STREAM socket. `handle(line)` takes one request line without its CR and returns the full reply
bytes, CR included; it never raises on bad input: garbage gets an `!` error reply.

The twin holds the state a real box holds (enabled, tripped and why) and reports the output
voltage the rig sets from the model after every block. The output voltage itself is computed by
the model (gain, limits, slew into the PZT capacitance). The rig's amplifier follows its analog
input from the DAQ, as the real one does with its external input: a Thorlabs unit adds that input
to its own set voltage, and the model's amplifier is such a unit with its set voltage at 0 V. So
`xvoltage=0` (the driver's E-stop with the Thorlabs command set) is accepted and changes nothing
(the output still follows the AO), and any other `xvoltage=` is refused (`!EXTERNAL_INPUT`): the
model has no set voltage other than 0 V to add.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the config model is re-exported by drivers.config; no runtime dependency
    from drivers.config import AmplifierConfig

#: Identity reported by `id?`.
IDENTITY = "stagelab amplifier twin, MDT694B dialect, fw 1.0"


class AmplifierTwin:
    """Device logic of the amplifier: state machine, dialect, error codes.

    Thorlabs commands: id?, vlimit?, xvoltage?, xmin?, xmax?, xvoltage=0 (accepted; any other
    xvoltage=V in range is refused with !EXTERNAL_INPUT). Extension (ours): enable?, enable=0|1, trip?, tripreason?, reset, gain?,
    ilimit?. Errors: !CMD_NOT_DEFINED, !BAD_ARGUMENT, !ARG_OUT_OF_RANGE, !TRIPPED,
    !EXTERNAL_INPUT.
    """

    def __init__(self, config: AmplifierConfig) -> None:
        self.config = config
        self.terminator: bytes = config.terminator.encode("ascii")
        self.enabled: bool = bool(config.enabled_at_power_on)
        self.tripped: bool = False
        self.trip_reason: str = ""
        #: the amplifier's output voltage, V; the rig sets it after every block
        self.output_v: float = 0.0
        #: `xvoltage=0` requests accepted (the driver's E-stop without extensions)
        self.zero_setpoints = 0
        #: request lines handled and error replies sent (diagnostics)
        self.requests = 0
        self.errors = 0

    # -- state machine
    def trip(self, reason: str) -> None:
        """Trip the output stage (over-current, fault injection): output off until reset+enable."""
        self.tripped = True
        self.enabled = False
        self.trip_reason = reason or "tripped"

    def reset(self) -> None:
        """Clear a trip; the output stays disabled until `enable=1`."""
        self.tripped = False
        self.trip_reason = ""

    # -- dialect
    def handle(self, line: bytes) -> bytes:
        """One request line (without terminator) -> the full reply bytes (with terminator)."""
        self.requests += 1
        reply = self._dispatch(line)
        if reply.startswith("!"):
            self.errors += 1
        return reply.encode("ascii") + self.terminator

    def _dispatch(self, line: bytes) -> str:
        try:
            text = line.decode("ascii").strip().lower()
        except UnicodeDecodeError:
            return "!CMD_NOT_DEFINED"
        if not text:
            return "!CMD_NOT_DEFINED"
        if text.endswith("?"):
            return self._query(text[:-1])
        if "=" in text:
            name, _, arg = text.partition("=")
            return self._set(name.strip(), arg.strip())
        if text == "reset":
            self.reset()
            return "*"
        return "!CMD_NOT_DEFINED"

    def _query(self, name: str) -> str:
        c = self.config
        if name == "id":
            return f"*[{IDENTITY}]"
        if name == "vlimit":
            return f"*[{c.vlimit_v:d}]"
        if name == "xvoltage":
            return f"*[{self.output_v:6.1f}]"
        if name == "xmin":
            return f"*[{c.output_low_v:6.1f}]"
        if name == "xmax":
            return f"*[{c.output_high_v:6.1f}]"
        if name == "enable":
            return f"*[{int(self.enabled)}]"
        if name == "trip":
            return f"*[{int(self.tripped)}]"
        if name == "tripreason":
            return f"*[{self.trip_reason or 'none'}]"
        if name == "gain":
            return f"*[{c.gain_v_per_v:6.1f}]"
        if name == "ilimit":
            return f"*[{c.current_limit_a:5.3f}]"
        return "!CMD_NOT_DEFINED"

    def _set(self, name: str, arg: str) -> str:
        if name == "enable":
            if arg not in ("0", "1"):
                return "!BAD_ARGUMENT"
            if arg == "1":
                if self.tripped:
                    return "!TRIPPED"
                self.enabled = True
            else:
                self.enabled = False
            return "*"
        if name == "xvoltage":
            try:
                value_v = float(arg)
            except ValueError:
                return "!BAD_ARGUMENT"
            if not (self.config.output_low_v <= value_v <= self.config.output_high_v):
                return "!ARG_OUT_OF_RANGE"
            if value_v == 0.0:
                # the set voltage the model's amplifier has: the output keeps following the AO
                self.zero_setpoints += 1
                return "*"
            # The rig's amplifier follows the DAQ's analog output (external input mode).
            return "!EXTERNAL_INPUT"
        return "!CMD_NOT_DEFINED"
