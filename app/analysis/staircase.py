"""Staircase analysis: displacement per step, the up and down curves, hysteresis, linearity.

Each dwell's displacement is taken from its settled part (the last `settled_fraction` of the
hold, after the step's ramp and the ringing that follows it): mean and standard deviation.
- max_displacement_um: the up curve's value at the top level minus its value at the bottom
  level (the output at V_max after a stepwise 0 → V_max drive, as the paper's table gives it).
- hysteresis_pct: the largest |up − down| gap over the levels both curves hold, as % of span.
- linearity_pct: the largest deviation of the up curve from its least-squares straight line,
  as % of span (gain_um_per_v is that line's slope).

Streaming (StaircaseStream, driven by app.analysis.stream): each dwell is a window over the
sample index that keeps only its last max(2, settled_fraction x dwell) rows while it is open;
when it closes its settled mean and std are taken, the rows dropped. What is held: one dwell's
settled part, and one small summary per dwell.
"""

from __future__ import annotations

import math
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from app.analysis.accumulate import Collect, Grow
from app.analysis.signals import VOLTAGE_CHANNELS

if TYPE_CHECKING:
    from app.analysis.stream import StreamingAnalysis

SETTLED_FRACTION = 0.5
MIN_DWELL_ROWS = 8


def _steps_from_command(volts: np.ndarray, sample_rate_hz: float) -> list[dict[str, Any]]:
    """Find dwells in the drive itself when the protocol's step table is not given.

    A dwell is a run of samples whose voltage stays within 1 % of the drive's span of the run's
    first sample, at least 5 ms (or MIN_DWELL_ROWS) long.
    """
    span = float(np.ptp(volts)) if volts.size else 0.0
    if span <= 0:
        return []
    tol = 0.01 * span
    min_len = max(MIN_DWELL_ROWS, int(0.005 * sample_rate_hz))
    steps: list[dict[str, Any]] = []
    i, n = 0, volts.size
    prev_level: float | None = None
    direction = "up"
    while i < n:
        j = i + 1
        while j < n and abs(volts[j] - volts[i]) <= tol:
            j += 1
        if j - i >= min_len:
            level = float(np.median(volts[i:j]))
            if prev_level is not None and abs(level - prev_level) > tol:
                direction = "up" if level > prev_level else "down"
            if prev_level is None or abs(level - prev_level) > tol:
                steps.append({"start": i, "hold_start": i, "end": j, "level_v": level,
                              "direction": direction, "repeat": 0})
            prev_level = level
        i = j
    return steps


def _curve(points: list[dict[str, Any]]) -> dict[str, list[float]]:
    levels = sorted({round(p["level_v"], 9) for p in points})
    out: dict[str, list[float]] = {"level_v": [], "voltage_v": [], "displacement_um": [],
                                   "std_um": []}
    for lv in levels:
        sel = [p for p in points if round(p["level_v"], 9) == lv]
        out["level_v"].append(float(lv))
        out["voltage_v"].append(float(np.mean([p["voltage_v"] for p in sel])))
        out["displacement_um"].append(float(np.mean([p["mean_um"] for p in sel])))
        out["std_um"].append(float(np.sqrt(np.mean([p["std_um"] ** 2 for p in sel]))))
    return out


def _settled_fraction(meta: dict[str, Any]) -> float:
    settled_fraction = float(meta.get("settled_fraction", SETTLED_FRACTION))
    if not (0.05 <= settled_fraction <= 1.0):
        raise ValueError(f"settled_fraction of {settled_fraction:g} is not in range [0.05, 1]")
    return settled_fraction


def complete_staircase_meta(meta: dict[str, Any], volts: np.ndarray) -> dict[str, Any]:
    """meta with the dwells found in the drive (volts: the analysed voltage channel, whole) when
    the protocol's step table is not given; the step source is marked."""
    _settled_fraction(meta)
    if meta.get("steps"):
        return meta
    rate = float(meta.get("sample_rate_hz") or 0.0)
    if rate <= 0:
        raise ValueError("staircase analysis needs meta['steps'] or meta['sample_rate_hz']")
    steps = _steps_from_command(volts, rate)
    if not steps:
        raise ValueError("staircase analysis: no complete dwell in the data")
    return {**meta, "steps": steps, "step_source": "detected from the drive"}


