"""A small map end to end: on a Dask LocalCluster and serially (same values), the Figure 7
point against `stagelab model separation-threshold`, xarray opens the store, lookup reads it,
another map against the store refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from app.cli.main import main
from app.maps.engine import executor, plan_map, run_map
from app.maps.lookup import open_map
from app.maps.spec import parse_map_spec
from app.maps.store import MapStoreError

# cheap: a coarse tolerance and few points (a sine point is ~10 bisection runs of 2-8 ms)
SMALL = """[map]
drive = "sine"
samples = 1
rel_tol = 0.05
check_points = 1
chunk_points = 2
[axes]
offset_mm = [0.0, 3.5]
drive_hz = [400.0, 500.0]
amplitude_um = [10.0]
"""


def _plan(text: str = SMALL):  # type: ignore[no-untyped-def]
    return plan_map(parse_map_spec(text), text)


def test_small_map_on_a_dask_local_cluster(tmp_path: Path) -> None:
    plan = _plan()
    with executor("dask", workers=1, processes=False) as ex:
        s = run_map(plan, tmp_path / "dask.zarr", kind="dask", ex=ex)
    serial = run_map(_plan(), tmp_path / "serial.zarr", kind="serial")
    assert s["chunks_computed_now"] == s["chunks"] == serial["chunks"] == 3  # 2 grid + 1 check
    a = xr.open_zarr(tmp_path / "dask.zarr")  # consolidated: no fallback warning
    b = xr.open_zarr(tmp_path / "serial.zarr")
    assert a.attrs["complete"] and a.attrs["drive"] == "sine"
    assert a.threshold_n.dims == ("offset_mm", "drive_hz", "amplitude_um", "sample")
    assert np.isfinite(a.threshold_n.values).all()
    np.testing.assert_array_equal(a.threshold_n.values, b.threshold_n.values)
    # mean/std over the one draw; the nominal (sample 0) differs from the draw
    np.testing.assert_array_equal(a.threshold_mean_n.values, a.threshold_n.values[..., 1])
    assert (a.threshold_n.values[..., 0] != a.threshold_n.values[..., 1]).any()
    assert float(a.interp_error_n) >= 0.0
    png = tmp_path / "m.png"
    assert main(["map", "--plot", str(tmp_path / "dask.zarr"), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    view = open_map(tmp_path / "dask.zarr")
    p = view.threshold({"offset_mm": 3.5, "drive_hz": 500.0, "amplitude_um": 10.0})
    assert p.mean_n == pytest.approx(float(a.threshold_mean_n.sel(
        offset_mm=3.5, drive_hz=500.0, amplitude_um=10.0)))


def test_figure7_point_is_the_model_command(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    text = ('[map]\ndrive = "sine"\ncheck_points = 0\n[axes]\noffset_mm = [0.0]\n'
            'drive_hz = [500.0]\namplitude_um = [10.0]\n')
    run_map(_plan(text), tmp_path / "f7.zarr", kind="serial")
    assert main(["model", "separation-threshold", "--drive-hz", "500", "--amplitude-um", "10",
                 "--offset-mm", "0", "--json"]) == 0
    want = json.loads(capsys.readouterr().out)["threshold_n"]
    got = open_map(tmp_path / "f7.zarr").threshold(
        {"offset_mm": 0.0, "drive_hz": 500.0, "amplitude_um": 10.0}).mean_n
    assert abs(got - want) <= 0.01 * want  # the same function: equal in fact
    assert 6.0 < got < 8.0


def test_another_map_against_the_store_is_refused(tmp_path: Path) -> None:
    text = SMALL.replace("drive_hz = [400.0, 500.0]", "drive_hz = [500.0]")
    run_map(_plan(text), tmp_path / "m.zarr", kind="serial")
    other = text.replace("seed", "seed").replace("samples = 1", "samples = 0")
    with pytest.raises(MapStoreError, match="holds another map"):
        run_map(_plan(other), tmp_path / "m.zarr", kind="serial")
    calls: list[tuple[int, int]] = []
    s = run_map(_plan(other), tmp_path / "m.zarr", kind="serial", overwrite=True,
                progress=lambda done, total, _el, _left: calls.append((done, total)))
    assert s["samples"] == 0 and s["chunks_done_before"] == 0
    assert len(calls) == s["chunks"] and calls[-1][0] == calls[-1][1]  # the bar's feed
    # the same map again: nothing recomputed
    again = run_map(_plan(other), tmp_path / "m.zarr", kind="serial")
    assert again["chunks_computed_now"] == 0 and again["chunks_done_before"] == s["chunks"]
