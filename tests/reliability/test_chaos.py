"""Chaos: seeded exceptions at every call site of a run, on the simulated rig, all four protocols.

Whatever raises — a device call, the recorder's write or flush, the detector, a live
subscriber, the analysis, the sim truth, an event being recorded; RuntimeError, ValueError,
OSError(ENOSPC), a device's refusal or KeyboardInterrupt — the run must end with the AO at 0 V
within 0.5 s of the fault (measured at the DAQ twin by a watcher on its own link), the amplifier
disabled, the record readable with the status the RunResult carries and a reason naming the
fault, and no run thread left behind.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from chaoslib import SURVIVABLE, ChaosRig, injections

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

#: The bound the issue sets: fault → AO at 0 V at the twin, s.
SAFE_STATE_BOUND_S = 0.5


def test_every_injected_fault_ends_at_0_v_with_a_truthful_record(tmp_path: Path) -> None:
    rig = ChaosRig(tmp_path)
    outcomes = []
    try:
        for inj in injections(seed=11):
            outcomes.append(rig.run(inj))
    finally:
        rig.close()
    fired = [o for o in outcomes if o.fired]
    problems: list[str] = []
    for o in outcomes:
        inj = o.injection
        what = f"{inj.label}: status {o.status}, record {o.record_status}, reason {o.abort_reason!r}"
        if o.ao_end_v > 1e-3:
            problems.append(f"{what}: AO {o.ao_end_v:.3f} V after the run")
        if o.amplifier_enabled_end:
            problems.append(f"{what}: amplifier still enabled")
        if o.threads_left:
            problems.append(f"{what}: threads left {o.threads_left}")
        if o.record_status and o.reader_status != o.record_status:
            problems.append(f"{what}: the reader says {o.reader_status!r}")
        if not o.fired:
            continue
        if o.ao_zero_after_s is not None and not o.ao_zero_after_s <= SAFE_STATE_BOUND_S:
            problems.append(f"{what}: AO at 0 V only {o.ao_zero_after_s:.3f} s after the fault "
                            f"(peak {o.ao_max_after_v:.3f} V)")
        marker = f"injected fault at {inj.label}"
        said = marker in o.abort_reason or any(marker in f for f in o.faults)
        if not said:
            problems.append(f"{what}: the fault is in neither the reason nor the faults")
        if inj.site in SURVIVABLE or (inj.site, inj.method) in (("daq", "safe_stop"),
                                                               ("amplifier", "disable")):
            # a cut-off sink, or a safe-stop step that was retried: the run went on
            if inj.site in SURVIVABLE and o.status != "complete":
                problems.append(f"{what}: a non-required sink's failure stopped the run")
        elif inj.site == "recorder" and inj.method == "finish":
            if o.record_status != "incomplete":
                problems.append(f"{what}: an unfinished record must say incomplete")
        elif o.status != "aborted" or o.record_status not in ("aborted", "incomplete"):
            problems.append(f"{what}: a stopped run must be aborted")
    assert not problems, "\n".join(problems[:40])
    assert len(fired) >= 200, f"only {len(fired)} of {len(outcomes)} injections fired"
    assert {o.injection.protocol for o in fired} == {"staircase", "square", "triangle", "sweep"}
