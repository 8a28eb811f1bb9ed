"""Plants that are not the model: the simulated rig as another stage (docs/plants.md).

The software believes in one lumped model (sim_device/model/). A real stage has what that model
leaves out. Each variant here is a plant with the rig's Plant interface (`advance(amp_input_v)
-> BlockOutput`, set_offset_mm/set_preload_n, amplifier_enabled, state_dict/load_state_dict,
samples_done, `operating`, the ground-truth contact) and one structural difference:

- ``second_mode``: a resonator on the output (mass m_r = μ·M on a spring and damper to the stage);
  the sensor looks at the resonator, and its reaction loads the stage;
- ``creep``: ln-type creep of the stack, one first-order filter per decade of time on the free
  stroke, normalised so that the fully crept stroke is the model's (the static tables are what
  a user measures after the stage has settled): the fast stroke is (1 − G) of it;
- ``contact_exponent``: a contact law F = k_n·δ^n (Hertz-like, n = 1.5) instead of linear, its
  tangent equal to the model's k_c at a reference force (10 N): softer below, stiffer above;
- ``sensor_drift_hum``: the sensor's zero drifts (a first-order warm-up) and mains hum (50 Hz and
  harmonics) is added to what it reads; the mechanics are the model's;
- ``amplifier_error``: the amplifier's gain is off by a fraction and its output has an offset;
- ``friction_law``: the stage's friction by another law — Stribeck (stiction above sliding,
  smoothed like the model's) or Dahl (presliding stiffness, a friction state).

second_mode, creep, contact_exponent and friction_law are a different physics: their equations
are this module's own kernel (`variant_step_block`, numba), deliberately not the model's — with
every variant term off it computes exactly what the model's `step_block` computes (a test checks
it sample for sample). It reuses the model's laws where the physics is the same (stage spring,
damped velocity updates, hysteresis plays, noise), compiled here from sim_device/model/laws.py.
The sensor and amplifier variants wrap the model's own kernel.

Each class subclasses TimeDomainModel, so the parameter vector, the operating point, the state
snapshot and the block-size invariance are the model's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

from drivers.config import (
    SIM_VARIANTS,
    AmplifierErrorConfig,
    ContactExponentConfig,
    CreepConfig,
    FrictionLawConfig,
    SecondModeConfig,
    SensorDriftHumConfig,
    SimVariantsConfig,
)
from sim_device.model import kernel as _model_kernel
from sim_device.model import laws
from sim_device.model import layout as K
from sim_device.model.kernel import (
    _amplifier_step,
    _amplifier_target,
    _mix_scalar,
    _sensor_step,
    flush_stale_cache,
)
from sim_device.model.params import ChainParams, StageParams
from sim_device.model.statics import OperatingPoint
from sim_device.model.timedomain import BlockOutput, TimeDomainModel

__all__ = ["SIM_VARIANTS", "VARIANT_CLASSES", "make_variant", "variant_factory",
           "static_output_um", "first_resonance_hz", "output_difference_um_rms"]

# ------------------------------------------------------------------------------------------------
# The variant kernel's extra parameters `q` and state `t`
# ------------------------------------------------------------------------------------------------
Q_CREEP_N, Q_CREEP_G = 0, 1  # number of creep filters, total gain G
Q_CREEP_GAIN0, Q_CREEP_A0 = 2, 8  # per filter: gain g_j (2..7), per-sub-step a_j (8..13)
Q_CONTACT_N, Q_CONTACT_K = 14, 15  # contact exponent n, k_n (SI: N/m^n)
Q_FRICTION, Q_FC, Q_FS, Q_VS, Q_SIGMA0 = 16, 17, 18, 19, 20  # law 0 model | 1 stribeck | 2 dahl
Q_RES_ON, Q_RES_M, Q_RES_K, Q_RES_C = 21, 22, 23, 24  # resonator on the output
N_Q = 25
MAX_CREEP = 6
T_CREEP0 = 0  # creep filter states (0..5), m
T_UR, T_VR, T_FDAHL = 6, 7, 8  # resonator position (m, from the stage's unloaded rest), velocity; Dahl force
N_T = 9

_spring = njit(cache=True, inline="always")(laws.stage_spring_n)
_damped_velocity = njit(cache=True, inline="always")(laws.damped_velocity)
_viscous_velocity = njit(cache=True, inline="always")(laws.viscous_velocity)
_pi_step = njit(cache=True, inline="always")(laws.pi_step)


@njit(cache=True, inline="always")
def _contact_force_n(delta: float, delta_rate: float, k: float, n_exp: float,
                     alpha: float) -> float:
    """F = k_n·δ^n·(1 + α·δ̇) for δ > 0, clipped at 0 (n = 1: the model's law, same rounding)."""
    if delta <= 0.0:
        return 0.0
    spring = k * delta if n_exp == 1.0 else k * delta ** n_exp
    f = spring * (1.0 + alpha * delta_rate)
    return f if f > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def variant_step_block(drive: np.ndarray, p: np.ndarray, s: np.ndarray, z: np.ndarray,
                       r: np.ndarray, w: np.ndarray, table: np.ndarray, ctr: np.ndarray,
                       out: np.ndarray, contact: np.ndarray, q: np.ndarray,
                       t: np.ndarray) -> None:
    """The model's chain (sim_device/model/kernel.py's step_block) with the variant terms q.

    Per sub-step, beyond the model: creep x0 = (1 − G)·x0_PI + Σ g_j·c_j, c_j += a_j·(x0_PI − c_j);
    contact F_c = k_n·δ^n·(1 + α·δ̇); friction by law q[Q_FRICTION] (Stribeck magnitude
    F_C + (F_S − F_C)·exp(−(v/v_S)²), smoothed and linearised as the model's; Dahl
    dF/dt = σ0·v·(1 − F/F_C·sgn v), explicit); the resonator F_r = k_r·(u_r − u_s)
    + c_r·(v_r − v_s) on the stage and −F_r on m_r (symplectic Euler, explicit damping), the
    sensor then reading the resonator. Arrays as step_block's; q, t: N_Q parameters, N_T states.
    """
    dt = p[K.P_DT]
    n_sub = int(p[K.P_NSUB])
    gain = p[K.P_GAIN]
    v_lo = p[K.P_VLO]
    v_hi = p[K.P_VHI]
    a_bw = p[K.P_ABW]
    slew = p[K.P_SLEW]
    enabled = p[K.P_ENABLED] > 0.5
    d_eff = p[K.P_D]
    lin = p[K.P_LIN]
    h_ref = p[K.P_HREF]
    kh = p[K.P_KH]
    mb = p[K.P_MB]
    ch = p[K.P_CH]
    alpha = p[K.P_ALPHA]
    m_s = p[K.P_M]
    cs = p[K.P_CS]
    k1 = p[K.P_K1]
    k2 = p[K.P_K2]
    ks = p[K.P_KS]
    ff = p[K.P_FF]
    vf = p[K.P_VF]
    base = p[K.P_BASE]
    lever = p[K.P_LEVER]
    x_ref = p[K.P_XREF]
    up_ref = p[K.P_UPREF]
    a_sens = p[K.P_ASENS]
    b_sens = p[K.P_BSENS]
    sigma = p[K.P_SIGMA]
    key = ctr[0]
    first = ctr[1]
    mask = np.uint64(table.shape[0] - 1)
    cap = p[K.P_CAP]
    ts = p[K.P_TS]
    free_stroke_mode = p[K.P_MODE] > 0.5
    mb_dt = mb / dt
    inv_b = 1.0 / (mb_dt + ch)
    ms_dt = m_s / dt
    inv_dt = 1.0 / dt
    cap_per_ts = cap / ts
    n_creep = int(q[Q_CREEP_N])
    g_total = q[Q_CREEP_G]
    n_exp = q[Q_CONTACT_N]
    kc = q[Q_CONTACT_K]
    law = int(q[Q_FRICTION])
    f_c = q[Q_FC]
    f_s = q[Q_FS]
    v_str = q[Q_VS]
    sigma0 = q[Q_SIGMA0]
    res_on = q[Q_RES_ON] > 0.5
    m_r = q[Q_RES_M]
    k_r = q[Q_RES_K]
    c_r = q[Q_RES_C]
    mr_dt = m_r / dt if res_on else 1.0

    v_amp = s[K.S_VAMP]
    u_b = s[K.S_UB]
    v_b = s[K.S_VB]
    x0 = s[K.S_X0]
    u_s = s[K.S_US]
    v_s = s[K.S_VS]
    y_sens = s[K.S_YSENS]
    x_prev = s[K.S_XPREV]
    u_r = t[T_UR]
    v_r = t[T_VR]
    f_dahl = t[T_FDAHL]
    fc = 0.0
    for k in range(drive.shape[0]):
        v_start = v_amp
        target = 0.0
        x0_held = drive[k] * 1e-6
        if not free_stroke_mode:
            target = _amplifier_target(drive[k], gain, enabled, v_lo, v_hi)
        for _ in range(n_sub):
            x0_prev = x0
            if free_stroke_mode:
                x0 = x0_held
            else:
                v_amp = _amplifier_step(v_amp, target, a_bw, slew)
                x0 = d_eff * _pi_step(v_amp, z, r, w, lin, h_ref)
                if n_creep > 0:
                    # creep: each filter lags the rate-independent stroke by its own time constant
                    crept = (1.0 - g_total) * x0
                    for j in range(n_creep):
                        c_j = t[T_CREEP0 + j]
                        c_j += (x0 - c_j) * q[Q_CREEP_A0 + j]
                        t[T_CREEP0 + j] = c_j
                        crept += q[Q_CREEP_GAIN0 + j] * c_j
                    x0 = crept
            dx0 = (x0 - x0_prev) * inv_dt
            fc = _contact_force_n(u_b + x0 - u_s, v_b + dx0 - v_s, kc, n_exp, alpha)
            v_b = _viscous_velocity(v_b, kh * (base - u_b) - fc, mb_dt, inv_b)
            force = fc - _spring(u_s, k1, k2, ks)
            if res_on:
                f_r = k_r * (u_r - u_s) + c_r * (v_r - v_s)
                force += f_r
                v_r += -f_r / mr_dt
            if law == 0:
                v_new = _damped_velocity(v_s, force, ms_dt, cs, ff, vf)
            elif law == 1:
                ratio = v_s / v_str
                mag = f_c + (f_s - f_c) * math.exp(-ratio * ratio)
                v_new = _damped_velocity(v_s, force, ms_dt, cs, mag, vf)
            else:
                v_new = _damped_velocity(v_s, force - f_dahl, ms_dt, cs, 0.0, vf)
                sgn = 1.0 if v_new > 0.0 else (-1.0 if v_new < 0.0 else 0.0)
                f_dahl += sigma0 * v_new * (1.0 - f_dahl / f_c * sgn) * dt
                if f_dahl > f_c:
                    f_dahl = f_c
                elif f_dahl < -f_c:
                    f_dahl = -f_c
            v_s = v_new
            u_b += v_b * dt
            u_s += v_s * dt
            if res_on:
                u_r += v_r * dt
        seen = u_r if res_on else u_s
        x_out = lever * (seen - x_ref) * 1e6
        y_sens = _sensor_step(y_sens, x_prev, x_out, a_sens, b_sens)
        x_prev = x_out
        h = _mix_scalar((first + np.uint64(k)) ^ key)
        out[K.O_AMP, k] = v_amp
        out[K.O_PZT, k] = (u_b + x0 - up_ref) * 1e6
        out[K.O_DISP, k] = x_out
        out[K.O_SENS, k] = y_sens + sigma * table[h & mask]
        out[K.O_FORCE, k] = fc
        out[K.O_CURRENT, k] = cap_per_ts * (v_amp - v_start)
        contact[k] = fc > 0.0
    s[K.S_VAMP] = v_amp
    s[K.S_UB] = u_b
    s[K.S_VB] = v_b
    s[K.S_X0] = x0
    s[K.S_US] = u_s
    s[K.S_VS] = v_s
    s[K.S_YSENS] = y_sens
    s[K.S_XPREV] = x_prev
    t[T_UR] = u_r
    t[T_VR] = v_r
    t[T_FDAHL] = f_dahl


flush_stale_cache((variant_step_block, _contact_force_n, _spring, _damped_velocity,
                   _viscous_velocity, _pi_step),
                  (laws.__file__, _model_kernel.__file__, __file__.replace(".pyc", ".py")),
                  "variants.laws.sha256")


# ------------------------------------------------------------------------------------------------
# The plants
# ------------------------------------------------------------------------------------------------
class KernelVariant(TimeDomainModel):
    """The model's chain run by the variant kernel (q set by a subclass; all off = the model)."""

    variant = "none"

    def __init__(self, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0) -> None:
        if (stage.stage_stiction_n > 0.0 or stage.output_mode_mass_ratio > 0.0
                or stage.pzt_creep_fraction > 0.0):
            # the variant kernel's law 0 is the Coulomb one; its output mode and creep its own
            raise ValueError(f"stage_stiction_n {stage.stage_stiction_n:g} N, "
                             f"output_mode_mass_ratio {stage.output_mode_mass_ratio:g}, "
                             f"pzt_creep_fraction {stage.pzt_creep_fraction:g}: a variant "
                             "plant starts from a stage with the Coulomb friction law, no "
                             "output mode and no creep (allowed: 0, 0 and 0)")
        self._q = np.zeros(N_Q)
        self._t = np.zeros(N_T)
        self._q[Q_CONTACT_N] = 1.0
        self._base_shift_m = 0.0
        super().__init__(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)
        # the model's contact law (k_n = F_r^(1−n)·k_c^n: laws.contact_force_n) unless the variant's
        n_model = self._p[K.P_NC]
        self._q[Q_CONTACT_N] = n_model
        self._q[Q_CONTACT_K] = (K.CONTACT_REFERENCE_FORCE_N ** (1.0 - n_model)
                                * self._p[K.P_KC] ** n_model)
        self._configure()
        # the operating point again, now that the variant's contact law is known
        self._op = self._apply_operating_point()
        self._s[K.S_UB] = self._op.pzt_end_um * 1e-6 + self._base_shift_m
        self._t[T_UR] = self._s[K.S_US]

    def _configure(self) -> None:
        """Fill self._q for this variant (called once, after the model's parameters)."""

    def _contact_compression_m(self, force_n: float) -> float:
        """The contact spring's compression at a static force (the variant's law), m."""
        n, k = self._q[Q_CONTACT_N], self._q[Q_CONTACT_K]
        return (force_n / k) ** (1.0 / n) if force_n > 0.0 else 0.0

    def _apply_operating_point(self) -> OperatingPoint:
        op = super()._apply_operating_point()
        if getattr(self, "_q", None) is None or self._q[Q_CONTACT_K] == 0.0:
            return op
        # The screw sets the preload force: the contact compresses by the variant's law, so the
        # stack's end and the mount's rest sit that much further out than the model's.
        model_m = op.contact_compression_um * 1e-6  # the model's law's compression
        self._base_shift_m = self._contact_compression_m(op.preload_n) - model_m
        self._p[K.P_BASE] += self._base_shift_m
        self._p[K.P_UPREF] += self._base_shift_m
        return op

    @property
    def rest_contact_compression_um(self) -> float:
        """The contact's compression at the 0 V operating point by the variant's law, µm."""
        return self._op.pzt_end_um - self._op.stage_um + self._base_shift_m * 1e6

    def _step_block(self, drive: np.ndarray, ctr: np.ndarray, rows: np.ndarray,
                    contact: np.ndarray) -> None:
        variant_step_block(drive, self._p, self._s, self._z, self._r, self._w,
                           self._noise_table, ctr, rows, contact, self._q, self._t)

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d["variant"] = self.variant
        d["variant_state"] = self._t.tolist()
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        if d.get("variant") != self.variant:
            raise ValueError(f"snapshot of variant {d.get('variant')!r} is not {self.variant!r}")
        super().load_state_dict(d)
        self._t[:] = np.asarray(d["variant_state"], dtype=np.float64)


class SecondMode(KernelVariant):
    """An unmodelled second mode: a resonator on the output that the sensor sees."""

    variant = "second_mode"

    def __init__(self, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0,
                 params: SecondModeConfig | None = None) -> None:
        self.params = params or SecondModeConfig()
        super().__init__(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)

    def _configure(self) -> None:
        m_r = self.params.mass_ratio * self.stage.stage_mass_kg
        omega = 2.0 * math.pi * self.params.frequency_hz
        self._q[Q_RES_ON] = 1.0
        self._q[Q_RES_M] = m_r
        self._q[Q_RES_K] = m_r * omega * omega
        self._q[Q_RES_C] = 2.0 * self.params.damping_ratio * m_r * omega


class Creep(KernelVariant):
    """ln-type creep: one first-order filter per decade from tau_min_s, the crept stroke the model's."""

    variant = "creep"

    def __init__(self, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0,
                 params: CreepConfig | None = None) -> None:
        self.params = params or CreepConfig()
        super().__init__(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)

    @property
    def creep_taus_s(self) -> list[float]:
        return [self.params.tau_min_s * 10.0 ** j for j in range(self.params.decades)]

    def _configure(self) -> None:
        n = self.params.decades
        self._q[Q_CREEP_N] = n
        self._q[Q_CREEP_G] = self.params.gain_per_decade * n
        dt = self._p[K.P_DT]
        for j, tau in enumerate(self.creep_taus_s):
            self._q[Q_CREEP_GAIN0 + j] = self.params.gain_per_decade
            self._q[Q_CREEP_A0 + j] = 1.0 - math.exp(-dt / tau)


class ContactExponent(KernelVariant):
    """A Hertz-like contact F = k_n·δ^n, its tangent the model's k_c at reference_force_n."""

    variant = "contact_exponent"

    def __init__(self, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0,
                 params: ContactExponentConfig | None = None) -> None:
        self.params = params or ContactExponentConfig()
        super().__init__(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)

    def _configure(self) -> None:
        n = self.params.exponent
        kc = self._p[K.P_KC]  # N/m
        f_ref = self.params.reference_force_n
        # tangent n·k_n·δ^(n−1) = k_c and k_n·δ^n = F_ref at δ_ref = n·F_ref/k_c
        delta_ref = n * f_ref / kc
        self._q[Q_CONTACT_N] = n
        self._q[Q_CONTACT_K] = f_ref / delta_ref ** n

    def contact_tangent_n_per_um(self, force_n: float) -> float:
        """The variant's contact tangent at a static force, N/µm."""
        n, k = self._q[Q_CONTACT_N], self._q[Q_CONTACT_K]
        delta = self._contact_compression_m(force_n)
        return n * k * delta ** (n - 1.0) * 1e-6


class FrictionLaw(KernelVariant):
    """Stribeck (stiction) or Dahl (presliding) friction on the stage instead of the model's."""

    variant = "friction_law"

    def __init__(self, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0,
                 params: FrictionLawConfig | None = None) -> None:
        self.params = params or FrictionLawConfig()
        super().__init__(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)

    def _configure(self) -> None:
        pr = self.params
        self._q[Q_FRICTION] = 1.0 if pr.law == "stribeck" else 2.0
        self._q[Q_FC] = pr.coulomb_n
        self._q[Q_FS] = pr.static_n
        self._q[Q_VS] = pr.stribeck_um_per_s * 1e-6
        self._q[Q_SIGMA0] = pr.dahl_stiffness_n_per_um * 1e6  # FrictionLawConfig: F_C > 0 for Dahl


class SensorDriftHum(TimeDomainModel):
    """The model, its sensor's zero drifting (first-order) with mains hum added (µm at the output).

    sensor_um += D·(1 − e^(−t/τ)) + Σ_k A_k·sin(2π·k·f_mains·t + φ_k), t from the plant's first
    sample (power-on), φ_k = k·π/3; a function of the absolute sample index only (block-size
    invariant). The truth (displacement_um, contact) is the model's.
    """

    variant = "sensor_drift_hum"

    def __init__(self, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0,
                 params: SensorDriftHumConfig | None = None) -> None:
        self.params = params or SensorDriftHumConfig()
        super().__init__(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)

    def sensor_error_um(self, first_sample: int, n: int) -> np.ndarray:
        """What the drift and the hum add to samples first_sample … first_sample + n − 1, µm."""
        pr = self.params
        t = (first_sample + np.arange(n, dtype=np.float64)) / self.sample_rate_hz
        err = pr.drift_um * -np.expm1(-t / pr.drift_time_constant_s)
        for k, amp in enumerate(pr.hum_um, start=1):
            if amp:
                err += amp * np.sin(2.0 * np.pi * k * pr.mains_hz * t + k * np.pi / 3.0)
        return err

    def _run(self, drive: np.ndarray, mode: float) -> BlockOutput:
        first = self.samples_done
        out = super()._run(drive, mode)
        out.sensor_um = out.sensor_um + self.sensor_error_um(first, len(out))
        return out

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "variant": self.variant}


