"""The amplifier layer of the E-stop with a genuine Thorlabs unit (extensions = false): disable()
commands the output to 0 V over the link (`xvoltage=0`) and reads it back, never a silent
success; state() says what the driver cannot know. Byte for byte, against the twin's dialect,
and through the served rig's serial endpoint with the DAQ driving the amplifier's input."""

from __future__ import annotations

import pytest
from serial_fakes import expected_protocol

from drivers.amplifier import AmplifierConfig, SerialAmplifier, SerialAmplifierState
from drivers.errors import DeviceError, DeviceFault
from drivers.interfaces import Amplifier, AmplifierState
from drivers.serial_link import HandlerPort
from sim_device.twins.amplifier import AmplifierTwin

THORLABS_CONNECT = [(b"id?\r", b"*[MDT694B]\r"), (b"vlimit?\r", b"*[150]\r")]
EXT_CONNECT = [*THORLABS_CONNECT, (b"gain?\r", b"*[  20.0]\r"), (b"ilimit?\r", b"*[0.300]\r")]
THORLABS_STATE = [(b"xvoltage?\r", b"*[   0.0]\r"), (b"xmin?\r", b"*[ -30.0]\r"),
                  (b"xmax?\r", b"*[ 150.0]\r")]


def _cfg(**kw: object) -> AmplifierConfig:
    return AmplifierConfig(timeout_s=0.05, **kw)  # type: ignore[arg-type]


def test_thorlabs_disable_commands_zero_volts_and_reads_it_back() -> None:
    script = [*THORLABS_CONNECT, (b"xvoltage=0\r", b"*\r"), (b"xvoltage?\r", b"*[   0.0]\r"),
              *THORLABS_STATE]
    with expected_protocol(script) as port:
        amp = SerialAmplifier(_cfg(extensions=False), port_factory=port.factory())
        amp.connect()
        assert not amp.can_disable
        amp.disable()
        assert amp.last_disable == "set voltage 0 V (xvoltage=0), output reads 0.0 V"
        st = amp.state()
    assert isinstance(st, AmplifierState) and isinstance(st, SerialAmplifierState)
    assert st.output_v == 0.0
    # what it cannot know it does not claim: enable/trip are not reported by the unit, and its
    # output cannot be switched off over the link (enabled is the safe assumption: live)
    assert (st.enabled_known, st.tripped_known, st.can_disable) == (False, False, False)
    assert st.enabled is True and st.tripped is False
    assert "Thorlabs command set only" in st.detail
    assert isinstance(amp, Amplifier)


def test_thorlabs_disable_with_the_output_still_driven_raises_not_zeroed() -> None:
    script = [*THORLABS_CONNECT, (b"xvoltage=0\r", b"*\r"), (b"xvoltage?\r", b"*[  60.0]\r")]
    with expected_protocol(script) as port:
        amp = SerialAmplifier(_cfg(extensions=False), port_factory=port.factory())
        amp.connect()
        with pytest.raises(DeviceFault, match="still reads 60.0 V") as e:
            amp.disable()
    assert e.value.code == "not_zeroed"
    assert amp.last_disable == "set voltage 0 V (xvoltage=0), output reads 60.0 V"


def test_thorlabs_disable_refused_by_the_unit_is_an_error_and_reads_nothing_back() -> None:
    script = [*THORLABS_CONNECT, (b"xvoltage=0\r", b"!EXTERNAL_INPUT\r")]
    with expected_protocol(script) as port:
        amp = SerialAmplifier(_cfg(extensions=False), port_factory=port.factory())
        amp.connect()
        with pytest.raises(DeviceError, match="EXTERNAL_INPUT") as e:
            amp.disable()
    assert e.value.code == "external_input"
    assert amp.last_disable.startswith("disable failed")


def test_thorlabs_enable_still_refuses_without_sending() -> None:
    with expected_protocol(THORLABS_CONNECT) as port:
        amp = SerialAmplifier(_cfg(extensions=False), port_factory=port.factory())
        amp.connect()
        with pytest.raises(DeviceError) as e:
            amp.enable()
    assert e.value.code == "unsupported"


