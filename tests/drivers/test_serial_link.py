"""SerialLink: framing, bounded retries, reconnect, and typed errors for every failure mode.

Scripted byte exchanges for the logic; real pyserial `socket://` against a plain loopback TCP
socket for the behaviour of an actual port (silent device, dropped connection). No sleeps: the
socket tests use short timeouts, and a listening socket's backlog completes the connect.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest
from serial_fakes import DROP, SILENT, expected_protocol

from drivers.errors import DeviceTimeout, NotConnected, ProtocolError
from drivers.serial_link import HandlerPort, SerialLink


def _link(factory, **kw) -> SerialLink:  # type: ignore[no-untyped-def]
    kw.setdefault("timeout_s", 0.05)
    return SerialLink("dev", "fake://", port_factory=factory, **kw)


def _as_text(line: bytes) -> str:
    if not line.startswith(b"*"):
        raise ProtocolError("dev", "?", f"bad line {line!r}")
    return line.decode()


def test_one_exchange_strips_the_terminator() -> None:
    with expected_protocol([(b"id?\r", b"*[x]\r")]) as port:
        link = _link(port.factory())
        link.open()
        assert link.exchange("id?", _as_text) == "*[x]"
        assert link.retry_count == 0


def test_crlf_replies_and_echo_is_skipped() -> None:
    with expected_protocol([(b"?\r", b"?\r\n4.285 Nm\r\n")]) as port:
        link = _link(port.factory(), read_terminator=b"\r\n")
        link.open()
        assert link.exchange("?", lambda b: b) == b"4.285 Nm"


def test_timeout_is_retried_then_succeeds() -> None:
    with expected_protocol([(b"a?\r", SILENT), (b"a?\r", b"*ok\r")]) as port:
        link = _link(port.factory(), retries=2)
        link.open()
        assert link.exchange("a?", _as_text) == "*ok"
        assert link.retry_count == 1


def test_timeout_on_every_attempt_is_a_device_timeout_after_bounded_retries() -> None:
    with expected_protocol([(b"a?\r", SILENT)] * 3) as port:
        link = _link(port.factory(), retries=2)
        link.open()
        with pytest.raises(DeviceTimeout, match="after 3 attempts"):
            link.exchange("a?", _as_text)
    assert sum(1 for kind, _ in port.log if kind == "write") == 3


def test_partial_line_is_a_protocol_error() -> None:
    with expected_protocol([(b"a?\r", b"*[  2")]) as port:
        link = _link(port.factory(), retries=0)
        link.open()
        with pytest.raises(ProtocolError, match="partial reply"):
            link.exchange("a?", _as_text)


def test_garbage_is_retried_and_then_refused() -> None:
    with expected_protocol([(b"a?\r", b"\x00\xffzz\r"), (b"a?\r", b"#\r")]) as port:
        link = _link(port.factory(), retries=1)
        link.open()
        with pytest.raises(ProtocolError, match="after 2 attempts"):
            link.exchange("a?", _as_text)


def test_endless_line_is_bounded_by_max_line_bytes() -> None:
    with expected_protocol([(b"a?\r", b"x" * 500)]) as port:
        link = _link(port.factory(), retries=0, max_line_bytes=64)
        link.open()
        with pytest.raises(ProtocolError, match="longer than 64 bytes"):
            link.exchange("a?", _as_text)


def test_stale_bytes_from_a_late_reply_are_dropped() -> None:
    # The first reply arrives late and partial; the retry must not read it as its own answer.
    with expected_protocol([(b"a?\r", b"*la"), (b"a?\r", b"*ok\r")]) as port:
        link = _link(port.factory(), retries=1)
        link.open()
        assert link.exchange("a?", _as_text) == "*ok"


def test_dropped_link_reconnects_and_retries() -> None:
    with expected_protocol([(b"a?\r", DROP), (b"a?\r", b"*ok\r")]) as port:
        link = _link(port.factory())
        link.open()
        assert link.exchange("a?", _as_text) == "*ok"
        assert port.opens == 2 and link.reconnect_count == 1


def test_dropped_link_that_cannot_reopen_is_not_connected() -> None:
    with expected_protocol([(b"a?\r", DROP)]) as port:
        link = _link(port.factory())
        link.open()
        port.fail_opens = 5
        with pytest.raises(NotConnected, match="cannot open"):
            link.exchange("a?", _as_text)


def test_dropped_link_without_reconnect_fails_at_once() -> None:
    with expected_protocol([(b"a?\r", DROP)]) as port:
        link = _link(port.factory(), reconnect=False)
        link.open()
        with pytest.raises(NotConnected, match="lost"):
            link.exchange("a?", _as_text)
        assert port.opens == 1


def test_requests_before_open_and_after_close_are_refused() -> None:
    port = HandlerPort(lambda line: b"*\r", b"\r")
    link = _link(port.factory())
    with pytest.raises(NotConnected):
        link.exchange("a?", _as_text)
    link.open()
    assert link.exchange("a?", _as_text) == "*"
    link.close()
    with pytest.raises(NotConnected):
        link.exchange("a?", _as_text)


def test_open_failure_is_not_connected() -> None:
    link = SerialLink("dev", "/dev/does-not-exist-stagelab", timeout_s=0.05)
    with pytest.raises(NotConnected, match="cannot open"):
        link.open()


def test_bad_link_settings_are_refused_with_the_range() -> None:
    with pytest.raises(ValueError, match=r"timeout_s of 0 is not in range \(0, 60\]"):
        SerialLink("dev", "x", timeout_s=0.0)
    with pytest.raises(ValueError, match=r"retries of 11 is not in range \[0, 10\]"):
        SerialLink("dev", "x", retries=11)


# ---------------------------------------------------------------- real pyserial socket:// ports


@pytest.fixture
def listener():  # type: ignore[no-untyped-def]
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    yield srv
    srv.close()


def test_silent_device_over_a_real_socket_times_out_in_bounded_time(listener) -> None:  # type: ignore[no-untyped-def]
    port = listener.getsockname()[1]
    link = SerialLink("dev", f"socket://127.0.0.1:{port}", timeout_s=0.05, retries=1)
    link.open()
    try:
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="after 2 attempts"):
            link.exchange("id?", _as_text)
        # bound from the docstring: (retries + 1) x 2 x timeout, plus generous slack
        assert time.monotonic() - t0 < 2.0
    finally:
        link.close()


def test_device_that_hangs_up_over_a_real_socket_is_not_connected(listener) -> None:  # type: ignore[no-untyped-def]
    port = listener.getsockname()[1]
    link = SerialLink("dev", f"socket://127.0.0.1:{port}", timeout_s=0.2, retries=2)
    link.open()
    try:
        conn, _ = listener.accept()
        conn.close()  # the device end hangs up ...
        listener.close()  # ... and nobody listens any more: reconnect must fail
        with pytest.raises(NotConnected):
            link.exchange("id?", _as_text)
        assert not link.is_open
    finally:
        link.close()


def test_real_socket_round_trip(listener) -> None:  # type: ignore[no-untyped-def]
    port = listener.getsockname()[1]
    link = SerialLink("dev", f"socket://127.0.0.1:{port}", timeout_s=2.0)
    link.open()
    conn, _ = listener.accept()

    def serve() -> None:
        data = b""
        while not data.endswith(b"\r"):
            data += conn.recv(64)
        conn.sendall(b"*[" + data[:-1] + b"]\r")

    t = threading.Thread(target=serve)
    t.start()
    try:
        assert link.exchange("id?", _as_text) == "*[id?]"
    finally:
        t.join(timeout=2.0)
        conn.close()
        link.close()
