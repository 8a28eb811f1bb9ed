"""The map's store: a Zarr v3 directory, written chunk by chunk by one process (the parent).

Layout (readable with xarray.open_zarr(path); docs/maps.md):
- one coordinate per axis (float64, dimension = itself) and `sample` (0 = nominal stage,
  1..samples = Monte-Carlo draws);
- `threshold_n` (axes..., sample) float64: NaN where not yet computed, +inf where no admissible
  preload holds; `status` (axes..., sample) int8: -1 not computed, 0 ok, 1 no preload holds,
  2 failed (app.maps.points). Their Zarr chunks are the map's chunks (app.maps.grid), so each
  chunk is one write of whole files (zarr writes atomically: a temporary file, then rename);
- per chunk (dimension `chunk`; grid chunks first, then the check points' chunks):
  `chunk_done` (bool, written after the chunk's values), `chunk_computed` (how many times it
  was computed: 1 for every chunk of a map resumed without recomputing),
  `chunk_elapsed_s` (worker time), `chunk_cpu_s` (its CPU time), `chunk_finished_unix_s`;
- the check points between nodes (dimension `check`): `check_<axis>` and `check_threshold_n`
  (nominal stage), and after completion `check_interp_n` (interpolated from the grid) and
  `check_error_n`;
- after completion: `threshold_mean_n`, `threshold_std_n` (axes...), `interp_error_n` (scalar);
- attributes: stagelab_map_version = 1, drive, map_toml (the text), stage_params (JSON of the
  nominal stage), stage_file, uncertainty, complete, criterion = "relation 6", axes,
  spec_key (what a resumed run must match).
"""

from __future__ import annotations

import json
import math
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.maps.lookup import MAP_VERSION


class MapStoreError(ValueError):
    """A store that cannot be used for this map (one line, says what to do)."""