class AmplifierError(TimeDomainModel):
    """The model driven by an amplifier whose gain is (1 + ε)·g and whose output is offset.

    The amplifier's target becomes clamp((1 + ε)·g·v_in + V_off, V_lo, V_hi) (0 V when disabled):
    exactly the model's amplifier fed v_in·(1 + ε) + V_off/g. Its monitor reads the true output.
    """

    variant = "amplifier_error"

    def __init__(self, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0,
                 params: AmplifierErrorConfig | None = None) -> None:
        self.params = params or AmplifierErrorConfig()
        super().__init__(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)

    def advance(self, amp_input_v: np.ndarray) -> BlockOutput:
        v = self._as_drive(amp_input_v, "amp_input_v")
        pr = self.params
        return super().advance(v * (1.0 + pr.gain_error) + pr.offset_v / self.chain.gain_v_per_v)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "variant": self.variant}


VARIANT_CLASSES: dict[str, type[TimeDomainModel]] = {
    "second_mode": SecondMode, "creep": Creep, "contact_exponent": ContactExponent,
    "sensor_drift_hum": SensorDriftHum, "amplifier_error": AmplifierError,
    "friction_law": FrictionLaw,
}


def make_variant(name: str, stage: StageParams, chain: ChainParams, sample_rate_hz: float,
                 offset_mm: float, preload_n: float, seed: int = 0,
                 params: SimVariantsConfig | None = None) -> TimeDomainModel:
    """The plant `name` (one of SIM_VARIANTS; "none" is the model itself) with its parameters.

    params: the [sim.variants] tables (defaults when None). Raises ValueError naming the value
    and the names allowed.
    """
    if name not in SIM_VARIANTS:
        raise ValueError(f"variant: Value of {name!r} is not one of {', '.join(SIM_VARIANTS)}")
    if name == "none":
        return TimeDomainModel(stage, chain, sample_rate_hz, offset_mm, preload_n, seed)
    tables = params or SimVariantsConfig()
    cls: Any = VARIANT_CLASSES[name]
    return cls(stage, chain, sample_rate_hz, offset_mm, preload_n, seed,  # type: ignore[no-any-return]
               params=getattr(tables, name))


