"""SerialAmplifier byte for byte (scripted exchanges), against the twin's dialect in-process,
the twin's own state machine, and AmplifierConfig validation."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from serial_fakes import SILENT, expected_protocol

from drivers.amplifier import AmplifierConfig, SerialAmplifier
from drivers.errors import DeviceError, DeviceFault, DeviceTimeout, LimitError, ProtocolError
from drivers.interfaces import Amplifier
from drivers.serial_link import HandlerPort
from sim_device.twins.amplifier import AmplifierTwin

CONNECT = [
    (b"id?\r", b"*[MDT694B]\r"),
    (b"vlimit?\r", b"*[150]\r"),
    (b"gain?\r", b"*[  20.0]\r"),
    (b"ilimit?\r", b"*[0.300]\r"),
]


def _cfg(**kw: object) -> AmplifierConfig:
    return AmplifierConfig(timeout_s=0.05, **kw)  # type: ignore[arg-type]


def test_connect_sends_exactly_the_identity_and_limit_queries() -> None:
    with expected_protocol(CONNECT) as port:
        amp = SerialAmplifier(_cfg(), port_factory=port.factory())
        amp.connect()
        assert amp.identity == "MDT694B"
    assert isinstance(amp, Amplifier)


def test_monitor_parses_the_thorlabs_frame() -> None:
    with expected_protocol([*CONNECT, (b"xvoltage?\r", b"*[  24.8]\r"),
                            (b"xvoltage?\r", b"*[ -12.5]\r")]) as port:
        amp = SerialAmplifier(_cfg(), port_factory=port.factory())
        amp.connect()
        assert amp.monitor_v() == pytest.approx(24.8)
        assert amp.monitor_v() == pytest.approx(-12.5)


def test_enable_disable_reset_bytes() -> None:
    with expected_protocol([*CONNECT, (b"enable=1\r", b"*\r"), (b"enable=0\r", b"*\r"),
                            (b"reset\r", b"*\r")]) as port:
        amp = SerialAmplifier(_cfg(), port_factory=port.factory())
        amp.connect()
        amp.enable()
        amp.disable()
        amp.reset_trip()


def test_error_replies_become_typed_errors_without_retry() -> None:
    with expected_protocol([*CONNECT, (b"enable=1\r", b"!TRIPPED\r"),
                            (b"xvoltage?\r", b"!CMD_NOT_DEFINED\r")]) as port:
        amp = SerialAmplifier(_cfg(), port_factory=port.factory())
        amp.connect()
        with pytest.raises(DeviceFault) as e:
            amp.enable()
        assert e.value.code == "tripped"
        with pytest.raises(DeviceError, match="CMD_NOT_DEFINED"):
            amp.monitor_v()


def test_config_mismatch_is_refused_and_the_port_closed() -> None:
    with expected_protocol([CONNECT[0], (b"vlimit?\r", b"*[100]\r")]) as port:
        amp = SerialAmplifier(_cfg(), port_factory=port.factory())
        with pytest.raises(DeviceFault, match="limit switch at 100 V, config says 150 V"):
            amp.connect()
        assert not amp.link.is_open


def test_gain_mismatch_is_refused() -> None:
    with expected_protocol([*CONNECT[:2], (b"gain?\r", b"*[  10.0]\r")]) as port:
        amp = SerialAmplifier(_cfg(), port_factory=port.factory())
        with pytest.raises(DeviceFault, match="gain 10 V/V, config says 20 V/V"):
            amp.connect()


@pytest.mark.parametrize("reply", [b"*[  2x.8]\r", b"[  24.8]\r", b"*[nan]\r", b"24.8\r",
                                   b"*[\xff]\r"])
def test_garbage_monitor_replies_are_protocol_errors(reply: bytes) -> None:
    script = [*CONNECT, (b"xvoltage?\r", reply), (b"xvoltage?\r", reply)]
    with expected_protocol(script) as port:
        amp = SerialAmplifier(_cfg(retries=1), port_factory=port.factory())
        amp.connect()
        with pytest.raises(ProtocolError, match="after 2 attempts"):
            amp.monitor_v()


def test_silent_amplifier_times_out() -> None:
    with expected_protocol([(b"id?\r", SILENT)] * 3) as port:
        amp = SerialAmplifier(_cfg(retries=2), port_factory=port.factory())
        with pytest.raises(DeviceTimeout):
            amp.connect()


def test_thorlabs_only_mode_uses_only_thorlabs_commands() -> None:
    """(Its E-stop, which zeroes the output instead of disabling it: test_amplifier_estop.py.)"""
    script = [CONNECT[0], CONNECT[1], (b"xvoltage?\r", b"*[   0.0]\r"),
              (b"xmin?\r", b"*[ -30.0]\r"), (b"xmax?\r", b"*[ 150.0]\r")]
    with expected_protocol(script) as port:
        amp = SerialAmplifier(_cfg(extensions=False), port_factory=port.factory())
        amp.connect()
        st_ = amp.state()
        assert (st_.output_low_v, st_.output_high_v, st_.gain_v_per_v) == (-30.0, 150.0, 20.0)
        assert "Thorlabs command set only" in st_.detail


def test_slew_limit_is_current_over_capacitance() -> None:
    amp = SerialAmplifier(_cfg(current_limit_a=0.3))
    assert amp.max_slew_v_per_s(1.0e-6) == pytest.approx(3.0e5)
    assert amp.max_slew_v_per_s(2.0e-6) == pytest.approx(1.5e5)
    with pytest.raises(LimitError, match="load_capacitance_f of 0 F is not in range"):
        amp.max_slew_v_per_s(0.0)
    # f_max = I / (pi Vpp C): 0.3 A into 1 µF over 100 V -> 955 Hz
    assert _cfg().max_full_swing_hz(100.0) == pytest.approx(0.3 / (3.141592653589793 * 1e-4))


# ---------------------------------------------------------------- against the twin's dialect


def _twin_amp(**kw: object) -> tuple[SerialAmplifier, AmplifierTwin, HandlerPort]:
    cfg = _cfg(**kw)
    twin = AmplifierTwin(cfg)
    port = HandlerPort(twin.handle, twin.terminator)
    amp = SerialAmplifier(cfg, port_factory=port.factory())
    amp.connect()
    return amp, twin, port


def test_driver_against_twin_state_trip_and_reset() -> None:
    amp, twin, port = _twin_amp()
    twin.output_v = 73.25
    s = amp.state()
    assert s.enabled and not s.tripped
    assert s.output_v == pytest.approx(73.2, abs=0.051)  # 0.1 V resolution of the frame
    assert (s.gain_v_per_v, s.current_limit_a) == (20.0, 0.3)
    twin.trip("over-current 0.41 A")
    s = amp.state()
    assert s.tripped and not s.enabled and "over-current" in s.detail
    with pytest.raises(DeviceFault):
        amp.enable()
    amp.reset_trip()
    assert not twin.tripped and not twin.enabled
    amp.enable()
    assert twin.enabled
    amp.disable()
    assert not twin.enabled
    assert twin.errors == 1  # only the refused enable=1
    assert port.requests[:4] == [b"id?", b"vlimit?", b"gain?", b"ilimit?"]


def test_twin_refuses_mismatched_driver_config() -> None:
    twin = AmplifierTwin(_cfg(vlimit_v=100))
    port = HandlerPort(twin.handle, twin.terminator)
    amp = SerialAmplifier(_cfg(vlimit_v=150), port_factory=port.factory())
    with pytest.raises(DeviceFault, match="config_mismatch|config says"):
        amp.connect()


@pytest.mark.parametrize(
    "line,reply",
    [(b"id?", None), (b"VLIMIT?", b"*[150]\r"), (b"xvoltage=200", b"!ARG_OUT_OF_RANGE\r"),
     (b"xvoltage=50", b"!EXTERNAL_INPUT\r"), (b"xvoltage=abc", b"!BAD_ARGUMENT\r"),
     (b"enable=2", b"!BAD_ARGUMENT\r"), (b"", b"!CMD_NOT_DEFINED\r"),
     (b"frobnicate", b"!CMD_NOT_DEFINED\r"), (b"\xff\xfe", b"!CMD_NOT_DEFINED\r"),
     (b"xmin?", b"*[ -30.0]\r"), (b"tripreason?", b"*[none]\r")],
)
def test_twin_dialect_bytes(line: bytes, reply: bytes | None) -> None:
    twin = AmplifierTwin(_cfg())
    got = twin.handle(line)
    if reply is None:
        assert got.startswith(b"*[") and got.endswith(b"]\r")
    else:
        assert got == reply


@given(st.binary(max_size=64))
def test_twin_answers_any_bytes_with_one_framed_line(line: bytes) -> None:
    twin = AmplifierTwin(_cfg())
    before = (twin.enabled, twin.tripped)
    reply = twin.handle(line.replace(b"\r", b""))
    assert reply.endswith(b"\r") and reply.count(b"\r") == 1
    assert reply[:1] in (b"*", b"!")
    if reply.startswith(b"!"):
        assert (twin.enabled, twin.tripped) == before  # a refused request changes nothing


# ---------------------------------------------------------------- config validation


@pytest.mark.parametrize(
    "field,value,fragment",
    [("gain_v_per_v", 130.0, "less than or equal to 100"),
     ("current_limit_a", 0.0, "greater than 0"),
     ("vlimit_v", 120, "75, 100 or 150"),
     ("baudrate", 12345, "not a standard baud rate; allowed: 1200, 2400"),
     ("terminator", "\t", "not a line terminator"),
     ("output_low_v", 10.0, "less than or equal to 0")],
)
def test_config_refuses_bad_values_naming_field_and_value(field: str, value: object,
                                                          fragment: str) -> None:
    with pytest.raises(ValidationError) as e:
        AmplifierConfig(**{field: value})  # type: ignore[arg-type]
    err = e.value.errors()[0]
    assert err["loc"] == (field,)
    assert err["input"] == value
    assert fragment in err["msg"]


def test_config_refuses_unknown_fields() -> None:
    with pytest.raises(ValidationError, match="extra"):
        AmplifierConfig(gain=20)  # type: ignore[call-arg]
