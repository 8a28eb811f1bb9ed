"""`stagelab eval-detector`: score the separation detector against the simulated rig's truth."""

from __future__ import annotations

import argparse
import time
from typing import Any

from app.cli.common import ProgressBar, fail, print_json, progress_wanted


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "eval-detector",
        help="score the live separation detector on a labelled matrix of simulated runs",
        description="Run a labelled matrix (waveform × drive × amplitude × preload around and far "
        "from the threshold × offset × sensor noise) through the lumped model in-process, feed "
        "the detector what the rig's DAQ would deliver, and score it against the ground truth.",
    )
    p.add_argument("--quick", action="store_true",
                   help="the smaller tuning matrix (same as --matrix quick)")
    p.add_argument("--matrix", default=None, metavar="NAME",
                   help="quick | full (the matrices the detector was tuned on) | holdout (other "
                   "drives, amplitudes, offsets, noise levels and seeds, never tuned on: the one "
                   "reported); default full")
    p.add_argument("--variant", default="none", metavar="NAME",
                   help="the plant is this structural variant of the model (docs/plants.md): "
                   "none | second_mode | creep | contact_exponent | sensor_drift_hum | "
                   "amplifier_error | friction_law; its parameters from --rig's [sim.variants]")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--rig", default=None, help="rig config (default configs/rig.toml)")
    p.add_argument("--stage", default=None, help="model config (default configs/stage.toml)")
    p.add_argument("--sample-rate-hz", type=float, default=100_000.0,
                   help="DAQ sample rate, Hz (default 100000)")
    p.add_argument("--block-samples", type=int, default=100,
                   help="samples per block fed to the detector (default 100 = 1 ms at 100 kHz)")
    p.add_argument("--seed", type=int, default=None,
                   help="first noise seed of the matrix (default 1; holdout 100001)")
    p.add_argument("--mismatch", type=float, default=0.0,
                   help="move the simulated plant's parameters this fraction away from the "
                   "calibrated model the detector uses (mass, stiffnesses, damping, friction, "
                   "stroke; see docs/detection.md), [0, 0.3], default 0")
    p.add_argument("--preload-error", type=float, default=None,
                   help="relative rms error of the preload estimate handed to the detector, "
                   "[0, 0.5] (default 0.1; the torque tool's nut factor scatters by ±0.25)")
    p.add_argument("--method", choices=("bank", "held_reference"), default="bank",
                   help="detector method (default bank; held_reference is the first method)")
    p.add_argument("--detector-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="set one DetectorConfig field for this evaluation (repeatable; e.g. "
                   "bank_observer_tau_s=0.005): how a tuning choice is measured")
    p.add_argument("--identify", action="store_true",
                   help="first characterise the plant (configs/experiments/characterise.toml on "
                   "the simulated rig whose plant it is), identify the detector's model from "
                   "those records (as `stagelab identify`), and evaluate the detector keeping "
                   "the identified stage")
    p.add_argument("--characterise", default="characterise", metavar="EXP.toml",
                   help="with --identify: the experiment run on the plant (default "
                   "configs/experiments/characterise.toml; its runs whose names hold 'holdout' "
                   "are held out)")
    p.add_argument("--identify-params", default=None, metavar="A,B,...",
                   help="with --identify: the parameters to fit (as `stagelab identify "
                   "--params`; default its default set)")
    p.add_argument("--identify-band-hz", type=float, default=None, metavar="HZ",
                   help="with --identify: fit in the model's band below this corner, Hz "
                   "(stagelab identify --band-hz; default the whole band)")
    p.add_argument("--identify-structure", default=None, metavar="NAME,...",
                   help="with --identify: the structures the identification may add (as "
                   "`stagelab identify --structure`; default all)")
    p.add_argument("--identify-dir", default=None, metavar="DIR",
                   help="with --identify: keep the plant's records and the identified stage "
                   "here (default a new temporary directory)")
    p.add_argument("--limit", type=int, default=None,
                   help="run only the first N cases of the matrix (for smoke tests)")
    p.set_defaults(func=run)


def _detector_overrides(items: list[str]) -> dict[str, Any]:
    """FIELD=VALUE pairs as DetectorConfig keyword arguments (VALUE a TOML value, as rig.toml
    overrides take it); ValueError naming the item otherwise."""
    from app.detection.detector import DetectorConfig
    from drivers.config import _parse_value

    out: dict[str, Any] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"{item!r} is not FIELD=VALUE")
        if name in ("method", "stage_path"):
            raise ValueError(f"{name}: set by --method / --stage, not here")
        if name not in DetectorConfig.model_fields:
            raise ValueError(f"{name}: not a DetectorConfig field (app/detection/detector.py)")
        out[name] = _parse_value(raw.strip())
    return out


