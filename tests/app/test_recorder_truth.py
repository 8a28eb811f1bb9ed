"""Ground-truth contact in the record: int8 (1 contact, 0 separated, -1 unknown), late truth by
sample index, the unknown count; reading old bool records; the pre-run disk check; the writer's
bounded memory."""

from __future__ import annotations

import subprocess
import sys
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest

import app.recorder as recorder_mod
from app.recorder import (
    CHUNK_ROWS,
    CONTACT_UNKNOWN,
    MAX_BUFFER_ROWS,
    RECORD_FIXED_BYTES,
    RunRecorder,
    check_free_space,
    contact_known,
    expected_record_bytes,
    read_run,
)

CHANNELS = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _block(first: int, n: int) -> dict[str, np.ndarray]:
    idx = np.arange(first, first + n, dtype=np.float64)
    return {"command_v": idx, "amplifier_v": 2 * idx, "displacement_um": -idx}


def _rec(path: Path, clock: FakeClock | None = None, sim: bool = True) -> RunRecorder:
    return RunRecorder(path, protocol_name="truth", channels=CHANNELS, sample_rate_hz=1000.0,
                       metadata={"protocol_kind": "staircase"}, sim=sim,
                       clock=clock or FakeClock())


def test_contact_is_int8_with_unknown_and_counted(tmp_path: Path) -> None:
    p = tmp_path / "r.h5"
    with _rec(p) as rec:
        rec.append(0, _block(0, 10), sim_contact=np.array([1, 0] * 5, dtype=bool))
        rec.append(10, _block(10, 10), sim_contact=np.array([1, 0, -1, -1, 1, 1, 0, -1, 1, 1],
                                                            dtype=np.int8))
        rec.append(20, _block(20, 5), sim_contact=CONTACT_UNKNOWN)  # truth not there (yet)
        assert rec.contact_unknown_samples == 3 + 5
        rec.finish("complete")
    run = read_run(p)
    assert run.sim is not None and run.contact is not None and run.contact_known is not None
    c = run.sim["contact"]
    assert c.dtype == np.int8
    np.testing.assert_array_equal(c[:10], [1, 0] * 5)
    np.testing.assert_array_equal(c[10:20], [1, 0, -1, -1, 1, 1, 0, -1, 1, 1])
    np.testing.assert_array_equal(c[20:], [-1] * 5)
    np.testing.assert_array_equal(run.contact_known, c != -1)
    assert run.sim["contact_unknown_samples"] == 8
    with h5py.File(p, "r") as f:
        ds = f["entry/sim/contact"]
        assert ds.dtype == np.int8 and ds.fillvalue == -1 and "unknown" in ds.attrs["values"]
        assert f["entry/sim"].attrs["contact_unknown_samples"] == 8
        assert f["entry/sim/contact_unknown_samples"][()] == 8


@pytest.mark.parametrize("bad,needle", [
    (np.array([0, 1, 2]), "values must be 1"),
    (np.array([0.0, 1.0, 1.0]), "dtype float64"),
    (np.ones(4, bool), "shape"),
])
def test_bad_contact_is_refused(tmp_path: Path, bad: np.ndarray, needle: str) -> None:
    with _rec(tmp_path / "b.h5") as rec, pytest.raises(ValueError, match=needle):
        rec.append(0, _block(0, 3), sim_contact=bad)


def test_late_truth_by_sample_index_in_buffer_on_disk_and_across_a_gap(tmp_path: Path) -> None:
    p = tmp_path / "late.h5"
    clock = FakeClock()
    rec = _rec(p, clock)
    rec.open()
    rec.append(0, _block(0, 100), sim_contact=CONTACT_UNKNOWN)
    clock.t += 1.0
    rec.append(100, _block(100, 100), sim_contact=CONTACT_UNKNOWN)  # flushed: 200 rows on disk
    assert rec.samples_flushed == 200
    rec.append(250, _block(250, 100), sim_contact=CONTACT_UNKNOWN)  # 50 lost: rows 200.. = 250..
    assert rec.samples_flushed == 200 and rec.contact_unknown_samples == 300
    # truth for samples 150..299: 150..199 on disk, 200..249 are the gap, 250..299 buffered
    truth = (np.arange(150, 300) % 2 == 0)
    rec.append_contact(150, truth)
    # a -1 in late truth keeps what the row holds
    rec.append_contact(150, np.full(10, -1, np.int8))
    rec.append_contact(0, np.zeros(10, np.int8))  # rows on disk, from the first block
    with pytest.raises(ValueError, match="past the last recorded sample"):
        rec.append_contact(340, np.ones(20, bool))
    assert rec.contact_unknown_samples == 300 - 50 - 50 - 10
    rec.finish("complete")
    run = read_run(p)
    assert run.sim is not None
    idx = run.data["sample_index"]
    c = run.sim["contact"]
    expect = np.full(idx.size, -1, np.int8)
    expect[:10] = 0
    sel = (idx >= 150) & (idx < 300)
    expect[sel] = (idx[sel] % 2 == 0).astype(np.int8)
    np.testing.assert_array_equal(c, expect)
    assert run.sim["contact_unknown_samples"] == int(np.count_nonzero(expect == -1)) == 190
    with h5py.File(p, "r") as f:
        assert f["entry/sim"].attrs["contact_unknown_samples"] == 190


