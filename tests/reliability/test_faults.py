"""Injected faults stop a live run safely, are recorded, and the same session runs again after.

For each fault (sim control's sensor unplugged, amplifier trip, stream stall; and the rig process
SIGKILLed and restarted on the same ports) a 2 s square runs on the simulated rig in its own
process, through the app's RigSession and RunEngine; mid-run the fault is injected. The engine
must detect it within a generous bound (the stall timeout + 1.5 s), ramp the output to 0 V, close
the record with status "aborted" and the reason, and — once the fault is cleared or the rig is
back — run again on the same session after ``reconnect()``, without restarting the app.

The times measured here are figures, not assertions (bounds only): ``python benchmarks/load.py
--json`` prints them, and docs/reliability.md quotes them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from faultlib import FAULTS, REASON_WORDS, run_fault

STALL_TIMEOUT_S = 0.5
#: Generous bound on injection → safe stop: the stall timeout (the slowest detector) + 1.5 s
#: (a killed rig is noticed by the lost heartbeat, 3 × 0.1 s, then requests fail fast).
BOUND_S = STALL_TIMEOUT_S + 1.5
#: One AO code of the 0–5 V 12-bit channel: "0 V" within the converter's resolution.
AO_LSB_V = 5.0 / 4095


@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize("fault", FAULTS)
def test_fault_stops_safely_is_recorded_and_the_session_reconnects(tmp_path: Path,
                                                                  fault: str) -> None:
    fig = run_fault(fault, tmp_path, stall_timeout_s=STALL_TIMEOUT_S)
    out = os.environ.get("STAGELAB_FIGURES")
    if out:
        with open(out, "a", encoding="utf-8") as f:
            f.write(json.dumps({"figure": "fault", **fig.as_dict()}) + "\n")
    print("\nFAULT", json.dumps(fig.as_dict()))
    assert fig.status == "aborted", fig
    assert fig.record_status == "aborted", f"the record must say why it stopped: {fig}"
    assert REASON_WORDS[fault] in fig.abort_reason, fig
    assert fig.abort_reason, fig
    assert 0.0 < fig.detected_s <= BOUND_S, f"time to safe state {fig.detected_s:.3f} s > {BOUND_S} s"
    if fig.output_v_after is not None:
        assert fig.output_v_after <= AO_LSB_V, f"output {fig.output_v_after} V after the stop"
    assert fig.reconnected, "the same session did not run again after the fault cleared"
