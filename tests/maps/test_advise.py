"""The preload advisor (app.maps.advise, app.maps.torque, `stagelab advise`).

- the torque for a preload and its uncertainty come from drivers/preload.py's relation (round
  trip through the estimate, the nut factor's share), bad input refused naming the field;
- the margin is the fixed point F_set = F + k·√(u_src² + u_read(F_set)²), or as given;
- the sources in order: a complete map covering the drive (hand-built store), else the
  pre-run check's simulation, else the paper's relation 6; the pre-run check and the console's
  checks pane show the advice and let a covering map decide;
- the paper's four drives (configs/experiments: staircase 0–100 V, square, triangle, sweep):
  the advice holds on the model at the recommended preload and separates at 0.7× the threshold;
  the square end to end on the simulated rig (`stagelab run square --sim`), its ground truth.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import zarr

from app.cli.main import main
from app.config import load_experiment
from app.maps.advise import (
    DEFAULT_COVERAGE,
    ThresholdSource,
    advise,
    advise_campaign,
    default_map_search,
    map_point,
    recommend,
)
from app.maps.torque import reading_uncertainty_n, torque_advice
from app.protocols import Square, Staircase, check
from app.protocols.checks import CriterionModel, RigLimits
from app.rig_session import StageCriterion, limits_from_rig_config
from app.tui.catalog import check_lines
from drivers.config import load_rig_config
from drivers.preload import PreloadConfig, estimate_preload

pytestmark = pytest.mark.timeout(120)

PAPER_DRIVES = ("staircase", "square", "triangle", "sweep")


@pytest.fixture(scope="module")
def model() -> StageCriterion:
    return StageCriterion.load(rig_config=load_rig_config())


@pytest.fixture(scope="module")
def limits() -> RigLimits:
    cfg = load_rig_config()
    rng = cfg.daq.ao_range(cfg.daq.amplifier_ao_channel)
    return limits_from_rig_config(cfg, rng.low_v, rng.high_v)


@pytest.fixture(autouse=True)
def _no_user_maps(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No map but the test's own: the user's maps directory and $STAGELAB_MAPS are empty."""
    monkeypatch.setenv("STAGELAB_CONFIG_DIR", str(tmp_path / "config"))
    monkeypatch.delenv("STAGELAB_MAPS", raising=False)


# -- torque -------------------------------------------------------------------------------------

def test_torque_round_trips_through_the_preload_estimate_with_its_uncertainty() -> None:
    cfg = PreloadConfig()  # K = 0.2 ± 25 % rectangular, d = 3 mm
    t = torque_advice(10.0, cfg)
    assert t.torque_nm == pytest.approx(0.2 * 10.0 * 3e-3)  # T = K·F·d
    est = estimate_preload([t.torque_nm], cfg)
    assert est.preload_n == pytest.approx(10.0)
    assert reading_uncertainty_n(10.0, cfg) == pytest.approx(est.uncertainty_n)
    # u_T from K's scatter (F·d·u_K, u_K = 0.25·K/√3) and the tool's reading, in quadrature
    u_k_part = 10.0 * 3e-3 * 0.2 * 0.25 / math.sqrt(3.0)
    assert t.scatter_uncertainty_nm == pytest.approx(u_k_part)
    assert t.uncertainty_nm == pytest.approx(math.hypot(u_k_part, t.tool_uncertainty_nm))
    assert 0.14 < t.uncertainty_nm / t.torque_nm < 0.15  # K's ±25 % dominates
    lube = torque_advice(10.0, PreloadConfig(nut_factor=0.15))
    assert lube.torque_nm == pytest.approx(0.75 * t.torque_nm)


def test_torque_by_calibration_table_and_bad_input() -> None:
    table = PreloadConfig(method="calibration_table", calibration=[
        {"torque_nm": 0.002, "force_n": 3.0}, {"torque_nm": 0.006, "force_n": 10.0},
        {"torque_nm": 0.010, "force_n": 18.0}])
    t = torque_advice(10.0, table)
    assert t.torque_nm == pytest.approx(0.006)
    assert estimate_preload([t.torque_nm], table).preload_n == pytest.approx(10.0)
    with pytest.raises(ValueError, match=r"preload_n: Value of 30 N is not in range \[3, 18\]"):
        torque_advice(30.0, table)
    with pytest.raises(ValueError, match=r"preload_n: Value of -1 N is not in range"):
        torque_advice(-1.0, PreloadConfig())


# -- margin -------------------------------------------------------------------------------------

