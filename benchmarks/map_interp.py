"""How good a map's interpolation is between its grid points, checked at points it never saw.

    python benchmarks/map_interp.py [--json] [--points N] [--workers N]

A sine map (the paper's Figure 7 kind) is computed by `stagelab map`'s engine (app.maps.engine,
on the process pool) on a grid of Δy × drive frequency × amplitude with Monte-Carlo samples of
the stage; the map states its uncertainty at a point as the samples' std and its interpolation
error (interp_error_n, the largest error at its own check points between the nodes). Then at
--points points drawn uniformly inside the grid (a seed of its own, not the map's check points)
the threshold is simulated directly on the nominal stage (sim_device.model.separation.
separation_threshold, the map's own per-point function) and compared with:
- the multilinear interpolation of the map's nominal values (the interpolation error itself),
  against the stated interp_error_n;
- the map's interpolated mean, against the stated total uncertainty √(std² + interp_error²)
  (what the advisor uses).
The baseline in the same run: the direct simulation's own cost per point against the map's
lookup.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MAP_TOML = """
[map]
drive = "sine"
samples = 4
seed = 0
check_points = 16
[axes]
offset_mm = [0.0, 3.5, 7.0]
drive_hz = [300.0, 400.0, 500.0, 600.0, 700.0, 800.0]
amplitude_um = [5.0, 10.0, 15.0]
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--points", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    import xarray as xr

    from app.maps.engine import plan_map, run_map
    from app.maps.lookup import open_map
    from app.maps.points import sine_threshold_n
    from app.maps.spec import parse_map_spec

    spec = parse_map_spec(MAP_TOML)
    plan = plan_map(spec, MAP_TOML)
    tmp = Path(tempfile.mkdtemp(prefix="map-interp-"))
    t0 = time.perf_counter()
    run_map(plan, tmp / "sine.zarr", kind="pool", workers=args.workers)
    map_s = time.perf_counter() - t0
    view = open_map(tmp / "sine.zarr")
    nominal = xr.open_zarr(tmp / "sine.zarr")["threshold_n"].isel(sample=0).load()
    stage, chain = plan.samples[0].stage, plan.samples[0].chain
    from sim_device.model.params import ChainParams, StageParams

    st, ch = StageParams.model_validate(stage), ChainParams.model_validate(chain)
    rng = np.random.default_rng(20261216)
    axes = {k: np.asarray(v, dtype=float) for k, v in spec.axes.items()}
    rows = []
    direct_s = []
    lookup_s = []
    for _ in range(args.points):
        p = {k: float(rng.uniform(v[0], v[-1])) for k, v in axes.items()}
        t = time.perf_counter()
        direct = sine_threshold_n(st, ch, p, spec.map.rel_tol)
        direct_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        mp = view.threshold(p)
        lookup_s.append(time.perf_counter() - t)
        interp_nominal = float(nominal.interp(**p).values)
        u_total = math.hypot(mp.std_n, mp.interp_error_n)
        rows.append({"point": p, "direct_n": direct, "interp_nominal_n": interp_nominal,
                     "map_mean_n": mp.mean_n, "map_std_n": mp.std_n,
                     "interp_error_stated_n": mp.interp_error_n,
                     "interp_error_n": interp_nominal - direct,
                     "within_stated_interp_error": abs(interp_nominal - direct)
                     <= mp.interp_error_n,
                     "within_stated_uncertainty": abs(mp.mean_n - direct) <= u_total,
                     "total_uncertainty_n": u_total})
    err = np.asarray([abs(r["interp_error_n"]) for r in rows])
    rel = np.asarray([abs(r["interp_error_n"]) / r["direct_n"] for r in rows])
    out = {
        "benchmark": "map_interp",
        "map": {"points": int(np.prod([len(v) for v in axes.values()])),
                "samples": spec.map.samples, "axes": {k: v.tolist() for k, v in axes.items()},
                "wall_s": round(map_s, 2), "workers": args.workers,
                "interp_error_stated_n": rows[0]["interp_error_stated_n"] if rows else None},
        "independent_points": args.points,
        "interp_error_n_median": float(np.median(err)),
        "interp_error_n_p90": float(np.percentile(err, 90)),
        "interp_error_n_max": float(err.max()),
        "interp_error_rel_median": float(np.median(rel)),
        "interp_error_rel_max": float(rel.max()),
        "within_stated_interp_error": int(sum(r["within_stated_interp_error"] for r in rows)),
        "within_stated_uncertainty": int(sum(r["within_stated_uncertainty"] for r in rows)),
        "baseline_direct_simulation_s_median": float(np.median(direct_s)),
        "lookup_s_median": float(np.median(lookup_s)),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"map of {out['map']['points']} points x {spec.map.samples + 1} stages in "
              f"{map_s:.1f} s; at {args.points} independent points: interpolation error median "
              f"{out['interp_error_n_median']:.3f} N (max {out['interp_error_n_max']:.3f} N; "
              f"the map states {out['map']['interp_error_stated_n']:.3f} N), within the "
              f"stated interpolation error {out['within_stated_interp_error']}/{args.points}, "
              f"within the stated uncertainty {out['within_stated_uncertainty']}/{args.points}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
