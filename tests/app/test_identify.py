"""`stagelab identify`: the model fitted to the rig's own records (app.identify).

The records are made the way a user makes them: `stagelab run characterise --sim` on the
embedded simulated rig (the twin's DAQ quantization, amplifier, sensor and torque tool, whose
preload estimates are 5–9 % off the true preload), once with the plant the software believes in
(configs/stage.toml) and once with a perturbed plant ([sim] stage_params: the mount 8 % stiffer,
the lever input 6 % softer). Expectations come from the model: its own parameters, and the
noise floor of the records (the sensor's converter: q/sqrt(12)).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from app import identify as ident
from app.cli.main import main
from sim_device.model.params import load_model_params, load_stage_params

pytestmark = pytest.mark.timeout(300)

PERTURB = {"mount_stiffness_n_per_um": 1.08, "lever_input_stiffness_n_per_um": 0.94}


def _characterise(out: Path, extra: list[str]) -> dict[str, Path]:
    rc = main(["run", "characterise", "--sim", "--out", str(out), *extra])
    assert rc == 0
    files = {p.name.split("characterise-")[1].removesuffix(".h5"): p for p in out.glob("*.h5")}
    assert set(files) == {"staircase-2N", "staircase-10N", "sweep-10N", "ringdown-10N",
                          "holdout-10N", "staircase-10N-7mm", "sweep-10N-7mm",
                          "ringdown-10N-7mm", "staircase-2N-7mm"}
    return files


@pytest.fixture(scope="module")
def model_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return _characterise(tmp_path_factory.mktemp("char_model"), [])


@pytest.fixture(scope="module")
def plant_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    stage, chain = load_model_params()
    st = stage.model_copy(update={k: getattr(stage, k) * f for k, f in PERTURB.items()})
    p = tmp_path_factory.mktemp("plant") / "plant.toml"
    p.write_text(ident.render_params_toml(st, chain, "the perturbed plant"))
    return p


@pytest.fixture(scope="module")
def plant_runs(tmp_path_factory: pytest.TempPathFactory, plant_file: Path) -> dict[str, Path]:
    return _characterise(tmp_path_factory.mktemp("char_plant"),
                         ["--set", f"sim.stage_params={plant_file}"])


def _fit_args(runs: dict[str, Path]) -> list[str]:
    return [str(runs[k]) for k in ("staircase-2N", "staircase-10N", "sweep-10N", "ringdown-10N")
            ] + ["--holdout", str(runs["holdout-10N"])]


def test_identify_on_the_model_itself_recovers_its_parameters(
        model_runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "identified.toml"
    before = {p: p.read_bytes() for p in model_runs.values()}
    assert main(["identify", *_fit_args(model_runs), "--out", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    stage, chain = load_model_params()
    truth = {"k1": stage.stage_linear_stiffness_n_per_um[0],
             "hysteresis_fraction": chain.hysteresis_fraction}
    ratios = {}
    for f in d["fitted"]:
        true = truth.get(f["name"], getattr(stage, f["name"], None))
        assert f["std_error"] > 0
        ratios[f["name"]] = abs(f["value"] - true) / f["std_error"]
        truth[f["name"]] = true
    # within two standard errors, every one (measured on seeds 0-3: within 1.1)
    assert max(ratios.values()) <= 2.0, ratios
    # and jointly: (θ − θ_true)ᵀ·C⁻¹·(θ − θ_true) below χ² at 99 % for as many degrees of
    # freedom as fitted parameters (C: the data's and the fixed choices' covariance)
    corr = np.asarray(d["correlation"])
    sd = np.asarray([f["std_error"] for f in d["fitted"]])
    delta = np.asarray([f["value"] - truth[f["name"]] for f in d["fitted"]])
    from scipy.stats import chi2

    assert float(delta @ np.linalg.pinv(corr * np.outer(sd, sd)) @ delta) < chi2.ppf(
        0.99, len(delta))
    # every fitted record and the held-out one: at the records' noise floor
    for r in d["records"] + d["cross_validation"]["records"]:
        assert r["residual_over_noise"] < 1.4, r
    assert d["cross_validation"]["method"] == "held-out records"
    assert not [n for n in d["notes"] if n.startswith("WARNING")], d["notes"]
    # the model describes its own records: no structure is tried, none added
    assert d["structure"] == [] and not [n for n in d["notes"] if n.startswith("structure")]
    assert d["fit_s"] < 60
    # the file: loadable as a stage file, says which records it was identified from
    st = load_stage_params(out)
    assert st.mount_stiffness_n_per_um == pytest.approx(
        next(f["value"] for f in d["fitted"] if f["name"] == "mount_stiffness_n_per_um"))
    head = out.read_text().splitlines()[:2]
    assert "IDENTIFIED" in head[0] and model_runs["sweep-10N"].name in head[1]
    assert tomllib.loads(out.read_text())["identification"]["held_out_files"] == [
        model_runs["holdout-10N"].name]
    # identify only reads records
    assert {p: p.read_bytes() for p in model_runs.values()} == before


def test_identify_on_a_perturbed_plant_predicts_a_run_it_did_not_fit(
        plant_runs: dict[str, Path], plant_file: Path) -> None:
    stage, chain = load_model_params()
    fit = [ident.load_record(plant_runs[k], chain)
           for k in ("staircase-2N", "staircase-10N", "sweep-10N", "ringdown-10N")]
    hold = [ident.load_record(plant_runs["holdout-10N"], chain)]
    # the software's model as shipped does not predict the held-out run within 2x the noise
    before = ident.predict_records(stage, chain, hold)[0]
    assert before.residual_um_rms > 2.0 * before.noise_um_rms
    res = ident.identify(fit, stage, chain, holdout=hold)
    cv = res.cross_validation[0]
    assert cv.residual_um_rms <= 2.0 * cv.noise_um_rms, cv
    # and with no refit at all: the preload at the fit's common scale of the torque estimates
    assert cv.residual_at_estimate_um_rms <= 2.0 * cv.noise_um_rms, cv
    # The two moved parameters land on the plant's values, the ones the plant shares with the
    # model stay. The forces (the masses, the stiffnesses, the friction) are compared per unit
    # stage mass: the records fix those ratios; their common scale comes from the preload prior
    # and the fixed choices (the stack's stiffness), and has its own standard error.
    true = load_stage_params(plant_file)
    got = {f.name: f for f in res.fitted}
    m_fit, m_true = got["stage_mass_kg"].value, true.stage_mass_kg
    assert abs(m_fit - m_true) < 2.0 * got["stage_mass_kg"].std_error
    per_mass = {"mount_stiffness_n_per_um", "base_mass_kg", "lever_input_stiffness_n_per_um",
                "k1", "stage_friction_n"}
    for name, f in got.items():
        if name == "stage_mass_kg":
            continue
        want = (true.stage_linear_stiffness_n_per_um[0] if name == "k1"
                else chain.hysteresis_fraction if name == "hysteresis_fraction"
                else getattr(true, name))
        value = f.value
        if name in per_mass:
            value, want = value / m_fit, want / m_true
        tol = 0.1 if name == "stage_friction_n" else 0.015  # 0.02 N: a weak effect
        assert abs(value - want) < tol * abs(want), (name, value, want)


def test_a_held_out_run_predicted_above_twice_the_noise_is_warned_about() -> None:
    def row(name: str, residual_um: float) -> ident.RecordFit:
        return ident.RecordFit(path=f"runs/{name}.h5", kind="triangle", offset_mm=0.0,
                               preload_estimate_n=10.0, preload_fit_n=10.0,
                               preload_std_error_n=0.1, sensor_offset_um=0.0,
                               residual_um_rms=residual_um, noise_um_rms=0.05,
                               rest_noise_um_rms=0.05, quantization_um_rms=0.02,
                               seconds_used=1.0, role="held out")

    assert ident.adequacy_warning([]) is None
    assert ident.adequacy_warning([row("a", 0.099)]) is None  # 1.98x: within
    text = ident.adequacy_warning([row("a", 0.06), row("b", 0.135)])
    assert text is not None and text.startswith("WARNING")
    assert "b.h5 at 2.70x" in text and "a.h5" not in text


def test_bad_input_gives_one_line_errors(model_runs: dict[str, Path], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "s.toml")
    assert main(["identify", str(tmp_path / "missing.h5"), "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.h5: no such file" in err and "\n" not in err
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = np.zeros(3)
    assert main(["identify", str(plain), "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert "plain.h5" in err and "not a readable run record" in err and "\n" not in err
    assert main(["identify", str(model_runs["sweep-10N"]), "--params", "lever_ratio",
                 "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert "'lever_ratio'" in err and "allowed:" in err and "\n" not in err
    assert main(["identify", str(model_runs["sweep-10N"]), "--holdout",
                 str(model_runs["sweep-10N"]), "--out", out]) == 2
    assert "given twice" in capsys.readouterr().err
    assert not Path(out).exists()
    # no overlap: a held-out record at an offset no fitted record is at
    stage, chain = load_model_params()
    rec = ident.load_record(model_runs["sweep-10N"], chain, max_seconds=0.2)
    other = ident.load_record(model_runs["holdout-10N"], chain, max_seconds=0.2)
    other.offset_mm = 3.5
    with pytest.raises(ident.IdentifyError, match="no overlap"):
        ident.identify([rec], stage, chain, holdout=[other])
    with pytest.raises(ident.IdentifyError, match="too short"):
        ident.load_record(model_runs["sweep-10N"], chain, max_seconds=0.001)


def test_two_offsets_fit_k1_at_each_node(model_runs: dict[str, Path], tmp_path: Path) -> None:
    """Records at 0 and 7 mm: k1 is one parameter per node, recovered at both (the records are
    the model's own, the fit starts 8–10 % off), 3.5 mm follows with the table's shape, and
    the stage file keeps them in stage_linear_stiffness_n_per_um with their standard errors."""
    from app.maps.sampling import std_errors

    stage, chain = load_model_params()
    table = list(stage.stage_linear_stiffness_n_per_um)
    start = stage.model_copy(update={"stage_linear_stiffness_n_per_um": [
        table[0] * 1.10, table[1], table[2] * 0.92]})
    recs = [ident.load_record(model_runs[k], chain, max_seconds=0.4)
            for k in ("staircase-10N", "sweep-10N", "staircase-10N-7mm", "sweep-10N-7mm")]
    hold = [ident.load_record(model_runs["holdout-10N"], chain, max_seconds=0.1)]
    res = ident.identify(recs, start, chain, params=("k1",), holdout=hold, max_nfev=10)
    got = {f.name: f for f in res.fitted}
    assert list(got) == [ident.k1_node_name(0), ident.k1_node_name(2)]
    for node in (0, 2):
        f = got[ident.k1_node_name(node)]
        assert f.std_error > 0 and f.unit == "N/um"
        assert abs(f.value - table[node]) <= 2.0 * f.std_error, (node, f)
        assert res.stage.stage_linear_stiffness_n_per_um[node] == f.value
    assert res.k1_offsets_mm == [0.0, 7.0]
    # 3.5 mm: the table's stiffening shape through the fitted nodes (ident.k1_table)
    k1 = res.stage.stage_linear_stiffness_n_per_um
    share = (table[1] - start.stage_linear_stiffness_n_per_um[0]) / (
        start.stage_linear_stiffness_n_per_um[2] - start.stage_linear_stiffness_n_per_um[0])
    assert k1[1] == pytest.approx(k1[0] + share * (k1[2] - k1[0]), rel=1e-12)
    assert res.stage.hardening_coefficient == start.hardening_coefficient
    assert res.covariance.shape == (2, 2)
    # the file: k1 where the stage file keeps it, each node's standard error readable as such
    out = tmp_path / "two-offsets.toml"
    out.write_text(ident.render_identified_toml(res, "test"))
    assert load_stage_params(out).stage_linear_stiffness_n_per_um == k1
    doc = tomllib.loads(out.read_text())
    assert doc["identification"]["k1_offsets_mm"] == [0.0, 7.0]
    errs = std_errors(out)
    assert [(e.field, e.node) for e in errs] == [("stage_linear_stiffness_n_per_um", 0),
                                                 ("stage_linear_stiffness_n_per_um", 2)]
    assert all(len(e.correlation) == 2 for e in errs)


def test_k1_table_keeps_the_single_offset_scaling() -> None:
    stage = load_stage_params()
    t = stage.stage_linear_stiffness_n_per_um
    for node in range(3):
        got = ident.k1_table(stage, {node: t[node] * 1.1})
        assert got == pytest.approx([v * 1.1 for v in t], rel=1e-12)
        assert got[node] == t[node] * 1.1
    # beyond the fitted nodes: the nearest one's ratio; between them: the table's shape
    got = ident.k1_table(stage, {1: t[1] * 1.2, 2: t[2] * 0.9})
    assert got[0] == pytest.approx(t[0] * 1.2)
    got = ident.k1_table(stage, {0: t[0] * 1.2, 2: t[2] * 0.9})
    assert got[0] < got[1] < got[2]
    assert (got[1] - got[0]) / (got[2] - got[0]) == pytest.approx((t[1] - t[0]) / (t[2] - t[0]))


def test_offsets_k1_cannot_be_fitted_at_are_refused(model_runs: dict[str, Path]) -> None:
    stage, chain = load_model_params()
    at0 = ident.load_record(model_runs["staircase-10N"], chain, max_seconds=0.05)
    at7 = ident.load_record(model_runs["staircase-10N-7mm"], chain, max_seconds=0.05)
    assert (at0.offset_mm, at7.offset_mm) == (0.0, 7.0)
    odd = ident.load_record(model_runs["sweep-10N"], chain, max_seconds=0.05)
    odd.offset_mm = 2.0
    # k1 fitted: every record at a tested offset, named in the error with what is allowed
    with pytest.raises(ident.IdentifyError,
                       match=r"sweep-10N\.h5: offset 2 mm is not a tested offset.*0, 3\.5, 7 mm"):
        ident.identify([at0, at7, odd], stage, chain, params=("k1",))
    far = ident.load_record(model_runs["sweep-10N"], chain, max_seconds=0.05)
    far.offset_mm = 8.0
    with pytest.raises(ident.IdentifyError, match=r"offset 8 mm is outside.*0–7 mm"):
        ident.identify([at0, far], stage, chain, params=("pzt_free_stroke_um_per_v",))
    # held out at 3.5 mm while the fit has records at 0 and 7 mm only: nothing to predict from
    mid = ident.load_record(model_runs["holdout-10N"], chain, max_seconds=0.05)
    mid.offset_mm = 3.5
    with pytest.raises(ident.IdentifyError, match=r"held out at offset 3\.5 mm.*no overlap"):
        ident.identify([at0, at7], stage, chain, holdout=[mid])


def test_the_console_offers_characterise_this_rig(tmp_path: Path) -> None:
    """The console's picker: "characterise this rig" loads configs/experiments/characterise.toml
    as the experiment file to run (the campaign whose runs the fits above use)."""
    import asyncio

    from textual.widgets import Input, Select

    from app.config import load_experiment
    from app.tui.app import ConsoleApp
    from app.tui.backend import ConsoleBackend
    from app.tui.catalog import CHARACTERISE, CHARACTERISE_FILE, protocol_models
    from tests.tui.fakes import FakeEngine, FakeSession

    session = FakeSession()
    backend = ConsoleBackend(session, FakeEngine(session, tmp_path), sim=True, label="fake rig",
                             out_dir=tmp_path)

    async def go() -> None:
        app = ConsoleApp(backend, protocols=protocol_models(),
                         campaign_loader=lambda path: load_experiment(path).protocol)
        async with app.run_test(size=(100, 30)) as pilot:
            select = app.query_one("#protocol-select", Select)
            assert CHARACTERISE in [v for _, v in select._options]
            select.value = CHARACTERISE
            path = app.query_one("#campaign-path", Input)
            for _ in range(50):  # the change is handled by the app's message loop (slow under load)
                await pilot.pause(0.1)
                if path.display and path.value == str(CHARACTERISE_FILE):
                    break
            assert path.display and path.value == str(CHARACTERISE_FILE)
            campaign = app.build_protocol()
            names = [getattr(i, "name", None) for i in campaign.items]
            assert "characterise-sweep-10N" in names and "characterise-holdout-10N" in names

    try:
        asyncio.run(go())
    finally:
        backend.close()


def test_the_band_option_is_validated_in_one_line(model_runs: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "s.toml")
    for bad in ("100", "50000", "nan"):
        assert main(["identify", str(model_runs["sweep-10N"]), "--band-hz", bad,
                     "--out", out]) == 2
        err = capsys.readouterr().err.strip()
        assert "--band-hz" in err and "[600, 20000] Hz" in err and "0 = the whole band" in err
        assert "\n" not in err
    assert not Path(out).exists()
    assert ident.check_band_hz(None) is None and ident.check_band_hz(0) is None
    assert ident.check_band_hz(1200) == 1200.0
    # and not above 0.4 of a record's sample rate (the filter's design)
    _, chain = load_model_params()
    rec = ident.load_record(model_runs["sweep-10N"], chain, max_seconds=0.05)
    slow = replace(rec, sample_rate_hz=10_000.0)
    with pytest.raises(ident.IdentifyError, match=r"sweep-10N\.h5: --band-hz 5000 is above 0\.4"):
        ident.check_band_hz(5000, [slow])


def test_the_band_limited_fit_on_the_model_itself(model_runs: dict[str, Path]) -> None:
    """In the band (BAND_HZ, `--band-hz 1200`), the model's own records: the parameters recovered
    within two standard errors from a start 5–8 % off, every fitted record at its in-band
    noise floor and the held-out one judged in the whole band; a ring at 1.5 kHz added to a
    record moves its whole-band residual, not its in-band one."""
    stage, chain = load_model_params()
    truth = {"pzt_free_stroke_um_per_v": stage.pzt_free_stroke_um_per_v,
             "k1": stage.stage_linear_stiffness_n_per_um[0],
             "stage_damping_ratio": stage.stage_damping_ratio}
    k1 = list(stage.stage_linear_stiffness_n_per_um)
    start = stage.model_copy(update={
        "pzt_free_stroke_um_per_v": truth["pzt_free_stroke_um_per_v"] * 1.05,
        "stage_linear_stiffness_n_per_um": [k1[0] * 0.92, *k1[1:]],
        "stage_damping_ratio": truth["stage_damping_ratio"] * 1.08})
    recs = [ident.load_record(model_runs[k], chain, max_seconds=0.4)
            for k in ("staircase-10N", "sweep-10N", "ringdown-10N")]
    hold = [ident.load_record(model_runs["holdout-10N"], chain, max_seconds=0.1)]
    band = ident.BAND_HZ
    res = ident.identify(recs, start, chain, params=tuple(truth), holdout=hold, max_nfev=12,
                         band_hz=band)
    assert res.band_hz == band and res.as_dict()["band_hz"] == band
    for f in res.fitted:
        assert f.std_error > 0
        assert abs(f.value - truth[f.name]) <= 2.0 * f.std_error, (f, truth[f.name])
    for r in res.records:
        # the noise floor in the band is below the whole band's (the converter's white part
        # of the quantization is cut), and the fit is at it, in the band and in the whole band
        assert 0.0 < r.band_noise_um_rms < r.noise_um_rms
        assert r.band_residual_um_rms < 1.4 * r.band_noise_um_rms, r
        assert r.residual_um_rms < 1.4 * r.noise_um_rms, r
    cv = res.cross_validation[0]
    # the held-out run: judged in the whole band, against the whole band's noise floor
    assert math.isnan(cv.band_residual_um_rms) and "band_residual_um_rms" not in cv.as_dict()
    assert cv.noise_um_rms == hold[0].noise_um_rms and cv.residual_um_rms < 1.4 * cv.noise_um_rms
    # what the band is for: an out-of-band ring (a resonance at 1.5 kHz, as `second_mode`'s)
    ring = res.records[2]
    rec = next(r for r in recs if str(r.path) == ring.path)
    t = np.arange(len(rec.measured_um)) / rec.sample_rate_hz
    rung = replace(rec, measured_um=rec.measured_um + 1.0 * np.sin(2 * np.pi * 1500.0 * t)
                   * np.exp(-(t % 0.05) / 0.01))
    ratio = res.records[2].band_noise_um_rms / rec.noise_um_rms
    full, _ = ident._record_residual(res.stage, res.chain.hysteresis_fraction, rung,
                                     ring.preload_fit_n)
    inband, _ = ident._record_residual(
        res.stage, res.chain.hysteresis_fraction,
        replace(rung, band_hz=band, band_noise_um_rms=rec.noise_um_rms * ratio),
        ring.preload_fit_n)
    assert float(np.sqrt(np.mean(full ** 2))) > 3.0
    assert float(np.sqrt(np.mean(inband ** 2))) < 1.4


HERTZ_CHARACTERISE = """
[protocol]
kind = "campaign"
name = "characterise-hertz"
stop_on_failure = true

[run]
on_separation = "warn"
criterion = "warn"

[[protocol.items]]
kind = "set_offset"
offset_mm = 0.0
""" + "".join(f"""
[[protocol.items]]
kind = "set_preload"
preload_n = {pre}

[[protocol.items]]
kind = "staircase"
name = "{name}"
sample_rate_hz = 20000.0
v_start_v = 0.0
v_max_v = 100.0
step_v = 20.0
dwell_s = 0.03
step_ramp_s = 0.005
""" for pre, name in ((2.0, "staircase-2N"), (10.0, "staircase-10N"), (5.0, "holdout-5N")))


def test_a_hertz_contact_is_given_its_structure_and_then_predicts_the_held_out_run(
        tmp_path: Path) -> None:
    """A plant whose contact is Hertz-like (the contact_exponent variant: its own kernel):
    the default structure does not describe its records (reduced χ² far above 2); the
    contact-exponent structure is tried, kept, and predicts a staircase at a preload it did not
    fit better than the starting stage does; n lands near the plant's 1.5."""
    exp = tmp_path / "hertz.toml"
    exp.write_text(HERTZ_CHARACTERISE)
    out = tmp_path / "runs"
    assert main(["run", str(exp), "--sim", "--out", str(out),
                 "--set", 'sim.variant="contact_exponent"']) == 0
    files = {p.name.split("_", 1)[1].removesuffix(".h5"): p for p in out.glob("*.h5")}
    stage, chain = load_model_params()
    fit = [ident.load_record(files[k], chain) for k in ("staircase-2N", "staircase-10N")]
    hold = [ident.load_record(files["holdout-5N"], chain)]
    got = ident.identify(fit, stage, chain, holdout=hold, structures=("contact_exponent",))
    assert got.structure == ["contact_exponent"], got.notes
    # the default structure's fit, as the note reports it: far above the noise floor
    note = next(n for n in got.notes if n.startswith("structure: contact_exponent added"))
    base_chi2 = float(note.split("reduced chi2 ")[1].split(" ")[0])
    assert base_chi2 > ident.STRUCTURE_CHI2 and "tried contact_exponent" in note
    assert got.reduced_chi2 <= ident.STRUCTURE_GAIN * base_chi2
    n = next(f for f in got.fitted if f.name == "contact_exponent")
    assert 1.3 < n.value < 1.7 and n.std_error > 0
    assert got.stage.contact_exponent == n.value
    # the held-out staircase at a preload it did not fit: better than the starting stage
    cv = got.cross_validation[0]
    assert cv.residual_um_rms < 0.5 * cv.start_residual_um_rms
    # the structure reaches the stage file, read back by the model
    text = ident.render_identified_toml(got, "test")
    assert tomllib.loads(text)["identification"]["structure"] == ["contact_exponent"]
    assert tomllib.loads(text)["stage"]["contact_exponent"] == pytest.approx(n.value)


def test_an_unknown_structure_is_refused_in_one_line(model_runs: dict[str, Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", *_fit_args(model_runs), "--out", str(tmp_path / "x.toml"),
                 "--structure", "second_mode_x"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--structure 'second_mode_x' is not a structure" in err and "contact_exponent" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "x.toml").exists()


def _staircases_on(tmp_path: Path, variant: str) -> Path:
    """HERTZ_CHARACTERISE's staircases run on the simulated rig serving `variant`; their dir."""
    exp = tmp_path / "steps.toml"
    exp.write_text(HERTZ_CHARACTERISE)
    out = tmp_path / "runs"
    assert main(["run", str(exp), "--sim", "--out", str(out),
                 "--set", f'sim.variant="{variant}"']) == 0
    return out


def test_an_output_modes_start_is_where_the_residual_rings(tmp_path: Path) -> None:
    """residual_peak_hz: on a plant with a resonator under its target (the second_mode variant,
    1500 Hz alone, its own kernel) the model's residual peaks at the resonator's ring, which is
    where the output_mode structure's fit starts."""
    from types import SimpleNamespace

    stage, chain = load_model_params()
    out = _staircases_on(tmp_path, "second_mode")
    recs = [ident.load_record(p, chain) for p in sorted(out.glob("*staircase-10N.h5"))]
    result = SimpleNamespace(stage=stage, chain=chain, records=[])  # the stage file's fit
    peak = ident.residual_peak_hz(result, recs)  # type: ignore[arg-type]
    assert peak is not None and 1400.0 < peak < 1800.0, peak


def test_a_structure_that_cannot_be_fitted_leaves_the_default_fit(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A structure's fit that fails (a parameter the optimizer drove out of its model's range,
    a singular system) is reported and skipped: the default fit, already done, is kept."""
    from types import SimpleNamespace

    stage, chain = load_model_params()
    base = SimpleNamespace(reduced_chi2=40.0, notes=["fitted"], structure=[],
                           cross_validation=[])
    calls = []

    def fake_one(records, start, ch, params, *rest, origin=None,  # type: ignore[no-untyped-def]
                 start_residuals=None, preload_scale_start=1.0, preload_starts=None):
        calls.append(tuple(params))
        if origin is None:
            return base
        raise ValueError("contact_exponent: Input should be less than or equal to 3\nmore")

    monkeypatch.setattr(ident, "_identify_one", fake_one)
    got = ident.identify([object()], stage, chain, structures=("contact_exponent",))  # type: ignore[list-item]
    assert got is base and got.structure == []
    assert calls[1][-1] == "contact_exponent"
    assert got.notes[-1].startswith("structure: default kept (reduced chi2 40 with the default")
    assert "contact_exponent (not fitted: contact_exponent: Input should be" in got.notes[-1]


def test_a_stribeck_curves_start_is_searched_on_the_records(tmp_path: Path) -> None:
    """search_start: on records of a plant with another friction law (the friction_law
    variant's Stribeck curve: its own kernel), the searched start describes the records better
    than the structure table's fixed start and than the stage file's Coulomb friction, within
    the evaluations it was given; it is a point of the parameters' allowed range, and so is
    the common preload scale searched with it."""
    stage, chain = load_model_params()
    out = _staircases_on(tmp_path, "friction_law")
    recs = [ident.load_record(p, chain) for p in sorted(out.glob("*staircase-*.h5"))]
    axes = ident.STRUCTURE_SEARCH["stribeck_friction"]
    found = ident.search_start(recs, stage, chain, axes, max_nfev=30)
    n_grid = math.prod(len(v) for v in axes.values()) + 3 ** len(axes)
    assert found.evaluations <= (n_grid + 30 + 2 * ident.SEARCH_PROFILE_MAX_NFEV
                                 + ident.SEARCH_POLISH_ROUNDS * (ident.SEARCH_POLISH_NFEV + 1) + 1)

    def chi2(values: dict[str, float], preloads: tuple[float, ...] | None = None) -> float:
        st = stage.model_copy(update=values)
        fixed = [replace(r, preload_uncertainty_n=math.nan,
                         preload_estimate_n=r.preload_estimate_n if preloads is None else p)
                 for r, p in zip(recs, preloads or [None] * len(recs), strict=True)]
        prob = ident._Problem(st, chain, fixed, (), 0)
        r = prob.fun(prob.x0())
        return float(r @ r) / len(r)

    table = {p: (getattr(stage, p) if v is None else v)
             for p, v in ident.STRUCTURES["stribeck_friction"].items()}
    lo, hi = ident.PRELOAD_SCALE_BOUNDS
    assert lo <= found.preload_scale <= hi
    assert found.preloads_n is not None and len(found.preloads_n) == len(recs)
    assert found.reduced_chi2 == pytest.approx(chi2(found.values, found.preloads_n))
    # the records' own preloads are no worse a start than the torque tool's estimates
    assert found.reduced_chi2 <= chi2(found.values)
    assert found.reduced_chi2 < 0.5 * chi2(table)
    assert found.reduced_chi2 < 0.5 * chi2({})
    # the fit starts there: its κ and every record's preload at the searched ones
    prob = ident._Problem(stage.model_copy(update=found.values), chain, recs, (), 0,
                          found.preload_scale, found.preloads_n)
    x0 = prob.x0()
    assert math.exp(x0[prob.scale_col]) == pytest.approx(found.preload_scale)
    for j in range(len(recs)):
        assert prob.preload(x0, j) == pytest.approx(found.preloads_n[j], rel=1e-9)
    assert set(found.values) == set(axes)
    type(stage).model_validate({**stage.model_dump(), **found.values})  # inside its ranges
    with pytest.raises(ident.IdentifyError, match="two or more positive values per axis"):
        ident.search_start(recs, stage, chain, {"stage_stiction_n": (0.1,)})