def test_late_truth_older_than_the_segment_table_is_dropped(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(recorder_mod, "MAX_SEGMENTS", 2)
    with _rec(tmp_path / "s.h5") as rec:
        for k in range(4):  # four runs of indices (three gaps): only the last two are kept
            rec.append(k * 20, _block(k * 20, 10), sim_contact=CONTACT_UNKNOWN)
        rec.append_contact(0, np.ones(10, bool))
        assert rec.late_truth_dropped == 10
        rec.append_contact(60, np.ones(10, bool))
        assert rec.contact_unknown_samples == 30


def test_the_unknown_count_is_live_during_the_run(tmp_path: Path) -> None:
    p = tmp_path / "live.h5"
    clock = FakeClock()
    rec = _rec(p, clock)
    rec.open()
    rec.append(0, _block(0, 50), sim_contact=CONTACT_UNKNOWN)
    clock.t += 1.0
    rec.append(50, _block(50, 50), sim_contact=np.ones(50, bool))  # flushes 100 rows
    code = ("import sys, h5py; f = h5py.File(sys.argv[1], 'r', libver='latest', swmr=True); "
            "d = f['entry/sim/contact_unknown_samples']; d.refresh(); print(int(d[()]))")
    seen = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True,
                          timeout=60, check=True).stdout.strip()
    assert seen == "50"
    live = read_run(p)
    assert live.sim is not None and live.sim["contact_unknown_samples"] == 50
    rec.append_contact(0, np.zeros(50, bool))  # rows on disk: written, flushed on poll
    clock.t += 1.0
    rec.poll()
    seen = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True,
                          timeout=60, check=True).stdout.strip()
    assert seen == "0"
    rec.close()


def test_an_old_bool_record_still_reads(tmp_path: Path) -> None:
    p = tmp_path / "old.h5"
    with _rec(p) as rec:
        rec.append(0, _block(0, 6), sim_contact=np.ones(6, bool))
    with h5py.File(p, "r+") as f:  # the format before int8: bool contact, no unknown count
        g = f["entry/sim"]
        del g["contact"], g["contact_unknown_samples"]
        del g.attrs["contact_unknown_samples"]
        g.create_dataset("contact", data=np.array([1, 1, 0, 0, 1, 0], bool), maxshape=(None,),
                         chunks=(64,))
    run = read_run(p)
    assert run.sim is not None
    np.testing.assert_array_equal(run.sim["contact"], [1, 1, 0, 0, 1, 0])
    assert run.sim["contact"].dtype == np.int8 and run.sim["contact_known"].all()
    assert run.sim["contact_unknown_samples"] == 0
    assert contact_known(np.array([True, False])).all()
    np.testing.assert_array_equal(contact_known(np.array([1, -1, 0], np.int8)), [True, False, True])


def test_rows_past_samples_written_are_never_read(tmp_path: Path) -> None:
    """A writer that hit a full disk can leave datasets resized past what it flushed."""
    p = tmp_path / "clamp.h5"
    rec = _rec(p)
    rec.open()
    rec.append(0, _block(0, 40), sim_contact=np.ones(40, bool))
    rec.close()
    with h5py.File(p, "r+") as f:
        for name in f["entry/data"]:
            f["entry/data"][name].resize((50,))
        f["entry/sim/contact"].resize((50,))
    run = read_run(p)
    assert run.data["sample_index"].size == 40 and run.sim is not None
    assert run.sim["contact"].size == 40


