"""The paper campaign end to end on the embedded simulated rig (fast pace): wall time.

    python benchmarks/campaign.py [--json] [--experiment paper-campaign] [--out DIR]

Runs configs/experiments/paper-campaign.toml (or --experiment) exactly as
`stagelab run EXPERIMENT --sim` does: the embedded rig is started, every operator step is
carried out through sim control, every run is recorded, detected and analysed. Measured in the
same run:
- campaign_wall_s: from opening the rig to the last record closed (the goal: < 180 s);
- rig_start_s: the part spent starting the embedded rig and connecting the twins;
- baseline_realtime_s: the campaign's acquisition time at the DAQ's real sample clock (the sum
  of the runs' waveform durations), i.e. what the same runs take on hardware or at realtime pace;
- speedup_vs_realtime: baseline_realtime_s / (campaign_wall_s − rig_start_s).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.config import load_experiment  # noqa: E402
from app.engine import RunEngine  # noqa: E402
from app.rig_session import open_rig  # noqa: E402

GOAL_S = 180.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--experiment", default="paper-campaign")
    ap.add_argument("--out", default=None, help="record directory (default: a temporary one)")
    args = ap.parse_args(argv)
    exp = load_experiment(args.experiment)
    baseline_s = (exp.protocol.estimated_duration_s()
                  if hasattr(exp.protocol, "estimated_duration_s") else 0.0)
    tmp = tempfile.TemporaryDirectory(prefix="stagelab-campaign-")
    out = Path(args.out) if args.out else Path(tmp.name)
    t0 = time.perf_counter()
    session = open_rig(None, sim=True, pace="fast", sim_offset_mm=exp.sim.offset_mm,
                       sim_preload_n=exp.sim.preload_n)
    t_open = time.perf_counter() - t0
    try:
        engine = RunEngine.from_settings(session, out, exp.run)
        result = engine.run(exp.protocol)
    finally:
        session.close()
    wall_s = time.perf_counter() - t0
    results = result if isinstance(result, list) else [result]
    report = {
        "experiment": args.experiment,
        "campaign_wall_s": round(wall_s, 2),
        "rig_start_s": round(t_open, 2),
        "baseline_realtime_s": round(baseline_s, 2),
        "speedup_vs_realtime": round(baseline_s / max(1e-9, wall_s - t_open), 2),
        "goal_s": GOAL_S,
        "within_goal": wall_s < GOAL_S,
        "runs": [{"protocol": r.protocol, "status": r.status, "abort_reason": r.abort_reason}
                 for r in results],
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for k, v in report.items():
            if k != "runs":
                print(f"{k}: {v}")
        for r in report["runs"]:
            print(f"  {r['protocol']}: {r['status']} {r['abort_reason']}")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