def variant_factory(name: str, stage: StageParams, chain: ChainParams,
                    params: SimVariantsConfig | None = None
                    ) -> Callable[[float, float, float, int], TimeDomainModel]:
    """(sample_rate_hz, offset_mm, preload_n, seed) -> the variant's plant (the rig's factory)."""
    make_variant(name, stage, chain, 100_000.0, 0.0, 0.0, 0, params)  # refuse bad input now

    def make(sample_rate_hz: float, offset_mm: float, preload_n: float, seed: int
             ) -> TimeDomainModel:
        return make_variant(name, stage, chain, sample_rate_hz, offset_mm, preload_n, seed, params)

    return make


# ------------------------------------------------------------------------------------------------
# What a variant does to the model's fit, measured in the time domain on any plant
# ------------------------------------------------------------------------------------------------
PlantMaker = Callable[[float, float, float, int], TimeDomainModel]


def static_output_um(make: PlantMaker, offset_mm: float, preload_n: float,
                     voltage_v: float = 100.0, sample_rate_hz: float = 50_000.0,
                     ramp_s: float = 0.05, hold_s: float = 5.0) -> float:
    """The settled output at voltage_v after a ramp from 0 V (the rising branch), µm.

    Time domain on the plant (the truth, displacement_um: no sensor noise or drift): the mean
    over the last 10 ms of hold_s (5 s: the slowest default creep filter, 1 s, settles).
    """
    plant = make(sample_rate_hz, offset_mm, preload_n, 0)
    gain = plant.chain.gain_v_per_v
    n_ramp = int(ramp_s * sample_rate_hz)
    n_hold = int(hold_s * sample_rate_hz)
    ramp = 0.5 * (1.0 - np.cos(np.pi * np.arange(1, n_ramp + 1) / n_ramp))
    drive = np.concatenate([ramp, np.ones(n_hold)]) * voltage_v / gain
    out = plant.advance(drive)
    return float(np.mean(out.displacement_um[-int(0.01 * sample_rate_hz):]))


