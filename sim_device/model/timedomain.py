"""Time-domain simulation of the rig's physical chain, advanced block by block at the DAQ rate.

amplifier input (DAQ AO, V) -> amplifier (gain, rails, bandwidth, slew I_max/C) -> PZT voltage
-> Prandtl–Ishlinskii hysteresis -> free stroke x0 of the stiff stack, imposed between the base
(m_b on its mount k_h) and the unilateral contact spring (k_c: stack, tip, lever input) -> stage
(hardening NSM + preload path, damping, friction) -> output ×lever -> sensor (bandwidth, noise).

The equations are in sim_device/model/kernel.py (numba). The state is carried exactly across
blocks and the sensor noise is a function of (seed, absolute sample index), so any split of the
same input into blocks gives bit-identical samples.

Coordinates: `displacement_um` is the true output at the sensor (×lever), measured from the 0 V
operating point of the current preload and offset (the sensor is zeroed after the operator sets
them); `pzt_um` is the stack's end (base + free stroke) in the interface coordinate measured from its
own 0 V operating position (at zero preload: its rest, a clearance short of the stage). In
contact pzt_um − displacement_um/lever = (F_c − F_p)/k_c, the change of the contact spring's
compression — not small: the lever's input compliance is about as soft as the stage, so the
stack's end moves (1 + K_t/k_c) times as far as the stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_device.model import layout as K
from sim_device.model import noise
from sim_device.model.mechanics import (
    build_hysteresis,
    contact_stiffness_n_per_um,
    mount_damping_n_s_per_m,
    stage_damping_n_s_per_m,
)
from sim_device.model.params import (
    OFFSET_MAX_MM,
    OFFSET_MIN_MM,
    ChainParams,
    StageParams,
    check_range,
)
from sim_device.model.statics import OperatingPoint, operating_point

#: Sample rates the model accepts (Hz): the myRIO's AO/AI rates are well inside.
MIN_SAMPLE_RATE_HZ = 1_000.0
MAX_SAMPLE_RATE_HZ = 2_000_000.0
STATE_VERSION = 2


@dataclass
class BlockOutput:
    """One value per sample for each quantity (arrays of length n)."""

    amplifier_v: np.ndarray  # amplifier output voltage on the PZT, V
    pzt_um: np.ndarray  # the stack's end (base + free stroke, interface coordinate), µm
    displacement_um: np.ndarray  # TRUE stage output displacement (at the sensor, ×lever), µm
    sensor_um: np.ndarray  # true output through the sensor's bandwidth, plus noise, µm
    contact: np.ndarray  # bool, ground truth: PZT and stage in contact
    contact_force_n: np.ndarray  # ground truth, N (>= 0)
    amplifier_current_a: np.ndarray  # C·dV/dt into the PZT, A

    def __len__(self) -> int:
        return int(self.displacement_um.shape[0])

    @staticmethod
    def concatenate(parts: list[BlockOutput]) -> BlockOutput:
        """Join consecutive blocks into one."""
        names = BlockOutput.__dataclass_fields__
        return BlockOutput(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})


def _substeps(sample_rate_hz: float, max_step_s: float) -> int:
    return max(1, math.ceil((1.0 / sample_rate_hz) / max_step_s - 1e-9))


class TimeDomainModel:
    """The lumped stage and its electrical chain, advanced sample by sample (numba kernel).

    Parameters: stage and chain parameters; sample_rate_hz (1 kHz–2 MHz); offset_mm Δy (0–7 mm);
    preload_n (0–max_preload_n); seed of the sensor noise. The model starts at rest at the 0 V
    operating point set by the preload. The JIT compiles on the first `advance` (cached on disk).
    """

    def __init__(
        self,
        stage: StageParams,
        chain: ChainParams,
        sample_rate_hz: float,
        offset_mm: float,
        preload_n: float,
        seed: int = 0,
    ) -> None:
        check_range("sample_rate_hz", sample_rate_hz, MIN_SAMPLE_RATE_HZ, MAX_SAMPLE_RATE_HZ, "Hz")
        check_range("offset_mm", offset_mm, OFFSET_MIN_MM, OFFSET_MAX_MM, "mm")
        check_range("preload_n", preload_n, 0.0, stage.max_preload_n, "N")
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: value of {seed!r} is not a non-negative integer")
        self.stage = stage
        self.chain = chain
        self.sample_rate_hz = float(sample_rate_hz)
        self.seed = int(seed)
        self.samples_done = 0
        self._offset_mm = float(offset_mm)
        self._preload_n = float(preload_n)
        self._amplifier_enabled = True
        hyst = build_hysteresis(chain)
        self._r = np.ascontiguousarray(hyst.thresholds_v, dtype=np.float64)
        self._w = np.ascontiguousarray(hyst.weights, dtype=np.float64)
        self._z = np.ascontiguousarray(hyst.initial_state(), dtype=np.float64)
        self._p = np.zeros(K.N_PARAMS)
        self._s = np.zeros(K.N_STATE)
        self._noise_table = noise.noise_table(self.seed)
        self._noise_key = noise.noise_key(self.seed)
        self._fill_constant_params()
        self._op = self._apply_operating_point()
        # Start at rest at the 0 V operating point.
        self._s[K.S_US] = self._op.stage_um * 1e-6
        self._s[K.S_UR] = self._s[K.S_US]  # the output mode at rest on the stage
        self._s[K.S_UB] = self._op.pzt_end_um * 1e-6  # the base; x0 = 0 at 0 V

    # ------------------------------------------------------------------------------------------
    def _fill_constant_params(self) -> None:
        st, ch, p = self.stage, self.chain, self._p
        ts = 1.0 / self.sample_rate_hz
        n_sub = _substeps(self.sample_rate_hz, ch.max_step_s)
        dt = ts / n_sub
        p[K.P_DT] = dt
        p[K.P_NSUB] = n_sub
        p[K.P_TS] = ts
        p[K.P_GAIN] = ch.gain_v_per_v
        p[K.P_VLO] = ch.output_low_v
        p[K.P_VHI] = ch.output_high_v
        p[K.P_ABW] = 1.0 - math.exp(-2.0 * math.pi * ch.bandwidth_hz * dt)
        p[K.P_SLEW] = ch.current_limit_a / ch.pzt_capacitance_f * dt
        p[K.P_ENABLED] = 1.0
        p[K.P_D] = st.pzt_free_stroke_um_per_v * 1e-6
        hyst = build_hysteresis(ch)
        p[K.P_LIN] = hyst.linear_weight
        p[K.P_HREF] = hyst.reference
        p[K.P_KH] = st.mount_stiffness_n_per_um * 1e6
        p[K.P_MB] = st.base_mass_kg
        p[K.P_CH] = mount_damping_n_s_per_m(st)
        p[K.P_ALPHA] = st.contact_damping_s_per_m
        p[K.P_M] = st.stage_mass_kg
        p[K.P_CS] = stage_damping_n_s_per_m(st)
        p[K.P_FF] = st.stage_friction_n
        p[K.P_VF] = st.friction_smoothing_um_per_s * 1e-6
        p[K.P_FST] = st.stage_stiction_n
        p[K.P_IVST] = 1.0 / (st.stribeck_velocity_um_per_s * 1e-6)
        p[K.P_SST] = st.stribeck_shape
        # the output mode: m_r = μ·M on k_r = m_r·ω_r² and c_r = 2ζ_r·m_r·ω_r (μ = 0: none)
        m_r = st.output_mode_mass_ratio * st.stage_mass_kg
        w_r = 2.0 * math.pi * st.output_mode_frequency_hz
        p[K.P_MR] = m_r
        p[K.P_KR] = m_r * w_r * w_r
        p[K.P_CR] = 2.0 * st.output_mode_damping_ratio * m_r * w_r
        # the stack's creep: G of the stroke through a lag of τ, a = 1 − e^(−dt/τ) per sub-step
        p[K.P_GCR] = st.pzt_creep_fraction
        p[K.P_ACR] = 1.0 - math.exp(-dt / st.pzt_creep_time_s)
        p[K.P_LEVER] = st.lever_ratio
        a_sens = 1.0 - math.exp(-2.0 * math.pi * ch.sensor_bandwidth_hz * ts)
        tau_sens = 1.0 / (2.0 * math.pi * ch.sensor_bandwidth_hz)
        p[K.P_ASENS] = a_sens
        p[K.P_BSENS] = 1.0 - a_sens * tau_sens / ts
        p[K.P_CAP] = ch.pzt_capacitance_f
        p[K.P_MODE] = K.MODE_VOLTAGE
        p[K.P_SIGMA] = ch.sensor_noise_um_rms

    def _apply_operating_point(self) -> OperatingPoint:
        op = operating_point(self.stage, self._offset_mm, self._preload_n)
        p = self._p
        p[K.P_K1] = op.coefficients.k1_n_per_um * 1e6  # N/µm -> N/m
        p[K.P_K2] = op.coefficients.k2_n_per_um2 * 1e12  # N/µm² -> N/m²
        # κ_s in N/µm^1.5 -> N/m^1.5: κ·(u_m·1e6)^1.5 = κ·1e9·u_m^1.5.
        p[K.P_KS] = op.coefficients.ks_n_per_um1p5 * 1e9
        p[K.P_KC] = contact_stiffness_n_per_um(self.stage) * 1e6
        p[K.P_NC] = self.stage.contact_exponent  # the contact law's exponent (1: linear)
        p[K.P_BASE] = op.base_um * 1e-6
        p[K.P_XREF] = op.stage_um * 1e-6
        p[K.P_UPREF] = op.pzt_end_um * 1e-6
        return op

    # ------------------------------------------------------------------------------------------
    @property
    def offset_mm(self) -> float:
        return self._offset_mm

    @property
    def preload_n(self) -> float:
        return self._preload_n

    @property
    def operating(self) -> OperatingPoint:
        """The 0 V operating point of the current offset and preload."""
        return self._op

    @property
    def amplifier_enabled(self) -> bool:
        return self._amplifier_enabled

    @amplifier_enabled.setter
    def amplifier_enabled(self, enabled: bool) -> None:
        self._amplifier_enabled = bool(enabled)
        self._p[K.P_ENABLED] = 1.0 if enabled else 0.0

    def set_offset_mm(self, offset_mm: float) -> None:
        """Turn the NSM bolt to Δy (0–7 mm, refused outside); effective from the next sample.

        The preload force is kept (the operator re-seats the screw at the same force), so the
        stage moves to its new operating point and the output reference moves with it.
        """
        check_range("offset_mm", offset_mm, OFFSET_MIN_MM, OFFSET_MAX_MM, "mm")
        self._offset_mm = float(offset_mm)
        self._op = self._apply_operating_point()

    def set_preload_n(self, preload_n: float) -> None:
        """Tighten/loosen the preload screw to F_p (0–max_preload_n N); from the next sample."""
        check_range("preload_n", preload_n, 0.0, self.stage.max_preload_n, "N")
        self._preload_n = float(preload_n)
        self._op = self._apply_operating_point()

    # ------------------------------------------------------------------------------------------
    def _step_block(self, drive: np.ndarray, ctr: np.ndarray, rows: np.ndarray,
                    contact: np.ndarray) -> None:
        """Advance the state over one block with the kernel (a plant of another physics, such
        as sim_device.variants, replaces this call and nothing else)."""
        # Imported here: numba loads (and the kernel compiles or loads from its cache) on the
        # first advance, not when the model is built.
        from sim_device.model import kernel

        kernel.step_block(drive, self._p, self._s, self._z, self._r, self._w,
                          self._noise_table, ctr, rows, contact)

    def _run(self, drive: np.ndarray, mode: float) -> BlockOutput:
        n = int(drive.shape[0])
        rows = np.empty((K.N_OUT, n))
        contact = np.empty(n, dtype=np.bool_)
        if n > 0:
            self._p[K.P_MODE] = mode
            ctr = np.array([self._noise_key, self.samples_done], dtype=np.uint64)
            try:
                self._step_block(drive, ctr, rows, contact)
            finally:
                self._p[K.P_MODE] = K.MODE_VOLTAGE
        self.samples_done += n
        return BlockOutput(
            amplifier_v=rows[K.O_AMP],
            pzt_um=rows[K.O_PZT],
            displacement_um=rows[K.O_DISP],
            sensor_um=rows[K.O_SENS],
            contact=contact,
            contact_force_n=rows[K.O_FORCE],
            amplifier_current_a=rows[K.O_CURRENT],
        )

    @staticmethod
    def _as_drive(values: np.ndarray, name: str) -> np.ndarray:
        arr = np.ascontiguousarray(values, dtype=np.float64)
        if arr.ndim != 1:
            raise ValueError(f"{name}: expected a 1-D array, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero(~np.isfinite(arr))[0])
            raise ValueError(f"{name}: value of {arr[bad]!r} at index {bad} is not finite")
        return arr

    def advance(self, amp_input_v: np.ndarray) -> BlockOutput:
        """Advance one block; amp_input_v is the amplifier's input (the DAQ AO voltage), V.

        The amplifier's own rails limit what reaches the PZT (a real amplifier saturates); the
        input itself must be finite.
        """
        return self._run(self._as_drive(amp_input_v, "amp_input_v"), K.MODE_VOLTAGE)

    def advance_free_stroke(self, free_stroke_um: np.ndarray) -> BlockOutput:
        """Advance with the PZT free stroke x0 (µm, interface) imposed directly (ideal drive).

        No amplifier and no hysteresis: for the separation threshold, where the drive needed at
        300–800 Hz exceeds what the rig's amplifier can deliver (docs/model.md).
        """
        return self._run(self._as_drive(free_stroke_um, "free_stroke_um"), K.MODE_FREE_STROKE)

    # ------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """An exact snapshot of the mutable state (restore with load_state_dict)."""
        return {
            "version": STATE_VERSION,
            "samples_done": self.samples_done,
            "offset_mm": self._offset_mm,
            "preload_n": self._preload_n,
            "amplifier_enabled": self._amplifier_enabled,
            "seed": self.seed,
            "sample_rate_hz": self.sample_rate_hz,
            "state": self._s.tolist(),
            "plays": self._z.tolist(),
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore a snapshot taken by state_dict (same parameters and sample rate)."""
        if d.get("version") != STATE_VERSION:
            raise ValueError(f"state version {d.get('version')!r} is not {STATE_VERSION}")
        if float(d["sample_rate_hz"]) != self.sample_rate_hz:
            raise ValueError(
                f"snapshot sample_rate_hz {d['sample_rate_hz']} differs from {self.sample_rate_hz}"
            )
        s = np.asarray(d["state"], dtype=np.float64)
        z = np.asarray(d["plays"], dtype=np.float64)
        if s.shape != self._s.shape or z.shape != self._z.shape:
            raise ValueError("snapshot does not match this model's state layout")
        if int(d["seed"]) != self.seed:
            self.seed = int(d["seed"])
            self._noise_table = noise.noise_table(self.seed)
            self._noise_key = noise.noise_key(self.seed)
        self._offset_mm = float(d["offset_mm"])
        self._preload_n = float(d["preload_n"])
        self._op = self._apply_operating_point()
        self.amplifier_enabled = bool(d["amplifier_enabled"])
        self._s[:] = s
        self._z[:] = z
        self.samples_done = int(d["samples_done"])