def test_extensions_disable_switches_the_stage_off_and_knows_it() -> None:
    script = [*EXT_CONNECT, (b"enable=0\r", b"*\r"),
              (b"xvoltage?\r", b"*[   0.0]\r"), (b"xmin?\r", b"*[ -30.0]\r"),
              (b"xmax?\r", b"*[ 150.0]\r"), (b"trip?\r", b"*[0]\r"), (b"gain?\r", b"*[  20.0]\r"),
              (b"ilimit?\r", b"*[0.300]\r"), (b"enable?\r", b"*[0]\r")]
    with expected_protocol(script) as port:
        amp = SerialAmplifier(_cfg(), port_factory=port.factory())
        amp.connect()
        assert amp.can_disable
        amp.disable()
        assert amp.last_disable == "output stage off (enable=0)"
        st = amp.state()
    assert st.enabled is False and st.output_v == 0.0
    assert isinstance(st, SerialAmplifierState)
    assert (st.enabled_known, st.tripped_known, st.can_disable) == (True, True, True)


@pytest.mark.parametrize("line,reply", [(b"xvoltage=0", b"*\r"), (b"XVOLTAGE=0.0", b"*\r"),
                                        (b"xvoltage=-0", b"*\r"),
                                        (b"xvoltage=50", b"!EXTERNAL_INPUT\r"),
                                        (b"xvoltage=200", b"!ARG_OUT_OF_RANGE\r")])
def test_twin_accepts_only_a_zero_set_voltage(line: bytes, reply: bytes) -> None:
    twin = AmplifierTwin(_cfg())
    assert twin.handle(line) == reply
    assert twin.zero_setpoints == (1 if reply == b"*\r" else 0)


def test_thorlabs_driver_against_the_twin_in_process() -> None:
    cfg = _cfg(extensions=False)
    twin = AmplifierTwin(cfg)
    port = HandlerPort(twin.handle, twin.terminator)
    amp = SerialAmplifier(cfg, port_factory=port.factory())
    amp.connect()
    twin.output_v = 60.0  # the DAQ still drives the external input
    with pytest.raises(DeviceFault) as e:
        amp.disable()
    assert e.value.code == "not_zeroed"
    twin.output_v = 0.0
    amp.disable()
    assert twin.zero_setpoints == 2 and twin.enabled  # set voltage zeroed, stage untouched
    assert port.requests == [b"id?", b"vlimit?", b"xvoltage=0", b"xvoltage?", b"xvoltage=0",
                             b"xvoltage?"]


def test_thorlabs_estop_through_the_served_rig_with_the_daq_driving() -> None:
    """The unchanged driver (Thorlabs set) on the rig's serial endpoint: while the DAQ holds the
    amplifier's input at 3 V the amplifier layer cannot zero the output and says so; once the
    DAQ layer has ramped the AO to 0 V, disable() reads 0 V back."""
    from drivers.config import RigConfig
    from drivers.daq_twin import TwinDaq
    from sim_device.rig import linear_factory
    from sim_device.server import ThreadedRig

    cfg = RigConfig()
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr, \
            TwinDaq(tr.endpoints, cfg) as daq:
        amp = SerialAmplifier(cfg.amplifier.model_copy(update={
            "url": f"socket://127.0.0.1:{tr.endpoints.amplifier_port}", "timeout_s": 2.0,
            "extensions": False}))
        amp.connect()
        try:
            daq.write_ao_v("ao0", 3.0)  # 60 V at the amplifier's output
            with pytest.raises(DeviceFault) as e:
                amp.disable()
            assert e.value.code == "not_zeroed"
            daq.safe_stop(ramp_s=0.05)
            amp.disable()
            assert abs(amp.state().output_v) <= 0.5
            assert amp.last_disable.startswith("set voltage 0 V (xvoltage=0), output reads")
        finally:
            amp.close()
