"""A full disk (or a file-size limit, a quota, an I/O error) is an ordinary error for the recorder.

The child process records under RLIMIT_FSIZE with SIGXFSZ ignored, so HDF5's writes fail with
EFBIG as they would with ENOSPC on a full disk; a variant fills a real 3 MB tmpfs when this
machine lets us mount one. Before the fix such a run ended in a flood of h5py "Exception
ignored" tracebacks and a segmentation fault (rc 139): HDF5 2.0 retried the failed writes on
every object close and crashed in H5F__dest -> H5D_flush_all when the file's last object was
closed. Now: one RecordWriteError, no further h5py write call, a clean exit, and a file that
reads "incomplete" with the rows flushed before the failure (or RecordUnreadable).
"""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app.recorder import RecordUnreadable, read_run

ROOT = Path(__file__).resolve().parents[2]

CHILD = r"""
import json, resource, signal, sys
from pathlib import Path
import h5py
import numpy as np
from app.recorder import RecordWriteError, RunRecorder

path, limit, block = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
mode = sys.argv[4] if len(sys.argv) > 4 else ""
phase2 = mode in ("phase2", "phase2limit")
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
if limit:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


class Clock:
    t = 0.0

    def __call__(self):
        return self.t


clock = Clock()
channels = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}
rec = RunRecorder(path, protocol_name="full-disk", channels=channels, sample_rate_hz=10000.0,
                  metadata={"protocol_kind": "staircase"}, sim=True, flush_interval_s=0.5,
                  clock=clock)


def block_at(first):
    idx = np.arange(first, first + block, dtype=np.float64)
    return {"command_v": idx, "amplifier_v": 2.0 * idx, "displacement_um": -idx}


err = None
first = 0
if mode == "phase2":  # the disk fills while the final attributes are set (status flushed)
    import app.recorder as r

    def full(*a, **k):
        raise OSError(28, "No space left on device (errno = 28, injected)")

    r._write_analysis_datasets = full
try:
    rec.open()
    for k in range(100000):
        rec.append(first, block_at(first), sim_contact=(np.arange(first, first + block) % 5) != 0)
        if k % 4 == 0:
            rec.add_event("separation", first / 1e4, first / 1e4 + 1e-3, 1.0, f"at {first}")
        first += block
        clock.t += 0.6  # every append is due for a flush
        if phase2 and first >= 20 * block:
            break
    if mode == "phase2limit":  # room for the last rows and the status, not for the attributes
        room = path.stat().st_size + 200_000
        resource.setrlimit(resource.RLIMIT_FSIZE, (room, room))
    res = rec.finish("complete", analysis={"x_um": 1.0})
except RecordWriteError as exc:
    err = exc
print("ERROR " + str(err), flush=True)
assert err is not None and rec.write_error is err

# From here on the recorder must not call h5py's write paths again.
calls = []


def spy(name, orig):
    def wrapper(*a, **k):
        calls.append(name)
        return orig(*a, **k)
    return wrapper


for cls, names in ((h5py.Dataset, ("__setitem__", "resize")),
                   (h5py.File, ("flush", "close", "__init__"))):
    for n in names:
        setattr(cls, n, spy(f"{cls.__name__}.{n}", getattr(cls, n)))
rec.append(first, block_at(first), sim_contact=np.ones(block, bool))
rec.append_contact(0, np.ones(3, bool))
rec.add_event("fault", 0.0, 0.0, 0.0, "after the error")
rec.flush()
rec.poll()
res = rec.finish("aborted", abort_reason="disk full")
rec.close()
with rec:
    pass
print("RESULT " + json.dumps({
    "errno": err.errno, "reason": err.reason, "kept": err.kept_samples, "path": str(err.path),
    "status_written": err.status_written, "calls": calls, "finish_status": res.status,
    "finish_status_written": res.status_written, "finish_samples": res.samples,
    "same_error": res.write_error is err, "rec_status": rec.status,
    "samples_flushed": rec.samples_flushed, "block": block}), flush=True)
"""


def _run_child(tmp: Path, out: Path, limit: int, block: int, *extra: str
               ) -> tuple[subprocess.CompletedProcess[str], dict[str, object], str]:
    script = tmp / "full_disk_child.py"
    script.write_text(CHILD)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(script), str(out), str(limit), str(block), *extra],
                          capture_output=True, text=True, timeout=120, env=env)
    lines = proc.stdout.splitlines()
    error = next((ln[6:] for ln in lines if ln.startswith("ERROR ")), "")
    result: dict[str, object] = next(
        (json.loads(ln[7:]) for ln in lines if ln.startswith("RESULT ")), {})
    return proc, result, error


def _check_clean_exit(proc: subprocess.CompletedProcess[str]) -> None:
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])
    # no flood of h5py tracebacks (the dealloc retries) and no crash report
    assert "Exception ignored" not in proc.stderr, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "Segmentation fault" not in proc.stderr