def _check_args(args: argparse.Namespace) -> str | None:
    if not (10_000.0 <= args.sample_rate_hz <= 1_000_000.0):
        return (f"--sample-rate-hz: Value of {args.sample_rate_hz:g} Hz is not in range "
                f"[10000, 1e+06] Hz")
    if not (1 <= args.block_samples <= 1_000_000):
        return f"--block-samples: Value of {args.block_samples} is not in range [1, 1000000]"
    if args.identify_dir is not None and not args.identify:
        return "--identify-dir: only with --identify"
    if args.characterise != "characterise" and not args.identify:
        return "--characterise: only with --identify"
    if args.identify_params is not None and not args.identify:
        return "--identify-params: only with --identify"
    if args.identify_band_hz is not None and not args.identify:
        return "--identify-band-hz: only with --identify"
    if args.identify_structure is not None:
        if not args.identify:
            return "--identify-structure: only with --identify"
        from app.cli.cmd_identify import parse_structures
        from app.identify import IdentifyError

        try:
            parse_structures(args.identify_structure)
        except IdentifyError as exc:
            return str(exc).replace("--structure", "--identify-structure", 1)
    if args.identify_band_hz is not None:
        from app.identify import IdentifyError, check_band_hz

        try:
            check_band_hz(args.identify_band_hz)
        except IdentifyError as exc:
            return str(exc).replace("--band-hz", "--identify-band-hz", 1)
    if args.limit is not None and args.limit < 1:
        return f"--limit: Value of {args.limit} is not in range [1, inf)"
    if not (0.0 <= args.mismatch <= 0.3):
        return f"--mismatch: Value of {args.mismatch:g} is not in range [0, 0.3]"
    if args.preload_error is not None and not (0.0 <= args.preload_error <= 0.5):
        return f"--preload-error: Value of {args.preload_error:g} is not in range [0, 0.5]"
    if args.seed is not None and args.seed < 0:
        return f"--seed: Value of {args.seed} is not in range [0, inf)"
    from app.detection.evaluate import MATRICES
    from drivers.config import SIM_VARIANTS

    if args.matrix is not None and args.matrix not in MATRICES:
        return f"--matrix: Value of {args.matrix!r} is not one of {', '.join(MATRICES)}"
    if args.quick and args.matrix not in (None, "quick"):
        return f"--quick with --matrix {args.matrix}: give one of them"
    if args.variant not in SIM_VARIANTS:
        return f"--variant: Value of {args.variant!r} is not one of {', '.join(SIM_VARIANTS)}"
    return None


