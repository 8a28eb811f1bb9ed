"""`stagelab identify RUN.h5 [RUN.h5 ...] --out STAGE.toml`: the model fitted to this rig's runs.

Time-domain least squares on the recorded signals (app.identify, docs/identification.md). The
stage file it writes loads with sim_device.model.params.load_stage_params: give it to the
software with `[model] stage_params` in rig.toml (the detector, the pre-run check and the
predictions), or `--config FILE` / `--stage FILE` where a command takes one.
"""

from __future__ import annotations

import argparse
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.cli.common import fail, print_json


def register(sub: Any) -> None:
    from app.identify import BAND_HZ, BAND_MAX_HZ, BAND_MIN_HZ, DEFAULT_BAND_HZ, STRUCTURES

    p = sub.add_parser("identify", help="fit the model's parameters to this rig's run records",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("records", nargs="+", metavar="RUN.h5", help="run records to fit (read only)")
    p.add_argument("--out", required=True, metavar="STAGE.toml",
                   help="the identified stage file to write (refused if it exists, unless "
                        "--overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--holdout", action="append", default=[], metavar="RUN.h5",
                   help="a record not fitted, predicted by the identified stage "
                        "(cross-validation; repeatable). Without one: leave-one-record-out")
    p.add_argument("--stage", default=None, metavar="FILE",
                   help="the stage file the fit starts from (default: [model] stage_params of "
                        "rig.toml, else configs/stage.toml)")
    p.add_argument("--params", default=None, metavar="A,B,...",
                   help="parameters to fit (default: the stroke per volt, mount, base mass, "
                        "lever input, k1 at each tested offset (0, 3.5, 7 mm) the records are "
                        "at, both damping ratios, hysteresis)")
    p.add_argument("--structure", default="all", metavar="NAME,...",
                   help="structures the model may be given when the default one does not "
                        "describe the records (reduced chi2 above 2): each is fitted and the "
                        "best kept if it halves the chi2 at least (allowed: "
                        f"{', '.join(STRUCTURES)}; all (default); none)")
    p.add_argument("--max-seconds", type=float, default=None, metavar="S",
                   help="use at most this much of each record, s (default 5)")
    p.add_argument("--band-hz", type=float, default=None, metavar="HZ",
                   help="fit in the band below this corner, Hz: the measured and predicted "
                        "displacement both low-passed (zero phase) before the least squares, "
                        "so dynamics above the model's modes do not pull its parameters "
                        f"(e.g. {BAND_HZ:g}: above the model's modes, up to 552 Hz, and the "
                        f"chirps' 1 kHz; default {DEFAULT_BAND_HZ or 0:g}; 0 = the whole band; "
                        f"allowed {BAND_MIN_HZ:g}-{BAND_MAX_HZ:g}). The cross-validation is "
                        "always in the whole band. Experimental: the band's standard "
                        "errors undercover (docs/identification.md)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_identify)


def _start_stage(arg: str | None) -> Path | None:
    if arg:
        return Path(arg)
    from drivers.config import ConfigError, load_rig_config

    try:
        cfg = load_rig_config()
    except ConfigError:
        return None
    return Path(cfg.model.stage_params) if cfg.model.stage_params else None


def parse_structures(text: str) -> tuple[str, ...]:
    """--structure: "all", "none" or names from app.identify.STRUCTURES (checked)."""
    from app import identify as ident

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if names == ("all",):
        return ident.check_structures(None)
    if names == ("none",):
        return ()
    return ident.check_structures(names)


def cmd_identify(args: argparse.Namespace) -> int:
    from app import identify as ident
    from sim_device.model.params import ModelConfigError, load_model_params

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        return fail(f"--out {out}: exists (give --overwrite to replace it)")
    if out.suffix != ".toml":
        return fail(f"--out {out}: a stage file ends in .toml")
    params = ident.DEFAULT_PARAMS
    if args.params:
        params = tuple(p.strip() for p in args.params.split(",") if p.strip())
    max_s = ident.DEFAULT_MAX_SECONDS if args.max_seconds is None else args.max_seconds
    if not (0.01 <= max_s <= 600.0):
        return fail(f"--max-seconds {max_s:g}: Value of {max_s:g} s is not in range "
                    "[0.01, 600] s")
    band = ident.DEFAULT_BAND_HZ if args.band_hz is None else args.band_hz
    try:
        band = ident.check_band_hz(band)
        structures = parse_structures(args.structure)
    except ident.IdentifyError as exc:
        return fail(str(exc))
    start = _start_stage(args.stage)
    try:
        stage, chain = load_model_params(start)
    except ModelConfigError as exc:
        return fail(f"--stage: {exc}")
    seen: set[Path] = set()
    try:
        recs, hold = [], []
        for group, paths in ((recs, args.records), (hold, args.holdout)):
            for path in paths:
                rp = Path(path).resolve()
                if rp in seen:
                    return fail(f"{path}: given twice (a held-out record must not be fitted)")
                seen.add(rp)
                group.append(ident.load_record(path, chain, max_seconds=max_s))
        result = ident.identify(recs, stage, chain, params=params, holdout=hold, band_hz=band,
                                structures=structures)
    except ident.IdentifyError as exc:
        return fail(str(exc))
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    text = ident.render_identified_toml(result, f"identified {stamp}")
    import tomllib

    from sim_device.model.params import ChainParams, StageParams

    data = tomllib.loads(text)  # what it writes loads as a stage file (a bug if not)
    StageParams.model_validate(data["stage"])
    ChainParams.model_validate(data["chain"])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    d = result.as_dict()
    if args.json:
        print_json({"out": str(out), **d})
        return 0
    print(f"identified from {len(recs)} records in {result.fit_s:.1f} s "
          f"({result.nfev} model runs), reduced chi2 {result.reduced_chi2:.2f}, the torque "
          f"tool's estimates x {result.preload_scale:.3f}")
    for f in d["fitted"]:
        print(f"  {f['name']:<34} {f['value']:.6g} ± {f['std_error']:.2g} {f['unit']}"
              f"   (start {f['start']:.6g}, {f['change_pct']:+.2f} %)")
    for r in d["records"] + d["cross_validation"]["records"]:
        print(f"  {r['role']:<8} {Path(r['path']).name}: residual {r['residual_um_rms']:.4f} um "
              f"rms = {r['residual_over_noise']:.2f}x noise {r['noise_um_rms']:.4f} um; preload "
              f"{r['preload_fit_n']:.2f} N (estimate {r['preload_estimate_n']:.2f} N)"
              + ("; at the fit's common scale of the estimates, no refit: "
                 f"{r['residual_at_estimate_um_rms']:.4f} um"
                 if "residual_at_estimate_um_rms" in r else ""))
    print(f"cross-validation: {result.cross_validation_method}")
    for note in result.notes[1:]:
        print(note)
    print(f"wrote {out}: use it with [model] stage_params = \"{out}\" in rig.toml")
    return 0
