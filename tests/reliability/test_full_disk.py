"""A full disk under `stagelab run` is an ordinary error: one line, output at 0 V, exit 1.

A small tmpfs is the --out directory (we run as root on these machines; the test skips if the
mount is not permitted). The run's expected size fits when it starts (the pre-run check passes),
then another file fills the disk while it runs. Also: a run larger than the free disk is refused
before anything moves, with both sizes named.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.recorder import read_run

REPO = Path(__file__).resolve().parents[2]
STAGELAB = [sys.executable, "-m", "app.cli.main"]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def _rows_flushed(out: Path) -> int:
    """Rows the run's record (still being written) holds as flushed; 0 if there is none yet."""
    found = list(out.glob("*.h5"))
    if not found:
        return 0
    try:
        return int(read_run(found[0]).data["command_v"].size)
    except OSError:  # RecordUnreadable: not laid down yet
        return 0


@pytest.fixture
def small_disk(tmp_path: Path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=60m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_run_larger_than_the_free_disk_is_refused_with_the_sizes(small_disk: Path) -> None:
    r = subprocess.run([*STAGELAB, "run", "square", "--sim", "--out", str(small_disk),
                        "--set", "protocol.cycles=4000"], cwd=REPO, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1, r.stderr[-2000:]
    assert "record needs about" in r.stdout and "MB free" in r.stdout, r.stdout
    assert not list(small_disk.glob("*.h5"))  # refused before anything was written


def test_the_disk_filling_mid_run_stops_it_in_one_line_with_the_record_kept(
        small_disk: Path) -> None:
    proc = subprocess.Popen([*STAGELAB, "run", "square", "--sim", "--out", str(small_disk),
                             "--set", "protocol.cycles=400"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        # the disk fills once the record holds rows (a flush came before the fault), however
        # long the run took to get there on a loaded machine (a fixed 0.5 s once was too short)
        while not _rows_flushed(small_disk) and time.monotonic() < deadline:
            time.sleep(0.05)  # polling another process's file, bounded by the deadline
        with open(small_disk / "filler", "wb") as f:  # another writer fills the disk
            try:
                while True:
                    f.write(b"\0" * (1 << 20))
                    f.flush()
            except OSError:
                pass
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, err[-3000:]
    assert proc.returncode != -11 and "Traceback" not in err, err[-3000:]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("stagelab: error: --out ") and "no space left on device" in lines[0]
    assert "run stopped at t = " in lines[0] and "record kept up to t = " in lines[0]
    (small_disk / "filler").unlink()
    rec = read_run(next(small_disk.glob("*.h5")))
    assert rec.status == "incomplete"
    # the rows kept end where the line says; the stop ramped the output (the run's own record
    # ends at the last flushed row; the safe stop itself is in the engine's chaos test)
    assert rec.data["command_v"].size > 0