@dataclass(frozen=True)
class StoreLayout:
    """Everything that fixes a store's shape; a resumed map must have the same."""

    drive: str
    axes: dict[str, np.ndarray]
    n_samples: int  # samples + 1 (the nominal)
    block: tuple[int, ...]  # chunk shape over the axes
    n_grid_chunks: int
    check: np.ndarray  # (n_check, n_axes)
    check_block: int  # check points per check chunk

    @property
    def n_check_chunks(self) -> int:
        return -(-self.check.shape[0] // self.check_block) if self.check.shape[0] else 0

    @property
    def n_chunks(self) -> int:
        return self.n_grid_chunks + self.n_check_chunks


def _array(root: Any, name: str, shape: tuple[int, ...], dtype: str, dims: list[str],
           chunks: tuple[int, ...] | None = None, fill: Any = None) -> Any:
    if chunks is None:  # one chunk (an empty array: a chunk of 1)
        chunks = tuple(max(1, n) for n in shape)
    return root.create_array(name, shape=shape, dtype=dtype, dimension_names=dims,
                             chunks=chunks or "auto", fill_value=fill)


class MapStore:
    """The open store of one map (the parent process's writer)."""

    def __init__(self, path: Path, root: Any, layout: StoreLayout) -> None:
        self.path = path
        self.root = root
        self.layout = layout
        self._done = np.asarray(root["chunk_done"][...], dtype=bool)
        self._computed = np.asarray(root["chunk_computed"][...], dtype=np.int32)

    # -- creating or resuming --------------------------------------------------------------
    @classmethod
    def open_or_create(cls, path: Path, layout: StoreLayout, attrs: dict[str, Any],
                       overwrite: bool = False) -> MapStore:
        """Resume the store at path if it is this map, create it if absent (or --overwrite);
        MapStoreError if it holds another map or is not a map store."""
        import zarr

        path = Path(path)
        if path.exists():
            is_map = (path / "zarr.json").is_file() and "stagelab_map_version" in json.loads(
                (path / "zarr.json").read_text(encoding="utf-8")).get("attributes", {})
            if not is_map and any(path.iterdir()):
                raise MapStoreError(f"--out {path}: exists and is not a stagelab map store "
                                    f"(give a new directory)")
            if is_map and overwrite:
                shutil.rmtree(path)
            elif is_map:
                root = zarr.open_group(str(path), mode="r+", use_consolidated=False)
                if not root.attrs.get("layout_written", False):
                    # killed while creating it: nothing was computed yet, create it again
                    shutil.rmtree(path)
                    return cls.open_or_create(path, layout, attrs, overwrite)
                old = root.attrs.get("spec_key")
                if old != attrs["spec_key"]:
                    raise MapStoreError(
                        f"--out {path}: holds another map (its MAP.toml or stage differ from "
                        f"this one's); give another --out, or --overwrite to discard it")
                return cls(path, root, layout)
        root = zarr.open_group(str(path), mode="w", zarr_format=3)
        root.attrs.update({"stagelab_map_version": MAP_VERSION, **attrs, "complete": False,
                           "layout_written": False, "created_unix_s": time.time()})
        cls._create(root, layout)
        root.attrs["layout_written"] = True
        return cls(path, root, layout)

    @staticmethod
    def _create(root: Any, lay: StoreLayout) -> None:
        names = list(lay.axes)
        for name, values in lay.axes.items():
            _array(root, name, values.shape, "float64", [name])[...] = values
        _array(root, "sample", (lay.n_samples,), "int64", ["sample"])[...] = np.arange(
            lay.n_samples)
        shape = (*(v.size for v in lay.axes.values()), lay.n_samples)
        block = (*lay.block, lay.n_samples)
        _array(root, "threshold_n", shape, "float64", [*names, "sample"], block, np.nan)
        _array(root, "status", shape, "int8", [*names, "sample"], block, -1)
        n = lay.n_chunks
        _array(root, "chunk_done", (n,), "bool", ["chunk"], (1,), False)
        _array(root, "chunk_computed", (n,), "int32", ["chunk"], (1,), 0)
        _array(root, "chunk_elapsed_s", (n,), "float64", ["chunk"], (1,), np.nan)
        _array(root, "chunk_finished_unix_s", (n,), "float64", ["chunk"], (1,), np.nan)
        _array(root, "chunk_cpu_s", (n,), "float64", ["chunk"], (1,), np.nan)
        n_check = lay.check.shape[0]
        cb = (max(1, lay.check_block),)
        for k, name in enumerate(names):
            _array(root, f"check_{name}", (n_check,), "float64", ["check"])[...] = \
                lay.check[:, k]
        _array(root, "check_threshold_n", (n_check,), "float64", ["check"], cb, np.nan)

    # -- chunks ----------------------------------------------------------------------------
    def done_chunks(self) -> set[int]:
        return {int(i) for i in np.flatnonzero(self._done)}

    def computed_counts(self) -> np.ndarray:
        return self._computed.copy()

    def write_chunk(self, chunk_id: int, slices: tuple[slice, ...] | None,
                    values: np.ndarray, status: np.ndarray | None, elapsed_s: float,
                    cpu_s: float = math.nan) -> None:
        """A grid chunk's (points, samples) values, or a check chunk's (points,) nominal
        values (slices None: chunk_id past the grid's); then its done flag, last."""
        lay = self.layout
        if slices is not None:
            block = tuple(s.stop - s.start for s in slices)
            self.root["threshold_n"][(*slices, slice(None))] = values.reshape(
                (*block, lay.n_samples))
            assert status is not None
            self.root["status"][(*slices, slice(None))] = status.reshape((*block, lay.n_samples))
        else:
            k = chunk_id - lay.n_grid_chunks
            lo = k * lay.check_block
            self.root["check_threshold_n"][lo:lo + values.shape[0]] = values[:, 0]
        self._computed[chunk_id] += 1
        self.root["chunk_computed"][chunk_id] = self._computed[chunk_id]
        self.root["chunk_elapsed_s"][chunk_id] = elapsed_s
        self.root["chunk_cpu_s"][chunk_id] = cpu_s
        self.root["chunk_finished_unix_s"][chunk_id] = time.time()
        self.root["chunk_done"][chunk_id] = True
        self._done[chunk_id] = True

    # -- completion ------------------------------------------------------------------------
    def finalize(self, mean_n: np.ndarray, std_n: np.ndarray, check_interp_n: np.ndarray,
                 interp_error_n: float, summary: dict[str, Any]) -> None:
        """The derived variables, then complete = True (last)."""
        names = list(self.layout.axes)
        shape = mean_n.shape
        for name, v in (("threshold_mean_n", mean_n), ("threshold_std_n", std_n)):
            if name in self.root:
                del self.root[name]
            _array(self.root, name, shape, "float64", names)[...] = v
        n_check = check_interp_n.shape[0]
        check_sim = np.asarray(self.root["check_threshold_n"][...])
        for name, v in (("check_interp_n", check_interp_n),
                        ("check_error_n", check_interp_n - check_sim)):
            if name in self.root:
                del self.root[name]
            _array(self.root, name, (n_check,), "float64", ["check"])[...] = v
        if "interp_error_n" in self.root:
            del self.root["interp_error_n"]
        _array(self.root, "interp_error_n", (), "float64", [])[...] = interp_error_n
        self.root.attrs.update({"summary": summary, "complete": True,
                                "completed_unix_s": time.time()})
        _consolidate(self.path)

    def threshold(self) -> np.ndarray:
        return np.asarray(self.root["threshold_n"][...])

    def status(self) -> np.ndarray:
        return np.asarray(self.root["status"][...])

    def check_values(self) -> np.ndarray:
        return np.asarray(self.root["check_threshold_n"][...])


def _consolidate(path: Path) -> None:
    """Consolidated metadata (zarr.json holds every array's), so `xarray.open_zarr(path)` opens
    a complete map without falling back (and warning). Zarr warns that consolidation is not
    yet in the v3 specification: zarr-python and xarray read it, which is what a map needs."""
    import zarr

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
        zarr.consolidate_metadata(str(path))


def read_progress(path: Path) -> dict[str, Any] | None:
    """A store's chunks done / computed counts (readable while a map runs); None while the
    store does not exist or its arrays are still being created."""
    import zarr

    if not (Path(path) / "zarr.json").is_file():
        return None
    root: Any = zarr.open_group(str(path), mode="r", use_consolidated=False)
    if not root.attrs.get("layout_written", False):
        return None
    done = np.asarray(root["chunk_done"][...], dtype=bool)
    return {"chunks": int(done.size), "done": int(done.sum()), "done_mask": done,
            "computed": np.asarray(root["chunk_computed"][...]),
            "finished_unix_s": np.asarray(root["chunk_finished_unix_s"][...]),
            "complete": bool(root.attrs.get("complete", False))}
