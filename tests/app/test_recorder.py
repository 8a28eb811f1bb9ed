"""The HDF5 run recorder: layout, units, metadata, flushing, SWMR reading, validation."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.recorder import RecorderError, RecordUnreadable, RunRecorder, read_run

CHANNELS = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}
META = {
    "rig_config": {"daq": {"sample_rate_hz": 10000.0}},
    "stage_config": {"stage": {"mass_kg": 0.093}},
    "protocol_config": {"kind": "staircase", "v_max": 100.0},
    "offset_mm": 3.5,
    "preload": {"preload_n": 10.0, "uncertainty_n": 2.5, "method": "nut_factor",
                "readings_nm": [0.0071, 0.0069, 0.0072]},
    "software_version": "9.9.9-test",
    "operator": "tester",
    "protocol_kind": "staircase",
    "segments": [[0, "up"], [600, "down"]],
    "extra_key": {"anything": [1, 2, 3]},
}


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _block(first: int, n: int) -> dict[str, np.ndarray]:
    idx = np.arange(first, first + n, dtype=np.float64)
    return {"command_v": idx * 0.5, "amplifier_v": idx * 10.0, "displacement_um": idx * 0.25}


def _recorder(path: Path, clock: FakeClock | None = None, sim: bool = True,
              **kw: object) -> RunRecorder:
    return RunRecorder(path, protocol_name="stair-1", channels=CHANNELS, sample_rate_hz=1000.0,
                       metadata=META, sim=sim, clock=clock or FakeClock(), **kw)  # type: ignore[arg-type]


def test_round_trip_layout_units_metadata(tmp_path: Path) -> None:
    p = tmp_path / "run.h5"
    clock = FakeClock()
    with _recorder(p, clock) as rec:
        for k in range(12):
            rec.append(k * 100, _block(k * 100, 100), sim_contact=np.arange(100) % 3 != 0)
            clock.t += 0.1
        rec.add_event("separation", 0.25, 0.31, 0.8, "contact force < 0")
        rec.add_event("custom_thing", 0.5, 0.5, 0.0, "x" * 400)
        rec.finish("complete", analysis={"max_displacement_um": np.float64(150.5),
                                         "amplitudes_um": np.array([3.0, 2.0]),
                                         "half_power_hz": [200.0, float("nan")],
                                         "fit": {"fnf_hz": 214.2}},
                   sim_truth={"true_preload_n": 9.75})
    run = read_run(p)
    assert run.status == "complete" and not run.live
    assert run.protocol == "stair-1" and run.protocol_kind == "staircase"
    n = 1200
    np.testing.assert_array_equal(run.data["sample_index"], np.arange(n))
    np.testing.assert_allclose(run.data["time_s"], np.arange(n) / 1000.0)
    np.testing.assert_allclose(run.data["amplifier_v"], np.arange(n) * 10.0)
    np.testing.assert_allclose(run.data["displacement_um"], np.arange(n) * 0.25)
    assert run.units == {"sample_index": "1", "time_s": "s", **CHANNELS}
    assert run.metadata["preload"]["readings_nm"] == META["preload"]["readings_nm"]  # type: ignore[index]
    assert run.metadata["extra_key"] == {"anything": [1, 2, 3]}
    assert run.attrs["software_version"] == "9.9.9-test"
    assert run.attrs["samples"] == n
    assert run.analysis == {"max_displacement_um": 150.5, "amplitudes_um": [3.0, 2.0],
                            "half_power_hz": [200.0, None], "fit": {"fnf_hz": 214.2}}
    assert run.sim is not None and run.sim["true_preload_n"] == pytest.approx(9.75)
    np.testing.assert_array_equal(run.sim["contact"], np.tile(np.arange(100) % 3 != 0, 12))
    kinds = [e["kind"] for e in run.events]
    assert kinds == ["separation", "custom_thing"]
    assert run.events[0]["end_s"] == pytest.approx(0.31)
    assert run.events[1]["detail"].endswith("[cut]")
    with h5py.File(p, "r") as f:  # a finished file opens plainly, too
        e = f["entry"]
        assert e.attrs["NX_class"] == "NXentry" and e.attrs["status"] == "complete"
        assert e["data"].attrs["NX_class"] == "NXdata"
        assert e["data"].attrs["signal"] == "displacement_um"
        assert e["data"].attrs["axes"] == "time_s"
        assert e["data/displacement_um"].attrs["units"] == "um"
        assert e["sample"].attrs["NX_class"] == "NXsample"
        assert e["sample/offset_mm"][()] == 3.5 and e["sample/offset_mm"].attrs["units"] == "mm"
        assert e["sample/preload_uncertainty_n"][()] == 2.5
        np.testing.assert_allclose(e["sample/torque_readings_nm"][:], [0.0071, 0.0069, 0.0072])
        assert json.loads(e["config/rig_json"][()]) == META["rig_config"]
        assert json.loads(e["config/protocol_json"][()]) == META["protocol_config"]
        assert e["analysis/max_displacement_um"][()] == 150.5
        assert e["analysis/max_displacement_um"].attrs["units"] == "um"
        assert e["analysis/fit/fnf_hz"][()] == 214.2
        hp = e["analysis/half_power_hz"][:]
        assert hp[0] == 200.0 and np.isnan(hp[1]) and e["analysis/half_power_hz"].attrs["units"] == "Hz"
        assert e["data/displacement_um"].chunks is not None
        assert e["data/displacement_um"].maxshape == (None,)
        assert list(e["segments"]["index"]) == [0, 600]


def test_flush_follows_the_injected_clock_and_block_size(tmp_path: Path) -> None:
    clock = FakeClock()
    rec = _recorder(tmp_path / "f.h5", clock, sim=False, flush_interval_s=0.5)
    rec.open()
    rec.append(0, _block(0, 100))
    assert rec.samples_flushed == 0  # buffered, not yet due
    clock.t += 0.49
    rec.append(100, _block(100, 100))
    assert rec.samples_flushed == 0
    clock.t += 0.02
    rec.append(200, _block(200, 100))
    assert rec.samples_flushed == 300
    rec.append(300, _block(300, 50))
    rec.poll()  # nothing due yet
    assert rec.samples_flushed == 300
    clock.t += 0.5
    rec.poll()  # no new block arrived (a pause), but the interval passed: flushed
    assert rec.samples_flushed == 350
    rec.close()
    run = read_run(tmp_path / "f.h5")
    assert run.status == "incomplete" and run.data["sample_index"].shape == (350,)


def test_exception_in_block_aborts_with_reason(tmp_path: Path) -> None:
    p = tmp_path / "a.h5"
    with pytest.raises(RuntimeError), _recorder(p, sim=False) as rec:
        rec.append(0, _block(0, 50))
        raise RuntimeError("amplifier tripped")
    run = read_run(p)
    assert run.status == "aborted"
    assert "amplifier tripped" in run.attrs["abort_reason"]
    assert run.data["displacement_um"].shape == (50,)
    assert run.attrs["end_time"] >= run.attrs["start_time"]


def test_gap_is_recorded_and_overlap_refused(tmp_path: Path) -> None:
    p = tmp_path / "g.h5"
    with _recorder(p, sim=False) as rec:
        rec.append(0, _block(0, 100))
        rec.append(150, _block(150, 100))  # 50 samples lost
        with pytest.raises(ValueError, match="overlaps"):
            rec.append(200, _block(200, 10))
        rec.finish("complete")
    run = read_run(p)
    gaps = [e for e in run.events if e["kind"] == "gap"]
    assert len(gaps) == 1 and gaps[0]["severity"] == 50.0
    assert gaps[0]["start_s"] == pytest.approx(0.1) and gaps[0]["end_s"] == pytest.approx(0.15)
    assert run.data["sample_index"][99] == 99 and run.data["sample_index"][100] == 150


@pytest.mark.parametrize("kwargs,needle", [
    ({"sample_rate_hz": -5.0}, "sample_rate_hz"),
    ({"flush_interval_s": 2.0}, "flush_interval_s"),
    ({"channels": {"command_v": "V", "displacement_um": "um"}}, "amplifier_v"),
    ({"channels": {**CHANNELS, "time_s": "s"}}, "reserved"),
    ({"metadata": {**META, "offset_mm": 9.0}}, "offset_mm"),
    ({"metadata": {**META, "preload": {"preload_n": -1.0, "uncertainty_n": 1.0}}}, "preload_n"),
])
def test_bad_arguments_are_refused_with_the_value(tmp_path: Path, kwargs: dict[str, object],
                                                  needle: str) -> None:
    args: dict[str, object] = {"protocol_name": "x", "channels": CHANNELS, "sample_rate_hz": 1e3,
                               "metadata": META, "sim": False, **kwargs}
    with pytest.raises(ValueError, match=needle):
        RunRecorder(tmp_path / "x.h5", **args)  # type: ignore[arg-type]


def test_bad_appends_and_misuse(tmp_path: Path) -> None:
    p = tmp_path / "m.h5"
    rec = _recorder(p, sim=True)
    rec.open()
    with pytest.raises(ValueError, match="sim_contact is required"):
        rec.append(0, _block(0, 10))
    with pytest.raises(ValueError, match="do not match"):
        rec.append(0, {"command_v": np.zeros(3)}, sim_contact=np.ones(3, bool))
    bad = _block(0, 10)
    bad["amplifier_v"] = np.zeros(9)
    with pytest.raises(ValueError, match="same length"):
        rec.append(0, bad, sim_contact=np.ones(10, bool))
    with pytest.raises(ValueError, match="before start_s"):
        rec.add_event("separation", 1.0, 0.5, 1.0, "")
    with pytest.raises(ValueError, match="status"):
        rec.finish("incomplete")
    assert rec.status == "incomplete"
    rec.finish("aborted", abort_reason="operator stop")
    assert rec.status == "aborted" and rec.finished
    with pytest.raises(RecorderError, match="after finish"):
        rec.append(10, _block(10, 10), sim_contact=np.ones(10, bool))
    with pytest.raises(RecorderError, match="exists"):
        _recorder(p).open()
    assert read_run(p).attrs["abort_reason"] == "operator stop"


READER = r"""
import json, sys
from app.recorder import read_run
r = read_run(sys.argv[1])
print(json.dumps({"status": r.status, "n": int(r.data["sample_index"].shape[0]),
                  "last": float(r.data["displacement_um"][-1]) if r.data["sample_index"].size else None,
                  "events": len(r.events), "live": r.live}))
