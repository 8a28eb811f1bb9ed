"""A model-light separation evidence from the stage's own equation, beside the model bank.

    python benchmarks/flight_channel.py [--json] [--mismatch M ...] [--matrix quick]

Measured and left out of the detector (docs/detection.md, "Tried and left out"). From the
measured output alone, decimated to 20 kHz, in the interface coordinate u (output / lever):

    q(t) = −(k_t·Δu + M·ü + c·u̇)   N   (k_t = k1 at Δy, M the stage mass, c its damping)

is F_p − F_c by the stage's equation of motion (M·ü = F_c − F_p − k_t·Δu − c·u̇ about the
preloaded rest): during a flight (F_c = 0) it sits flat at the preload whatever the PZT side does.
A window of W samples is a flight candidate when q's slope is under SLOPE_N_PER_SAMPLE, its mean
above LEVEL × the preload estimate and the stage moves by more than MOVE_UM; candidates of at
least MIN_MS, farther than PROX_MS from every bank event, are added to the bank's events. The
baseline in the same run: the bank alone on the same cases. Tuning matrix only (quick), never
the held-out one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DECIMATION = 5  # 100 kHz → 20 kHz
W = 6  # samples (0.3 ms)
SLOPE_N_PER_SAMPLE = 0.1
LEVEL = 0.75
MOVE_UM = 2.0
MIN_MS = 0.4
PROX_MS = 1.0


def q_of(y_um: np.ndarray, stage, offset_mm: float, fs: float) -> np.ndarray:
    from sim_device.model.mechanics import stage_coefficients

    u = y_um / stage.lever_ratio * 1e-6
    k = stage_coefficients(stage, offset_mm).k1_n_per_um * 1e6
    m = stage.stage_mass_kg
    c = 2.0 * stage.stage_damping_ratio * np.sqrt(k * m)
    acc = np.zeros_like(u)
    acc[1:-1] = (u[2:] - 2.0 * u[1:-1] + u[:-2]) * fs * fs
    vel = np.zeros_like(u)
    vel[1:-1] = (u[2:] - u[:-2]) * fs / 2.0
    return -(k * u + m * acc + c * vel)


def flight_events(y_um, est_n, stage, offset_mm, bank, fs_raw):
    from app.detection.events import SeparationEvent

    n = len(y_um) // DECIMATION * DECIMATION
    yd = y_um[:n].reshape(-1, DECIMATION).mean(1)
    fs = fs_raw / DECIMATION
    q = q_of(yd, stage, offset_mm, fs)
    t = np.arange(W) - (W - 1) / 2.0
    flag = np.zeros(len(q), bool)
    for i in range(W, len(q) - 1):
        seg = q[i - W:i]
        s = float(np.dot(t, seg) / np.dot(t, t))
        if abs(s) < SLOPE_N_PER_SAMPLE and seg.mean() > LEVEL * est_n \
                and abs(yd[i - 1] - yd[i - W]) > MOVE_UM:
            flag[i - W // 2 - 1] = True
    idx = np.flatnonzero(flag)
    out = []
    if idx.size:
        cut = np.flatnonzero(np.diff(idx) > W)
        starts = np.concatenate([[idx[0]], idx[cut + 1]])
        ends = np.concatenate([idx[cut], [idx[-1]]])
        prox = int(PROX_MS * 1e-3 * fs_raw)
        for a, b in zip(starts, ends, strict=True):
            if (b - a + 1) / fs * 1e3 < MIN_MS:
                continue
            s0, s1 = int(a * DECIMATION), int((b + 1) * DECIMATION)
            if any(e.start_sample <= s1 + prox and e.end_sample >= s0 - prox for e in bank):
                continue
            out.append(SeparationEvent(start_s=s0 / fs_raw, end_s=s1 / fs_raw, severity=0.0,
                                       evidence={"method": "free flight"},
                                       detected_at_sample=s1, event_id=10_000 + len(out),
                                       start_sample=s0, end_sample=s1))
    return out


def measure(mismatch: float, matrix: str) -> dict:
    from app.detection import evaluate as ev
    from app.detection.detector import DetectorConfig
    from sim_device.model.params import load_model_params

    daq = ev.daq_view_from_rig(None)
    plant = ev.model_plant_factory(None, mismatch=mismatch)
    stage, _chain = load_model_params(None)  # the detector's model, not the plant
    fs = 100_000.0
    cases = ev.build_named_matrix(matrix, plant, fs)
    tot = {k: 0 for k in ("scorable", "matched_bank", "events_bank", "true_bank", "matched",
                          "events", "true")}
    for c in cases:
        rng = np.random.default_rng(c.seed + 7919)  # the evaluation's own estimate
        est = max(0.0, c.preload_n * (1.0 + ev.PRELOAD_ESTIMATE_ERROR * rng.standard_normal()))
        evs, contact, _sat, _gap = ev.run_case_with_gap(c, plant, daq, fs, 100, DetectorConfig())
        bank = [e for e in evs if e.end_s is not None]
        out = plant(c, fs).advance(daq.ao(ev.waveform_v(c, fs)))  # the same seeded plant again
        y = daq.displacement_um(ev._get(out, "sensor_um"))
        extra = flight_events(y, est, stage, c.offset_mm, bank, fs)
        kw = {"min_separation_s": 0.2e-3, "merge_gap_s": 1e-3, "match_tolerance_s": 0.5e-3}
        rb = ev.score_case(c, bank, contact, fs, **kw)
        rc = ev.score_case(c, bank + extra, contact, fs, **kw)
        tot["scorable"] += rc.n_scorable
        tot["matched_bank"] += rb.n_matched
        tot["events_bank"] += rb.n_events
        tot["true_bank"] += rb.n_true_events
        tot["matched"] += rc.n_matched
        tot["events"] += rc.n_events
        tot["true"] += rc.n_true_events

    def ratio(a: int, b: int) -> float | None:
        return round(a / b, 3) if b else None

    return {"mismatch": mismatch, "matrix": matrix, "cases": len(cases), **tot,
            "bank_recall": ratio(tot["matched_bank"], tot["scorable"]),
            "bank_precision": ratio(tot["true_bank"], tot["events_bank"]),
            "with_flight_recall": ratio(tot["matched"], tot["scorable"]),
            "with_flight_precision": ratio(tot["true"], tot["events"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--mismatch", type=float, nargs="+", default=[0.0, 0.05])
    ap.add_argument("--matrix", default="quick", choices=("quick", "full"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    rows = [measure(m, args.matrix) for m in args.mismatch]
    res = {"benchmark": "flight_channel", "rows": rows,
           "settings": {"decimation": DECIMATION, "window": W, "slope": SLOPE_N_PER_SAMPLE,
                        "level": LEVEL, "move_um": MOVE_UM, "min_ms": MIN_MS,
                        "prox_ms": PROX_MS},
           "wall_s": round(time.perf_counter() - t0, 1)}
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        for r in rows:
            print(f"mismatch {r['mismatch']:g}: bank recall {r['bank_recall']} precision "
                  f"{r['bank_precision']}; with the flight channel recall "
                  f"{r['with_flight_recall']} precision {r['with_flight_precision']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
