"""Through the whole chain, in two processes: `stagelab sim --variant NAME` serves a stage that is
not the software's model, `stagelab run` (another process, over the sockets) runs the paper's
square at 0.5 N and its triangle at 0 N against it, and the record's separation events agree with the twin's
ground truth recorded beside them (`/entry/sim/contact`, scored one to one)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from tests_support import port_base as _port_base

from app.cli.cmd_devices import port_base_overrides
from app.detection.evaluate import score_record

STAGELAB = [sys.executable, "-m", "app.cli.main"]
pytestmark = pytest.mark.timeout(180)


@pytest.mark.parametrize(("experiment", "preload_n"), [("square", 0.5), ("triangle", 0.0)])
def test_a_served_variant_is_run_from_another_process_and_the_events_are_its_separations(
        repo_root: Path, tmp_path: Path, experiment: str, preload_n: float) -> None:
    base = _port_base()
    ports = [x for o in port_base_overrides(base) for x in ("--set", o)]
    sim = subprocess.Popen([*STAGELAB, "sim", "--pace", "fast", "--port-base", str(base),
                            "--variant", "amplifier_error", "--set", f"sim.preload_n={preload_n}",
                            "--json"], cwd=repo_root, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout is not None
        json.loads(sim.stdout.readline())  # serving
        out = subprocess.run([*STAGELAB, "run", experiment, "--out", str(tmp_path), *ports,
                              "--json"], cwd=repo_root, capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=10)
    (record,) = tmp_path.glob("*.h5")
    score = score_record(str(record))
    assert score["truth_unknown_samples"] == 0
    assert score["separated_samples"] > 0
    # every event is a true separation, and every scorable separation (>= 0.2 ms) is an event
    assert score["events"] == score["events_matching_a_separation"] >= 1
    assert score["matched"] == score["scorable"]
    if experiment == "square":  # the paper's square at 0.5 N: a flight after every fall
        assert score["scorable"] >= 5
