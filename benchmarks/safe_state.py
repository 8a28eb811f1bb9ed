"""Time from a fault to the AO at 0 V, per failure kind, beside the watchdog path.

    python benchmarks/safe_state.py [--json] [--seed N] [--per-kind K]

On the simulated rig (its own process, realtime pace so the ramp to 0 V takes its real
duration, the linear plant: this measures the safe state, not the model), the chaos library (tests/reliability/chaoslib.py) injects exceptions at
the run's call sites across the four protocols; a watcher on its own link (no lease) polls the
DAQ twin's AO every 2 ms and the time from the raised exception to the first AO reading at 0 V is
taken. Failure kinds: device (a DAQ, amplifier or sensor call), recorder (append, flush,
add_event, finish), detector, live view, analysis, sim truth. A fault in a sink the run does
not need (live view, analysis, sim truth, the detector when it does not stop on separation) cuts
that sink off and the run goes on to its end: counted as `run_went_on`, not timed. Faults that
hit while the AO was already at 0 V are counted but not timed.

The baseline in the same run is the watchdog path: a control loop frozen mid-run (a live
subscriber that blocks) with the process and its heartbeat thread alive; the lease is renewed
only from the loop's progress, so the rig's watchdog ramps the output: freeze → AO at 0 V.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "reliability"))

KINDS = {"daq": "device", "amplifier": "device", "sensor": "device", "recorder": "recorder",
         "detector": "detector", "live": "live view", "analysis": "analysis", "truth": "sim truth"}


def _stats(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0}
    a = np.asarray(values)
    return {"n": int(a.size), "p50_s": round(float(np.percentile(a, 50)), 4),
            "p99_s": round(float(np.percentile(a, 99)), 4), "max_s": round(float(a.max()), 4)}


def faults(out_dir: Path, seed: int, per_kind: int) -> dict[str, Any]:
    from chaoslib import SURVIVABLE, ChaosRig, injections

    pool = injections(seed)
    rnd = random.Random(seed)
    chosen: list[Any] = []
    for kind in sorted(set(KINDS.values())):
        of_kind = [i for i in pool if KINDS[i.site] == kind]
        chosen.extend(rnd.sample(of_kind, min(per_kind, len(of_kind))))
    # realtime pace: the ramp to 0 V takes its real duration at the twin, as on the rig
    rig = ChaosRig(out_dir, pace="realtime")
    times: dict[str, list[float]] = {k: [] for k in set(KINDS.values())}
    fired: dict[str, int] = dict.fromkeys(times, 0)
    went_on: dict[str, int] = dict.fromkeys(times, 0)
    untimed: dict[str, int] = dict.fromkeys(times, 0)
    worst: dict[str, str] = {}
    try:
        for inj in chosen:
            o = rig.run(inj)
            kind = KINDS[inj.site]
            if not o.fired:
                continue
            fired[kind] += 1
            if inj.site in SURVIVABLE and o.status == "complete":
                went_on[kind] += 1  # cut off and reported; the run went on to its end
                continue
            if o.ao_zero_after_s is None:
                untimed[kind] += 1  # the AO was at 0 V already when it hit
                continue
            times[kind].append(o.ao_zero_after_s)
            if o.ao_zero_after_s == max(times[kind]):
                worst[kind] = inj.label
    finally:
        rig.close()
    return {kind: {**_stats(times[kind]), "fired": fired[kind],
                   "run_went_on": went_on[kind], "at_0_v_already": untimed[kind],
                   "worst": worst.get(kind, "")} for kind in sorted(times)}


def watchdog_path(out_dir: Path, repeats: int) -> dict[str, Any]:
    """Freeze the control loop mid-run (process alive): freeze → AO at 0 V at the twin."""
    from chaoslib import AoWatcher
    from faultlib import rig_config, start_rig

    from app.engine import RunEngine
    from app.protocols import Square
    from app.rig_session import connect_devices

    cfg = rig_config(pace="realtime", plant="linear")
    rig = start_rig(cfg)
    session = connect_devices(cfg, sim_control=True)
    watcher = AoWatcher(cfg)
    times: list[float] = []
    try:
        for _ in range(repeats):
            release = threading.Event()
            frozen: list[float] = []

            def freeze(b: Any, release: threading.Event = release, frozen: list[float] = frozen
                       ) -> None:
                if b.first_sample_index >= 4000 and not frozen and b.command_v.max() > 1.0:
                    frozen.append(time.monotonic())
                    release.wait(3.0)  # the loop is stuck here; the heartbeat thread lives

            eng = RunEngine(session, out_dir, stall_timeout_s=2.0)
            watcher.start()
            # never at 0 V while it drives (low 20 V): the first 0 V the watcher sees is the trip
            handle = eng.start(Square(low_v=20.0, high_v=60.0, frequency_hz=5.0, cycles=8,
                                      duty=0.9, sample_rate_hz=10_000.0, edge_s=0.002),
                               subscribers=[freeze])
            deadline = time.monotonic() + 20
            while not frozen and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(1.5)
            release.set()
            res = handle.wait(timeout_s=30)
            if not frozen:
                print(f"watchdog path: the run never froze ({getattr(res, 'status', res)})",
                      file=sys.stderr)
            watcher.stop()
            if frozen:
                t, _ = watcher.zero_after(frozen[0])
                if t is not None:
                    times.append(t)
            session.reconnect()  # the watchdog took the lease: claim it again
    finally:
        watcher.close()
        session.close()
        rig.stop()
    lease = cfg.watchdog.timeout_s
    return {**_stats(times), "lease_timeout_s": lease, "watchdog_ramp_s": cfg.watchdog.ramp_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--per-kind", type=int, default=20)
    ap.add_argument("--watchdog-repeats", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        per_kind = faults(Path(tmp), args.seed, args.per_kind)
        baseline = watchdog_path(Path(tmp), args.watchdog_repeats)
        wall = time.monotonic() - t0
    out = {"benchmark": "safe_state", "fault_to_ao_0_v": per_kind,
           "baseline_watchdog_path": baseline, "bound_s": 0.5, "wall_s": round(wall, 1)}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for kind, s in per_kind.items():
            print(f"{kind:10s} {s}")
        print(f"watchdog   {baseline}")
    worst = max((s.get("max_s", 0.0) for s in per_kind.values()), default=0.0)
    return 0 if worst <= 0.5 else 1


if __name__ == "__main__":
    sys.exit(main())
