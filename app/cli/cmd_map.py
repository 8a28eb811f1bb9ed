"""`stagelab map`: a preload design map over a drive grid, in parallel; and its figure.

    stagelab map MAP.toml --out STORE [--workers N] [--json]          # local process pool
    stagelab map MAP.toml --out STORE --dask-local [--workers N]      # a Dask LocalCluster
    stagelab map MAP.toml --out STORE --scheduler tcp://HOST:PORT     # a Dask cluster
    stagelab map --plot STORE [--out PNG]

Run again with the same MAP.toml and --out to resume a killed map (finished chunks are not
recomputed); another map against an existing store is refused unless --overwrite.
docs/maps.md: the method, MAP.toml, the store, running on a cluster.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from app.cli.common import ProgressBar, fail, print_json, progress_wanted


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--workers: {text!r} is not an integer") from exc
    if not 1 <= n <= 1024:
        raise argparse.ArgumentTypeError(f"--workers: value of {n} is not in range [1, 1024]")
    return n


def _plot(args: argparse.Namespace) -> int:
    from app.maps.plot import plot_map

    path = plot_map(Path(args.plot), Path(args.out) if args.out else None)
    if args.json:
        print_json({"store": args.plot, "figure": str(path)})
    else:
        print(f"figure: {path}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from app.maps.engine import plan_map, run_map
    from app.maps.spec import load_map_spec

    if not args.map_toml:
        return fail("give MAP.toml (or --plot STORE)")
    if not args.out:
        return fail("--out STORE: where the map's store goes (a directory, e.g. maps/sine.zarr)")
    if args.scheduler and args.workers is not None:
        return fail("--workers with --scheduler: the cluster's workers are started with "
                    "`dask worker` (docs/maps.md); give one of them")
    if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://")):
        return fail(f"--scheduler {args.scheduler!r}: expected an address like "
                    f"tcp://HOST:PORT")
    workers = args.workers or os.cpu_count() or 1
    kind = "dask" if (args.scheduler or args.dask_local) else "serial" if args.serial else "pool"
    spec, text = load_map_spec(args.map_toml)
    plan = plan_map(spec, text, Path(args.map_toml).resolve().parent)
    bar = ProgressBar(progress_wanted(args.json))

    def progress(done: int, total: int, elapsed_s: float, left_s: float) -> None:
        bar.show(done / total if total else 1.0, elapsed_s, left_s, f"{done}/{total} thresholds")

    try:
        summary = run_map(plan, Path(args.out), kind=kind, workers=workers,
                          scheduler=args.scheduler, overwrite=args.overwrite, progress=progress)
    except OSError as exc:
        if args.scheduler:
            return fail(f"--scheduler {args.scheduler}: cannot connect ({exc})")
        raise
    finally:
        bar.done()
    if args.json:
        print_json(summary)
    else:
        _print_summary(summary)
    return 1 if summary["failed"] else 0


def _print_summary(s: dict[str, Any]) -> None:
    print(f"{s['drive']} map {s['out']}: {s['points']} points × {s['samples'] + 1} stages = "
          f"{s['thresholds']} thresholds in {s['chunks']} chunks "
          f"({s['chunks_done_before']} done before, {s['chunks_computed_now']} computed now)")
    rate = s["thresholds_per_s"]
    print(f"  {s['executor']} on {s['workers']} worker(s): {s['wall_s']:.1f} s wall"
          + (f", {rate:g} thresholds/s" if rate else ""))
    std = s["threshold_std_n_median"]
    print(f"  interpolation error at {s['check_points']} check points: "
          f"{s['interp_error_n']:.3g} N; std over samples: median "
          + (f"{std:.3g} N" if std is not None else "n/a") + f" ({s['uncertainty']})")
    if s["no_preload_holds"] or s["failed"]:
        print(f"  {s['no_preload_holds']} thresholds with no admissible preload (inf), "
              f"{s['failed']} failed (NaN)")
        for m in s["failures"]:
            print(f"    {m}")


def _cmd(args: argparse.Namespace) -> int:
    from app.maps.spec import MapSpecError
    from app.maps.store import MapStoreError
    from drivers.config import ConfigError
    from sim_device.model.params import ModelConfigError

    try:
        return _plot(args) if args.plot else _run(args)
    except (MapSpecError, MapStoreError, ModelConfigError, ConfigError) as exc:
        return fail(str(exc))
    except ValueError as exc:  # e.g. open_map: not a (complete) map store
        return fail(str(exc))


def register(subparsers: Any) -> None:
    """Add `stagelab map`."""
    p = subparsers.add_parser("map", help="a preload design map over a drive grid (parallel, "
                              "resumable), or --plot one")
    p.add_argument("map_toml", nargs="?", metavar="MAP.toml", help="the map's grid "
                   "(docs/maps.md; examples in configs/maps/)")
    p.add_argument("--out", default=None, help="the store (a Zarr directory); with --plot, "
                   "the PNG (default: beside the store)")
    p.add_argument("--workers", type=_workers, default=None,
                   help="local workers (default: the CPU count): a process pool, or with "
                        "--dask-local a Dask LocalCluster of that many processes")
    p.add_argument("--dask-local", action="store_true",
                   help="run on a Dask LocalCluster on this machine instead of the pool")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on this Dask scheduler's workers")
    p.add_argument("--serial", action="store_true", help="no worker processes (debugging)")
    p.add_argument("--overwrite", action="store_true",
                   help="discard an existing store of another map at --out")
    p.add_argument("--plot", default=None, metavar="STORE", help="draw a complete map's "
                   "threshold against frequency per Δy with relation 6 and the ±std band")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd)
