"""Plants that are not the model (sim_device/variants.py): each selectable, each different from
the model by what its physics says, the model itself when its terms are off, the truth kept."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.cli.main import main
from drivers.config import (
    SIM_VARIANTS,
    ContactExponentConfig,
    CreepConfig,
    FrictionLawConfig,
    load_rig_config,
)
from sim_device import variants as V
from sim_device.model import modal
from sim_device.model.mechanics import contact_stiffness_n_per_um
from sim_device.model.params import load_model_params
from sim_device.model.statics import operating_point, static_state
from sim_device.model.timedomain import TimeDomainModel
from sim_device.rig import SimRig, model_plant_factory

FS = 100_000.0
STAGE, CHAIN = load_model_params()


def model(fs: float, off: float, pre: float, seed: int) -> TimeDomainModel:
    return TimeDomainModel(STAGE, CHAIN, fs, off, pre, seed)


def square_drive(n: int = 20_000, high_v: float = 5.0) -> np.ndarray:
    """A 100 Hz square 0 ↔ high_v (amplifier input) after a 20 ms ramp: separates at 0.5 N."""
    ramp = np.linspace(0.0, high_v, 2000)
    return np.concatenate([ramp, np.where((np.arange(n) / FS * 100.0) % 1.0 < 0.5, high_v, 0.0)])


def test_the_variant_kernel_with_its_terms_off_is_the_model_sample_for_sample() -> None:
    drive = square_drive()
    ref = model(FS, 0.0, 0.5, 3).advance(drive)
    for plant in (V.KernelVariant(STAGE, CHAIN, FS, 0.0, 0.5, 3),
                  V.ContactExponent(STAGE, CHAIN, FS, 0.0, 0.5, 3,
                                    params=ContactExponentConfig(exponent=1.0)),
                  V.FrictionLaw(STAGE, CHAIN, FS, 0.0, 0.5, 3, params=FrictionLawConfig(
                      coulomb_n=STAGE.stage_friction_n, static_n=STAGE.stage_friction_n)),
                  V.Creep(STAGE, CHAIN, FS, 0.0, 0.5, 3, params=CreepConfig(gain_per_decade=0.0))):
        # in blocks of 777 samples: the state carries exactly across blocks
        parts = [plant.advance(drive[i:i + 777]) for i in range(0, drive.shape[0], 777)]
        out = type(ref).concatenate(parts)
        assert (~ref.contact).sum() > 1000  # the drive does separate
        np.testing.assert_array_equal(out.sensor_um, ref.sensor_um)
        np.testing.assert_array_equal(out.contact, ref.contact)


@pytest.mark.parametrize("name", [n for n in SIM_VARIANTS if n != "none"])
def test_each_variant_is_selectable_in_the_rig_config_and_keeps_the_truth(name: str) -> None:
    cfg = load_rig_config(overrides=[f'sim.variant="{name}"', "sim.preload_n=0.5"])
    plant = model_plant_factory(cfg)(FS, 0.0, 0.5, 0)
    assert type(plant) is V.VARIANT_CLASSES[name]
    rig = SimRig(cfg)
    assert type(rig.model) is V.VARIANT_CLASSES[name]
    rig.load_waveform(np.concatenate([np.linspace(0, 5, 2000), np.tile(
        np.repeat([5.0, 0.0], 500), 10)]))
    rig.start()
    blocks = [rig.advance_block() for _ in range(6)]
    contact = np.concatenate([b.contact for b in blocks])
    assert contact.dtype == bool and (~contact).any()  # the truth: separations at 0.5 N
    assert np.concatenate([b.contact_force_n for b in blocks]).max() > 0.5
    # and the plant is not the model: the same drive gives another output
    drive = square_drive()
    a = model(FS, 0.0, 10.0, 0).advance(drive)
    b = V.make_variant(name, STAGE, CHAIN, FS, 0.0, 10.0, 0, cfg.sim.variants).advance(drive)
    assert np.sqrt(np.mean((a.sensor_um - b.sensor_um) ** 2)) > 0.03  # > 2× the sensor noise


def test_a_bad_variant_name_is_refused_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--variant", "bogus"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--variant: Value of 'bogus' is not one of none, second_mode" in err
    with pytest.raises(ValueError, match="sim.variants.creep.decades: Value of 9"):
        load_rig_config(overrides=["sim.variants.creep.decades=9"])
    with pytest.raises(ValueError, match="static_n: Value of 0.01 N is not in range"):
        load_rig_config(overrides=["sim.variants.friction_law.static_n=0.01"])
    with pytest.raises(ValueError, match="variant: Value of 'x'"):
        V.make_variant("x", STAGE, CHAIN, FS, 0.0, 1.0)


def test_a_snapshot_of_a_kernel_variant_restores_exactly() -> None:
    drive = square_drive(6000)
    p = V.make_variant("second_mode", STAGE, CHAIN, FS, 0.0, 2.0, 1)
    p.advance(drive[:3000])
    snap = p.state_dict()
    a = p.advance(drive[3000:])
    p.load_state_dict(snap)
    np.testing.assert_array_equal(p.advance(drive[3000:]).sensor_um, a.sensor_um)
    with pytest.raises(ValueError, match="variant"):
        V.make_variant("creep", STAGE, CHAIN, FS, 0.0, 2.0, 1).load_state_dict(snap)


def test_second_mode_keeps_the_statics_and_moves_the_first_resonance_as_three_bodies_do() -> None:
    params = load_rig_config().sim.variants.second_mode
    make = V.variant_factory("second_mode", STAGE, CHAIN)
    assert V.static_output_um(make, 0.0, 10.0, hold_s=1.0) == pytest.approx(
        V.static_output_um(model, 0.0, 10.0, hold_s=1.0), rel=1e-4)  # the resonator holds no load

    # the expected shift, from the linearised chain with the resonator on the stage
    kt = modal.modal(STAGE, CHAIN, 0.0, 10.0, 20.0).tangent_stiffness_n_per_um * 1e6
    kc = contact_stiffness_n_per_um(STAGE) * 1e6
    kh, mb, ms = STAGE.mount_stiffness_n_per_um * 1e6, STAGE.base_mass_kg, STAGE.stage_mass_kg
    from sim_device.model.mechanics import mount_damping_n_s_per_m, stage_damping_n_s_per_m
    ch, cs = mount_damping_n_s_per_m(STAGE), stage_damping_n_s_per_m(STAGE)
    mr = params.mass_ratio * ms
    wr = 2 * math.pi * params.frequency_hz
    kr, cr = mr * wr * wr, 2 * params.damping_ratio * mr * wr

    def gain(f: float, resonator: bool) -> float:
        w = 2 * math.pi * f
        a11 = kh + kc - mb * w * w + 1j * w * ch
        a22 = kt + kc - ms * w * w + 1j * w * cs
        tr = 1.0
        if resonator:
            zr = kr + 1j * w * cr
            tr = zr / (zr - mr * w * w)
            a22 += zr * (1.0 - tr)
        return abs(tr * kc * (a11 - kc) / (a11 * a22 - kc * kc))

    grid = np.arange(190.0, 240.0, 0.01)
    shift = (grid[np.argmax([gain(f, True) for f in grid])]
             - grid[np.argmax([gain(f, False) for f in grid])])
    assert shift < -1.0  # the added mass lowers it
    measured = V.first_resonance_hz(make, 0.0, 10.0) - V.first_resonance_hz(model, 0.0, 10.0)
    assert measured == pytest.approx(shift, abs=0.4)


def test_creep_leaves_the_settled_statics_and_lowers_the_fast_stroke_by_its_filters() -> None:
    p = CreepConfig()
    make = V.variant_factory("creep", STAGE, CHAIN)
    assert V.static_output_um(make, 0.0, 10.0) == pytest.approx(
        V.static_output_um(model, 0.0, 10.0), rel=5e-4)
    # a 300 Hz sine in contact: the stroke's transfer (1 − G) + Σ g_j/(1 + jωτ_j)
    f = 300.0
    w = 2 * math.pi * f
    taus = [p.tau_min_s * 10.0 ** j for j in range(p.decades)]
    expected = abs((1 - p.gain_per_decade * p.decades)
                   + sum(p.gain_per_decade / (1 + 1j * w * tau) for tau in taus))
    ratio = abs(V._lock_in(make, 0.0, 10.0, f, 50_000.0, 20.0, 10.0)) / abs(
        V._lock_in(model, 0.0, 10.0, f, 50_000.0, 20.0, 10.0))
    assert ratio == pytest.approx(expected, abs=1e-3)
    assert expected < 0.96


def test_a_hertz_contact_moves_the_static_output_as_its_own_statics_say() -> None:
    params = ContactExponentConfig()
    make = V.variant_factory("contact_exponent", STAGE, CHAIN)
    kc = contact_stiffness_n_per_um(STAGE)  # N/µm
    n, f_ref = params.exponent, params.reference_force_n
    delta_ref = n * f_ref / kc
    k_n = f_ref / delta_ref ** n  # N/µm^n

    def delta_um(force: float) -> float:
        return (force / k_n) ** (1 / n)

    for preload in (10.0, 2.0):
        op = operating_point(STAGE, 0.0, preload)
        x0 = static_state(STAGE, CHAIN, 0.0, preload, 100.0).free_stroke_um
        base = op.base_um + delta_um(preload) - preload / kc
        kh = STAGE.mount_stiffness_n_per_um
        lo, hi = 0.0, 100.0
        for _ in range(80):  # b − F/k_h + x0 − u_s(F) − δ(F) = 0, decreasing in F
            mid = 0.5 * (lo + hi)
            if base - mid / kh + x0 - op.coefficients.deflection_um(mid) - delta_um(mid) > 0:
                lo = mid
            else:
                hi = mid
        expected = STAGE.lever_ratio * (op.coefficients.deflection_um(lo) - op.stage_um)
        got = V.static_output_um(make, 0.0, preload, hold_s=1.0)
        model_um = V.static_output_um(model, 0.0, preload, hold_s=1.0)
        assert got == pytest.approx(expected, rel=2e-3)
        assert abs(got - model_um) > 0.5  # a difference the tables would show
    plant = V.ContactExponent(STAGE, CHAIN, FS, 0.0, 10.0)
    assert plant.contact_tangent_n_per_um(f_ref) == pytest.approx(kc, rel=1e-9)


def _assert_the_model_follows(variant: type, params: object, stage: object) -> None:
    """The model with a structure term (stage) against the variant plant of that physics
    (its own kernel), at 0.5 and 10 N: the term shows (the plain model is off the variant by
    more than 0.05 µm), and the model follows the variant to 1e-6 µm through impacts, run in
    blocks of 777 samples (its state carries across them)."""
    drive = square_drive()
    for preload in (0.5, 10.0):
        ref = variant(STAGE, CHAIN, FS, 0.0, preload, 3, params=params).advance(drive)
        m = TimeDomainModel(stage, CHAIN, FS, 0.0, preload, 3)  # type: ignore[arg-type]
        mine = type(ref).concatenate([m.advance(drive[i:i + 777])
                                      for i in range(0, drive.shape[0], 777)])
        plain = model(FS, 0.0, preload, 3).advance(drive)
        assert np.abs(plain.sensor_um - ref.sensor_um).max() > 0.05  # the term shows
        np.testing.assert_allclose(mine.sensor_um, ref.sensor_um, rtol=0, atol=1e-6)
        assert (mine.contact != ref.contact).sum() <= 2


def test_the_model_given_the_variants_contact_law_computes_what_the_variant_does() -> None:
    """StageParams.contact_exponent: the model's own power-law contact (k_c the secant at F_r)
    set to the Hertz variant's law follows the variant's kernel."""
    from sim_device.model.params import CONTACT_REFERENCE_FORCE_N as F_R

    params = ContactExponentConfig()
    kc = contact_stiffness_n_per_um(STAGE)
    n, f_ref = params.exponent, params.reference_force_n
    k_n = f_ref / (n * f_ref / kc) ** n  # N/µm^n: the variant's tangent is k_c at f_ref
    kc_secant = F_R / (F_R / k_n) ** (1.0 / n)  # the same law as a secant at F_r
    lever = 1.0 / (1.0 / kc_secant - 1.0 / STAGE.stack_stiffness_n_per_um)
    hertz = STAGE.model_copy(update={"contact_exponent": n,
                                     "lever_input_stiffness_n_per_um": lever})
    assert contact_stiffness_n_per_um(hertz) == pytest.approx(kc_secant, rel=1e-12)
    _assert_the_model_follows(V.ContactExponent, params, hertz)
    # the statics and the modal analysis use the same law: its tangent at f_ref is the variant's
    m = modal.modal(hertz, CHAIN, 0.0, f_ref)
    assert m.contact_stiffness_n_per_um == pytest.approx(kc, rel=1e-6)


def test_the_model_given_an_output_mode_computes_what_the_second_mode_variant_does() -> None:
    """StageParams.output_mode_*: the model's own output mode set to the second_mode variant's
    resonator follows the variant's kernel, the sensor on the mode's mass."""
    from drivers.config import SecondModeConfig

    cfg = SecondModeConfig()
    moded = STAGE.model_copy(update={"output_mode_mass_ratio": cfg.mass_ratio,
                                     "output_mode_frequency_hz": cfg.frequency_hz,
                                     "output_mode_damping_ratio": cfg.damping_ratio})
    _assert_the_model_follows(V.SecondMode, cfg, moded)
    with pytest.raises(ValueError, match="output_mode_mass_ratio 0.05"):
        V.SecondMode(moded, CHAIN, FS, 0.0, 0.5, 3)  # a variant starts from the plain model


def test_the_model_given_creep_computes_what_the_one_decade_creep_variant_does() -> None:
    """StageParams.pzt_creep_*: the model's own creep lag set to a one-filter creep variant
    follows it; settled, the stroke is the model's without creep."""
    cfg = CreepConfig(gain_per_decade=0.04, tau_min_s=0.02, decades=1)
    crept = STAGE.model_copy(update={"pzt_creep_fraction": 0.04, "pzt_creep_time_s": 0.02})
    _assert_the_model_follows(V.Creep, cfg, crept)
    assert V.static_output_um(lambda *a: TimeDomainModel(crept, CHAIN, *a), 0.0, 10.0,
                              hold_s=1.0) == pytest.approx(
        V.static_output_um(model, 0.0, 10.0, hold_s=1.0), abs=2e-3)