def test_the_margin_covers_the_source_and_the_reading_at_the_preload_set() -> None:
    cfg = PreloadConfig()
    src = ThresholdSource("simulation", 5.0, 0.2, {"bracket_width_n": 0.2}, "test")
    a = recommend(src, cfg)
    u_read = reading_uncertainty_n(a.preload_n, cfg)
    assert a.preload_n - 5.0 == pytest.approx(DEFAULT_COVERAGE * math.hypot(0.2, u_read),
                                              rel=1e-4)
    assert a.torque is not None and a.torque.preload_n == pytest.approx(a.preload_n)
    given = recommend(src, cfg, margin_n=1.0)
    assert given.preload_n == pytest.approx(6.0) and given.margin_given
    with pytest.raises(ValueError, match="margin: Value of -1 N"):
        recommend(src, cfg, margin_n=-1.0)
    # a screwdriver that scatters as much as the preload itself: no margin can cover it
    wild = PreloadConfig(nut_factor_rel_scatter=0.9, nut_factor_distribution="normal")
    with pytest.raises(ValueError, match="nut_factor_rel_scatter"):
        recommend(src, wild)
    none = recommend(ThresholdSource("simulation", math.inf, 0.0, {}, "t"), cfg)
    assert not none.holds_at_any_preload and none.torque is None
    assert "separates at any preload" in none.sentence()


# -- sources ------------------------------------------------------------------------------------

def _square_map(path: Path, mean_n: float = 4.0, std_n: float = 0.3,
                interp_n: float = 0.1) -> Path:
    """A complete square map (docs/maps.md's layout) with a threshold linear in height_v:
    mean_n at 100 V, mean_n − 1 N at 80 V; one edge (1.5 ms) and frequency (20 Hz)."""
    axes = {"offset_mm": np.array([0.0, 7.0]), "height_v": np.array([80.0, 100.0]),
            "edge_ms": np.array([1.0, 2.0]), "frequency_hz": np.array([10.0, 40.0])}
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    for name, v in axes.items():
        a = root.create_array(name, shape=v.shape, dtype="f8", dimension_names=[name])
        a[...] = v
    shape = tuple(v.size for v in axes.values())
    mean = np.broadcast_to((mean_n - 1.0 + (axes["height_v"] - 80.0) / 20.0)[None, :, None, None],
                           shape)
    for name, v in (("threshold_mean_n", mean), ("threshold_std_n", np.full(shape, std_n))):
        a = root.create_array(name, shape=shape, dtype="f8", dimension_names=list(axes))
        a[...] = v
    e = root.create_array("interp_error_n", shape=(), dtype="f8")
    e[...] = interp_n
    root.attrs.update({"stagelab_map_version": 1, "drive": "square", "complete": True,
                       "axes": list(axes), "criterion": "relation 6"})
    return path


def test_a_covering_map_is_used_and_otherwise_the_simulation(model, limits, tmp_path) -> None:
    store = _square_map(tmp_path / "square.zarr")
    a = advise(Square(high_v=90.0), model, limits, offset_mm=3.5, search=[tmp_path])
    assert a.source.kind == "map" and str(store) in a.source.detail
    assert a.source.threshold_n == pytest.approx(3.5)  # interpolated halfway in height_v
    assert a.source.uncertainty_n == pytest.approx(math.hypot(0.3, 0.1))  # std ⊕ interp error
    # outside the map (a 0.5 ms edge) or not a drive maps hold (duty 0.3, a staircase): simulated
    for proto in (Square(edge_s=0.0005), Square(duty=0.3), Staircase()):
        b = advise(proto, model, limits, offset_mm=0.0, search=[tmp_path])
        assert b.source.kind == "simulation", proto
    # no calibrated model: the paper's relation 6, as CriterionModel computes it
    crit = CriterionModel()
    c = advise(Square(edge_s=0.0005), crit, limits, offset_mm=0.0, search=[tmp_path])
    want = max(crit.min_preload_n(f, v) for f, v in Square(edge_s=0.0005).drive_components())
    assert c.source.kind == "criterion" and want > 0 and c.source.threshold_n == pytest.approx(want)
    # $STAGELAB_MAPS is searched by default
    assert default_map_search() == []
    comp = Square().compile(50_000.0)
    assert map_point(comp, 0.0) == ("square", pytest.approx(
        {"offset_mm": 0.0, "height_v": 100.0, "low_v": 0.0, "high_v": 100.0,
         "frequency_hz": 20.0, "edge_ms": 1.5}))


def test_the_pre_run_check_and_the_checks_pane_use_the_advice(model, limits, tmp_path,
                                                              monkeypatch) -> None:
    _square_map(tmp_path / "square.zarr", mean_n=4.0)
    monkeypatch.setenv("STAGELAB_MAPS", str(tmp_path))
    mapped = check(Square(), limits, 5.0, model)  # the map (4.0 ± 2·0.32 N) decides
    sep = next(i for i in mapped.items if i.name == "separation")
    assert mapped.separation is None and "map's threshold is 4.00" in sep.message
    assert sep.level == "ok" and mapped.min_preload_n == pytest.approx(4.0)
    assert mapped.advice.source.kind == "map"
    low = check(Square(), limits, 3.0, model)
    assert next(i for i in low.items if i.name == "separation").level == "warning"
    monkeypatch.delenv("STAGELAB_MAPS")
    simulated = check(Square(), limits, 5.0, model)
    assert simulated.separation is not None and simulated.advice.source.kind == "simulation"
    item = next(i for i in simulated.items if i.name == "advice")
    assert "set at least" in item.message and "mN·m" in item.message
    assert simulated.as_dict()["advice"]["torque_nm"] > 0
    ok, lines = check_lines(simulated)
    assert ok and lines[0][1].startswith("recommended preload: ")
    assert f"{simulated.advice.preload_n:.3g} N" in lines[0][1]


