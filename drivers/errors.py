"""Typed errors raised by every driver backend (real, twin client, in-process fake).

Each carries the device it concerns and the request that failed, so the console can show a clear
notice ("amplifier: set_voltage 130 V refused: outside [0, 100] V") instead of a traceback.
"""

from __future__ import annotations


class DeviceError(Exception):
    """A device refused or failed a request."""

    def __init__(self, device: str, request: str, message: str, code: str = "device_error"):
        self.device = device
        self.request = request
        self.message = message
        self.code = code
        super().__init__(f"{device}: {request}: {message}")


class LimitError(DeviceError):
    """A value outside the device's or the configured limits (refused, never clipped)."""

    def __init__(self, device: str, request: str, message: str):
        super().__init__(device, request, message, code="limit")


class DeviceTimeout(DeviceError):
    """The device did not answer within the allowed time (after bounded retries)."""

    def __init__(self, device: str, request: str, message: str):
        super().__init__(device, request, message, code="timeout")


class NotConnected(DeviceError):
    """A request was made before connect() or after close()/loss of the link."""

    def __init__(self, device: str, request: str, message: str = "not connected"):
        super().__init__(device, request, message, code="not_connected")


class ProtocolError(DeviceError):
    """A reply that does not parse (garbage, partial line, wrong version)."""

    def __init__(self, device: str, request: str, message: str):
        super().__init__(device, request, message, code="protocol")


class StreamError(DeviceError):
    """Lost, duplicated or late blocks, FIFO under/overflow, or a stalled stream."""

    def __init__(self, device: str, request: str, message: str):
        super().__init__(device, request, message, code="stream")


class StreamStalled(StreamError):
    """No block arrived within the timeout asked for (the stream may only be slow)."""


class DeviceFault(DeviceError):
    """The device reports a fault state: amplifier tripped, sensor unplugged or over range."""

    def __init__(self, device: str, request: str, message: str, code: str = "fault"):
        super().__init__(device, request, message, code=code)


class NotController(DeviceError):
    """Another client holds the control lease; this one may watch but not command."""

    def __init__(self, device: str, request: str, message: str = "another client holds control"):
        super().__init__(device, request, message, code="not_controller")


def check_range(device: str, request: str, name: str, value: float, low: float, high: float,
                unit: str = "") -> float:
    """Return value if low <= value <= high, else raise LimitError naming value and range."""
    if not (low <= value <= high):  # also rejects NaN
        u = f" {unit}" if unit else ""
        raise LimitError(device, request,
                         f"{name} of {value:g}{u} is not in range [{low:g}, {high:g}]{u}")
    return value