def _check_record(out: Path, kept: int, block: int) -> None:
    try:
        run = read_run(out)
    except RecordUnreadable:
        assert kept == 0  # only a file that never got its layout down may be unreadable
        return
    assert run.status == "incomplete" and run.live
    n = run.data["sample_index"].shape[0]
    assert n >= kept, (n, kept)
    assert n % block == 0
    np.testing.assert_array_equal(run.data["sample_index"], np.arange(n))
    np.testing.assert_array_equal(run.data["command_v"], np.arange(n, dtype=float))
    np.testing.assert_array_equal(run.data["displacement_um"], -np.arange(n, dtype=float))
    assert run.sim is not None
    np.testing.assert_array_equal(run.sim["contact"], ((np.arange(n) % 5) != 0).astype(np.int8))
    assert run.sim["contact_unknown_samples"] == 0
    for e in run.events:
        assert e["kind"] == "separation" and e["detail"].startswith("at ")


LINE = re.compile(r"^(?P<path>\S+): cannot write the run record: (?P<reason>[^\[]+) \[(?P<code>\w+)\] "
                  r"while (?P<during>[^;]+); the record is kept up to row (?P<kept>\d+) "
                  r"\((?P=kept) samples flushed\), status left 'incomplete'$")


@pytest.mark.parametrize("limit,block", [
    (3_000_000, 1000),   # fails mid-run, after some flushes
    (6_000_000, 7000),   # a second chunk row, other block size
    (20_000, 1000),      # fails while the file is laid down
])
def test_file_size_limit_is_one_clean_error(tmp_path: Path, limit: int, block: int) -> None:
    out = tmp_path / "run.h5"
    proc, res, error = _run_child(tmp_path, out, limit, block)
    _check_clean_exit(proc)
    m = LINE.match(error)
    assert m, error
    assert m["code"] == "EFBIG" and m["reason"] == "file too large" and m["path"] == str(out)
    assert res["errno"] == errno.EFBIG and res["reason"] == "file too large"
    assert res["calls"] == []  # no h5py write, resize, flush, close or open after the error
    assert res["finish_status"] == "incomplete" and res["finish_status_written"] is False
    assert res["same_error"] and res["rec_status"] == "incomplete"
    kept = int(m["kept"])
    assert kept == res["kept"] == res["finish_samples"] == res["samples_flushed"]
    if limit > 1_000_000:
        assert kept > 0  # some flushes made it before the limit
    assert out.stat().st_size <= limit
    _check_record(out, kept, block)


def test_a_failure_while_setting_the_final_attributes(tmp_path: Path) -> None:
    out = tmp_path / "run.h5"
    proc, res, error = _run_child(tmp_path, out, 0, 1000, "phase2")
    _check_clean_exit(proc)
    assert "no space left on device [ENOSPC] while setting the final attributes" in error
    assert "/entry/live/status says 'complete'" in error
    assert res["status_written"] is True and res["kept"] == 20 * 1000
    assert res["finish_status"] == "complete" and res["finish_status_written"] is True
    assert res["calls"] == []
    try:
        run = read_run(out)
    except RecordUnreadable as exc:
        # the r+ open set the consistency flags and the detached close could not clear them
        assert "h5clear -s" in str(exc)
    else:
        assert run.status == "complete" and run.data["sample_index"].size == 20 * 1000


def test_no_room_for_the_final_attributes_leaves_a_readable_record(tmp_path: Path) -> None:
    """With too little room left for them, the final attributes are not tried (an r+ open that
    then fails leaves flags that no reader accepts): the record reads its live status."""
    out = tmp_path / "run.h5"
    proc, res, error = _run_child(tmp_path, out, 0, 1000, "phase2limit")
    _check_clean_exit(proc)
    assert "file too large" in error and "[EFBIG] while setting the final attributes" in error
    assert "/entry/live/status says 'complete'" in error
    assert res["status_written"] is True and res["calls"] == []
    run = read_run(out)
    assert run.status == "complete" and not run.live
    assert run.attrs["status"] == "incomplete"  # not set; the status is /entry/live's
    assert run.analysis == {"x_um": 1.0} and run.data["sample_index"].size == 20 * 1000


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                              capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here: {exc}")
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True, timeout=30).returncode:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


def test_a_full_tmpfs_is_one_clean_error(tmp_path: Path, small_tmpfs: Path) -> None:
    out = small_tmpfs / "runs" / "run.h5"
    proc, res, error = _run_child(tmp_path, out, 0, 1000)
    _check_clean_exit(proc)
    m = LINE.match(error)
    assert m, error
    assert m["code"] == "ENOSPC" and m["reason"] == "no space left on device"
    assert res["errno"] == errno.ENOSPC and res["calls"] == []
    kept = int(m["kept"])
    assert kept > 0
    _check_record(out, kept, 1000)
