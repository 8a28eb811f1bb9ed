"""`stagelab advise EXPERIMENT.toml`: the preload a drive needs, its margin, the torque to set.

    stagelab advise configs/experiments/square.toml
    stagelab advise paper-campaign --json
    stagelab advise sine --map maps/sine.zarr --margin 1.5

For the drive the experiment file compiles (or every run of a campaign, then the overall need):
"set at least F N (+ margin M N); at your screwdriver's nut factor K that is T N·m ± ΔT", and
which source gave F: a map covering the drive (--map STORE or a directory of stores, repeatable;
then $STAGELAB_MAPS; then the user's maps directory), else the pre-run check's simulated
threshold on the model (`[model] stage_params` of the rig config), else the paper's relation 6
(docs/advisor.md). The torque relation and its uncertainty are the rig config's
`[torque.preload]`. With --json one JSON object goes to stdout. Exit code 0 when a preload keeps
contact, 1 when no admissible preload does, 2 on bad input.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from app.cli.common import fail, print_json


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "advise", help="the preload (and screwdriver torque) an experiment's drive needs",
        description="The least preload that keeps PZT and stage in contact under an "
                    "experiment's drive, its margin and the torque to set (docs/advisor.md).")
    p.add_argument("experiment", help="experiment TOML file (or a name in configs/experiments/)")
    p.add_argument("--map", dest="maps", action="append", default=[], metavar="STORE",
                   help="a map store or a directory of them, searched first (repeatable)")
    p.add_argument("--margin", type=float, default=None, metavar="N",
                   help="margin over the threshold, N (default: coverage × the threshold's "
                        "and the torque reading's combined uncertainty)")
    p.add_argument("--coverage", type=float, default=None, metavar="K",
                   help="coverage factor of the default margin and of ±ΔT (default 2)")
    p.add_argument("--offset-mm", type=float, default=None,
                   help="the offset Δy, mm (default the experiment's [sim] offset_mm, else 0)")
    p.add_argument("--preload-n", type=float, default=None,
                   help="the preload a sine given in µm is converted to volts at, N (default "
                        "the experiment's [sim] preload_n)")
    p.add_argument("--rig", default=None, help="rig config (default configs/rig.toml)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=cmd_advise)


def _bad_number(args: argparse.Namespace) -> str | None:
    """The first refused numeric flag, in one line (the flag, the value, what is allowed)."""
    checks = (("--margin", args.margin, 0.0, math.inf, "N", True),
              ("--coverage", args.coverage, 0.0, math.inf, "", False),
              ("--offset-mm", args.offset_mm, 0.0, 7.0, "mm", True),
              ("--preload-n", args.preload_n, 0.0, 100.0, "N", True))
    for flag, value, low, high, unit, closed in checks:
        if value is None:
            continue
        below = value < low if closed else value <= low
        if not math.isfinite(value) or below or value > high:
            u = f" {unit}" if unit else ""
            return (f"{flag} {value:g}: Value of {value:g}{u} is not in range "
                    f"{'[' if closed else '('}{low:g}, {high:g}]{u}")
    return None


def _model(rig_cfg: Any) -> tuple[Any, str]:
    """The calibrated model (the check's), else the paper's criterion; and a note if so."""
    from app.protocols.checks import CriterionModel
    from app.rig_session import StageCriterion

    path = Path(rig_cfg.model.stage_params) if rig_cfg.model.stage_params else None
    try:
        return StageCriterion.load(path, rig_config=rig_cfg), ""
    except (OSError, ValueError) as exc:
        return CriterionModel(), f"stage parameters unavailable ({exc}): the paper's criterion"


def cmd_advise(args: argparse.Namespace) -> int:
    from app.config import ConfigError, load_experiment
    from app.maps.advise import DEFAULT_COVERAGE, advise, advise_campaign, default_map_search
    from app.protocols import Campaign
    from app.rig_session import limits_from_rig_config
    from drivers.config import ConfigError as RigConfigError
    from drivers.config import load_rig_config

    problem = _bad_number(args)
    if problem:
        return fail(problem)
    for m in args.maps:
        if not Path(m).exists():
            return fail(f"--map {m}: no such map store or directory")
    try:
        exp = load_experiment(args.experiment)
    except ConfigError as exc:
        return fail(str(exc))
    try:
        rig_cfg = load_rig_config(args.rig)
    except RigConfigError as exc:
        return fail(str(exc))
    model, note = _model(rig_cfg)
    rng = rig_cfg.daq.ao_range(rig_cfg.daq.amplifier_ao_channel)
    limits = limits_from_rig_config(rig_cfg, rng.low_v, rng.high_v)
    offset_mm = args.offset_mm if args.offset_mm is not None else (exp.sim.offset_mm or 0.0)
    preload_n = args.preload_n if args.preload_n is not None else exp.sim.preload_n
    search = default_map_search(args.maps)
    kw: dict[str, Any] = {"search": search, "preload_config": rig_cfg.torque.preload,
                          "coverage": args.coverage or DEFAULT_COVERAGE, "margin_n": args.margin}
    try:
        if isinstance(exp.protocol, Campaign):
            result: Any = advise_campaign(exp.protocol, model, limits, offset_mm=offset_mm,
                                          preload_n=preload_n, **kw)
            steps = result.steps
        else:
            result = advise(exp.protocol, model, limits, offset_mm=offset_mm,
                            preload_n=preload_n, **kw)
            steps = [result]
    except ValueError as exc:
        return fail(f"{Path(str(args.experiment)).name}: {exc}")
    holds = all(a.holds_at_any_preload for a in steps)
    if args.json:
        out = result.as_dict()
        out["search"] = [str(p) for p in search]
        out["model"] = getattr(model, "source", "")
        out["note"] = note
        print_json({"advice": out})
        return 0 if holds else 1
    if note:
        print(f"note: {note}")
    for a in steps:
        print(f"{a.protocol}: {a.sentence()}")
        if a.holds_at_any_preload:
            print(f"  {a.margin_text()}")
    if isinstance(exp.protocol, Campaign):
        print(result.sentence())
    return 0 if holds else 1
