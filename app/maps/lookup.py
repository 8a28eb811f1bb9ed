"""Read a preload design map (a `stagelab map` store) at a drive point.

    view = open_map("maps/sine.zarr")          # ValueError if not a complete stagelab map
    if view.covers("sine", {"offset_mm": 0, "drive_hz": 500, "amplitude_um": 10}):
        p = view.threshold({...})              # MapPoint(mean_n, std_n, interp_error_n, source)
    find_map("sine", point, [Path("maps")])   # first complete map in the search paths covering it

The store's layout is docs/maps.md's (written by app/maps/store.py): one dimension per axis of
the grid (coordinate = its values), `threshold_mean_n` / `threshold_std_n` over the axes,
`interp_error_n` and the attributes `stagelab_map_version`, `drive`, `complete`.
Interpolation is multilinear over the axes' nodes (axes with one value are exact there only).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: The store layout version this reader understands.
MAP_VERSION = 1


@dataclass(frozen=True)
class MapPoint:
    """A drive point's separation threshold read from a map, N."""

    mean_n: float  # mean over the Monte-Carlo samples (interpolated)
    std_n: float  # their standard deviation (interpolated; 0 with no samples)
    interp_error_n: float  # the largest interpolation error the map found between its nodes
    source: str  # the store's path


def _read_attrs(path: Path) -> dict[str, object]:
    """The root group's attributes of a Zarr v3 store (zarr.json), without opening arrays."""
    meta = path / "zarr.json"
    if not meta.is_file():
        raise ValueError(f"{path}: not a Zarr v3 store (no zarr.json)")
    try:
        doc = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable zarr.json ({exc})") from exc
    attrs = doc.get("attributes", {})
    return attrs if isinstance(attrs, dict) else {}


class MapView:
    """A complete map held in memory: its axes and the mean / std thresholds on the grid."""

    def __init__(self, path: Path, drive: str, axes: dict[str, np.ndarray], mean_n: np.ndarray,
                 std_n: np.ndarray, interp_error_n: float) -> None:
        self.path = path
        self.drive = drive
        self.axes = axes
        self._mean_n = mean_n
        self._std_n = std_n
        self.interp_error_n = interp_error_n

    @property
    def mean_grid_n(self) -> np.ndarray:
        """The mean threshold on the grid's nodes (axes...), N."""
        return self._mean_n

    @property
    def std_grid_n(self) -> np.ndarray:
        """The standard deviation over the samples on the grid's nodes (axes...), N."""
        return self._std_n

    def __repr__(self) -> str:
        dims = ", ".join(f"{k}[{v.size}]" for k, v in self.axes.items())
        return f"MapView({str(self.path)!r}, drive={self.drive!r}, {dims})"

    def covers(self, drive: str, point: dict[str, float]) -> bool:
        """Same drive kind and every axis' value in [min, max] of its nodes (an axis absent from
        `point`, or a non-finite value, is not covered)."""
        if drive != self.drive:
            return False
        for name, nodes in self.axes.items():
            if name not in point:
                return False
            v = float(point[name])
            if not math.isfinite(v) or not float(nodes[0]) <= v <= float(nodes[-1]):
                return False
        return True

    def _weights(self, point: dict[str, float]) -> list[tuple[int, int, float]]:
        """Per axis: the bracketing nodes (i, i+1 or i, i) and the weight of the upper one."""
        out = []
        for name, nodes in self.axes.items():
            if name not in point:
                raise ValueError(f"{self.path}: the point has no {name} (the map's axes: "
                                 f"{', '.join(self.axes)})")
            v = float(point[name])
            lo_v, hi_v = float(nodes[0]), float(nodes[-1])
            if not math.isfinite(v) or not lo_v <= v <= hi_v:
                raise ValueError(f"{name}: value of {v:g} is not in the map's range "
                                 f"[{lo_v:g}, {hi_v:g}] ({self.path})")
            if nodes.size == 1:
                out.append((0, 0, 0.0))
                continue
            i = int(np.clip(np.searchsorted(nodes, v, side="right") - 1, 0, nodes.size - 2))
            w = (v - float(nodes[i])) / (float(nodes[i + 1]) - float(nodes[i]))
            out.append((i, i + 1, float(np.clip(w, 0.0, 1.0))))
        return out

    def _interp(self, grid: np.ndarray, weights: list[tuple[int, int, float]]) -> float:
        """Multilinear interpolation: contract one axis at a time with (1 − w, w)."""
        sub = grid[tuple(slice(i, j + 1) for i, j, _ in weights)]
        for i, j, w in weights:
            sub = sub[0] if i == j else (1.0 - w) * sub[0] + w * sub[1]
        return float(sub)

    def threshold(self, point: dict[str, float]) -> MapPoint:
        """The threshold at `point` (axis name -> value): multilinear in mean and std.

        ValueError when a value is outside its axis' range or an axis is missing."""
        weights = self._weights(point)
        return MapPoint(self._interp(self._mean_n, weights), self._interp(self._std_n, weights),
                        self.interp_error_n, str(self.path))


def open_map(path: str | Path) -> MapView:
    """Open a complete stagelab map store. ValueError (one line) if it is not one, is of
    another layout version, or is incomplete (a map still running or killed: resume it)."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: no such map store (a directory written by `stagelab map`)")
    attrs = _read_attrs(path)
    if "stagelab_map_version" not in attrs:
        raise ValueError(f"{path}: not a stagelab map (no stagelab_map_version attribute)")
    if attrs["stagelab_map_version"] != MAP_VERSION:
        raise ValueError(f"{path}: stagelab_map_version {attrs['stagelab_map_version']!r}; "
                         f"this reader knows {MAP_VERSION}")
    if not attrs.get("complete", False):
        raise ValueError(f"{path}: the map is incomplete (resume it with `stagelab map "
                         f"MAP.toml --out {path}`)")
    import zarr

    root: Any = zarr.open_group(str(path), mode="r")
    names = attrs.get("axes", [])
    dims = [str(d) for d in names] if isinstance(names, list) else []
    if not dims:
        raise ValueError(f"{path}: the map names no axes")
    axes = {d: np.asarray(root[d][...], dtype=np.float64) for d in dims}
    mean = np.asarray(root["threshold_mean_n"][...], dtype=np.float64)
    std = np.asarray(root["threshold_std_n"][...], dtype=np.float64)
    if mean.shape != tuple(a.size for a in axes.values()) or std.shape != mean.shape:
        raise ValueError(f"{path}: threshold_mean_n's shape {mean.shape} does not match the "
                         f"axes {[a.size for a in axes.values()]}")
    err_all = np.asarray(root["interp_error_n"][...], dtype=np.float64).ravel()
    err = float(err_all.max()) if err_all.size else math.nan
    return MapView(path, str(attrs.get("drive", "")), axes, mean, std, err)


def find_map(drive: str, point: dict[str, float], search: list[Path]) -> MapPoint | None:
    """The threshold from the first complete map covering `point` in the search paths.

    Each search entry is a store itself or a directory holding stores (*.zarr, sorted by name);
    entries that are not complete stagelab maps are skipped."""
    for entry in search:
        entry = Path(entry)
        candidates = [entry] if (entry / "zarr.json").is_file() else \
            sorted(p for p in entry.glob("*.zarr") if p.is_dir()) if entry.is_dir() else []
        for cand in candidates:
            try:
                view = open_map(cand)
            except ValueError:
                continue
            if view.covers(drive, point):
                return view.threshold(point)
    return None
