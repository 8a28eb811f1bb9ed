"""Wire protocol: round trips, and every kind of malformed message becomes a WireError."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import wire


def test_request_round_trip_with_array() -> None:
    arr = np.linspace(0.0, 5.0, 1001).reshape(-1, 1)
    msg = wire.with_arrays(wire.DaqLoadWaveform(id=7, session="s", append=True), [arr])
    frames = [bytes(f) for f in wire.encode(msg, [arr])]
    assert frames[0] == b"daq.load_waveform"
    name, header, arrays = wire.decode(frames)
    assert name == "daq.load_waveform" and isinstance(header, wire.DaqLoadWaveform)
    assert header.id == 7 and header.append is True
    np.testing.assert_array_equal(arrays[0], arr)


def test_codes_round_trip_is_exact_on_the_grid() -> None:
    from drivers.interfaces import ChannelRange

    r = ChannelRange(-10.0, 10.0, 12)
    codes = np.arange(4096, dtype=np.uint16)
    volts = wire.codes_to_volts(codes, r.low_v, r.lsb_v)
    np.testing.assert_array_equal(wire.volts_to_codes(volts, r), codes)
    # beyond the rails the converter saturates at its end codes
    assert wire.volts_to_codes(np.array([-12.0, 12.0]), r).tolist() == [0, 4095]


def _frames(type_: bytes, header: dict[str, object], *arrays: bytes) -> list[bytes]:
    return [type_, json.dumps(header).encode(), *arrays]


@pytest.mark.parametrize("frames,code", [
    ([b"daq.status"], wire.E_MALFORMED),
    (_frames(b"no.such", {"v": 1, "id": 1}), wire.E_UNKNOWN),
    (_frames(b"daq.status", {"v": 2, "id": 1}), wire.E_VERSION),
    (_frames(b"daq.status", {"v": 1, "id": 1, "extra": 1}), wire.E_MALFORMED),
    (_frames(b"daq.write_ao", {"v": 1, "id": 1, "channel": "ao0"}), wire.E_MALFORMED),
    ([b"daq.status", b"{not json"], wire.E_MALFORMED),
    ([b"\xff\xfe", b"{}"], wire.E_MALFORMED),
    (_frames(b"daq.load_waveform", {"v": 1, "id": 3, "arrays": [{"dtype": "<f8", "shape": [4, 1]}]},
             b"\x00" * 8), wire.E_MALFORMED),
    (_frames(b"daq.load_waveform", {"v": 1, "id": 3, "arrays": [{"dtype": "O", "shape": [1]}]},
             b"\x00" * 8), wire.E_MALFORMED),
    (_frames(b"daq.status", {"v": 1, "id": 1}, b"stray"), wire.E_MALFORMED),
    ([b"daq.status", b" " * (wire.MAX_HEADER_BYTES + 1)], wire.E_OVERSIZED),
])
def test_malformed_messages_are_refused_with_a_code(frames: list[bytes], code: str) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.decode(frames)
    assert info.value.code == code


def test_error_keeps_the_request_id_when_it_can() -> None:
    with pytest.raises(wire.WireError) as info:
        wire.decode(_frames(b"daq.write_ao", {"v": 1, "id": 42, "channel": "ao0", "voltage_v": "x"}))
    assert info.value.request_id == 42


@given(st.lists(st.binary(max_size=200), min_size=0, max_size=5))
def test_decode_never_raises_anything_but_wire_error(frames: list[bytes]) -> None:
    try:
        wire.decode(frames)
    except wire.WireError as err:
        assert err.code in {wire.E_MALFORMED, wire.E_UNKNOWN, wire.E_VERSION, wire.E_OVERSIZED}


@given(st.sampled_from(sorted(wire.REQUESTS)), st.dictionaries(
    st.sampled_from(["v", "id", "channel", "voltage_v", "kind", "append", "ramp_s", "x"]),
    st.one_of(st.integers(-5, 2**64), st.floats(allow_nan=True), st.text(max_size=10), st.none(),
              st.booleans()), max_size=6))
def test_fuzzed_headers_of_known_types_are_refused_or_valid(name: str, header: dict[str, object]) -> None:
    frames = [name.encode(), json.dumps(header).encode()]
    try:
        got, msg, _ = wire.decode(frames)
    except wire.WireError:
        return
    assert got == name and msg.v == wire.PROTOCOL_VERSION


def test_empty_arrays_travel_too() -> None:
    arr = np.empty((0, 2), dtype=np.uint16)
    msg = wire.with_arrays(wire.Ok(id=1), [arr])
    _, _, arrays = wire.decode([bytes(f) for f in wire.encode(msg, [arr])])
    assert arrays[0].shape == (0, 2)
