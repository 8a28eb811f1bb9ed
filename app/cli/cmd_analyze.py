"""`stagelab analyze FILE.h5 [--json]`: re-run the analysis of a record and print it."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from app.cli.common import fail, print_json


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "analyze", help="re-run the analysis of a run record and print it",
        description="Re-run the analysis of a run record (HDF5) the way the engine ran it, "
                    "from the data and the protocol stored in the file, and print the results.")
    p.add_argument("file", type=Path, help="run record (.h5)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=cmd_analyze)


def _short(v: Any) -> str:
    if isinstance(v, float):
        return "null" if not math.isfinite(v) else f"{v:.6g}"
    if isinstance(v, list):
        inner = ", ".join(_short(x) for x in v[:10])
        return f"[{inner}{', …' if len(v) > 10 else ''}]"
    return str(v)


def cmd_analyze(args: argparse.Namespace) -> int:
    """Analyse the record in chunks (app.analysis.stream.analyze_record): memory bounded by
    the chunk, so a record of any length (an endurance run of many GB) can be analysed."""
    from app.analysis.record import read_record_info
    from app.analysis.stream import analyze_record
    from app.recorder import RecorderError

    path: Path = args.file
    if not path.is_file():
        return fail(f"{path}: no such file")
    try:
        run = read_record_info(path)
    except (RecorderError, OSError) as exc:
        return fail(str(exc))
    try:
        results = analyze_record(path)
    except ValueError as exc:
        return fail(f"{path}: cannot analyse: {exc}")
    except (RecorderError, OSError) as exc:
        return fail(str(exc))
    out = {"file": str(path), "protocol": run.protocol, "kind": run.protocol_kind,
           "status": run.status, "results": results}
    if args.json:
        print_json(out)
        return 0
    print(f"{path}: {run.protocol} ({run.protocol_kind}), {run.status}")
    for key, value in results.items():
        if isinstance(value, dict) or (isinstance(value, list) and value
                                       and isinstance(value[0], dict)):
            continue  # curves, tables and the FRF: see --json or `stagelab report`
        print(f"  {key}: {_short(value)}")
    model = results.get("model")
    if isinstance(model, dict):
        print("  model: " + ", ".join(f"{k} {_short(v)}" for k, v in model.items()))
    return 0