def test_expected_record_bytes_matches_a_real_record(tmp_path: Path) -> None:
    for n, sim in ((1, True), (CHUNK_ROWS + 1, False), (300_000, True)):
        p = tmp_path / f"size{n}{sim}.h5"
        clock = FakeClock()
        with _rec(p, clock, sim=sim) as rec:
            for a in range(0, n, 10_000):
                m = min(10_000, n - a)
                rec.append(a, _block(a, m), sim_contact=np.ones(m, bool) if sim else None)
                clock.t += 1.0
            for kind in ("separation", "fault", "operator", "other"):
                rec.add_event(kind, 0.0, 0.1, 1.0, "x" * 200)
            rec.finish("complete", analysis={"a_um": 1.0})
        size = p.stat().st_size
        expected = expected_record_bytes(n, CHANNELS, sim)
        rows = -(-n // CHUNK_ROWS) * CHUNK_ROWS * (41 if sim else 40)
        assert rows < size <= expected, (n, sim, size, expected)
        assert expected - size < RECORD_FIXED_BYTES
    assert expected_record_bytes(0, CHANNELS, True) == RECORD_FIXED_BYTES
    # the figure in the docs: 41 B per row with the sim contact
    assert expected_record_bytes(100 * CHUNK_ROWS, CHANNELS, True) == \
        100 * CHUNK_ROWS * 41 + RECORD_FIXED_BYTES


def test_check_free_space_names_both_sizes(tmp_path: Path) -> None:
    out = tmp_path / "not" / "yet" / "there"
    ok = check_free_space(out, 1000, CHANNELS, sim=True)
    assert ok.ok and ok.needed_bytes == int(np.ceil(expected_record_bytes(1000, CHANNELS, True) * 1.1))
    assert ok.free_bytes > 0
    assert ok.message.startswith("record needs about 4.1 MB, --out ") and " free" in ok.message
    huge = check_free_space(out, 10**13, CHANNELS, sim=False)
    assert not huge.ok and "not enough" in huge.message
    assert " TB, --out " in huge.message
    with pytest.raises(ValueError):
        check_free_space(out, 10, CHANNELS, sim=False, margin=0.5)


def test_memory_is_bounded_by_the_row_buffer(tmp_path: Path) -> None:
    """A long run (and one block larger than the buffer) holds at most MAX_BUFFER_ROWS rows."""
    clock = FakeClock()  # the clock never advances: only a full buffer makes it flush
    rec = _rec(tmp_path / "mem.h5", clock)
    rec.open()
    buffers = {k: id(v) for k, v in rec._buf.items()}
    first = 0
    tracemalloc.start()
    try:
        big = 3 * MAX_BUFFER_ROWS + 17
        rec.append(first, _block(first, big), sim_contact=np.ones(big, bool))
        first += big
        tracemalloc.reset_peak()
        base, _ = tracemalloc.get_traced_memory()
        for _ in range(200):
            rec.append(first, _block(first, 5000), sim_contact=np.ones(5000, bool))
            first += 5000
            assert rec._buffered_rows <= MAX_BUFFER_ROWS
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert {k: id(v) for k, v in rec._buf.items()} == buffers  # the same preallocated arrays
    assert now - base < 1_000_000  # 1.2 M rows later: nothing kept per sample
    # the peak is one block of inputs plus one write's temporaries (bounded by the buffer)
    assert peak - base < 3 * MAX_BUFFER_ROWS * 8 + 5000 * 8 * 8
    assert len(rec._seg_first) == 1  # no gap: one run of indices
    rec.close()
    assert read_run(tmp_path / "mem.h5").data["sample_index"].size == rec.samples_flushed


def test_the_report_draws_only_known_separations(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from matplotlib.figure import Figure

    import app.report as report_mod

    p = tmp_path / "plot.h5"
    with _rec(p) as rec:
        rec.append(0, _block(0, 30), sim_contact=np.array([1] * 10 + [0] * 10 + [-1] * 10, np.int8))
        rec.finish("complete")
    run = read_run(p)
    drawn: list[tuple[str, int]] = []
    save = report_mod._save

    def spy(fig: Figure, path: Path) -> Path:
        for ax in fig.axes:
            for line in ax.get_lines():
                drawn.append((str(line.get_label()), int(np.size(line.get_xdata()))))
        return save(fig, path)

    monkeypatch.setattr(report_mod, "_save", spy)
    assert report_mod.plot_traces(run, tmp_path / "t.png").stat().st_size > 0
    marks = dict(drawn)
    assert marks["no contact (sim ground truth)"] == 10  # the known 0s only, never the -1s
    assert marks["ground truth unknown"] == 10