def run(args: argparse.Namespace) -> int:
    problem = _check_args(args)
    if problem:
        return fail(problem)
    from app.detection import evaluate as ev
    from drivers.config import load_rig_config

    matrix = args.matrix or ("quick" if args.quick else "full")
    try:
        daq = ev.daq_view_from_rig(args.rig)
        variant_params = load_rig_config(args.rig).sim.variants
        factory = ev.model_plant_factory(args.stage, mismatch=args.mismatch,
                                         variant=args.variant, variant_params=variant_params)
    except (OSError, ValueError) as exc:  # config errors name the file, field, value and range
        return fail(str(exc))
    cases = ev.build_named_matrix(matrix, factory, args.sample_rate_hz, seed=args.seed)
    if args.limit is not None:
        cases = cases[: args.limit]

    bar = ProgressBar(progress_wanted(args.json))
    t0 = time.monotonic()

    def progress(done: int, total: int) -> None:
        # the time left from the mean time per case so far (the matrix's cases are alike)
        elapsed = time.monotonic() - t0
        left = elapsed / done * (total - done) if done else float("nan")
        bar.show(done / total if total else 1.0, elapsed, left, f"case {done}/{total}",
                 force=done == total)

    from app.detection.detector import DetectorConfig

    detector_stage = args.stage
    identified: dict[str, Any] | None = None
    if args.identify:
        from app.cli.cmd_identify import parse_structures
        from app.detection.identify_plant import identify_plant
        from app.identify import IdentifyError

        if not args.json:
            print("characterising the plant and identifying the detector's model ...",
                  flush=True)
        try:
            ip = identify_plant(args.identify_dir, rig_path=args.rig, stage_path=args.stage,
                                mismatch=args.mismatch, variant=args.variant,
                                seed=0 if args.seed is None else args.seed,
                                experiment=args.characterise, band_hz=args.identify_band_hz,
                                structures=(parse_structures(args.identify_structure)
                                            if args.identify_structure is not None else None),
                                params=(tuple(x.strip() for x in args.identify_params.split(",")
                                              if x.strip()) if args.identify_params else None))
        except (OSError, ValueError, RuntimeError, IdentifyError) as exc:
            return fail(f"--identify: {exc}")
        detector_stage, identified = str(ip.stage_path), ip.summary
        t0 = time.monotonic()
    from pydantic import ValidationError

    from drivers.config import format_validation_error

    try:
        config = DetectorConfig(method=args.method, stage_path=detector_stage,
                                **_detector_overrides(args.detector_set))
    except ValidationError as exc:
        return fail(format_validation_error(exc, DetectorConfig, "--detector-set"))
    except ValueError as exc:
        return fail(f"--detector-set: {exc}")
    try:
        result = ev.evaluate(cases, factory, daq, sample_rate_hz=args.sample_rate_hz,
                             block_samples=args.block_samples, config=config,
                             progress=progress,
                             preload_error=(ev.PRELOAD_ESTIMATE_ERROR
                                            if args.preload_error is None
                                            else args.preload_error),
                             tool_bias=identified["torque_tool_bias"] if identified else 1.0)
    finally:
        bar.done()
    result["quick"] = matrix == "quick"
    result["matrix_name"] = matrix
    result["plant_variant"] = args.variant
    result["plant_mismatch"] = args.mismatch
    result["method"] = args.method
    result["identified"] = identified
    if args.json:
        print_json(result)
        return 0
    _print_summary(result)
    return 0


def _fmt(x: Any, unit: str = "") -> str:
    if x is None:
        return "n/a"
    return f"{x:.3f}{unit}" if isinstance(x, float) else f"{x}{unit}"


def _print_summary(r: dict[str, Any]) -> None:
    rules = r["rules"]
    print(f"detector evaluation, matrix {r['matrix_name']}, plant {r['plant_variant']} "
          f"(mismatch {r['plant_mismatch']:g}): {r['matrix']['cases']} cases, {r['matrix']['simulated_s']} s "
          f"simulated at {rules['sample_rate_hz']:g} Hz, blocks of {rules['block_samples']} "
          f"samples ({rules['block_ms']:g} ms), {r['elapsed_s']} s")
    if r.get("identified"):
        i = r["identified"]
        print(f"  detector's model identified on the plant: reduced chi2 "
              f"{i['reduced_chi2']:.2f}, held-out run at {i['holdout_residual_over_noise']:.2f}x "
              f"the noise floor ({i['stage_path']})")
        for w in i.get("warnings", []):
            print(f"  identify: {w}")
    print(f"  recall (separations >= {rules['min_separation_ms']:g} ms): {_fmt(r['recall'])}"
          f"  ({r['matched_separations']}/{r['scorable_separations']})")
    print(f"    deep (>= 0.5 ms or >= 1 um gap): {_fmt(r['recall_deep'])}  "
          f"({r['matched_deep']}/{r['scorable_deep']}); shallow: {_fmt(r['recall_shallow'])}  "
          f"({r['matched_shallow']}/{r['scorable_shallow']}); by duration alone, >= 0.5 ms: "
          f"{_fmt(r['recall_long'])} ({r['scorable_long']}), shorter: "
          f"{_fmt(r['recall_short'])}")
    print(f"  precision: {_fmt(r['precision'])}  ({r['detected_events']} events, matched one "
          f"to one)")
    print(f"  false alarms per 1e4 cycles without separation: "
          f"{_fmt(r['false_alarms_per_1e4_cycles'])}  ({r['false_alarms']} in "
          f"{r['separation_free_cycles']:g} cycles)")
    print(f"  latency p50 / p99: {_fmt(r['latency_ms_p50'], ' ms')} / "
          f"{_fmt(r['latency_ms_p99'], ' ms')}  (onset → end of the alarm's block)")
    print(f"  separations with the sensor at a rail (not scored): {r['unobservable_separations']}")
    for key, val in r["paper_conditions"].items():
        print(f"  paper {key}: flagged in {val['runs_flagged']}/{val['runs']} runs "
              f"(truly separated in {val['runs_truly_separated']})")