"""


def _read_in_other_process(path: Path) -> dict[str, object]:
    out = subprocess.run([sys.executable, "-c", READER, str(path)], capture_output=True,
                         text=True, timeout=60, check=True)
    return json.loads(out.stdout)  # type: ignore[no-any-return]


def test_a_reader_in_another_process_sees_the_run_live(tmp_path: Path) -> None:
    p = tmp_path / "live.h5"
    clock = FakeClock()
    rec = _recorder(p, clock, sim=False, flush_interval_s=0.5)
    rec.open()
    rec.append(0, _block(0, 1000))
    clock.t += 0.6
    rec.append(1000, _block(1000, 1000))  # flushes 2000 rows
    rec.add_event("separation", 0.1, 0.2, 1.0, "seen")
    rec.append(2000, _block(2000, 500))  # buffered only
    seen = _read_in_other_process(p)
    assert seen == {"status": "incomplete", "n": 2000, "last": 1999 * 0.25, "events": 0,
                    "live": True}
    rec.finish("complete")
    done = _read_in_other_process(p)
    assert done == {"status": "complete", "n": 2500, "last": 2499 * 0.25, "events": 1,
                    "live": False}


ATTR_READER = r"""
import sys, h5py
f = h5py.File(sys.argv[1], "r", libver="latest", swmr=True)
print("open", flush=True)
sys.stdin.readline()
f["x"].refresh(); f["status"].refresh()
try:
    attr = f.attrs["status"]
