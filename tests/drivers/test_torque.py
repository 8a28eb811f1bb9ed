"""SerialTorqueTool byte for byte for both presets, unit conversion, faults, and the twin."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from serial_fakes import DROP, SILENT, expected_protocol

from drivers.errors import DeviceError, DeviceTimeout, LimitError, ProtocolError
from drivers.interfaces import TorqueTool
from drivers.preload import PreloadConfig, estimate_preload
from drivers.serial_link import HandlerPort
from drivers.torque import UNIT_TO_NM, SerialTorqueTool, TorqueToolConfig, from_nm, to_nm
from sim_device.twins.torque import TorqueToolTwin


def _tool(port, **kw: object) -> SerialTorqueTool:  # type: ignore[no-untyped-def]
    cfg = TorqueToolConfig(timeout_s=0.05, **kw)  # type: ignore[arg-type]
    return SerialTorqueTool(cfg, port_factory=port.factory())


def test_mark10_bytes_and_reading() -> None:
    with expected_protocol([(b"?\r", b"4.285 Nm\r\n"), (b"?\r", b"0.612 Ncm\r\n"),
                            (b"?C\r", b"0.700 Ncm\r\n")]) as port:
        tool = _tool(port, preset="mark10")
        tool.connect()
        r = tool.read_torque()
        assert (r.torque_nm, r.unit, r.raw, r.peak) == (pytest.approx(0.00612), "Ncm",
                                                        "0.612 Ncm", False)
        p = tool.read_peak()
        assert p.peak and p.torque_nm == pytest.approx(0.007)
    assert isinstance(tool, TorqueTool)


def test_imada_bytes_mode_and_peak_check() -> None:
    with expected_protocol([(b"D\r", b"+0.600NcmT\r"), (b"P\r", b"+0.650NcmP\r"),
                            (b"D\r", b"+0.640NcmP\r"), (b"P\r", b"+0.640NcmT\r")]) as port:
        tool = _tool(port, preset="imada", retries=0)
        tool.link.open()
        r = tool.read_torque()
        assert r.torque_nm == pytest.approx(0.006) and not r.peak
        assert tool.read_peak().torque_nm == pytest.approx(0.0065)
        assert tool.read_torque().peak  # the tool is in peak mode: the mode char says so
        with pytest.raises(ProtocolError, match="asked for the peak"):
            tool.read_peak()


def test_stream_takes_n_readings_and_checks_n() -> None:
    with expected_protocol([(b"?\r", b"6.00 mNm\r\n")] * 3) as port:
        tool = _tool(port)
        tool.link.open()
        readings = tool.stream(3)
        assert [r.torque_nm for r in readings] == pytest.approx([0.006] * 3)
        with pytest.raises(LimitError, match="n of 0 is not in range"):
            tool.stream(0)


@pytest.mark.parametrize("reply", [b"4.2.85 Nm\r\n", b"Nm 4.285\r\n", b"4.285 furlongs\r\n",
                                   b"\xff\xfe\r\n", b"\r\n"])
def test_garbage_is_a_protocol_error_after_retries(reply: bytes) -> None:
    with expected_protocol([(b"?\r", reply)] * 2) as port:
        tool = _tool(port, retries=1)
        tool.link.open()
        with pytest.raises(ProtocolError, match="after 2 attempts"):
            tool.read_torque()


def test_partial_line_then_good_line() -> None:
    with expected_protocol([(b"?\r", b"4.28"), (b"?\r", b"4.285 Nm\r\n")]) as port:
        tool = _tool(port, retries=1)
        tool.link.open()
        assert tool.read_torque().torque_nm == pytest.approx(4.285)


def test_error_reply_is_not_retried() -> None:
    with expected_protocol([(b"?\r", b"E\r\n")]) as port:
        tool = _tool(port, retries=2)
        tool.link.open()
        with pytest.raises(DeviceError, match="tool replied error 'E'"):
            tool.read_torque()


def test_timeout_and_disconnect() -> None:
    with expected_protocol([(b"?\r", SILENT)] * 2) as port:
        tool = _tool(port, retries=1)
        with pytest.raises(DeviceTimeout):
            tool.connect()
        assert not tool.link.is_open
    with expected_protocol([(b"?\r", DROP), (b"?\r", b"1.000 Nm\r\n")]) as port:
        tool = _tool(port)
        tool.link.open()
        assert tool.read_torque().torque_nm == 1.0 and tool.link.reconnect_count == 1


def test_custom_dialect_from_config() -> None:
    cfg = dict(preset="custom", request="READ", reply_regex=r"^T=(?P<value>[\d.]+)$",
               unit="lbf·in", reply_terminator="\n")
    with expected_protocol([(b"READ\r", b"T=2.000\n")]) as port:
        tool = _tool(port, **cfg)
        tool.link.open()
        r = tool.read_torque()
        assert r.unit == "lbf·in" and r.torque_nm == pytest.approx(2 * 4.4482216152605 * 0.0254)


@pytest.mark.parametrize(
    "unit,nm_per_unit",
    [("N·m", 1.0), ("mN·m", 1e-3), ("N·cm", 1e-2), ("cN·m", 1e-2), ("kgf·cm", 0.0980665),
     ("ozf·in", 0.00706155181), ("lbf·in", 0.112984829)],
)
def test_unit_conversions(unit: str, nm_per_unit: float) -> None:
    assert to_nm(1.0, unit) == pytest.approx(nm_per_unit, rel=1e-8)
    assert from_nm(to_nm(3.7, unit), unit) == pytest.approx(3.7)


def test_config_validation() -> None:
    with pytest.raises(ValidationError, match="not a torque unit"):
        TorqueToolConfig(unit="furlong")
    with pytest.raises(ValidationError, match="no \\(\\?P<value>"):
        TorqueToolConfig(preset="custom", request="R", reply_regex=r"(\d+)", unit="Nm",
                         reply_terminator="\r")
    with pytest.raises(ValidationError, match="needs reply_regex"):
        TorqueToolConfig(preset="custom", request="R", unit="Nm", reply_terminator="\r")
    with pytest.raises(ValidationError, match="'mark10' or 'imada' or 'custom'|literal"):
        TorqueToolConfig(preset="snapon")
    with pytest.raises(ValidationError) as e:
        TorqueToolConfig(retries=11)
    assert e.value.errors()[0]["input"] == 11


# ---------------------------------------------------------------- the twin


def _twin_pair(preset: str, seed: int = 7, **kw: object):  # type: ignore[no-untyped-def]
    cfg = TorqueToolConfig(preset=preset, timeout_s=0.05, **kw)  # type: ignore[arg-type]
    twin = TorqueToolTwin(cfg, seed=seed)
    port = HandlerPort(twin.handle, twin.terminator)
    tool = SerialTorqueTool(cfg, port_factory=port.factory())
    return cfg, twin, tool


@pytest.mark.parametrize("preset", ["mark10", "imada"])
def test_driver_against_twin_reads_the_nut_factor_torque(preset: str) -> None:
    cfg, twin, tool = _twin_pair(preset, sim={"true_nut_factor": 0.2, "reading_rel_scatter": 0.0})
    twin.set_true_preload_n(10.0)
    tool.connect()
    r = tool.read_torque()
    # T = K F d = 0.2 * 10 N * 3 mm = 6 mN·m, shown as 0.600 N·cm
    assert r.torque_nm == pytest.approx(0.006, abs=1e-6) and r.unit == "Ncm"
    assert tool.read_peak().peak


def test_twin_scatter_is_seeded_and_the_estimate_covers_the_truth() -> None:
    _, twin_a, tool_a = _twin_pair("mark10", seed=3)
    _, twin_b, tool_b = _twin_pair("mark10", seed=3)
    _, twin_c, tool_c = _twin_pair("mark10", seed=4)
    for twin, tool in ((twin_a, tool_a), (twin_b, tool_b), (twin_c, tool_c)):
        twin.set_true_preload_n(10.0)
        tool.connect()
    ra = [r.torque_nm for r in tool_a.stream(20)]
    rb = [r.torque_nm for r in tool_b.stream(20)]
    rc = [r.torque_nm for r in tool_c.stream(20)]
    assert ra == rb and ra != rc
    assert np.std(ra) > 0
    est = estimate_preload(tool_a.stream(20), PreloadConfig())
    # the twin's K is within ±25 % of nominal, so the truth is within ~2 u of the estimate
    assert abs(est.preload_n - 10.0) < 2.5 * est.uncertainty_n
    assert 0.15 <= twin_a.true_nut_factor <= 0.25


def test_twin_unknown_request_gets_the_error_reply_and_driver_raises() -> None:
    cfg, twin, tool = _twin_pair("imada")
    assert twin.handle(b"X") == b"E\r"
    assert twin.handle(b"\xff") == b"E\r"
    port = HandlerPort(twin.handle, twin.terminator)
    bad = SerialTorqueTool(cfg.model_copy(update={"request": "X"}), port_factory=port.factory())
    bad.link.open()
    with pytest.raises(DeviceError, match="tool replied error"):
        bad.read_torque()


@given(st.binary(max_size=32))
def test_twin_never_raises_and_always_frames_its_reply(line: bytes) -> None:
    twin = TorqueToolTwin(TorqueToolConfig(preset="mark10"), seed=1)
    reply = twin.handle(line.replace(b"\r", b""))
    assert reply.endswith(b"\r\n") and reply.count(b"\r\n") == 1


def test_twin_refuses_a_bad_preload() -> None:
    twin = TorqueToolTwin(TorqueToolConfig(), seed=1)
    with pytest.raises(ValueError, match="not in range"):
        twin.set_true_preload_n(-1.0)


def test_unit_table_matches_the_twins_firmware() -> None:
    from sim_device.twins import torque as twin_mod

    assert twin_mod._NM_PER_UNIT == pytest.approx(UNIT_TO_NM)
