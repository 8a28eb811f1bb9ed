"""The live-data path without a screen: ring buffer, decimation, braille packing, form specs."""

from __future__ import annotations

from typing import Annotated

import numpy as np
import pytest
from pydantic import BaseModel, Field
from pydantic_core import ValidationError

from app.protocols import Square, Staircase
from app.tui.form import field_specs, format_error
from app.tui.live import LiveBuffer, minmax_columns
from app.tui.plot import encode, envelope_mask

from .fakes import LiveBlock, SeparationEvent


def _block(i0: int, n: int, fs: float = 1000.0, events: list[object] | None = None) -> LiveBlock:
    idx = np.arange(i0, i0 + n)
    return LiveBlock(i0, idx / fs, idx * 1.0, idx * 2.0, idx * 3.0, list(events or []))


def test_ring_keeps_the_newest_samples_in_order_and_never_grows() -> None:
    buf = LiveBuffer(capacity_samples=1000, loop_points=100, loop_rate_hz=100.0)
    nbytes = buf.nbytes
    for k in range(0, 10_000, 333):  # block size not dividing the capacity: wrap-around
        buf.push(_block(k, 333))
    snap = buf.snapshot(window_s=1e9)
    assert buf.nbytes == nbytes
    assert snap.time_s.size == 1000
    last = 9990 + 333 - 1  # the last block pushed started at 9990
    np.testing.assert_array_equal(snap.command_v, np.arange(last - 999, last + 1) * 1.0)
    np.testing.assert_array_equal(snap.displacement_um, snap.command_v * 3.0)
    assert snap.samples_total == 31 * 333
    # The loop keeps ~loop_rate_hz points per second of data (1 kS/s -> every 10th sample).
    assert np.all(np.diff(snap.loop_amplifier_v) == 20.0)


def test_snapshot_window_selects_seconds_of_data() -> None:
    buf = LiveBuffer(capacity_samples=10_000)
    buf.push(_block(0, 5000, fs=1000.0))
    snap = buf.snapshot(window_s=2.0)
    assert snap.time_s.size == 2000
    assert snap.time_s[-1] == pytest.approx(4.999)


def test_events_are_kept_once_per_event_id() -> None:
    buf = LiveBuffer(capacity_samples=100)
    onset = SeparationEvent(1.0, None, 0.5)
    onset_d = {"start_s": 1.0, "end_s": None, "severity": 0.5, "event_id": 7}
    done_d = {"start_s": 1.0, "end_s": 1.2, "severity": 0.9, "event_id": 7}
    buf.push(_block(0, 10, events=[onset_d]))
    buf.push(_block(10, 10, events=[done_d, onset]))
    events = buf.snapshot().events
    assert buf.events_total == 2  # event 7 (onset, then completed) and one without an id
    assert events[0].end_s == pytest.approx(1.2) and events[0].severity == pytest.approx(0.9)
    assert [e.start_s for e in buf.take_new_events()] == [1.0, 1.0]
    assert buf.take_new_events() == []


def test_minmax_columns_matches_a_naive_loop() -> None:
    rng = np.random.default_rng(3)
    x = np.sort(rng.uniform(0.0, 10.0, 5000))
    y = rng.normal(0.0, 1.0, x.size)
    cols, ((lo, hi),) = minmax_columns(x, (y,), 0.0, 10.0, 37)
    col_of = np.minimum((x / 10.0 * 37).astype(int), 36)
    expect = sorted(set(col_of.tolist()))
    assert cols.tolist() == expect
    for c, a, b in zip(cols, lo, hi, strict=True):
        assert a == y[col_of == c].min() and b == y[col_of == c].max()


def test_envelope_keeps_a_single_sample_spike() -> None:
    x = np.arange(100_000) / 1e5
    y = np.zeros_like(x)
    y[54_321] = 1.0  # one sample in 100 000
    cols, ((lo, hi),) = minmax_columns(x, (y,), 0.0, 1.0, 40)
    mask = envelope_mask(cols, lo, hi, 0.0, 1.0, 40, 16)
    assert mask[0].any()  # the top row: the spike survived decimation
    assert mask[0, 21]  # in its column (54 321 / 100 000 × 40 = 21.7)


def test_braille_packing_of_known_dots() -> None:
    mask = np.zeros((4, 2), dtype=bool)
    assert encode(mask)[0, 0] == 0
    mask[0, 0] = mask[3, 1] = True  # dots 1 and 8
    assert encode(mask)[0, 0] == 0x01 | 0x80


def test_form_specs_read_the_protocols_ranges() -> None:
    specs = {s.name: s for s in field_specs(Square)}
    assert "kind" not in specs
    f = specs["frequency_hz"]
    assert (f.low, f.high, f.unit, f.kind) == (0.1, 2000.0, "Hz", "float")
    assert specs["cycles"].kind == "int"
    stair = {s.name: s for s in field_specs(Staircase)}
    assert stair["v_max_v"].range_text() == "[0, 150] V"


def test_form_specs_read_annotated_bounds_and_format_errors() -> None:
    class M(BaseModel):
        drive_hz: Annotated[float, Field(gt=0.0, le=500.0)] = 10.0

    spec = field_specs(M)[0]
    assert spec.range_text() == "(0, 500] Hz"
    with pytest.raises(ValidationError) as info:
        M.model_validate({"drive_hz": "700"})
    err = dict(info.value.errors()[0])
    assert format_error(spec, err) == "Value of 700 is not in range (0, 500] Hz"