def _lock_in(make: PlantMaker, offset_mm: float, preload_n: float, freq_hz: float,
             sample_rate_hz: float, bias_v: float, amplitude_v: float) -> complex:
    """Output over amplifier voltage (µm/V) at freq_hz: a small sine about bias_v, settled."""
    plant = make(sample_rate_hz, offset_mm, preload_n, 0)
    gain = plant.chain.gain_v_per_v
    n_bias = int(0.05 * sample_rate_hz)
    plant.advance(bias_v / gain * 0.5 * (1 - np.cos(np.pi * np.arange(1, n_bias + 1) / n_bias)))
    plant.advance(np.full(int(0.05 * sample_rate_hz), bias_v / gain))
    n_settle = int(math.ceil(0.15 * freq_hz)) / freq_hz
    n_meas = int(math.ceil(0.1 * freq_hz)) / freq_hz
    n = int(round((n_settle + n_meas) * sample_rate_hz))
    tt = np.arange(n) / sample_rate_hz
    out = plant.advance((bias_v + amplitude_v * np.sin(2 * np.pi * freq_hz * tt)) / gain)
    m = int(round(n_meas * sample_rate_hz))
    ph = np.exp(-2j * np.pi * freq_hz * tt[-m:])
    y = np.sum(out.displacement_um[-m:] * ph)
    v = np.sum(out.amplifier_v[-m:] * ph)
    return complex(y / v)


