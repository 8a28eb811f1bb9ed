"""`stagelab report FILE.h5|DIR [--out DIR] [--json]`: PNG figures and a Markdown summary."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.cli.common import fail, print_json


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "report", help="figures and a Markdown summary of a run or a campaign folder",
        description="Write PNG figures (time traces, displacement-voltage loops, Bode plots; for "
                    "a folder also the campaign's summary plots) and a Markdown summary, with "
                    "the twin's figures beside the paper's measured ones for a campaign.")
    p.add_argument("target", type=Path, help="a run record (.h5) or a folder of them")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: <stem>_report/ beside a file, <DIR>/report/)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from app.report import ReportError, report

    try:
        summary = report(args.target, args.out)
    except ReportError as exc:
        return fail(str(exc))
    if args.json:
        print_json(summary)
        return 0
    print(f"report written to {summary['out_dir']}")
    for r in summary["runs"]:
        note = f" (analysis: {r['analysis_error']})" if r.get("analysis_error") else ""
        print(f"  {Path(r['file']).name}: {r['kind']} {r['status']}{note}")
    camp = summary.get("campaign")
    if camp:
        print(f"  campaign summary: {camp['markdown']}")
    return 0