class StaircaseStream:
    """The staircase analysis over a stream (see the module docstring)."""

    setup_keys = ("steps", "settled_fraction", "step_source")

    def __init__(self, core: StreamingAnalysis, meta: dict[str, Any]) -> None:
        self.settled_fraction = _settled_fraction(meta)
        steps_meta = meta.get("steps")
        if not steps_meta:
            if float(meta.get("sample_rate_hz") or 0.0) <= 0:
                raise ValueError("staircase analysis needs meta['steps'] or meta['sample_rate_hz']")
            raise ValueError("a streamed staircase analysis needs meta['steps'] (the compiled "
                             "protocol's); analyze() and analyze_record() find the dwells in "
                             "the drive")
        self.source = str(meta.get("step_source", "protocol"))
        self._meta_steps = steps_meta
        sf = self.settled_fraction
        # per recorded dwell: its step, settled mean, std, rows and each voltage channel's mean
        self._i, self._mean, self._std, self._rows = Grow(np.int64), Grow(), Grow(), Grow(np.int64)
        self._volts = {name: Grow() for name in VOLTAGE_CHANNELS}
        cols = ("displacement_um", *VOLTAGE_CHANNELS)

        def hold(i: int) -> int:
            st = steps_meta[i]
            return int(st.get("hold_start", st["start"]))

        def end(i: int) -> int:
            return int(steps_meta[i]["end"])

        def open_(i: int) -> Collect:
            keep = max(2, int(round(sf * max(0, end(i) - hold(i)))))
            return Collect(cols, partial(self._dwell, i), keep_last=keep)

        core.windows.add_group(len(steps_meta), hold, end, open_)

    def block(self, idx: np.ndarray, row0: int, cols: dict[str, np.ndarray]) -> None: ...

    def _dwell(self, i: int, arrays: dict[str, np.ndarray], count: int, row0: int | None) -> None:
        if count < 2:
            return  # not recorded (an aborted run)
        k = max(2, int(round(self.settled_fraction * count)))
        seg = arrays["displacement_um"][-k:]
        self._i.append(i)
        self._mean.append(float(np.mean(seg)))
        self._std.append(float(np.std(seg)))
        self._rows.append(int(seg.size))
        for name, g in self._volts.items():
            g.append(float(np.mean(arrays[name][-k:])) if name in arrays else math.nan)

    def finish(self, core: StreamingAnalysis, meta: dict[str, Any], vname: str,
               reread: Any) -> dict[str, Any]:
        steps: list[dict[str, Any]] = []
        order = np.argsort(self._i.values, kind="stable")
        volts = self._volts[vname].values
        for j in order.tolist():
            st = self._meta_steps[int(self._i.values[j])]
            steps.append({
                "level_v": float(st["level_v"]),
                "direction": str(st.get("direction", "up")),
                "repeat": int(st.get("repeat", 0)),
                "voltage_v": float(volts[j]),
                "mean_um": float(self._mean.values[j]),
                "std_um": float(self._std.values[j]),
                "settled_rows": int(self._rows.values[j]),
            })
        return staircase_results(steps, vname, self.source)


def staircase_results(steps: list[dict[str, Any]], vname: str, source: str) -> dict[str, Any]:
    """The staircase figures from the per-dwell summaries (see the module docstring)."""
    if not steps:
        raise ValueError("staircase analysis: no complete dwell in the data")
    up_pts = [s for s in steps if s["direction"] == "up"]
    down_pts = [s for s in steps if s["direction"] == "down"]
    up = _curve(up_pts)
    top_level = max(up["level_v"]) if up["level_v"] else max(s["level_v"] for s in steps)
    # The top dwell is shared: the down curve starts where the up curve ends.
    down = _curve(down_pts + [s for s in up_pts if round(s["level_v"], 9) == round(top_level, 9)])
    up_d = np.asarray(up["displacement_um"])
    span_um = float(up_d.max() - up_d.min()) if up_d.size else math.nan
    max_disp = float(up_d[-1] - up_d[0]) if up_d.size else math.nan
    hyst = math.nan
    gaps: list[float] = []
    shared = sorted(set(up["level_v"]) & set(down["level_v"]))
    if len(shared) >= 2 and span_um > 0:
        for lv in shared:
            u = up["displacement_um"][up["level_v"].index(lv)]
            d = down["displacement_um"][down["level_v"].index(lv)]
            gaps.append(d - u)
        hyst = 100.0 * max(abs(g) for g in gaps) / span_um
    lin = math.nan
    gain = math.nan
    if len(up["level_v"]) >= 3 and span_um > 0:
        x = np.asarray(up["voltage_v"])
        slope, icept = np.polyfit(x, up_d, 1)
        lin = 100.0 * float(np.max(np.abs(up_d - (slope * x + icept)))) / span_um
        gain = float(slope)
    return {
        "kind": "staircase",
        "voltage_channel": vname,
        "step_source": source,
        "n_steps": len(steps),
        "max_voltage_v": float(top_level),
        "max_displacement_um": max_disp,
        "span_um": span_um,
        "hysteresis_pct": hyst,
        "hysteresis_gap_um": gaps,
        "linearity_pct": lin,
        "gain_um_per_v": gain,
        "settled_std_um": float(np.sqrt(np.mean([s["std_um"] ** 2 for s in steps]))),
        "up_curve": up,
        "down_curve": down,
        "steps": steps,
    }
