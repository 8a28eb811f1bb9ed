"""app.maps.lookup on a hand-built store: multilinear interpolation, coverage, refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from app.maps.lookup import MapPoint, find_map, open_map


def _store(path: Path, complete: bool = True, drive: str = "sine") -> Path:
    """A 2-axis map whose mean is linear in both axes (so interpolation is exact)."""
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    off = np.array([0.0, 3.5, 7.0])
    hz = np.array([300.0, 500.0, 800.0])
    for name, v in (("offset_mm", off), ("drive_hz", hz)):
        a = root.create_array(name, shape=v.shape, dtype="f8", dimension_names=[name])
        a[...] = v
    mean = 1.0 + 2.0 * off[:, None] + 0.01 * hz[None, :]
    for name, v in (("threshold_mean_n", mean), ("threshold_std_n", 0.1 * mean)):
        a = root.create_array(name, shape=v.shape, dtype="f8",
                              dimension_names=["offset_mm", "drive_hz"])
        a[...] = v
    e = root.create_array("interp_error_n", shape=(), dtype="f8")
    e[...] = 0.05
    root.attrs.update({"stagelab_map_version": 1, "drive": drive, "complete": complete,
                       "axes": ["offset_mm", "drive_hz"], "criterion": "relation 6"})
    return path


def test_threshold_interpolates_mean_and_std(tmp_path: Path) -> None:
    view = open_map(_store(tmp_path / "m.zarr"))
    assert view.drive == "sine" and list(view.axes) == ["offset_mm", "drive_hz"]
    p = view.threshold({"offset_mm": 1.0, "drive_hz": 400.0, "amplitude_um": 3.0})
    want = 1.0 + 2.0 * 1.0 + 0.01 * 400.0
    assert p == MapPoint(pytest.approx(want), pytest.approx(0.1 * want), 0.05,
                         str(tmp_path / "m.zarr"))
    # a node is exact; the upper corner too
    assert view.threshold({"offset_mm": 7.0, "drive_hz": 800.0}).mean_n == pytest.approx(23.0)


def test_covers_and_outside(tmp_path: Path) -> None:
    view = open_map(_store(tmp_path / "m.zarr"))
    assert view.covers("sine", {"offset_mm": 0.0, "drive_hz": 300.0})
    assert not view.covers("square", {"offset_mm": 0.0, "drive_hz": 300.0})
    assert not view.covers("sine", {"offset_mm": 0.0})  # an axis missing
    assert not view.covers("sine", {"offset_mm": 0.0, "drive_hz": 900.0})
    with pytest.raises(ValueError, match="drive_hz: value of 900"):
        view.threshold({"offset_mm": 0.0, "drive_hz": 900.0})


def test_refuses_incomplete_and_foreign(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="incomplete"):
        open_map(_store(tmp_path / "i.zarr", complete=False))
    (tmp_path / "x").mkdir()
    with pytest.raises(ValueError, match="not a Zarr"):
        open_map(tmp_path / "x")


def test_find_map_skips_what_does_not_cover(tmp_path: Path) -> None:
    _store(tmp_path / "a_square.zarr", drive="square")
    _store(tmp_path / "b_incomplete.zarr", complete=False)
    _store(tmp_path / "c_sine.zarr")
    pt = {"offset_mm": 3.5, "drive_hz": 500.0}
    got = find_map("sine", pt, [tmp_path])
    assert got is not None and got.source.endswith("c_sine.zarr")
    assert find_map("triangle", pt, [tmp_path]) is None
