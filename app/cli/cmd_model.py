"""`stagelab model ...`: the lumped model from the command line (each sub-command has --json).

    stagelab model predict --offset-mm DY --preload-n FP [--voltage-v V]
    stagelab model min-preload --drive-hz F --amplitude-um A [--fn-hz FN] [--offset-mm DY]
    stagelab model separation-threshold --drive-hz F --amplitude-um A [--offset-mm DY]
    stagelab model simulate --waveform sine|square|triangle --drive-hz F
                            (--amplitude-um A | --low-v L --high-v H) --preload-n FP
                            --offset-mm DY --duration-s T [--out FILE.h5]
    stagelab model calibrate [--out configs/stage.toml]
"""

from __future__ import annotations

import argparse
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.common import fail, print_json

CONFIG_HELP = "model parameters file (default: configs/stage.toml)"


def _default_config() -> Path:
    return Path(__file__).resolve().parents[2] / "configs" / "stage.toml"


def _load(args: argparse.Namespace) -> tuple[Any, Any]:
    from sim_device.model.params import load_model_params

    return load_model_params(args.config)


# ----------------------------------------------------------------------------------------------
def _cmd_predict(args: argparse.Namespace) -> int:
    from sim_device.model.modal import modal
    from sim_device.model.statics import static_state

    stage, chain = _load(args)
    st = static_state(stage, chain, args.offset_mm, args.preload_n, args.voltage_v)
    md = modal(stage, chain, args.offset_mm, args.preload_n)
    out = {
        "offset_mm": args.offset_mm,
        "preload_n": args.preload_n,
        "voltage_v": args.voltage_v,
        "displacement_um": st.displacement_um,
        "loaded_stroke_um": st.loaded_stroke_um,
        "free_stroke_um": st.free_stroke_um,
        "contact_force_n": st.contact_force_n,
        "fnf_hz": md.fnf_hz,
        "second_mode_hz": md.second_hz,
        "stage_alone_hz": md.stage_alone_hz,
        "tangent_stiffness_n_per_um": md.tangent_stiffness_n_per_um,
        "contact_stiffness_n_per_um": md.contact_stiffness_n_per_um,
        "operating_point_um": st.stage_um - st.loaded_stroke_um,
    }
    if args.json:
        print_json(out)
    else:
        print(f"Δy = {args.offset_mm:g} mm, F_p = {args.preload_n:g} N, V = {args.voltage_v:g} V")
        print(f"  static output displacement: {st.displacement_um:.2f} µm")
        print(f"  first natural frequency:    {md.fnf_hz:.2f} Hz (stage alone "
              f"{md.stage_alone_hz:.2f} Hz)")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from sim_device.model.calibration import calibrate, render_stage_toml
    from sim_device.model.params import ChainParams, load_chain_params

    out_path = Path(args.out) if args.out else _default_config()
    chain = load_chain_params(out_path) if out_path.exists() else ChainParams()
    result = calibrate(chain)
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    text = render_stage_toml(result, chain, f"generated {stamp}")
    if not args.dry_run:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(text, encoding="utf-8")
    rows = [r.as_dict() for r in result.rows]
    payload = {
        "written": None if args.dry_run else str(out_path),
        "success": result.success,
        "cost": result.cost,
        "all_within_tolerance": result.all_within_tolerance,
        "rows": rows,
        "fitted": {k: getattr(result.stage, k) for k in (
            "stage_mass_kg", "stage_linear_stiffness_n_per_um",
            "stage_cubic_stiffness_n_per_um3", "pzt_free_stroke_um_per_v",
            "pzt_stiffness_n_per_um", "pzt_mass_kg", "contact_hertz_n_per_um1p5")},
    }
    if args.json:
        print_json(payload)
    else:
        print(f"{'target':<8}{'Δy mm':>7}{'F_p N':>7}{'target':>10}{'model':>10}{'err %':>8}")
        for r in rows:
            print(f"{r['kind']:<8}{r['offset_mm']:>7g}{r['preload_n']:>7g}{r['target']:>10.2f}"
                  f"{r['model']:>10.2f}{r['error_pct']:>8.3f}  {r['unit']}")
        print("written:", payload["written"])
    return 0 if result.all_within_tolerance else 1


# ----------------------------------------------------------------------------------------------
def _finite(name: str):  # type: ignore[no-untyped-def]
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name}: {text!r} is not a number") from exc
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name}: {text!r} is not finite")
        return v

    return parse


def _run_guarded(func):  # type: ignore[no-untyped-def]
    """Turn the model's validation errors into one-line user errors (no traceback)."""

    def wrapper(args: argparse.Namespace) -> int:
        from sim_device.model.params import ModelConfigError

        try:
            return int(func(args))
        except (ModelConfigError, ValueError) as exc:
            return fail(str(exc))

    return wrapper


def register(subparsers: Any) -> None:
    """Add `stagelab model` and its sub-commands."""
    model = subparsers.add_parser("model", help="the lumped stage model: statics, modal, "
                                  "criterion, time-domain simulation, calibration")
    sub = model.add_subparsers(dest="model_command", metavar="SUBCOMMAND")
    model.set_defaults(func=lambda args: (model.print_help(), 2)[1])

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--json", action="store_true", help="print one JSON object")
        p.add_argument("--config", default=None, help=CONFIG_HELP)

    p = sub.add_parser("predict", help="static output and FNF at an offset and preload")
    p.add_argument("--offset-mm", type=_finite("offset-mm"), required=True)
    p.add_argument("--preload-n", type=_finite("preload-n"), required=True)
    p.add_argument("--voltage-v", type=_finite("voltage-v"), default=100.0)
    common(p)
    p.set_defaults(func=_run_guarded(_cmd_predict))

    p = sub.add_parser("calibrate", help="fit the model to the measured tables, write stage.toml")
    p.add_argument("--out", default=None, help="where to write (default configs/stage.toml)")
    p.add_argument("--dry-run", action="store_true", help="fit and print, write nothing")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run_guarded(_cmd_calibrate))

    _register_more(sub, common)


def _register_more(sub: Any, common: Any) -> None:
    """Sub-commands that need the criterion and the time-domain model."""
    del sub, common


__all__ = ["register", "np"]
