"""`eval-detector --identify`: characterise the plant, identify it, and hand that to the detector.

What an operator does on a new rig (docs/identification.md), done on the evaluation's plant:
1. the plant — the model with its parameters moved (`--mismatch`) or a structural variant
   (`--variant`) — becomes the simulated rig's `[sim]` plant (a stage file written for the
   mismatched parameters, `[sim] variant` for a variant);
2. configs/experiments/characterise.toml runs on that simulated rig through the whole chain
   (engine, DAQ twin, amplifier twin, torque tool's preload estimate), into records;
3. `app.identify.identify` fits the detector's model (the shipped stage file) to the records
   (the triangle held out), exactly as `stagelab identify` does;
4. the identified stage file is what the detector then keeps (`DetectorConfig.stage_path`).

The evaluation never passes the plant's parameters to the detector: only the records do.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: A characterise run whose name holds this is held out (predicted, not fitted); the others are
#: fitted (configs/experiments/characterise.toml).
HOLDOUT_MARK = "holdout"


@dataclass(frozen=True)
class IdentifiedPlant:
    stage_path: Path  # the identified stage file (what the detector keeps)
    summary: dict[str, Any]  # what the identification found (for the evaluation's JSON)


def identify_plant(workdir: str | Path | None = None, *, rig_path: str | None = None,
                   stage_path: str | None = None, mismatch: float = 0.0,
                   variant: str = "none", seed: int = 0, experiment: str = "characterise",
                   params: tuple[str, ...] | None = None,
                   band_hz: float | None = None,
                   structures: tuple[str, ...] | None = None) -> IdentifiedPlant:
    """Run characterise on the plant, identify the detector's model from the records.

    workdir: where the plant's stage file, the records and the identified stage go (a new
    temporary directory when None; kept, so the evidence can be read afterwards).
    """
    from app import identify as ident
    from app.api import run_experiment
    from app.detection.evaluate import mismatched_stage
    from drivers.config import load_rig_config
    from sim_device.model.params import load_model_params

    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="identify-"))
    work.mkdir(parents=True, exist_ok=True)
    model_stage, model_chain = load_model_params(stage_path)
    overrides = [f"sim.variant={variant!r}".replace("'", '"')]
    if mismatch:
        plant_file = work / "plant-stage.toml"
        plant_file.write_text(ident.render_params_toml(
            mismatched_stage(model_stage, mismatch), model_chain,
            f"the evaluation's plant: the model with its parameters moved by {mismatch:g} "
            "(app.detection.evaluate.MISMATCH_SIGNS)"), encoding="utf-8")
        overrides.append(f'sim.stage_params="{plant_file.as_posix()}"')
    elif stage_path is not None:
        overrides.append(f'sim.stage_params="{Path(stage_path).as_posix()}"')
    rig = load_rig_config(rig_path, overrides)
    results = run_experiment(experiment, rig=rig, sim=True, seed=seed,
                             out_dir=work / "records")
    by_name: dict[str, Path] = {}
    for r in results:
        if r.status != "complete" or r.file is None:
            raise RuntimeError(f"characterise on the plant: run {r.protocol!r} ended "
                               f"{r.status} ({r.abort_reason or 'no record'}): cannot identify")
        by_name[r.protocol] = Path(r.file)
    fit_names = [n for n in by_name if HOLDOUT_MARK not in n]
    hold_names = [n for n in by_name if HOLDOUT_MARK in n]
    if not fit_names or not hold_names:
        raise RuntimeError(f"characterise on the plant: runs {sorted(by_name)}: need fitted "
                           f"runs and one whose name holds {HOLDOUT_MARK!r}")
    recs = [ident.load_record(by_name[n], model_chain) for n in fit_names]
    hold = [ident.load_record(by_name[n], model_chain) for n in hold_names]
    result = ident.identify(recs, model_stage, model_chain, holdout=hold,
                            params=params or ident.DEFAULT_PARAMS,
                            band_hz=band_hz if band_hz is not None else ident.DEFAULT_BAND_HZ,
                            structures=structures)
    out = work / "identified-stage.toml"
    out.write_text(ident.render_identified_toml(
        result, f"identified on the evaluation's plant (variant {variant}, mismatch "
        f"{mismatch:g})"), encoding="utf-8")
    d = result.as_dict()
    # the simulated torque tool's systematic error in this session (its estimates / the twin's
    # true preload, from the records' ground truth): the evaluation's estimates carry it too,
    # as a rig's tool's would (the detector then scales them by the identified κ)
    bias = [rec.preload_estimate_n / _true_preload_n(rec.path) for rec in (*recs, *hold)]
    summary = {
        "stage_path": str(out),
        "records_dir": str(work / "records"),
        "reduced_chi2": result.reduced_chi2,
        "structure": list(result.structure),
        "fit_s": result.fit_s,
        "preload_scale": result.preload_scale,
        "torque_tool_bias": float(sum(bias) / len(bias)),
        "fitted": [{k: f[k] for k in ("name", "value", "std_error", "start", "change_pct")}
                   for f in d["fitted"]],
        "holdout_residual_over_noise": d["cross_validation"]["max_residual_over_noise"],
        # what `stagelab identify` warns of (a worse stage than the start, a held-out run
        # predicted above twice the noise: the model lacks something the plant has)
        "warnings": [n for n in result.notes if n.startswith("WARNING")],
    }
    return IdentifiedPlant(out, summary)


def _true_preload_n(path: Path) -> float:
    """The simulated rig's true preload of a record (its /entry/sim ground truth), N."""
    import h5py

    with h5py.File(path, "r") as f:
        return float(f["entry/sim/true_preload_n"][()])
