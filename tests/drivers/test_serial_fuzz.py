"""Hostile replies: whatever bytes a serial device sends back, the drivers end in a value or a
typed DeviceError (drivers/errors.py) — never another exception, never a hang (issue 7)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.amplifier import AmplifierConfig, SerialAmplifier
from drivers.errors import DeviceError
from drivers.serial_link import HandlerPort
from drivers.torque import SerialTorqueTool, TorqueToolConfig

replies = st.one_of(
    st.binary(max_size=80),
    st.binary(max_size=40).map(lambda b: b + b"\r"),
    st.binary(max_size=40).map(lambda b: b + b"\r\n"),
    st.text(alphabet="*[]!0123456789.+-eE nNmc\r\n", max_size=30).map(str.encode),
)


def _run(call):  # type: ignore[no-untyped-def]
    try:
        return call()
    except DeviceError as e:  # typed, carrying device and request
        assert e.device and e.request and e.message
        return e


@settings(max_examples=200)
@given(replies)
def test_amplifier_monitor_survives_any_reply(reply: bytes) -> None:
    port = HandlerPort(lambda line: reply, b"\r")
    amp = SerialAmplifier(AmplifierConfig(timeout_s=0.01, retries=2), port_factory=port.factory())
    amp.link.open()
    out = _run(amp.monitor_v)
    assert isinstance(out, DeviceError) or (isinstance(out, float) and math.isfinite(out))
    assert len(port.requests) <= 3  # bounded retries


@settings(max_examples=200)
@given(replies, st.sampled_from(["mark10", "imada"]))
def test_torque_reading_survives_any_reply(reply: bytes, preset: str) -> None:
    port = HandlerPort(lambda line: reply, b"\r")
    tool = SerialTorqueTool(TorqueToolConfig(preset=preset, timeout_s=0.01, retries=2),
                            port_factory=port.factory())
    tool.link.open()
    out = _run(tool.read_torque)
    if not isinstance(out, DeviceError):
        assert math.isfinite(out.torque_nm) and out.raw
    assert len(port.requests) <= 3


@pytest.mark.parametrize("reply,kind", [(b"*[  24.8]\r", float), (b"!TRIPPED\r", DeviceError),
                                        (b"", DeviceError)])
def test_the_fuzz_harness_tells_values_from_errors(reply: bytes, kind: type) -> None:
    port = HandlerPort(lambda line: reply, b"\r")
    amp = SerialAmplifier(AmplifierConfig(timeout_s=0.01), port_factory=port.factory())
    amp.link.open()
    assert isinstance(_run(amp.monitor_v), kind)
