"""Headers are validated strictly on the wire: no type coercion of what a peer sent."""

from __future__ import annotations

import json

import pytest

from drivers import wire


def _frames(header: dict) -> list[bytes]:
    return [b"hello", json.dumps(header).encode()]


def test_a_well_typed_hello_decodes() -> None:
    good = json.loads(bytes(wire.encode(wire.Hello(id=3, client="t"))[1]))
    name, header, _ = wire.decode(_frames(good))
    assert name == "hello" and header.id == 3


@pytest.mark.parametrize("field,value", [
    ("v", str(wire.PROTOCOL_VERSION)),   # "1" is not the version 1
    ("id", "3"),                          # a numeric string is not a request id
    ("id", 3.0),                          # nor is a float
    ("want_control", "true"),             # nor is "true" a bool
    ("want_control", 1),
])
def test_coercible_but_wrong_types_are_refused(field: str, value: object) -> None:
    header = json.loads(bytes(wire.encode(wire.Hello(id=3, client="t"))[1]))
    header[field] = value
    with pytest.raises(wire.WireError) as exc:
        wire.decode(_frames(header))
    assert exc.value.code in {wire.E_MALFORMED, wire.E_VERSION}