except OSError:  # HDF5 2.0: "len not positive after adjustment for EOA"
    attr = "unreadable"
print(attr, f["x"].shape[0], f["status"][()].decode(), flush=True)
"""


def test_swmr_rule_attribute_changes_are_invisible_to_a_live_reader(tmp_path: Path) -> None:
    """Pins the rule the recorder follows (h5py 3.16 / HDF5 2.0): under SWMR the writer may
    modify an attribute without error, but a reader that is already open does not see the new
    value (it reads a stale value or fails with OSError), while a fixed-size dataset written and
    refreshed is seen. Hence the live status is a dataset and attributes are set after SWMR."""
    p = tmp_path / "rule.h5"
    f = h5py.File(p, "w", libver="latest")
    f.attrs["status"] = "incomplete"
    x = f.create_dataset("x", shape=(0,), maxshape=(None,), chunks=(64,), dtype="f8")
    s = f.create_dataset("status", data=np.bytes_(b"incomplete"), dtype="S16")
    f.swmr_mode = True
    reader = subprocess.Popen([sys.executable, "-c", ATTR_READER, str(p)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout is not None and reader.stdin is not None
        assert reader.stdout.readline().strip() == "open"
        x.resize((10,))
        x[:] = 1.0
        f.attrs["status"] = "complete"  # accepted by the writer ...
        s[()] = b"complete"
        f.flush()
        reader.stdin.write("\n")
        reader.stdin.flush()
        attr_seen, n_seen, ds_seen = reader.stdout.readline().split()
    finally:
        reader.wait(timeout=30)
        f.close()
    assert (n_seen, ds_seen) == ("10", "complete")  # datasets: seen after refresh
    assert attr_seen in {"incomplete", "unreadable"}  # ... never the new attribute value


HOLDER = r"""
import sys, h5py
f = h5py.File(sys.argv[1], "r+")  # a plain writer: holds the file's lock
print("locked", flush=True)
sys.stdin.readline()
f.close()
print("released", flush=True)
"""


def test_read_run_waits_for_a_writer_lock_then_reads(tmp_path: Path) -> None:
    import threading

    p = tmp_path / "locked.h5"
    with _recorder(p, sim=False) as rec:
        rec.append(0, _block(0, 10))
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(p)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdin is not None
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RecordUnreadable, match="unable to lock") as err:
            read_run(p, lock_wait_s=0.0)
        assert isinstance(err.value, OSError)
        got: list[object] = []
        reader = threading.Thread(target=lambda: got.append(read_run(p, lock_wait_s=60.0)))
        reader.start()
        holder.stdin.write("\n")
        holder.stdin.flush()
        assert holder.stdout.readline().strip() == "released"
        reader.join(timeout=60)
    finally:
        holder.wait(timeout=30)
    assert len(got) == 1 and got[0].data["sample_index"].size == 10  # type: ignore[attr-defined]


def test_a_foreign_hdf5_file_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "foreign.h5"
    with h5py.File(p, "w", libver="latest") as f:
        f.create_dataset("x", data=[1, 2, 3])
    with pytest.raises(RecordUnreadable, match="not a stagelab run record"):
        read_run(p)