def test_the_model_given_stiction_computes_what_the_stribeck_variant_does() -> None:
    """StageParams.stage_stiction_n etc.: the model's generalised Stribeck curve at the
    variant's Gaussian shape follows the variant's kernel."""
    cfg = FrictionLawConfig()  # Stribeck: 0.05 N sliding, 0.15 N breakaway, 200 µm/s
    sticky = STAGE.model_copy(update={
        "stage_friction_n": cfg.coulomb_n, "stage_stiction_n": cfg.static_n - cfg.coulomb_n,
        "stribeck_velocity_um_per_s": cfg.stribeck_um_per_s, "stribeck_shape": 2.0})
    _assert_the_model_follows(V.FrictionLaw, cfg, sticky)


def test_sensor_drift_and_hum_are_added_to_the_reading_only() -> None:
    drive = square_drive(10_000, 2.0)
    ref = model(FS, 0.0, 10.0, 5).advance(drive)
    p = V.make_variant("sensor_drift_hum", STAGE, CHAIN, FS, 0.0, 10.0, 5)
    out = p.advance(drive)
    assert isinstance(p, V.SensorDriftHum)
    np.testing.assert_array_equal(out.displacement_um, ref.displacement_um)
    np.testing.assert_array_equal(out.contact, ref.contact)
    t = np.arange(drive.shape[0]) / FS
    pr = p.params
    expected = pr.drift_um * (1 - np.exp(-t / pr.drift_time_constant_s)) + sum(
        a * np.sin(2 * np.pi * k * pr.mains_hz * t + k * np.pi / 3)
        for k, a in enumerate(pr.hum_um, start=1))
    np.testing.assert_allclose(out.sensor_um - ref.sensor_um, expected, atol=1e-9)
    assert np.ptp(expected) > 0.1


