#!/usr/bin/env python3
"""Set up stagelab in a local virtual environment, then run the console or the test suite.

    python3 dev.py console [stagelab args...]   set up, then open the operator console on the
                                                 embedded simulated rig
    python3 dev.py test [pytest args...]         set up, then lint, type-check and run the tests
                                                 (on two pytest-xdist workers unless -n is given)

Needs only Python >= 3.11. The environment lives in .venv/ beside this file and is re-installed
whenever pyproject.toml or setup.py changes.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / ("python.exe" if os.name == "nt" else "python")
STAMP = VENV / ".stagelab-installed"


def _run(cmd: list[str | os.PathLike[str]], **kw: object) -> int:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.call([str(c) for c in cmd], cwd=ROOT, **kw)  # type: ignore[arg-type]


def setup() -> None:
    """Create .venv and install the project (editable, with dev extras) if needed."""
    if sys.version_info < (3, 11):  # noqa: UP036 - dev.py must say so on an older Python
        sys.exit(f"stagelab needs Python >= 3.11, this is {sys.version.split()[0]}")
    want = hashlib.sha256(b"".join((ROOT / f).read_bytes()
                                   for f in ("pyproject.toml", "setup.py"))).hexdigest()
    if STAMP.exists() and STAMP.read_text().strip() == want and PY.exists():
        return
    if not PY.exists():
        if _run([sys.executable, "-m", "venv", VENV]) != 0:
            sys.exit("could not create the virtual environment .venv")
    pip = [PY, "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    if _run([*pip, "--upgrade", "pip"]) != 0:
        sys.exit("pip upgrade failed")
    if _run([*pip, "-e", ".[dev]"]) != 0:
        sys.exit("installing stagelab failed")
    STAMP.write_text(want)


#: An older HDF5 reader the run records are opened with (tests/records): h5py 3.11 bundles
#: HDF5 1.14 (wheels for Python <= 3.12); on later Pythons h5py 3.12-3.15, also HDF5 1.14.
OLD_READER = "h5py==3.11.*" if sys.version_info < (3, 13) else "h5py>=3.12,<3.16"
OLD_READER_VENV = VENV / "old-reader"


def old_reader() -> Path:
    """Create (once) .venv/old-reader, a virtual environment with OLD_READER alone (it cannot
    share .venv: that has stagelab's own h5py); return its python. RuntimeError if pip fails."""
    py = OLD_READER_VENV / PY.relative_to(VENV)
    stamp = OLD_READER_VENV / ".installed"
    if py.exists() and stamp.exists() and stamp.read_text().strip() == OLD_READER:
        return py
    if not py.exists() and _run([sys.executable, "-m", "venv", OLD_READER_VENV]) != 0:
        raise RuntimeError(f"could not create {OLD_READER_VENV}")
    if _run([py, "-m", "pip", "install", "--disable-pip-version-check", "-q",
             "--only-binary=h5py", OLD_READER]) != 0:
        raise RuntimeError(f"could not install {OLD_READER} into {OLD_READER_VENV}")
    stamp.write_text(OLD_READER)
    return py


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"console", "test", "setup"}:
        print(__doc__)
        return 2
    cmd, rest = argv[0], argv[1:]
    setup()
    if cmd == "setup":
        return 0
    if cmd == "console":
        return _run([BIN / "stagelab", *rest])
    try:  # the old HDF5 reader of tests/records (the tests build it too, if this could not)
        old_reader()
    except RuntimeError as exc:
        print(f"warning: {exc}", flush=True)
    # test: lint, type-check the layers that must stay typed, then the suite.
    rc = _run([BIN / "ruff", "check", "."])
    if rc == 0:
        rc = _run([BIN / "mypy", "drivers", "sim_device"])
    if rc == 0:
        rc = _run([PY, "-m", "pytest", *_workers(rest), *rest])
    return rc


#: pytest-xdist workers for the suite: CI's machines have two cores, and much of the suite waits
#: on simulated rigs and subprocesses, so two workers nearly halve its time (about 11 min on one).
WORKERS = 2


def _workers(rest: list[str]) -> list[str]:
    """-n WORKERS --dist loadgroup (tests/conftest.py's groups keep a module's expensive shared
    fixtures on one worker), unless the caller chose (-n, --numprocesses, --dist, -p no:xdist)
    or this machine has a single core."""
    chosen = any(a in ("-n", "--numprocesses", "--dist", "no:xdist", "-pno:xdist")
                 or a.startswith(("-n", "--numprocesses=", "--dist=")) for a in rest)
    if chosen or (os.cpu_count() or 1) < 2:
        return []
    return ["-n", str(WORKERS), "--dist", "loadgroup"]


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
