"""The preload advisor on the paper's drives: what it advises, and whether the twin agrees.

    python benchmarks/advise.py [--json] [--no-twin]

For each experiment file (configs/experiments: the paper's staircase 0–100 V, square, triangle
and sweep, and Figure 7's sine) at its own offset, `app.maps.advise.advise` with the rig's
[torque.preload]: the source, the threshold F and its u_src, the margin M, the preload to set
F + M and the torque T ± k·u_T; the advisor's wall time (median of REPEATS after a warm-up).
Then the drive is run whole through the model at F + M, at F and at 0.7·F (contact lost or
not), and, unless --no-twin, on the simulated rig end to end (`stagelab run NAME --sim
--sim-preload-n P`, the record's ground truth: episodes of lost contact) at F + M and 0.7·F.
Baselines in the same run: the paper's relation 6 for the drive's harmonic content (what the
check prints as `criterion`) and the pre-run check's own bracket before the advisor refines it;
and a small square map (app.maps.engine, serial, 2 Monte-Carlo samples) read back by the
advisor beside the simulated advice for the same square.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.cli.main import main as stagelab
from app.config import load_experiment
from app.maps.advise import advise
from app.protocols.checks import separation_by_simulation
from app.rig_session import StageCriterion, limits_from_rig_config
from drivers.config import load_rig_config

DRIVES = ("staircase", "square", "triangle", "sweep", "sine")
REPEATS = 5
BELOW = 0.7
SQUARE_MAP = """
[map]
drive = "square"
samples = 2
check_points = 2
[axes]
offset_mm = [0.0, 3.5]
height_v = [90.0, 100.0]
edge_ms = [1.5]
frequency_hz = [20.0]
"""


def _episodes(path: Path) -> int:
    import h5py

    with h5py.File(path, "r") as fh:
        lost = fh["entry/sim/contact"][:] == 0
    return int(np.count_nonzero(np.diff(lost.astype(np.int8)) == 1) + int(lost[0]))


def _twin(name: str, preload_n: float, out: Path) -> int:
    """`stagelab run NAME --sim --sim-preload-n P`: episodes of lost contact in its record."""
    with contextlib.redirect_stdout(io.StringIO()):
        rc = stagelab(["run", name, "--sim", "--sim-preload-n", f"{preload_n:.5f}",
                       "--out", str(out), "--json"])
    if rc != 0:
        raise RuntimeError(f"stagelab run {name} exited {rc}")
    (record,) = sorted(out.glob("*.h5"))
    return _episodes(record)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-twin", action="store_true", help="skip the simulated-rig runs")
    args = ap.parse_args(argv)
    cfg = load_rig_config()
    rng = cfg.daq.ao_range(cfg.daq.amplifier_ao_channel)
    limits = limits_from_rig_config(cfg, rng.low_v, rng.high_v)
    model = StageCriterion.load(rig_config=cfg)
    rows: list[dict[str, Any]] = []
    tmp = Path(tempfile.mkdtemp(prefix="advise-bench-"))
    for name in DRIVES:
        exp = load_experiment(name)
        off = exp.sim.offset_mm or 0.0
        kw = {"offset_mm": off, "preload_n": exp.sim.preload_n,
              "preload_config": cfg.torque.preload}
        a = advise(exp.protocol, model, limits, **kw)  # warm-up (numba kernels)
        times = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            a = advise(exp.protocol, model, limits, **kw)
            times.append(time.perf_counter() - t0)
        proto = exp.protocol
        if getattr(proto, "needs_conversion", False):
            proto = proto.with_drive(model, float(exp.sim.preload_n), off)
        comp = proto.compile(proto.sample_rate_hz)
        whole = comp.samples(0, comp.n_samples)
        thr = a.source.threshold_n
        sep = {tag: bool(model.separates(whole, comp.sample_rate_hz, off, f))
               for tag, f in (("advised", a.preload_n), ("threshold", thr),
                              ("below", BELOW * thr))}
        check = separation_by_simulation(model, comp, None, 0.0, off, limits)
        paper = max(model.paper_min_preload_n(f, v, off) for f, v in proto.drive_components())
        row: dict[str, Any] = {
            "drive": name, "offset_mm": off, "source": a.source.kind, "threshold_n": thr,
            "u_src_n": a.source.uncertainty_n, "margin_n": a.margin_n,
            "u_read_n": a.reading_uncertainty_n, "preload_n": a.preload_n,
            "torque_mnm": a.torque.torque_nm * 1e3 if a.torque else None,
            "torque_pm_mnm": a.coverage * a.torque.uncertainty_nm * 1e3 if a.torque else None,
            "advise_s_median": statistics.median(times),
            "model_separates_at_advised": sep["advised"],
            "model_separates_at_threshold": sep["threshold"],
            f"model_separates_at_{BELOW:g}x": sep["below"],
            "baseline_check_bracket_n": list(check.min_bracket_n) if check.min_bracket_n
            else None,
            "baseline_relation6_n": paper, "whole_drive_s": comp.n_samples / comp.sample_rate_hz,
        }
        if not args.no_twin:
            row["twin_episodes_at_advised"] = _twin(name, a.preload_n, tmp / f"{name}-adv")
            row[f"twin_episodes_at_{BELOW:g}x"] = _twin(name, BELOW * thr, tmp / f"{name}-low")
        rows.append(row)
    # a map of the paper's square, read back by the advisor
    from app.maps.engine import plan_map, run_map
    from app.maps.spec import parse_map_spec

    spec = parse_map_spec(SQUARE_MAP)
    t0 = time.perf_counter()
    run_map(plan_map(spec, SQUARE_MAP), tmp / "square.zarr", kind="serial")
    map_s = time.perf_counter() - t0
    sq = load_experiment("square")
    by_map = advise(sq.protocol, model, limits, offset_mm=0.0, search=[tmp / "square.zarr"],
                    preload_config=cfg.torque.preload)
    comp = sq.protocol.compile(sq.protocol.sample_rate_hz)
    whole = comp.samples(0, comp.n_samples)
    mapped = {"source": by_map.source.kind, "threshold_n": by_map.source.threshold_n,
              "u_src_n": by_map.source.uncertainty_n, "parts": by_map.source.parts,
              "preload_n": by_map.preload_n, "map_s": map_s,
              "model_separates_at_advised": bool(model.separates(
                  whole, comp.sample_rate_hz, 0.0, by_map.preload_n)),
              "simulated_threshold_n": next(r["threshold_n"] for r in rows
                                            if r["drive"] == "square")}
    result = {"drives": rows, "square_map": mapped, "repeats": REPEATS,
              "torque_preload": cfg.torque.preload.model_dump(exclude={"calibration"})}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    for r in rows:
        twin = (f", twin episodes {r['twin_episodes_at_advised']} at F+M / "
                f"{r[f'twin_episodes_at_{BELOW:g}x']} at {BELOW:g}F" if not args.no_twin else "")
        print(f"{r['drive']:9s} F {r['threshold_n']:.4g} ± {r['u_src_n']:.2g} N ({r['source']}), "
              f"M {r['margin_n']:.3g} N, set {r['preload_n']:.4g} N = {r['torque_mnm']:.3g} ± "
              f"{r['torque_pm_mnm']:.2g} mN·m; model separates at F+M/F/{BELOW:g}F: "
              f"{r['model_separates_at_advised']}/{r['model_separates_at_threshold']}/"
              f"{r[f'model_separates_at_{BELOW:g}x']}{twin}; relation 6 "
              f"{r['baseline_relation6_n']:.3g} N; {r['advise_s_median'] * 1e3:.0f} ms")
    print(f"square map: F {mapped['threshold_n']:.4g} ± {mapped['u_src_n']:.2g} N (simulated "
          f"{mapped['simulated_threshold_n']:.4g} N), set {mapped['preload_n']:.4g} N, holds: "
          f"{not mapped['model_separates_at_advised']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