def first_resonance_hz(make: PlantMaker, offset_mm: float, preload_n: float,
                       f_lo_hz: float = 170.0, f_hi_hz: float = 300.0, step_hz: float = 5.0,
                       sample_rate_hz: float = 50_000.0, bias_v: float = 20.0,
                       amplitude_v: float = 10.0) -> float:
    """The first resonance of the voltage-to-output response (the paper's FNF), Hz.

    Stepped sine (lock-in on the truth) from f_lo_hz up; the first local maximum of |H| is refined
    by a second scan at step_hz/5 and a parabola through its three points in log |H|. The sine
    is 10 V about 20 V: at 1 V the model's smoothed friction (F_f/v_f at low speed) damps the
    peak away; on the model this gives 215.4 Hz at Δy = 0, 10 N against modal.frf_fnf_hz's 214.5
    Hz at 20 V (friction and the hardening spring's amplitude dependence).
    """
    def scan(freqs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mags = np.array([abs(_lock_in(make, offset_mm, preload_n, float(f), sample_rate_hz,
                                      bias_v, amplitude_v)) for f in freqs])
        return freqs, mags

    freqs, mags = scan(np.arange(f_lo_hz, f_hi_hz + 1e-9, step_hz))
    peaks = [i for i in range(1, len(mags) - 1) if mags[i] >= mags[i - 1] and mags[i] > mags[i + 1]]
    if not peaks:
        raise ValueError(f"no resonance between {f_lo_hz:g} and {f_hi_hz:g} Hz")
    i = peaks[0]
    fine_step = step_hz / 5.0
    freqs, mags = scan(np.arange(freqs[i] - step_hz, freqs[i] + step_hz + 1e-9, fine_step))
    j = int(np.argmax(mags))
    j = min(max(j, 1), len(mags) - 2)
    y0, y1, y2 = np.log(mags[j - 1:j + 2])
    den = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    return float(freqs[j] + shift * fine_step)


def output_difference_um_rms(make: PlantMaker, model: PlantMaker, offset_mm: float,
                             preload_n: float, sample_rate_hz: float = 100_000.0,
                             seconds: float = 0.2) -> float:
    """rms of (plant − model) sensor output for the same drive, µm: a 100 Hz square 10↔30 V
    after a raised-cosine lead-in (what a model-based detector must explain), noise-free."""
    n_lead = int(0.02 * sample_rate_hz)
    lead = 10.0 * 0.5 * (1 - np.cos(np.pi * np.minimum(1.0, np.arange(n_lead) / (n_lead // 2))))
    tt = np.arange(int(seconds * sample_rate_hz)) / sample_rate_hz
    sq = np.where((tt * 100.0) % 1.0 < 0.5, 30.0, 10.0)
    outs = []
    for mk in (make, model):
        plant = mk(sample_rate_hz, offset_mm, preload_n, 0)
        outs.append(plant.advance(np.concatenate([lead, sq]) / plant.chain.gain_v_per_v))
    diff = outs[0].sensor_um - outs[1].sensor_um
    return float(np.sqrt(np.mean(diff[n_lead:] ** 2)))


def fit_table(names: tuple[str, ...] = SIM_VARIANTS) -> dict[str, dict[str, float]]:
    """What each variant (default parameters) does to what the model was fitted to: static
    outputs at 100 V and the first resonance, measured the same way on the model and the plant,
    and the rms output difference on a 100 Hz square at 10 N. docs/plants.md prints it."""
    from sim_device.model.params import load_model_params

    stage, chain = load_model_params()

    def model(fs: float, off: float, pre: float, seed: int) -> TimeDomainModel:
        return TimeDomainModel(stage, chain, fs, off, pre, seed)

    rows: dict[str, dict[str, float]] = {}
    for name in names:
        make = model if name == "none" else variant_factory(name, stage, chain)
        row: dict[str, float] = {}
        for off, pre in ((0.0, 0.0), (0.0, 10.0), (7.0, 10.0)):
            row[f"static_um_dy{off:g}_{pre:g}n"] = round(static_output_um(make, off, pre), 2)
        for off, lo in ((0.0, 170.0), (7.0, 200.0)):
            row[f"fnf_hz_dy{off:g}_10n"] = round(first_resonance_hz(make, off, 10.0, f_lo_hz=lo), 2)
        row["square_100hz_diff_um_rms"] = round(output_difference_um_rms(make, model, 0.0, 10.0), 3)
        rows[name] = row
    return rows


if __name__ == "__main__":  # python -m sim_device.variants: the table of docs/plants.md
    import json

    print(json.dumps(fit_table(), indent=1))
