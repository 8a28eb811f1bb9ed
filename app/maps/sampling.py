"""The stage a map is computed on and its Monte-Carlo draws from the stage file's standard errors.

Where the standard errors are: a calibrated stage file (`stagelab model calibrate`,
sim_device.model.calibration.render_stage_toml) lists `[[calibration.fitted]]` entries
(name, value, std_error); an identified one (`stagelab identify`, app.identify) lists
`[[identification.fitted]]` with `k1` meaning stage_linear_stiffness_n_per_um at
[identification] k1_offset_mm and `hysteresis_fraction` a [chain] field. Names like
`stage_linear_stiffness_n_per_um[1]` are one node of a list. A stage file with neither has no
standard errors: every sample is the nominal stage, and the store says so
(attribute `uncertainty` = "none in the stage file").

Draws are normals about the nominal values, x_i = x̂_i + σ_i·z_i, independent for a calibrated
file and correlated as an identified one's [identification] correlation says (its estimates
share a force scale: the mass and the stiffnesses move together); a draw the stage model refuses (e.g. a non-positive mass, k1 not increasing
with Δy) is drawn again. Sample i's generator is numpy's default_rng((seed, i)), so sample i is
the same whatever the number of samples.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from app.maps.points import StageSample

#: Redraws of one sample before giving up (a draw the stage model refuses).
MAX_REDRAWS = 100
_NODE = re.compile(r"^(\w+)\[(\d+)\]$")


@dataclass(frozen=True)
class StdError:
    """One fitted parameter's standard error as the stage file gives it."""

    name: str  # as in the file (e.g. stage_linear_stiffness_n_per_um[1], k1)
    section: str  # "stage" or "chain"
    field: str  # the StageParams / ChainParams field
    node: int | None  # the list element, for a list field
    std_error: float
    #: the correlations with the other entries of the list (same order), when the stage file
    #: carries them ([identification] correlation); empty when it does not
    correlation: tuple[float, ...] = ()


def resolve_stage_path(stage: str, map_dir: Path) -> Path | None:
    """The stage file a map uses: [map] stage (relative to the MAP.toml), else the rig's model
    ([model] stage_params of rig.toml, as the pre-run check and the detector use it), else None
    (= configs/stage.toml, `stagelab model`'s default)."""
    if stage:
        p = Path(stage)
        return p if p.is_absolute() else map_dir / p
    from drivers.config import load_rig_config

    cfg = load_rig_config()
    return Path(cfg.model.stage_params) if cfg.model.stage_params else None


def load_stage(path: Path | None) -> tuple[Any, Any, Path]:
    """(StageParams, the rig's ChainParams, the file) as `stagelab model` loads them:
    load_model_params, then sim_device.rig.chain_from_config with the configured rig."""
    from drivers.config import load_rig_config
    from sim_device.model.params import default_stage_config_path, load_model_params
    from sim_device.rig import chain_from_config

    stage, chain = load_model_params(path)
    return stage, chain_from_config(chain, load_rig_config()), Path(
        path if path is not None else default_stage_config_path())


def std_errors(path: Path) -> list[StdError]:
    """The standard errors the stage file carries (empty when none)."""
    from sim_device.model.params import ChainParams, StageParams

    with path.open("rb") as fh:
        doc = tomllib.load(fh)
    out: list[StdError] = []
    cal = doc.get("calibration", {}).get("fitted", [])
    ident = doc.get("identification", {})
    k1_offset = ident.get("k1_offset_mm")
    fitted_id = list(ident.get("fitted", []))
    corr = ident.get("correlation")
    corr_ok = (isinstance(corr, list) and len(corr) == len(fitted_id)
               and all(isinstance(r, list) and len(r) == len(fitted_id) for r in corr))
    for k, entry in enumerate([*cal, *fitted_id]):
        name = str(entry.get("name", ""))
        se = float(entry.get("std_error", math.nan))
        if not (math.isfinite(se) and se > 0):
            continue
        node: int | None = None
        fld = name
        m = _NODE.match(name)
        if m:
            fld, node = m.group(1), int(m.group(2))
        elif name == "k1":
            from sim_device.model.params import TESTED_OFFSETS_MM

            fld = "stage_linear_stiffness_n_per_um"
            node = next((i for i, o in enumerate(TESTED_OFFSETS_MM)
                         if k1_offset is not None and abs(o - float(k1_offset)) < 1e-9), 0)
        section = ("stage" if fld in StageParams.model_fields else
                   "chain" if fld in ChainParams.model_fields else "")
        if section:
            row: tuple[float, ...] = ()
            j = k - len(cal)
            if corr_ok and not cal and 0 <= j:
                row = tuple(float(c) for c in corr[j])
            out.append(StdError(name, section, fld, node, se, row))
    if any(len(e.correlation) != len(fitted_id) for e in out) or len(out) != len(fitted_id):
        # a correlation only where every row is there and every entry was kept
        out = [StdError(e.name, e.section, e.field, e.node, e.std_error) for e in out]
    return out


def _normals(errors: list[StdError], rng: np.random.Generator) -> np.ndarray:
    """One draw of the standardised errors: independent, or correlated as the file says
    (z = L·n, L·Lᵀ the correlation matrix with negative eigenvalues clipped)."""
    n = rng.standard_normal(len(errors))
    if not errors or not errors[0].correlation:
        return n
    c = np.asarray([e.correlation for e in errors], dtype=np.float64)
    w, v = np.linalg.eigh(0.5 * (c + c.T))
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ (v.T @ n)


def _perturbed(stage: Any, chain: Any, errors: list[StdError], rng: np.random.Generator
               ) -> tuple[Any, Any]:
    st = stage.model_dump()
    ch = chain.model_dump()
    zs = _normals(errors, rng)
    for e, z_e in zip(errors, zs, strict=True):
        target = st if e.section == "stage" else ch
        z = float(z_e)
        if e.node is None:
            target[e.field] = float(target[e.field]) + e.std_error * z
        else:
            vals = list(target[e.field])
            vals[e.node] = float(vals[e.node]) + e.std_error * z
            target[e.field] = vals
    return type(stage).model_validate(st), type(chain).model_validate(ch)


def stage_samples(stage: Any, chain: Any, errors: list[StdError], samples: int, seed: int
                  ) -> list[StageSample]:
    """Sample 0 the nominal stage, 1..samples the draws (all nominal if no errors)."""
    out = [StageSample(0, stage.model_dump(), chain.model_dump())]
    for i in range(1, samples + 1):
        if not errors:
            out.append(StageSample(i, stage.model_dump(), chain.model_dump()))
            continue
        rng = np.random.default_rng((seed, i))
        for _ in range(MAX_REDRAWS):
            try:
                st, ch = _perturbed(stage, chain, errors, rng)
            except ValidationError:
                continue
            # every fitted quantity is positive (masses, stiffnesses, strokes, fractions)
            if all(_value(st if e.section == "stage" else ch, e) > 0 for e in errors):
                out.append(StageSample(i, st.model_dump(), ch.model_dump()))
                break
        else:
            raise ValueError(f"samples: could not draw a valid stage for sample {i} in "
                             f"{MAX_REDRAWS} tries (standard errors too large?)")
    return out


def _value(params: Any, e: StdError) -> float:
    v = getattr(params, e.field)
    return float(v if e.node is None else v[e.node])