def test_the_amplifier_error_is_its_gain_and_offset() -> None:
    p = V.make_variant("amplifier_error", STAGE, CHAIN, FS, 0.0, 10.0)
    pr = p.params  # type: ignore[attr-defined]
    out = p.advance(np.full(20_000, 2.0))
    assert out.amplifier_v[-1] == pytest.approx(CHAIN.gain_v_per_v * 2.0 * (1 + pr.gain_error)
                                                + pr.offset_v, abs=1e-6)
    p.amplifier_enabled = False
    assert p.advance(np.full(20_000, 2.0)).amplifier_v[-1] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("law", ["stribeck", "dahl"])
def test_another_friction_law_holds_the_stage_within_its_breakaway_force(law: str) -> None:
    params = FrictionLawConfig(law=law)
    make = V.variant_factory("friction_law", STAGE, CHAIN,
                             load_rig_config(overrides=[f'sim.variants.friction_law.law="{law}"'])
                             .sim.variants)
    got = V.static_output_um(make, 0.0, 10.0, hold_s=1.0)
    ref = V.static_output_um(model, 0.0, 10.0, hold_s=1.0)
    # the friction can hold the stage off the friction-free equilibrium by at most its largest
    # force over the chain's stiffness at the stage (stage, contact spring and mount)
    kt = modal.modal(STAGE, CHAIN, 0.0, 10.0, 100.0).tangent_stiffness_n_per_um
    kc, kh = contact_stiffness_n_per_um(STAGE), STAGE.mount_stiffness_n_per_um
    k_at_stage = kt + 1.0 / (1.0 / kc + 1.0 / kh)
    bound = STAGE.lever_ratio * max(params.static_n, params.coulomb_n) / k_at_stage
    assert abs(got - ref) <= bound
    drive = square_drive(10_000, 2.0)
    a = model(FS, 0.0, 10.0, 0).advance(drive)
    b = make(FS, 0.0, 10.0, 0).advance(drive)
    assert np.sqrt(np.mean((a.sensor_um - b.sensor_um) ** 2)) > 0.05


def test_a_served_variant_publishes_its_own_ground_truth() -> None:
    """Over real sockets (server in a thread on random loopback ports): the creeping stage at
    0.5 N under a 100 V square separates, and the truth topic says so, block for block."""
    from drivers.daq_twin import TwinDaq
    from drivers.sim_control import SimControl
    from sim_device.server import ThreadedRig

    cfg = load_rig_config(overrides=['sim.variant="creep"', "sim.preload_n=0.5"])
    with ThreadedRig(cfg, "fast") as tr, TwinDaq(tr.endpoints, cfg) as daq, \
            SimControl(tr.endpoints) as sim:
        assert type(tr.rig.model) is V.Creep
        sim.subscribe()
        daq.load_waveform(np.concatenate([np.linspace(0, 5, 2000),
                                          np.tile(np.repeat([5.0, 0.0], 500), 8)]))
        daq.start()
        ai = [b for b in iter(lambda: daq.read_block(5.0), None)]
        truth = [t for t in sim.truth(timeout_s=0.5) if t.playing]
        assert [t.first_sample_index for t in truth] == [b.first_sample_index for b in ai]
        contact = np.concatenate([t.contact for t in truth])
        assert (~contact).sum() > 100 and contact.any()