# -- the paper's drives -------------------------------------------------------------------------

@pytest.mark.parametrize("name", PAPER_DRIVES)
def test_the_paper_drive_holds_at_the_advice_and_separates_below(name, model, limits) -> None:
    exp = load_experiment(name)
    off = exp.sim.offset_mm or 0.0
    a = advise(exp.protocol, model, limits, offset_mm=off)
    assert a.source.kind == "simulation" and a.holds_at_any_preload
    assert a.source.threshold_n > 0  # each of them separates with the screw loose
    assert a.torque is not None and a.torque.torque_nm > 0 and a.torque.uncertainty_nm > 0
    comp = exp.protocol.compile(exp.protocol.sample_rate_hz)
    whole = comp.samples(0, comp.n_samples)  # the whole run, not only the check's stretch
    rate = comp.sample_rate_hz
    assert not model.separates(whole, rate, off, a.preload_n)
    assert not model.separates(whole, rate, off, a.source.threshold_n)
    assert model.separates(whole, rate, off, 0.7 * a.source.threshold_n)


def test_a_campaign_is_advised_per_run_and_overall(model, limits) -> None:
    camp = load_experiment("paper-campaign").protocol
    adv = advise_campaign(camp, model, limits)
    assert len(adv.steps) == 13
    top = adv.overall
    assert top is not None and top.protocol.startswith("square")
    assert top.preload_n == max(a.preload_n for a in adv.steps)
    below = {a.protocol for a in adv.steps if a.planned_below}
    assert below == {a.protocol for a in adv.steps if a.planned_preload_n == 0.0}


def _truth_episodes(path: Path) -> int:
    import h5py

    with h5py.File(path, "r") as fh:
        contact = fh["entry/sim/contact"][:]
    assert np.all(contact >= 0)
    lost = contact == 0
    return int(np.count_nonzero(np.diff(lost.astype(np.int8)) == 1) + int(lost[0]))


def test_stagelab_advise_then_the_square_on_the_simulated_rig(tmp_path, capsys) -> None:
    """`stagelab advise square --json`, then `stagelab run square --sim` at the advised preload
    (holds) and at 0.7× the threshold (separates), read from the record's ground truth."""
    assert main(["advise", "square", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)["advice"]
    assert out["source"]["kind"] == "simulation" and out["torque_nm"] > 0
    assert "set at least" in out["advice"] and out["margin_n"] > 0
    episodes = {}
    for tag, preload_n in (("advised", out["preload_n"]), ("low", 0.7 * out["threshold_n"])):
        rc = main(["run", "square", "--sim", "--sim-preload-n", f"{preload_n:.4f}",
                   "--out", str(tmp_path / tag), "--json"])
        assert rc == 0
        capsys.readouterr()
        (record,) = sorted((tmp_path / tag).glob("*.h5"))
        episodes[tag] = _truth_episodes(record)
    assert episodes["advised"] == 0 and episodes["low"] > 0, episodes


def test_stagelab_advise_text_campaign_and_refusals(capsys) -> None:
    assert main(["advise", "paper-campaign"]) == 0
    text = capsys.readouterr().out
    assert text.count("set at least") == 13 and "overall: at least" in text
    assert main(["advise", "square", "--margin", "-1"]) == 2
    assert "--margin -1: Value of -1 N is not in range" in capsys.readouterr().err
    assert main(["advise", "square", "--map", "no/such/store"]) == 2
    assert "--map no/such/store: no such map" in capsys.readouterr().err
    assert main(["advise", "no-such-experiment"]) == 2
    assert "no such experiment file" in capsys.readouterr().err


def test_a_damaged_map_is_said_and_the_check_goes_on(model, limits, tmp_path, capsys) -> None:
    import shutil

    store = _square_map(tmp_path / "square.zarr")
    shutil.rmtree(store / "threshold_std_n")  # the attributes say complete; an array is gone
    rep = check(Square(), limits, 5.0, model, map_search=[tmp_path])
    item = next(i for i in rep.items if i.name == "advice")
    assert rep.advice.source.kind == "simulation" and "cannot be read" in item.message
    assert main(["advise", "square", "--map", str(store)]) == 2
    err = capsys.readouterr().err
    assert "error: square: a map in" in err and "cannot be read: KeyError" in err
    assert err.count("\n") == 1  # one line, no traceback
