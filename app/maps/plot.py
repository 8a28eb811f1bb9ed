"""`stagelab map --plot STORE`: the threshold against frequency, one line per Δy, with the band.

One panel per value of the map's remaining axes (sine: amplitude_um; square: height_v × edge_ms;
triangle: height_v; at most MAX_PANELS, the first ones), the x axis the drive's frequency
(sine drive_hz, square frequency_hz, triangle rate_v_per_s). Each Δy: the map's mean threshold
(solid, markers at the nodes) with the ±1 standard deviation band over the Monte-Carlo draws,
and the paper's criterion (relation 6, dashed, same colour) at the same points:
- sine: sim_device.model.criterion.model_min_preload (relation 6 with the model's M and f_n at
  that Δy — the criterion `stagelab model separation-threshold` prints beside its threshold);
- square, triangle: relation 6 over the drive's harmonic components (the protocol's
  drive_components), as the pre-run check's supplementary criterion line
  (app.rig_session.StageCriterion.paper_min_preload_n).
matplotlib's object API on the Agg backend, as app/report.py draws.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

#: Panels drawn at most.
MAX_PANELS = 6
X_AXIS = {"sine": "drive_hz", "square": "frequency_hz", "triangle": "rate_v_per_s"}
UNITS = {"offset_mm": "mm", "drive_hz": "Hz", "amplitude_um": "µm", "height_v": "V",
         "edge_ms": "ms", "frequency_hz": "Hz", "rate_v_per_s": "V/s"}


def criterion_n(drive: str, stage: Any, chain: Any, point: dict[str, float]) -> float:
    """The paper's criterion (relation 6) at a map point, N (inf: none admissible)."""
    if drive == "sine":
        from sim_device.model.criterion import model_min_preload

        return float(model_min_preload(stage, point["offset_mm"], point["drive_hz"],
                                       point["amplitude_um"]).min_preload_n)
    from app.maps.points import periodic_protocol
    from app.rig_session import StageCriterion

    model = StageCriterion(stage, chain)
    comps = periodic_protocol(drive, point).drive_components()
    return max((model.paper_min_preload_n(f, a, point["offset_mm"]) for f, a in comps),
               default=0.0)


def plot_map(store: Path, out: Path | None = None) -> Path:
    """Draw the map at `store` to a PNG (default: STORE's name with .png beside it)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from app.maps.lookup import open_map
    from sim_device.model.params import ChainParams, StageParams

    view = open_map(store)
    import zarr

    attrs: dict[str, Any] = dict(zarr.open_group(str(store), mode="r").attrs)
    nominal = json.loads(str(attrs["stage_params"]))
    stage = StageParams.model_validate(nominal["stage"])
    chain = ChainParams.model_validate(nominal["chain"])
    drive = view.drive
    names = list(view.axes)
    x_name = X_AXIS[drive]
    rest = [n for n in names if n not in ("offset_mm", x_name)]
    combos = list(itertools.product(*(range(view.axes[n].size) for n in rest)))[:MAX_PANELS]
    cols = min(3, len(combos))
    rows = math.ceil(len(combos) / cols)
    fig = Figure(figsize=(4.6 * cols, 3.8 * rows), layout="constrained")
    axs = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    xs = view.axes[x_name]
    mean, std = view.mean_grid_n, view.std_grid_n
    for ax, combo in zip(axs, combos, strict=False):
        fixed = dict(zip(rest, (float(view.axes[n][i]) for n, i in zip(rest, combo,
                                                                           strict=True)),
                         strict=True))
        for k, dy in enumerate(view.axes["offset_mm"]):
            idx: list[Any] = []
            for n in names:
                idx.append(slice(None) if n == x_name else k if n == "offset_mm"
                           else combo[rest.index(n)])
            m, s = mean[tuple(idx)], std[tuple(idx)]
            color = f"C{k % 10}"
            ax.plot(xs, m, "o-", ms=3, lw=1.2, color=color, label=f"Δy {dy:g} mm (map)")
            ax.fill_between(xs, m - s, m + s, color=color, alpha=0.2, lw=0)
            crit = [criterion_n(drive, stage, chain, {**fixed, "offset_mm": float(dy),
                                                     x_name: float(x)}) for x in xs]
            ax.plot(xs, crit, "--", lw=1.0, color=color, label=f"Δy {dy:g} mm (relation 6)")
        ax.set_xlabel(f"{x_name} ({UNITS[x_name]})")
        ax.set_ylabel("minimum preload (N)")
        ax.set_title(", ".join(f"{n} {v:g} {UNITS[n]}" for n, v in fixed.items()) or drive,
                     fontsize=9)
        ax.grid(True, lw=0.5, alpha=0.4)
    for ax in axs[len(combos):]:
        ax.set_visible(False)
    axs[0].legend(fontsize=7, loc="best")
    band = ("band: ±1 std over the stage's Monte-Carlo draws" if int(attrs.get("samples", 0))
            else "no Monte-Carlo samples: no band")
    fig.suptitle(f"{drive} map {Path(store).name}: separation threshold by simulation; "
                 f"interpolation error ≤ {view.interp_error_n:.3g} N; {band}", fontsize=9)
    path = Path(out) if out is not None else Path(store).with_suffix(".png")
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path
