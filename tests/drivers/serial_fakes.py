"""Byte-level serial fakes for driver tests, in the style of pymeasure's `expected_protocol`.

`expected_protocol([(written, reply), ...])` gives a scripted port: every write must match the
next expected request byte for byte, and the reply bytes become readable. On leaving the context
every scripted exchange must have happened, in order — otherwise the test fails.

A reply may also be one of the markers below, to script faults:
    SILENT  nothing comes back (the driver sees a timeout)
    DROP    the link drops when the driver reads (pyserial's SerialException, like a closed socket)
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import serial

from drivers.serial_link import PortFactory, SerialPort

SILENT = b"<silent>"
DROP = b"<drop>"


class ScriptedPort:
    """A fake pyserial port that plays a script of (expected request, reply) exchanges."""

    def __init__(self, exchanges: Sequence[tuple[bytes, bytes]]) -> None:
        self.script: deque[tuple[bytes, bytes]] = deque(exchanges)
        self.timeout: float | None = 0.0
        self._open = True
        self._written = bytearray()
        self._rx = bytearray()
        self._drop_on_read = False
        self.opens = 0
        #: open attempts that should fail (simulated: the device is unplugged)
        self.fail_opens = 0
        self.log: list[tuple[str, bytes]] = []

    @property
    def is_open(self) -> bool:
        return self._open

    def write(self, data: bytes, /) -> int:
        if not self._open:
            raise serial.PortNotOpenError()
        self._written += data
        self.log.append(("write", bytes(data)))
        while self._written:
            assert self.script, f"unexpected write {bytes(self._written)!r}: script is done"
            expected, reply = self.script[0]
            n = min(len(expected), len(self._written))
            assert bytes(self._written[:n]) == expected[:n], (
                f"wrote {bytes(self._written)!r}, expected {expected!r}"
            )
            if len(self._written) < len(expected):
                break  # the rest of the request is still to come
            del self._written[: len(expected)]
            self.script.popleft()
            if reply == DROP:
                self._drop_on_read = True
            elif reply != SILENT:
                self._rx += reply
        return len(data)

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        if not self._open:
            raise serial.PortNotOpenError()
        if self._drop_on_read:
            self._drop_on_read = False
            self._open = False
            raise serial.SerialException("socket disconnected")
        i = self._rx.find(expected)
        n = len(self._rx) if i < 0 else i + len(expected)
        if size is not None:
            n = min(n, size)
        out = bytes(self._rx[:n])
        del self._rx[:n]
        self.log.append(("read", out))
        return out

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    def close(self) -> None:
        self._open = False

    def factory(self) -> PortFactory:
        def open_port(url: str, baudrate: int, timeout_s: float) -> SerialPort:
            self.opens += 1
            if self.fail_opens:
                self.fail_opens -= 1
                raise serial.SerialException(f"could not open port {url}: [Errno 2] unplugged")
            self._open = True
            return self

        return open_port


@contextmanager
def expected_protocol(exchanges: Sequence[tuple[bytes, bytes]]) -> Iterator[ScriptedPort]:
    """Yield a ScriptedPort; on exit, assert that every exchange happened, in order."""
    port = ScriptedPort(exchanges)
    yield port
    assert not port.script, f"exchanges never happened: {list(port.script)!r}"
    assert not port._written, f"a partial request was left: {bytes(port._written)!r}"
