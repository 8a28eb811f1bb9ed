"""Identification: fit the lumped model's parameters to this rig's own records.

Time-domain least squares on the recorded signals (docs/identification.md):
- each record's AO command (``command_v`` / the amplifier gain: the amplifier's input) drives
  sim_device.model.timedomain.TimeDomainModel, with the record's own amplifier and sensor (its
  rig config, through sim_device.rig.chain_from_config) and no sensor noise, at the record's
  offset; the command, not the recorded amplifier monitor, because the command is exact (the
  compiled waveform) while the monitor is the amplifier output divided by 30 and read by a 12-bit
  converter (36.6 mV at the PZT per count), and the model's own amplifier (gain, rails, slew,
  bandwidth) turns the command into the PZT voltage as the real one does;
- the model's ``sensor_um`` is compared with the recorded ``displacement_um``; the residual is
  divided by the record's noise floor (the rms of its rest segments about their means, not
  below the sensor converter's quantization q/sqrt(12)), less the sensor's nuisances (its
  zero, a linear drift and mains hum, projected out per record by linear least squares);
- optionally (band_hz, e.g. BAND_HZ = 1.2 kHz, above the model's modes and the chirps'; off
  by default: DEFAULT_BAND_HZ) the fit in a band: the residual is that of the measured and
  predicted displacement both low-passed by one zero-phase Butterworth, against each record's
  noise floor in that band (its quantization and sensor noise through the same filter on the
  record's own trajectory), so that dynamics above it are not fitted. The cross-validation
  stays in the whole band;
- the amplifier's settled gain and offset are read from its recorded monitor at the dwells and
  the drive corrected by them (the live detector is driven by the monitor);
- the stage mass, when fitted, has a prior (±10 %): the displacements fix only the ratios of
  the forces to it; the fixed choices' uncertainty (the stack's stiffness, the preload path's
  Hertz term) is propagated into the standard errors;
- the preload of each record is a nuisance parameter: an estimate 0.5 N off moves the output
  of a 100 V staircase by 0.4 µm rms, seven times the noise floor. The torque tool's estimates
  share one nut factor, so the prior is a common scale κ (log κ / u_rel joins the residuals,
  u_rel the estimates' stated relative uncertainty) and each record's preload scatters about
  κ·F_est only by its readings' own scatter (at least 1 % + 0.02 N);
- scipy.optimize.least_squares on log-parameters (the hysteresis fraction and the preloads
  linear, bounded), forward-difference Jacobian with fixed steps;
- standard errors from central secants of the residual at ±3 % (the residual is rough in the
  parameters at 0.1 % steps: friction creep in the dwells, contact switching), cov =
  s²·τ·(JᵀJ)⁻¹ (s² the reduced χ², τ the residual's integrated autocorrelation time by batch
  means: quantized dwells make neighbouring errors equal), or the cluster-robust sandwich over
  50 ms stretches where that is larger;
- records at several tested offsets (0, 3.5, 7 mm): k1 is one parameter per offset that has
  records, everything else shared; the other nodes follow from them (k1_table) and the
  hardening from its law k2 = γ·(k1(Δy) − k1(0))^n;
- cross-validation: each held-out record is predicted by the identified stage (its preload at
  the torque tool's estimate refined by the same prior-weighted fit of the preload alone, the
  model parameters frozen), or, without one, leave-one-record-out refits (capped);
- structure: when the default structure's reduced χ² is above STRUCTURE_CHI2, each of
  STRUCTURES (a power-law contact, friction by Coulomb or Stribeck, an output mode, creep:
  docs/model.md) is fitted in turn and the best kept if it halves the χ² (identify).

Only reads records (never writes them). Errors are IdentifyError with one line naming the file,
the value and what is allowed.
"""

from __future__ import annotations

import functools
import itertools
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim_device.model.calibration import toml_value

#: Protocol kinds a record may be of (the time-domain fit works for any drive).
KINDS = ("staircase", "sweep", "square", "triangle", "sine")
#: Parameters the records can determine (StageParams fields; `hysteresis_fraction` is the
#: chain's; `k1` is stage_linear_stiffness_n_per_um at each tested offset the records are at,
#: one parameter per offset: k1_node_name(i) when there are several).
FITTABLE = (
    "pzt_free_stroke_um_per_v",
    "mount_stiffness_n_per_um",
    "base_mass_kg",
    "lever_input_stiffness_n_per_um",
    "k1",
    "stage_damping_ratio",
    "mount_damping_ratio",
    "hysteresis_fraction",
    "contact_damping_s_per_m",
    "hardening_coefficient",
    "preload_path_hertz_n_per_um1p5",
    "stage_friction_n",
    "stage_mass_kg",
    "contact_exponent",
    "stage_stiction_n",
    "stribeck_velocity_um_per_s",
    "stribeck_shape",
    "output_mode_mass_ratio",
    "output_mode_frequency_hz",
    "output_mode_damping_ratio",
    "pzt_creep_fraction",
    "pzt_creep_time_s",
)
#: Fitted unless --params says otherwise: all of FITTABLE but these (the contact's damping, the
#: hardening and the preload path's Hertz term barely show at one offset; the friction, fitted
#: with the mass, leaves the force scale to the stack's stiffness alone: docs/identification.md).
NOT_FITTED_BY_DEFAULT = ("contact_damping_s_per_m", "hardening_coefficient",
                         "preload_path_hertz_n_per_um1p5", "stage_friction_n",
                         "contact_exponent", "stage_stiction_n", "stribeck_velocity_um_per_s",
                         "stribeck_shape",
                         "output_mode_mass_ratio", "output_mode_frequency_hz",
                         "output_mode_damping_ratio", "pzt_creep_fraction", "pzt_creep_time_s")
DEFAULT_PARAMS = tuple(p for p in FITTABLE if p not in NOT_FITTED_BY_DEFAULT)
UNITS = {
    "pzt_free_stroke_um_per_v": "um/V", "mount_stiffness_n_per_um": "N/um",
    "base_mass_kg": "kg", "lever_input_stiffness_n_per_um": "N/um", "k1": "N/um",
    "stage_damping_ratio": "1", "mount_damping_ratio": "1", "hysteresis_fraction": "1",
    "contact_damping_s_per_m": "s/m", "hardening_coefficient": "N/um^2 per (N/um)^n",
    "preload_path_hertz_n_per_um1p5": "N/um^1.5", "stage_friction_n": "N", "stage_mass_kg": "kg", "contact_exponent": "1",
    "stage_stiction_n": "N", "stribeck_velocity_um_per_s": "um/s", "stribeck_shape": "1",
    "output_mode_mass_ratio": "1", "output_mode_frequency_hz": "Hz",
    "output_mode_damping_ratio": "1", "pzt_creep_fraction": "1", "pzt_creep_time_s": "s",
}
#: Records longer than this are trimmed (s): a fit then takes seconds, not minutes.
DEFAULT_MAX_SECONDS = 5.0
#: At most this many residual samples per record (evenly strided; the model runs every sample).
DEFAULT_MAX_POINTS = 40_000
#: Shortest constant-command stretch that counts as rest, s (its second half is used).
REST_MIN_S = 0.02
#: Length of the contiguous clusters of the cluster-robust standard errors, s (a staircase's
#: dwell: its quantization error is one value over the whole of it).
CLUSTER_S = 0.05
#: A fit whose reduced χ² is above this gets a second start with fine steps (the lower kept).
SECOND_START_CHI2 = 2.0
#: The identified stage is reported worse than the starting one above this ratio of their
#: held-out residuals.
WORSE_FACTOR = 1.05
#: A stage the model's structure describes predicts a run it did not fit within this many times
#: the sensor's noise floor (docs/identification.md: 1.03–1.56× on the plants it describes,
#: 2.6–37× on those it does not); above it the identification says so.
ADEQUATE_RESIDUAL_OVER_NOISE = 2.0
#: The stage's moving mass is known from its drawings or a balance to this relative standard
#: uncertainty: the prior of a fitted stage_mass_kg about the starting stage file's value.
STAGE_MASS_REL_UNCERTAINTY = 0.1
#: Modelling choices the fit keeps fixed, with their relative standard uncertainty: not
#: measured values (docs/model.md), so what they leave uncertain in the fitted parameters is
#: part of the standard errors. With the stage mass fitted, the fixed forces (these, and the
#: friction unless it is fitted) are what pin the absolute force scale (the mass and every
#: stiffness together) besides the preload prior: taken as exact, they make the scale seem
#: known to a fraction of a per cent (a stack stiffness ±50 % leaves it ±7 %).
CHOICE_REL_UNCERTAINTY = {
    "stack_stiffness_n_per_um": 0.5,
    "preload_path_hertz_n_per_um1p5": 0.5,
}
#: Structure the model can be given when its default one does not describe the records: each
#: name, the parameters it adds to the fit and where each starts (None: the starting stage
#: file's value; docs/identification.md, "Structure", where the starts were measured). A
#: power-law contact starts at n = 2, above Hertz's 1.5: from the linear law's n = 1 (the
#: bound) the fit of a Hertz plant slides into a valley where the preloads absorb the law.
#: Friction: the Coulomb level alone, or with stiction fading above a Stribeck velocity.
#: An output mode: its frequency starts where the default fit's residual peaks above the
#: model's modes (NaN here: residual_peak_hz), its mass at a few per cent of the stage's.
#: The stack's creep: a few per cent of the stroke through a lag of 0.1 s (records last 1–5 s).
STRUCTURES: dict[str, dict[str, float | None]] = {
    "output_mode": {"output_mode_mass_ratio": 0.03, "output_mode_frequency_hz": math.nan,
                    "output_mode_damping_ratio": 0.05},
    "pzt_creep": {"pzt_creep_fraction": 0.03, "pzt_creep_time_s": 0.1},
    "contact_exponent": {"contact_exponent": 2.0},
    "coulomb_friction": {"stage_friction_n": None},
    "stribeck_friction": {"stage_friction_n": None, "stage_stiction_n": 0.1,
                          "stribeck_velocity_um_per_s": 100.0, "stribeck_shape": 1.0},
}
#: A fit whose reduced χ² is above this tries each structure in STRUCTURES (the records hold
#: more than the sensor's noise about the model: SECOND_START_CHI2's test).
STRUCTURE_CHI2 = 2.0
#: A structure is adopted when it brings the fitted records' reduced χ² to at most this
#: fraction of the default structure's (the fitted records decide; the held-out run stays the
#: check): a parameter the records need halves it at least, one they do not need moves it by
#: about its share of the degrees of freedom.
STRUCTURE_GAIN = 0.5

#: Leave-one-record-out refits: at most this many evaluations each (started at the full fit).
LOO_MAX_NFEV = 8
#: The fit's band, Hz: the least squares minimises the residual of the measured and the
#: predicted displacement both passed through one zero-phase low-pass at this corner
#: (docs/identification.md). The model's dynamics end at its second mode: the zero at 166 Hz,
#: the first mode at 214 Hz and the anti-phase second mode at 367 Hz at Δy = 0, 255 and 552 Hz
#: at 7 mm; the characterisation's chirps reach 1 kHz. Above that the records hold what the
#: model cannot have (a resonance of the output at 1.5 kHz on the `second_mode` plant, excited
#: by the squares' 0.2 ms edges), whose ring a whole-band fit would compensate. At 1.2 kHz
#: (BAND_ORDER 8, run forwards and backwards: |H|² of an 8th-order Butterworth) the chirp's top
#: keeps 0.95 of its amplitude, 552 Hz 1.000, 1.5 kHz 0.027.
BAND_HZ = 1200.0
#: The band `identify` fits in unless told (None: the whole band). Off: measured on the
#: simulated plants (docs/identification.md), the band at BAND_HZ did not free the `second_mode`
#: plant's parameters (the resonance pulls them through its in-band effect: the sensor looks at
#: the resonator, whose motion is the stage's times 1/(1 − (f/1.5 kHz)²), 1.8 at the chirp's
#: 1 kHz), it cost recall on `creep` and the mismatched plants (0.98 → 0.91, 0.97 → 0.86 at 5 %,
#: 0.995 → 0.77 at 10 %), and on the model itself its standard errors, half the whole band's,
#: no longer covered the force scale's deviation jointly (the test's χ² at 99 %: 21.8 > 21.7).
DEFAULT_BAND_HZ: float | None = None
#: Order of the band's Butterworth low-pass (second-order sections, applied by sosfiltfilt).
BAND_ORDER = 8
#: Corners allowed, Hz: above the model's highest mode (552 Hz at 7 mm), at most 0.4 of a
#: record's sample rate (the filter's design) and BAND_MAX_HZ.
BAND_MIN_HZ = 600.0
BAND_MAX_HZ = 20_000.0
#: Draws of the measurement's noise the in-band noise floor is averaged over (_band_noise_ratio).
BAND_NOISE_DRAWS = 8


def identification_table(stage_path: str | Path | None) -> dict[str, Any] | None:
    """The [identification] table of a stage file `identify` wrote; None for any other file
    (the shipped stage, calibrated to the paper's tables), a missing or unreadable one."""
    import tomllib

    if stage_path is None:
        return None
    try:
        data = tomllib.loads(Path(stage_path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    table = data.get("identification")
    return table if isinstance(table, dict) else None


def identified_preload_scale(stage_path: str | Path | None) -> float:
    """κ of an identified stage file ([identification] preload_scale), 1 for any other.

    The identification fits the torque tool's estimates as κ·F_est (one nut factor for all):
    in the identified model's own force units the preload is κ times the tool's estimate, so
    whoever hands that model a torque-tool estimate multiplies it by κ (the live detector does).
    """
    k = (identification_table(stage_path) or {}).get("preload_scale", 1.0)
    return float(k) if isinstance(k, (int, float)) and math.isfinite(k) and k > 0 else 1.0


class IdentifyError(ValueError):
    """Bad input to identification: one line naming the file or value and what is allowed."""


@dataclass
class IdRecord:
    """One record, as identification uses it."""

    path: Path
    kind: str
    sample_rate_hz: float
    offset_mm: float
    preload_estimate_n: float
    preload_uncertainty_n: float
    preload_scatter_n: float  # the torque readings' own scatter (standard error of their mean)
    amp_input_v: np.ndarray  # the amplifier's input (AO), V
    measured_um: np.ndarray  # recorded displacement, µm
    chain: Any  # ChainParams with the record's amplifier and sensor, no sensor noise
    rest_noise_um_rms: float  # rms of the rest segments about their means (NaN if none)
    quantization_um_rms: float  # q/sqrt(12) of the sensor's converter channel
    trimmed_s: float  # record length used, s
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    #: (amplifier input, recorded amplifier monitor at the PZT) means over the second half of
    #: each constant-command stretch ≥ REST_MIN_S, V; shape (k, 2), empty without a monitor
    dwell_levels_v: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    #: the sensor's nuisances at the fit points (_nuisance_basis), built on first use
    nuisance_basis: np.ndarray | None = None
    #: the sensor's own white noise, µm rms: the starting stage file's sensor_noise_um_rms
    #: (device data; the rest stretches measure it only where it is well above a count)
    sensor_noise_um_rms: float = 0.0
    #: the band its residual is taken in, Hz (None: the whole band); set by `identify` on the
    #: records it fits, never on the held-out ones (their prediction stays full-band)
    band_hz: float | None = None
    #: the noise floor in that band, µm rms (noise_um_rms times _band_noise_ratio)
    band_noise_um_rms: float = math.nan

    @property
    def noise_um_rms(self) -> float:
        """The record's noise floor: the rest segments' white noise, not below the quantization
    q/sqrt(12) (a constant input through a 12-bit converter with noise well under one count
    reads with less scatter than the quantization error a moving signal carries)."""
        rest = self.rest_noise_um_rms if math.isfinite(self.rest_noise_um_rms) else 0.0
        return float(max(rest, self.quantization_um_rms, 1e-6))


def _rest_noise_um(command_v: np.ndarray, y_um: np.ndarray, rate_hz: float) -> float:
    """The sensor's white noise in the constant-command stretches ≥ REST_MIN_S, µm rms.

    From second differences, rms(Δ²y)/sqrt(6): a decaying ring at a few hundred Hz (a square's
    ring-down fills its dwells) adds (ωT)² ≈ 1e-3 of its amplitude, white noise passes whole.
    """
    n_min = max(8, int(REST_MIN_S * rate_hz))
    change = np.flatnonzero(np.diff(command_v) != 0.0) + 1
    edges = np.concatenate([[0], change, [len(command_v)]])
    sq, count = 0.0, 0
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b - a >= n_min:
            d2 = np.diff(y_um[a:b], 2)
            sq += float(np.sum(d2 ** 2)) / 6.0
            count += len(d2)
    return math.sqrt(sq / count) if count else math.nan


def load_record(path: str | Path, stage_chain: Any, max_seconds: float = DEFAULT_MAX_SECONDS,
                max_points: int = DEFAULT_MAX_POINTS) -> IdRecord:
    """Read one run record for identification (read only); IdentifyError if it cannot serve.

    stage_chain: the ChainParams of the stage file the fit starts from (its hysteresis; the
    amplifier and sensor come from the record's own rig config).
    """
    from app.recorder import RecorderError, read_run
    from drivers.config import RigConfig
    from sim_device.rig import chain_from_config

    p = Path(path)
    if not p.is_file():
        raise IdentifyError(f"{p}: no such file (give run records, *.h5, made by `stagelab run`)")
    try:
        run = read_run(p)
    except (RecorderError, OSError) as exc:
        raise IdentifyError(f"{p}: not a readable run record: {str(exc).splitlines()[0]}") \
            from exc
    kind = run.protocol_kind
    if kind not in KINDS:
        raise IdentifyError(f"{p}: a record of kind {kind!r} cannot be identified from "
                            f"(allowed: {', '.join(KINDS)})")
    if run.status != "complete":
        raise IdentifyError(f"{p}: status {run.status!r}: only complete records are used")
    for ch in ("command_v", "displacement_um"):
        if ch not in run.data:
            raise IdentifyError(f"{p}: no channel {ch!r} (a run record has command_v and "
                                "displacement_um)")
    meta = run.metadata
    offset = meta.get("offset_mm")
    pre = meta.get("preload") if isinstance(meta.get("preload"), dict) else {}
    fp = pre.get("preload_n", meta.get("preload_n"))
    u_fp = pre.get("uncertainty_n", meta.get("preload_uncertainty_n"))
    if offset is None or not math.isfinite(float(offset)):
        raise IdentifyError(f"{p}: no offset_mm in the record (the bolt offset Δy, 0–7 mm, "
                            "must be known)")
    if fp is None or not math.isfinite(float(fp)):
        raise IdentifyError(f"{p}: no preload estimate in the record (read the torque tool "
                            "before the run)")
    try:
        rig = RigConfig.model_validate(meta.get("rig_config") or {})
    except ValueError as exc:
        raise IdentifyError(f"{p}: the record's rig config does not validate: "
                            f"{str(exc).splitlines()[0]}") from exc
    gain = float(meta.get("amplifier_gain_v_per_v") or rig.amplifier.gain_v_per_v)
    rate = run.sample_rate_hz
    idx = run.data.get("sample_index")
    if idx is not None and len(idx) > 1 and np.any(np.diff(idx) != 1):
        raise IdentifyError(f"{p}: the record has sample-index gaps (lost samples): the model "
                            "needs a continuous drive")
    n = min(len(run.data["command_v"]), int(round(max_seconds * rate)))
    if n < int(0.01 * rate):
        raise IdentifyError(f"{p}: {n} samples is too short (at least 10 ms of samples)")
    cmd = np.asarray(run.data["command_v"][:n], dtype=np.float64)
    y = np.asarray(run.data["displacement_um"][:n], dtype=np.float64)
    if not (np.all(np.isfinite(cmd)) and np.all(np.isfinite(y))):
        raise IdentifyError(f"{p}: non-finite samples in command_v or displacement_um")
    chain = chain_from_config(stage_chain, rig).model_copy(update={"sensor_noise_um_rms": 0.0})
    sens = rig.sensor
    readings = np.asarray(pre.get("readings_nm") or [], dtype=np.float64)
    rel = (float(np.std(readings, ddof=1) / abs(np.mean(readings)) / math.sqrt(len(readings)))
           if len(readings) > 1 and np.mean(readings) != 0 else 0.0)
    scatter_n = max(rel, 0.01) * abs(float(fp)) + 0.02
    lsb_um = rig.daq.ai_range(sens.ai_channel).lsb_v * float(sens.sensitivity_um_per_v)
    # the DAQ plays the command as its AO converter's codes (12 bit over 0–5 V: 24 mV at the
    # PZT per code): the model is driven with what was played, not with the ideal waveform
    ao = rig.daq.ao_range(rig.daq.amplifier_ao_channel)
    amp_in = ao.low_v + np.round((np.clip(cmd / gain, ao.low_v, ao.high_v) - ao.low_v)
                                 / ao.lsb_v) * ao.lsb_v
    stride = max(1, int(math.ceil(n / max_points)))
    dwell = np.zeros((0, 2))
    if "amplifier_v" in run.data:
        mon = np.asarray(run.data["amplifier_v"][:n], dtype=np.float64)
        if np.all(np.isfinite(mon)):
            dwell = _dwell_levels(amp_in, mon, rate)
    return IdRecord(
        path=p, kind=kind, sample_rate_hz=rate, offset_mm=float(offset),
        preload_estimate_n=float(fp),
        preload_uncertainty_n=float(u_fp) if u_fp is not None else math.nan,
        preload_scatter_n=scatter_n, amp_input_v=amp_in, measured_um=y, chain=chain,
        rest_noise_um_rms=_rest_noise_um(cmd, y, rate),
        quantization_um_rms=lsb_um / math.sqrt(12.0), trimmed_s=n / rate,
        index=np.arange(0, n, stride, dtype=np.int64), dwell_levels_v=dwell,
        sensor_noise_um_rms=float(getattr(stage_chain, "sensor_noise_um_rms", 0.0) or 0.0))


def _dwell_levels(amp_in_v: np.ndarray, monitor_v: np.ndarray, rate_hz: float) -> np.ndarray:
    """(input, monitor) means over the second half of each constant-input stretch ≥ REST_MIN_S."""
    n_min = max(8, int(REST_MIN_S * rate_hz))
    change = np.flatnonzero(np.diff(amp_in_v) != 0.0) + 1
    edges = np.concatenate([[0], change, [len(amp_in_v)]])
    rows = [(float(amp_in_v[a]), float(np.mean(monitor_v[(a + b) // 2:b])))
            for a, b in zip(edges[:-1], edges[1:], strict=True) if b - a >= n_min]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 2)


#: The amplifier's settled gain and offset are read from the monitor when the dwells span at
#: least this much at the PZT, V.
AMPLIFIER_SPAN_V = 10.0


def amplifier_correction(records: list[IdRecord]) -> tuple[float, float] | None:
    """The amplifier's own settled gain and offset, from the recorded monitor at the dwells.

    The fit is driven by the AO command (exact) through the model's amplifier (gain g); the
    live detector is driven by the monitor (what the amplifier really gives). An amplifier
    whose gain is (1 + ε)·g or whose output is offset would otherwise be fitted into the stroke
    per volt, and the detector, reading the true output, would then see a stroke too strong.
    Least squares over every record's dwells: V_mon = g·(a·u + b); returns (a, b) with b in
    input volts, or None when the dwells do not span AMPLIFIER_SPAN_V at the PZT.
    """
    rows = [r.dwell_levels_v for r in records if r.dwell_levels_v.size]
    if not rows:
        return None
    d = np.concatenate(rows)
    gains = {float(r.chain.gain_v_per_v) for r in records}
    if len(gains) != 1:
        return None
    g = gains.pop()
    if np.ptp(d[:, 0]) * g < AMPLIFIER_SPAN_V:
        return None
    A = np.column_stack([d[:, 0], np.ones(len(d))])
    (a, b), *_ = np.linalg.lstsq(A, d[:, 1] / g, rcond=None)
    return float(a), float(b)


# ----------------------------------------------------------------------------------------------
# The parameter vector
# ----------------------------------------------------------------------------------------------


@dataclass
class _Spec:
    name: str
    log: bool
    low: float
    high: float


def _k1_node(offset_mm: float) -> int | None:
    from sim_device.model.params import TESTED_OFFSETS_MM

    for i, o in enumerate(TESTED_OFFSETS_MM):
        if abs(offset_mm - o) < 1e-9:
            return i
    return None


#: The stage file's field that keeps k1 per tested offset (one node of it: ``K1_FIELD[i]``).
K1_FIELD = "stage_linear_stiffness_n_per_um"


def k1_node_name(node: int) -> str:
    """The name of k1 at tested offset `node` when records at several offsets fit it per node:
    the stage file's own list element (``stage_linear_stiffness_n_per_um[2]``: app.maps reads
    such names as one node of the list)."""
    return f"{K1_FIELD}[{node}]"


def _node_of(name: str) -> int | None:
    """The node of a per-node k1 name (k1_node_name), else None."""
    if name.startswith(K1_FIELD + "[") and name.endswith("]"):
        return int(name[len(K1_FIELD) + 1:-1])
    return None


def k1_table(stage: Any, fitted: dict[int, float]) -> list[float]:
    """k1 at every tested offset from its values at the fitted nodes: the stage file's table
    (``stage``'s) mapped through them, keeping the table's shape.

    A node between two fitted ones: the affine map of the table through them, k1 = k1_a +
    (k1_b − k1_a)·(t − t_a)/(t_b − t_a) (t the table's values): the stiffening with the offset
    keeps the table's shape (the quantity the hardening law k2 = γ·(k1 − k1(0))^n is written
    in), monotone between the fitted values. A node beyond the fitted ones (or every node, with
    one fitted): the table's value scaled by the nearest fitted node's ratio k1/t, the
    single-offset rule (a stage whose moving mass differs is identified with every stiffness
    scaled alike). Offsets between the nodes are then the model's own interpolation of the
    three (PCHIP, sim_device.model.mechanics.stage_coefficients).
    """
    t = [float(v) for v in stage.stage_linear_stiffness_n_per_um]
    nodes = sorted(fitted)
    out = []
    for i, ti in enumerate(t):
        if i in fitted:
            out.append(float(fitted[i]))
            continue
        lo = [n for n in nodes if n < i]
        hi = [n for n in nodes if n > i]
        if lo and hi and t[hi[0]] > t[lo[-1]]:
            a, b = lo[-1], hi[0]
            out.append(fitted[a] + (fitted[b] - fitted[a]) * (ti - t[a]) / (t[b] - t[a]))
        else:
            near = min(nodes, key=lambda n: (abs(n - i), n))
            out.append(ti * (fitted[near] / t[near]))
    return out


def _k1_bounds(stage: Any, node: int, fitted_nodes: tuple[int, ...]) -> tuple[float, float]:
    """Bounds of k1 at `node`: the table's neighbouring values (k1 rises with Δy), or, where
    the neighbour is fitted too, the geometric mean of the two table values (two fitted
    neighbours cannot cross)."""
    k1 = list(stage.stage_linear_stiffness_n_per_um)

    def edge(j: int) -> float:
        return math.sqrt(k1[j] * k1[node]) if j in fitted_nodes else k1[j]

    lo = edge(node - 1) if node > 0 else 1e-3
    hi = edge(node + 1) if node < len(k1) - 1 else 1e3
    return lo, hi


def _specs(names: tuple[str, ...], stage: Any, k1_node: int) -> list[_Spec]:
    out = []
    nodes = tuple(n for n in (_node_of(m) for m in names) if n is not None)
    for name in names:
        if name == "hysteresis_fraction":
            out.append(_Spec(name, False, 0.0, 0.3))
        elif name == "contact_exponent":
            out.append(_Spec(name, False, 1.0, 3.0))  # StageParams' range: linear to n = 3
        elif name in ("stage_friction_n", "stage_stiction_n"):
            out.append(_Spec(name, False, 0.0, 5.0))  # StageParams' range
        elif name == "stribeck_velocity_um_per_s":
            out.append(_Spec(name, True, math.log(1.0), math.log(1e5)))
        elif name == "stribeck_shape":
            out.append(_Spec(name, True, math.log(0.25), math.log(4.0)))
        elif name == "output_mode_mass_ratio":
            out.append(_Spec(name, True, math.log(1e-3), math.log(1.0)))
        elif name == "output_mode_frequency_hz":
            out.append(_Spec(name, True, math.log(50.0), math.log(20_000.0)))
        elif name == "output_mode_damping_ratio":
            out.append(_Spec(name, True, math.log(1e-3), math.log(0.5)))
        elif name == "pzt_creep_fraction":
            out.append(_Spec(name, True, math.log(1e-4), math.log(0.5)))
        elif name == "pzt_creep_time_s":
            out.append(_Spec(name, True, math.log(1e-3), math.log(10.0)))
        elif name == "k1" or _node_of(name) is not None:
            node = k1_node if name == "k1" else _node_of(name)
            assert node is not None
            lo, hi = _k1_bounds(stage, node, nodes)
            out.append(_Spec(name, True, math.log(lo), math.log(hi)))
        elif name in ("stage_damping_ratio", "mount_damping_ratio"):
            out.append(_Spec(name, True, math.log(1e-4), math.log(0.99)))
        else:
            out.append(_Spec(name, True, -np.inf, np.inf))
    return out


def _value(stage: Any, chain: Any, name: str, k1_node: int) -> float:
    if name == "hysteresis_fraction":
        return float(chain.hysteresis_fraction)
    if name == "k1":
        return float(stage.stage_linear_stiffness_n_per_um[k1_node])
    node = _node_of(name)
    if node is not None:
        return float(stage.stage_linear_stiffness_n_per_um[node])
    return float(getattr(stage, name))


def _apply(stage: Any, chain: Any, values: dict[str, float], k1_node: int) -> tuple[Any, Any]:
    st_up: dict[str, Any] = {}
    ch_up: dict[str, Any] = {}
    nodes: dict[int, float] = {}
    for name, v in values.items():
        if name == "hysteresis_fraction":
            ch_up[name] = float(v)
        elif name == "k1":
            k1 = list(stage.stage_linear_stiffness_n_per_um)
            k1[k1_node] = float(v)
            st_up["stage_linear_stiffness_n_per_um"] = k1
        elif _node_of(name) is not None:
            nodes[int(_node_of(name))] = float(v)  # type: ignore[arg-type]
        else:
            st_up[name] = float(v)
    if nodes:
        # k1 fitted at several offsets: the other nodes follow from them during the fit too
        # (the stage the fit evaluates is the one it reports)
        st_up[K1_FIELD] = k1_table(stage, nodes)
    st = type(stage).model_validate({**stage.model_dump(), **st_up})
    ch = type(chain).model_validate({**chain.model_dump(), **ch_up})
    return st, ch


def simulate_um(stage: Any, rec: IdRecord, preload_n: float, hysteresis_fraction: float
                ) -> np.ndarray:
    """The model's sensor output (µm, no noise) for the record's drive at this preload."""
    from sim_device.model.timedomain import TimeDomainModel

    chain = rec.chain.model_copy(update={"hysteresis_fraction": float(hysteresis_fraction)})
    m = TimeDomainModel(stage, chain, rec.sample_rate_hz, rec.offset_mm, float(preload_n))
    return np.asarray(m.advance(rec.amp_input_v).sensor_um)


def _record_residual(stage: Any, hyst: float, rec: IdRecord, preload_n: float,
                     full_band: bool = False) -> tuple[np.ndarray, float]:
    """(residual at the fit points, in units of the noise floor, less the sensor's nuisances;
    their mean, µm).

    The nuisances of a displacement sensor, projected out per record by linear least squares:
    its zero (the mean), a zero that drifts through the record (a linear trend) and mains hum
    (sine and cosine at MAINS_HZ). None of them is the stage's.

    A record with a band (``rec.band_hz``, the records `identify` fits) has the residual of its
    measured and predicted displacement both low-passed by band_sos (one linear filter: the
    filtered difference is the difference of the filtered), divided by its in-band noise floor
    ``rec.band_noise_um_rms``; full_band: the whole band against noise_um_rms regardless.
    """
    raw = simulate_um(stage, rec, preload_n, hyst) - rec.measured_um
    mean = float(raw[rec.index].mean())
    if rec.band_hz and not full_band:
        return _project(rec, _band_limit(raw, rec)) / rec.band_noise_um_rms, mean
    return _project(rec, raw[rec.index]) / rec.noise_um_rms, mean


def _project(rec: IdRecord, r: np.ndarray) -> np.ndarray:
    """r (at the record's fit points) less its least-squares fit by the sensor's nuisances."""
    basis = _nuisance_basis(rec)
    coef, *_ = np.linalg.lstsq(basis, r, rcond=None)
    return r - basis @ coef


def band_sos(sample_rate_hz: float, band_hz: float) -> np.ndarray:
    """The band's low-pass: Butterworth of BAND_ORDER at band_hz, second-order sections."""
    return _band_sos(float(sample_rate_hz), float(band_hz))


@functools.lru_cache(maxsize=16)
def _band_sos(sample_rate_hz: float, band_hz: float) -> np.ndarray:
    from scipy.signal import butter

    return np.asarray(butter(BAND_ORDER, band_hz, btype="low", fs=sample_rate_hz, output="sos"))


def _band_limit(x: np.ndarray, rec: IdRecord) -> np.ndarray:
    """x (every sample of the record) low-passed in the record's band, zero phase
    (sosfiltfilt: forwards and backwards, |H|²), at the fit points."""
    from scipy.signal import sosfiltfilt

    assert rec.band_hz
    return sosfiltfilt(band_sos(rec.sample_rate_hz, rec.band_hz), x)[rec.index]


def _band_noise_ratio(rec: IdRecord, clean_um: np.ndarray, band_hz: float) -> float:
    """The share of the record's noise floor left in the band (rms in band / rms full band).

    The floor is the converter's quantization (q/sqrt(12)) with the sensor's white noise under
    it, and how much of the quantization error a low-pass keeps depends on the drive: in a
    dwell it is one value for the whole dwell (all of it in band), on a moving signal it is
    white (cut by the low-pass like the sensor's noise). So it is measured on the record's own
    trajectory: clean_um (a noise-free prediction of the record, every sample) plus the sensor's
    white noise and a random offset against the codes, quantized with the record's step q, less
    clean_um; projected like the residual, full band and in band (the same filter), power
    averaged over BAND_NOISE_DRAWS draws (seeded: the fit is deterministic). The white noise is
    the record's sensor_noise_um_rms (the stage file's), or its rest stretches' where those are
    above twice the quantization's q/sqrt(12): below that the rest stretches' second
    differences measure the converter's flicker between two codes, not the sensor's noise (on
    the twin 0.035–0.06 µm against its 0.015 µm, which would put the in-band floor at half of
    what the model's own records show).
    """
    q = rec.quantization_um_rms * math.sqrt(12.0)
    rest = rec.rest_noise_um_rms if math.isfinite(rec.rest_noise_um_rms) else 0.0
    sigma = rest if rest > 2.0 * rec.quantization_um_rms else rec.sensor_noise_um_rms
    rng = np.random.default_rng(0)
    band_rec = replace(rec, band_hz=band_hz)
    p_full = p_band = 0.0
    for _ in range(BAND_NOISE_DRAWS):
        y = clean_um + rng.uniform(0.0, q) + rng.normal(0.0, sigma, len(clean_um))
        e = (q * np.round(y / q) if q > 0 else y) - clean_um
        p_full += float(np.mean(_project(rec, e[rec.index]) ** 2))
        p_band += float(np.mean(_project(rec, _band_limit(e, band_rec)) ** 2))
    return math.sqrt(p_band / p_full) if p_full > 0 else 1.0


def check_band_hz(band_hz: float | None, records: list[IdRecord] | None = None
                  ) -> float | None:
    """The fit's band corner, Hz, validated (None for the whole band: None or 0); IdentifyError
    in one line otherwise."""
    if band_hz is None or band_hz == 0:
        return None
    b = float(band_hz)
    if not (math.isfinite(b) and BAND_MIN_HZ <= b <= BAND_MAX_HZ):
        raise IdentifyError(
            f"--band-hz {band_hz:g}: Value of {band_hz:g} Hz is not in range "
            f"[{BAND_MIN_HZ:g}, {BAND_MAX_HZ:g}] Hz (0 = the whole band; the corner must be "
            "above the model's highest mode, 552 Hz)")
    for r in records or []:
        if b > 0.4 * r.sample_rate_hz:
            raise IdentifyError(
                f"{r.path}: --band-hz {b:g} is above 0.4 of the record's sample rate "
                f"({r.sample_rate_hz:g} Hz; allowed: up to {0.4 * r.sample_rate_hz:g} Hz, or 0)")
    return b


#: Mains frequencies whose hum a sensor may pick up (projected out of every record), Hz.
MAINS_HZ = (50.0, 60.0)


def _nuisance_basis(rec: IdRecord) -> np.ndarray:
    """[1, t, sin, cos at each of MAINS_HZ] at the record's fit points (t centred, s); built once
    per record (every residual evaluation of the fit uses it)."""
    if rec.nuisance_basis is not None and rec.nuisance_basis.shape[0] == rec.index.shape[0]:
        return rec.nuisance_basis
    t = rec.index / rec.sample_rate_hz
    t = t - t.mean()
    cols = [np.ones_like(t), t]
    for f in MAINS_HZ:
        cols += [np.sin(2.0 * np.pi * f * t), np.cos(2.0 * np.pi * f * t)]
    rec.nuisance_basis = np.column_stack(cols)
    return rec.nuisance_basis


def _autocorr_time(r: np.ndarray, batches: int = 20) -> float:
    """Integrated autocorrelation time of a residual, by batch means: τ = L·var(means)/var(r)
    for `batches` contiguous batches of L samples (not below 1). It sees the long correlations
    a sample-lag sum cut at the first small ρ misses: the quantization error of a staircase's
    dwell is one value for the whole dwell."""
    n = len(r)
    L = n // batches
    if L < 2:
        return 1.0
    x = r[: L * batches] - r[: L * batches].mean()
    var = float(np.mean(x ** 2))
    if var <= 0:
        return 1.0
    means = x.reshape(batches, L).mean(axis=1)
    return max(1.0, L * float(np.mean(means ** 2)) / var)


# ----------------------------------------------------------------------------------------------
# The fit
# ----------------------------------------------------------------------------------------------


@dataclass
class FittedValue:
    name: str
    value: float
    std_error: float  # total: the data's and the fixed choices' in quadrature
    start: float
    unit: str
    std_error_choices: float = 0.0  # the part from CHOICE_REL_UNCERTAINTY

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "value": self.value, "std_error": self.std_error,
                "std_error_choices": self.std_error_choices,
                "start": self.start, "unit": self.unit,
                "change_pct": 100.0 * (self.value - self.start) / self.start
                if self.start else None}


def adequacy_warning(cross_validation: list[RecordFit]) -> str | None:
    """A warning when a run the fit did not use is predicted above ADEQUATE_RESIDUAL_OVER_NOISE
    times the sensor's noise floor (None when every one is within it, or there is none).

    Identification fits the model's parameters, not its structure: a rig with physics the model
    lacks (an unmodelled mode, creep, another contact or friction law: docs/plants.md) is fitted
    into a compromise whose residual is not the sensor's noise, and the live detector keeping
    that stage raises false alarms or misses separations (docs/detection.md).
    """
    over = [r for r in cross_validation
            if r.noise_um_rms > 0.0
            and r.residual_um_rms > ADEQUATE_RESIDUAL_OVER_NOISE * r.noise_um_rms]
    if not over:
        return None
    return ("WARNING: the identified stage predicts " + ", ".join(
        f"{Path(r.path).name} at {r.residual_um_rms / r.noise_um_rms:.2f}x the sensor's noise"
        for r in over) + f" (a stage the model describes: within "
        f"{ADEQUATE_RESIDUAL_OVER_NOISE:g}x): this rig has something the model lacks; check "
        "the detector's events against the record (fit_rms_um) before trusting them")


@dataclass
class RecordFit:
    path: str
    kind: str
    offset_mm: float
    preload_estimate_n: float
    preload_fit_n: float
    preload_std_error_n: float
    sensor_offset_um: float
    residual_um_rms: float
    noise_um_rms: float
    rest_noise_um_rms: float
    quantization_um_rms: float
    seconds_used: float
    role: str  # "fitted" or "held out"
    #: held out: the prediction with no refit at all, the preload at κ·F_est (κ the fit's common
    #: scale of the torque tool's estimates), µm rms
    residual_at_estimate_um_rms: float = math.nan
    #: held out: the same prediction by the stage the fit started from, µm rms
    start_residual_um_rms: float = math.nan
    #: fitted in a band: the residual the fit minimised (in the band) and the noise floor in
    #: that band, µm rms (residual_um_rms and noise_um_rms are the whole band's, always)
    band_residual_um_rms: float = math.nan
    band_noise_um_rms: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["residual_over_noise"] = self.residual_um_rms / self.noise_um_rms
        for k in ("residual_at_estimate_um_rms", "start_residual_um_rms",
                  "band_residual_um_rms", "band_noise_um_rms"):
            if math.isnan(d[k]):
                del d[k]
        return d


@dataclass
class IdentificationResult:
    stage: Any  # the identified StageParams
    chain: Any  # the stage file's ChainParams with the identified hysteresis fraction
    fitted: list[FittedValue]
    records: list[RecordFit]
    cross_validation: list[RecordFit]
    cross_validation_method: str
    reduced_chi2: float
    autocorrelation_time: float
    nfev: int
    success: bool
    fit_s: float
    k1_offset_mm: float
    #: the tested offsets k1 was fitted at, one parameter each (empty when k1 is not fitted)
    k1_offsets_mm: list[float] = field(default_factory=list)
    preload_scale: float = 1.0  # κ: the fit's common scale of the torque tool's estimates
    #: covariance of the fitted parameters (the order of `fitted`, their units)
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    notes: list[str] = field(default_factory=list)
    #: the band the fit was in, Hz (None: the whole band); the cross-validation's is whole
    band_hz: float | None = None
    #: the structures (STRUCTURES) added to the model's default one ([]: none)
    structure: list[str] = field(default_factory=list)

    def mahalanobis2(self, truth: dict[str, float]) -> float:
        """(θ − θ_true)ᵀ·C⁻¹·(θ − θ_true) over the fitted parameters: χ² with len(fitted)
        degrees of freedom if the covariance is honest."""
        d = np.asarray([f.value - truth[f.name] for f in self.fitted])
        return float(d @ np.linalg.pinv(self.covariance) @ d)

    def as_dict(self) -> dict[str, Any]:
        cv = [r.as_dict() for r in self.cross_validation]
        return {
            "fitted": [f.as_dict() for f in self.fitted],
            "records": [r.as_dict() for r in self.records],
            "preload_scale": self.preload_scale,
            "cross_validation": {
                "method": self.cross_validation_method, "records": cv,
                "max_residual_over_noise": max((c["residual_over_noise"] for c in cv),
                                               default=None)},
            "reduced_chi2": self.reduced_chi2,
            "structure": list(self.structure),
            "band_hz": self.band_hz,
            "autocorrelation_time_samples": self.autocorrelation_time,
            "evaluations": self.nfev, "success": self.success, "fit_s": self.fit_s,
            "k1_offset_mm": self.k1_offset_mm, "k1_offsets_mm": self.k1_offsets_mm,
            "notes": self.notes,
            "correlation": (self.covariance / np.outer(
                np.sqrt(np.diag(self.covariance)), np.sqrt(np.diag(self.covariance)))).tolist()
            if self.covariance.size else [],
        }


#: The range of the common preload scale κ (the torque tool's estimates' nut factor), in the
#: fit and in a structure's search.
PRELOAD_SCALE_BOUNDS = (0.5, 2.0)
#: The bound of a record's own preload deviation e_j, in units of its readings' scatter.
PRELOAD_DEVIATION_MAX = 50.0


class _Problem:
    """Residuals and a block-aware forward-difference Jacobian over the records."""

    H_LOG = 1e-2  # relative step of the log-parameters (the fit's forward differences)
    H_LIN = 1e-3  # hysteresis fraction step
    H_PRE = 0.5  # step of a preload's own deviation e_j (in units of its readings' scatter)
    #: Relative step of the central secants the covariance is taken from: the residual is rough
    #: in the parameters at small scales (friction creep in the dwells, contact switching), so
    #: a 0.1 % derivative overstates the curvature the fit sees by 30–500x; ±3 % secants
    #: measure the valley itself (docs/identification.md).
    H_COV = 0.03

    def __init__(self, stage: Any, chain: Any, recs: list[IdRecord], names: tuple[str, ...],
                 k1_node: int, scale_start: float = 1.0,
                 preload_starts: tuple[float, ...] | None = None) -> None:
        self.stage, self.chain, self.recs, self.names, self.k1_node = (
            stage, chain, recs, names, k1_node)
        #: where the common preload scale κ and each record's preload start (a searched
        #: start's; else κ = 1 and every preload at its estimate)
        self.scale_start = float(scale_start)
        self.preload_starts = preload_starts
        self.specs = _specs(names, stage, k1_node)
        self.fit_pre = [math.isfinite(r.preload_uncertainty_n) and r.preload_uncertainty_n > 0
                        for r in recs]
        self.n_glob = len(names)
        fit_j = [j for j, f in enumerate(self.fit_pre) if f]
        # the torque tool's estimates share one nut factor: a common scale κ (log, prior
        # log κ / u_rel, u_rel the estimates' own relative uncertainty), each record's preload
        # then scatters about κ·F_est by the readings' scatter only
        self.scale_col = self.n_glob if fit_j else None
        self.pre_cols = {j: self.n_glob + 1 + k for k, j in enumerate(fit_j)}
        rels = [recs[j].preload_uncertainty_n / recs[j].preload_estimate_n for j in fit_j
                if recs[j].preload_estimate_n > 0.5]
        self.scale_u = float(np.median(rels)) if rels else 0.15
        self.mass_col = names.index("stage_mass_kg") if "stage_mass_kg" in names else None
        sizes = [len(r.index) for r in recs]
        self.offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.n_data = int(self.offs[-1])
        self.nfev = 0
        self._cache: tuple[bytes, list[np.ndarray]] | None = None

    def x0(self) -> np.ndarray:
        x = [math.log(v) if s.log else v for s, v in
             zip(self.specs, (_value(self.stage, self.chain, n, self.k1_node)
                              for n in self.names), strict=True)]
        if self.scale_col is not None:
            x.append(math.log(self.scale_start))
        for j in self.pre_cols:
            # e_j where κ·F_est + s_j·e_j is the record's preload start (within the bounds)
            rec = self.recs[j]
            e = (0.0 if self.preload_starts is None or rec.preload_scatter_n <= 0.0 else
                 (self.preload_starts[j] - self.scale_start * rec.preload_estimate_n)
                 / rec.preload_scatter_n)
            x.append(min(max(e, -PRELOAD_DEVIATION_MAX), PRELOAD_DEVIATION_MAX))
        return np.asarray(x, dtype=np.float64)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        sc = [] if self.scale_col is None else [math.log(PRELOAD_SCALE_BOUNDS[0])]
        sh = [] if self.scale_col is None else [math.log(PRELOAD_SCALE_BOUNDS[1])]
        lo = [s.low for s in self.specs] + sc + [-PRELOAD_DEVIATION_MAX for _ in self.pre_cols]
        hi = [s.high for s in self.specs] + sh + [PRELOAD_DEVIATION_MAX for _ in self.pre_cols]
        return np.asarray(lo), np.asarray(hi)

    def values(self, x: np.ndarray) -> dict[str, float]:
        return {s.name: (math.exp(v) if s.log else float(v))
                for s, v in zip(self.specs, x[: self.n_glob], strict=True)}

    def params(self, x: np.ndarray) -> tuple[Any, Any]:
        return _apply(self.stage, self.chain, self.values(x), self.k1_node)

    def preload(self, x: np.ndarray, j: int) -> float:
        """Record j's preload, N: κ·F_est + s_j·e_j (the common scale, its own scatter)."""
        rec = self.recs[j]
        if j not in self.pre_cols or self.scale_col is None:
            return rec.preload_estimate_n
        f = (math.exp(float(x[self.scale_col])) * rec.preload_estimate_n
             + rec.preload_scatter_n * float(x[self.pre_cols[j]]))
        return min(max(f, 0.0), float(self.stage.max_preload_n))

    def preload_gradient(self, x: np.ndarray, j: int) -> np.ndarray:
        """∂F_j/∂x (for the preload's standard error by the delta method)."""
        g = np.zeros(len(x))
        if j in self.pre_cols and self.scale_col is not None:
            g[self.scale_col] = math.exp(float(x[self.scale_col])) * self.recs[j].preload_estimate_n
            g[self.pre_cols[j]] = self.recs[j].preload_scatter_n
        return g

    def _blocks(self, x: np.ndarray, only: int | None = None, base: list[np.ndarray] | None = None
                ) -> list[np.ndarray]:
        stage, chain = self.params(x)
        self.nfev += 1
        out = list(base) if base is not None else [np.zeros(0)] * len(self.recs)
        for j, rec in enumerate(self.recs):
            if only is None or j == only:
                out[j] = _record_residual(stage, chain.hysteresis_fraction, rec,
                                          self.preload(x, j))[0]
        return out

    def _prior(self, x: np.ndarray) -> np.ndarray:
        rows = []
        if self.mass_col is not None:
            # the moving mass is known (drawings, a balance) to STAGE_MASS_REL_UNCERTAINTY
            rows.append((float(x[self.mass_col]) - math.log(float(self.stage.stage_mass_kg)))
                        / STAGE_MASS_REL_UNCERTAINTY)
        if self.scale_col is None:
            return np.asarray(rows)
        return np.asarray(rows + [float(x[self.scale_col]) / self.scale_u]
                          + [float(x[c]) for c in self.pre_cols.values()])

    def fun(self, x: np.ndarray) -> np.ndarray:
        blocks = self._blocks(x)
        self._cache = (x.tobytes(), blocks)
        return np.concatenate([*blocks, self._prior(x)])

    def jac(self, x: np.ndarray) -> np.ndarray:
        if self._cache is not None and self._cache[0] == x.tobytes():
            base = self._cache[1]
        else:
            base = self._blocks(x)
        r0 = np.concatenate([*base, self._prior(x)])
        n = len(x)
        lo, hi = self.bounds()
        J = np.zeros((len(r0), n))
        rec_of = {c: j for j, c in self.pre_cols.items()}
        for i in range(n):
            if i < self.n_glob:
                h = self.H_LOG if self.specs[i].log else self.H_LIN
            elif i == self.scale_col:
                h = self.H_LOG
            else:
                h = self.H_PRE
            if x[i] + h > hi[i]:
                h = -h
            xp = x.copy()
            xp[i] += h
            blocks = self._blocks(xp, only=rec_of.get(i), base=base)
            rp = np.concatenate([*blocks, self._prior(xp)])
            J[:, i] = (rp - r0) / h
        return J


def _choice_shifts(prob: _Problem, x: np.ndarray, J: np.ndarray, stage: Any, chain: Any,
                   records: list[IdRecord], params: tuple[str, ...], node: int) -> np.ndarray:
    """How far the fit would move if each fixed choice were off by its stated uncertainty.

    Linear response of the least-squares solution: δx = −(JᵀJ)⁻¹·Jᵀ·∂r/∂ln c · u_c, with
    ∂r/∂ln c by a secant at ±10 % of the choice c (CHOICE_REL_UNCERTAINTY). One row per choice,
    in the fit's own coordinates (log for log-parameters).
    """
    rows = []
    pinv = np.linalg.pinv(J)
    for name, u in CHOICE_REL_UNCERTAINTY.items():
        if name in params:
            continue
        v = float(getattr(stage, name))
        if v == 0.0:
            continue
        r = []
        for f in (0.9, 1.1):
            st_c = type(stage).model_validate({**stage.model_dump(), name: v * f})
            r.append(_Problem(st_c, chain, records, params, node).fun(x))
        dr = (r[1] - r[0]) / math.log(1.1 / 0.9)
        rows.append(-(pinv @ dr) * u)
    return np.asarray(rows).reshape(-1, len(x))


def _covariance_jac(prob: _Problem, x: np.ndarray) -> np.ndarray:
    """Central secants of the residual at ±H_COV (log-parameters; ±10·H_COV N for preloads)."""
    lo, hi = prob.bounds()
    cols = []
    for i in range(len(x)):
        h = prob.H_COV if (i < prob.n_glob or i == prob.scale_col) else 1.0
        if i < prob.n_glob and not prob.specs[i].log:
            h = prob.H_COV * max(abs(float(x[i])), 0.01)
        xp, xm = x.copy(), x.copy()
        xp[i] = min(x[i] + h, hi[i])
        xm[i] = max(x[i] - h, lo[i])
        cols.append((prob.fun(xp) - prob.fun(xm)) / (xp[i] - xm[i]))
    return np.asarray(cols).T


def _records_fit(prob: _Problem, x: np.ndarray, se_pre: dict[int, float], role: str
                 ) -> list[RecordFit]:
    stage, chain = prob.params(x)
    out = []
    for j, rec in enumerate(prob.recs):
        # the whole band's residual against the whole band's noise floor, whatever the band
        # the fit was in (the rows of fitted and held-out records mean the same)
        r, mean = _record_residual(stage, chain.hysteresis_fraction, rec, prob.preload(x, j),
                                   full_band=True)
        band_r = band_n = math.nan
        if rec.band_hz:
            rb, _ = _record_residual(stage, chain.hysteresis_fraction, rec, prob.preload(x, j))
            band_n = rec.band_noise_um_rms
            band_r = float(np.sqrt(np.mean(rb ** 2))) * band_n
        out.append(RecordFit(
            path=str(rec.path), kind=rec.kind, offset_mm=rec.offset_mm,
            preload_estimate_n=rec.preload_estimate_n, preload_fit_n=prob.preload(x, j),
            preload_std_error_n=se_pre.get(j, math.nan), sensor_offset_um=mean,
            residual_um_rms=float(np.sqrt(np.mean(r ** 2))) * rec.noise_um_rms,
            noise_um_rms=rec.noise_um_rms, rest_noise_um_rms=rec.rest_noise_um_rms,
            quantization_um_rms=rec.quantization_um_rms, seconds_used=rec.trimmed_s,
            role=role, band_residual_um_rms=band_r, band_noise_um_rms=band_n))
    return out


def _solve(prob: _Problem, x0: np.ndarray, max_nfev: int | None) -> Any:
    from scipy.optimize import least_squares

    lo, hi = prob.bounds()
    return least_squares(prob.fun, np.clip(x0, lo, hi), jac=prob.jac, bounds=(lo, hi),
                         method="trf", x_scale="jac", max_nfev=max_nfev, xtol=1e-8,
                         ftol=1e-8, gtol=1e-8)


def predict_records(stage: Any, chain: Any, recs: list[IdRecord], role: str = "held out",
                    k1_node: int = 0, preload_scale: float = 1.0) -> list[RecordFit]:
    """Predict records with the parameters frozen; only each record's preload is refined from
    the torque tool's estimate (prior-weighted, as in the fit). Each row also carries the
    prediction without any refit, at preload_scale·F_est (residual_at_estimate_um_rms).

    Always in the whole band (a record's band, if it has one, is dropped): the prediction of a
    run the fit did not use is judged against the sensor's whole noise floor."""
    out = []
    for rec in (replace(r, band_hz=None) if r.band_hz else r for r in recs):
        r_est, _ = _record_residual(stage, chain.hysteresis_fraction, rec,
                                    min(preload_scale * rec.preload_estimate_n,
                                        float(stage.max_preload_n)))
        at_est = float(np.sqrt(np.mean(r_est ** 2))) * rec.noise_um_rms
        prob = _Problem(stage, chain, [rec], (), k1_node)
        if prob.pre_cols:
            sol = _solve(prob, prob.x0(), 20)
            x = sol.x
            se = _std_errors(sol.jac, sol.fun, len(x), 1.0)
            cov = np.linalg.pinv(sol.jac.T @ sol.jac)
            dn = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
            corr: np.ndarray | None = cov / np.outer(dn, dn)
        else:
            x, se, corr = prob.x0(), np.zeros(0), None
        row = _records_fit(prob, x, _preload_se(prob, x, se, corr), role)
        row[0].residual_at_estimate_um_rms = at_est
        out += row
    return out


def _preload_se(prob: _Problem, x: np.ndarray, se: np.ndarray,
                corr: np.ndarray | None = None) -> dict[int, float]:
    """Each fitted preload's standard error, N: the delta method through κ and e_j."""
    c = (np.eye(len(x)) if corr is None else corr) * np.outer(se, se)
    out = {}
    for j in prob.pre_cols:
        g = prob.preload_gradient(x, j)
        out[j] = float(math.sqrt(max(0.0, float(g @ c @ g))))
    return out


def _cluster_ids(prob: _Problem, n_rows: int, cluster_s: float) -> np.ndarray:
    """A cluster number per residual row: contiguous stretches of cluster_s per record, each
    prior row its own."""
    ids = np.empty(n_rows, dtype=np.int64)
    nxt = 0
    for j, rec in enumerate(prob.recs):
        t = rec.index / rec.sample_rate_hz
        c = np.floor(t / cluster_s).astype(np.int64)
        ids[prob.offs[j]:prob.offs[j + 1]] = nxt + c
        nxt += int(c.max()) + 1 if len(c) else 0
    ids[prob.n_data:] = nxt + np.arange(n_rows - prob.n_data)
    return ids


def _sandwich_se(J: np.ndarray, r: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Cluster-robust standard errors, cov = (JᵀJ)⁻¹·(Σ_c g_c·g_cᵀ)·(JᵀJ)⁻¹ with g_c = J_cᵀ·r_c
    over contiguous clusters: honest where neighbouring samples share their error (a dwell's
    quantization error is one value), with no model of that correlation."""
    n = J.shape[1]
    bread = np.linalg.pinv(J.T @ J)
    G = np.zeros((int(ids.max()) + 1, n))
    np.add.at(G, ids, J * r[:, None])
    n_c = len(np.unique(ids))
    corr = n_c / max(1, n_c - n)  # small-sample correction (as CR1)
    cov = bread @ (G.T @ G) @ bread * corr
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))


def _std_errors(J: np.ndarray, r: np.ndarray, n: int, inflate: float) -> np.ndarray:
    m = len(r)
    s2 = max(1.0, float(np.dot(r, r)) / max(1, m - n))
    try:
        cov = np.linalg.pinv(J.T @ J) * s2 * inflate
    except np.linalg.LinAlgError:
        return np.full(n, math.nan)
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))


#: Where an output mode's starting frequency is looked for in the default fit's residual, Hz:
#: above the model's own modes (up to 552 Hz) and below the sensor's band.
MODE_SEARCH_MIN_HZ = 600.0
MODE_SEARCH_MAX_HZ = 10_000.0


def residual_peak_hz(result: IdentificationResult, records: list[IdRecord]) -> float | None:
    """The frequency at which the fitted stage's residual on the records peaks above
    MODE_SEARCH_MIN_HZ (Welch periodogram of measured − predicted per record; the record whose
    peak stands highest above its median decides), Hz; None when no record has the band."""
    from scipy.signal import welch

    best, best_ratio = None, 0.0
    by_path = {str(r.path): r for r in result.records}
    for rec in records:
        row = by_path.get(str(rec.path))
        pre = row.preload_fit_n if row is not None else rec.preload_estimate_n
        raw = simulate_um(result.stage, rec, min(pre, float(result.stage.max_preload_n)),
                          result.chain.hysteresis_fraction) - rec.measured_um
        f, pxx = welch(raw - raw.mean(), fs=rec.sample_rate_hz,
                       nperseg=min(4096, raw.shape[0]))
        band = (f >= MODE_SEARCH_MIN_HZ) & (f <= min(MODE_SEARCH_MAX_HZ, 0.4 * rec.sample_rate_hz))
        if band.sum() < 4:
            continue
        i = int(np.argmax(pxx[band]))
        ratio = float(pxx[band][i] / max(np.median(pxx[band]), 1e-300))
        if ratio > best_ratio:
            best, best_ratio = float(f[band][i]), ratio
    return best


#: Structures whose start is searched rather than set: a point of this grid (each axis
#: geometric), then a grid of half the spacing about the best point, then Nelder–Mead in the
#: logarithms (at most SEARCH_MAX_NFEV evaluations), all on the fitted records' reduced χ² at
#: the starting stage file's other values and the torque tool's preload estimates times a
#: common scale κ, itself searched (no fit: one simulation of the records per point, about
#: 0.1 s). A Stribeck curve has no start that serves every rig: on the `friction_law` plant the
#: fit from the table's one start (the file's F_f, 0.1 N, 100 µm/s, shape 1) stopped at reduced
#: χ² 18 and from a shape of 2 at 190, in valleys where the stage's other parameters absorb the
#: friction (docs/identification.md, "Structure"). κ is searched with the friction: that
#: plant's torque tool reads 7 % high, and at its estimates (κ = 1) the preloads' error
#: dominates the records' χ² (30.3 at the plant's own friction, 30.5 at the start then found);
#: at κ = 0.935 the plant's friction gives 2.51 and that start 4.47. The grid spans the stage's
#: plausible friction: 10 mN to 0.3 N sliding, the breakaway as much again, Stribeck velocities
#: 10 µm/s to 1 mm/s (its slowest ramps to its ring).
STRUCTURE_SEARCH: dict[str, dict[str, tuple[float, ...]]] = {
    "stribeck_friction": {
        "stage_friction_n": (0.01, 0.03, 0.1, 0.3),
        "stage_stiction_n": (0.01, 0.03, 0.1, 0.3),
        "stribeck_velocity_um_per_s": (10.0, 30.0, 100.0, 300.0, 1000.0),
        "stribeck_shape": (1.0, 2.0),
    },
}
#: The search's Nelder–Mead: at most this many evaluations.
SEARCH_MAX_NFEV = 150
#: Each of the search's two profiles of κ: at most this many evaluations.
SEARCH_PROFILE_MAX_NFEV = 30
#: At the searched point each record's own preload is profiled: a grid of this many points
#: over κ·F_est·(1 ± SEARCH_PRELOAD_SPAN), then Brent's method within a step of its best. One
#: κ does not fit every record: the torque tool's readings scatter about it (on the
#: friction_law plant the κ searched with the friction was 0.961 and the fit from there ended
#: with every 10 N preload 1–2 % high and the held-out run at 2.4× the noise; from the plant's
#: own friction and κ 0.935, at 1.7×).
SEARCH_PRELOAD_POINTS = 41
SEARCH_PRELOAD_SPAN = 0.1
#: The search's polish: this many rounds of each record's preload profiled, then Nelder–Mead in
#: the axes at those preloads (at most SEARCH_POLISH_NFEV evaluations each). On the
#: friction_law plant the common-κ search stopped at a Stribeck velocity 2 % off the plant's
#: (χ² 1.53 at the profiled preloads); two rounds reached 0.5 % (χ² 1.17; the plant's own
#: friction at its own preloads: 1.15).
SEARCH_POLISH_ROUNDS = 2
SEARCH_POLISH_NFEV = 80
#: An axis of STRUCTURE_SEARCH whose every value is a start of its own: the other axes are
#: searched with it held there, and each start is fitted (the lower reduced χ² kept). The
#: Stribeck curve's shape: at the stage file's other values a shape of about 1.4 describes the
#: friction_law plant's records best (reduced χ² 27.9 at the torque tool's preloads; the
#: plant's own shape, 2, gives 30.3), and the one fit from there stayed in that valley (χ² 2.05,
#: shape 1.46, the held-out run at 4.5× the noise); the start searched at shape 2 is fitted to
#: χ² 1.19 and the plant's values within 0.5 %, the one at shape 1 to 2.89
#: (docs/identification.md).
SEARCH_BRANCH: dict[str, str] = {"stribeck_friction": "stribeck_shape"}


@dataclass(frozen=True)
class SearchedStart:
    values: dict[str, float]  # where the structure's fit starts
    reduced_chi2: float  # the fitted records' at that point and preloads_n
    evaluations: int
    preload_scale: float = 1.0  # κ at that point: where the fit's common preload scale starts
    #: each record's preload of least χ² at that point, N (where the fit's preloads start)
    preloads_n: tuple[float, ...] | None = None


def _drive_corrected(recs: list[IdRecord], corr: tuple[float, float] | None
                     ) -> list[IdRecord]:
    """Copies of recs with the drive corrected by amplifier_correction's (gain, offset)."""
    if corr is None:
        return recs
    a, b = corr
    return [replace(r, amp_input_v=a * r.amp_input_v + b) for r in recs]


def _chi2_at_preloads(stage: Any, chain: Any, recs: list[IdRecord],
                      preloads: tuple[float, ...], k1_node: int) -> float:
    """Reduced χ² of the records simulated by `stage`, each at its given preload (clamped to
    [0, max_preload_n]; nothing fitted); +inf for a stage the simulation refuses."""
    max_pre = float(stage.max_preload_n)
    fixed = [replace(r, preload_uncertainty_n=math.nan,
                     preload_estimate_n=min(max(p, 0.0), max_pre))
             for r, p in zip(recs, preloads, strict=True)]
    try:
        prob = _Problem(stage, chain, fixed, (), k1_node)
        r = prob.fun(prob.x0())
    except (ValueError, ArithmeticError):
        return math.inf
    c = float(r @ r) / max(1, len(r))
    return c if math.isfinite(c) else math.inf


def search_start(records: list[IdRecord], stage: Any, chain: Any,
                 axes: dict[str, tuple[float, ...]], k1_node: int = 0,
                 max_nfev: int = SEARCH_MAX_NFEV,
                 monitors: list[IdRecord] | None = None) -> SearchedStart:
    """Where a structure's fit starts: the lowest reduced χ² of the records over `axes` and
    their preloads.

    Each point: the records simulated by `stage` with the axes' parameters at the point, each
    at a preload (nothing else is fitted: the search chooses where the least squares start, it
    does not replace them), the drive corrected by the amplifier's settled gain and offset read
    from the monitors of these records and of `monitors` (the held-out ones: as the fit reads
    it). A point StageParams refuses, or whose simulation fails, counts as +inf.

    First at the torque tool's estimates times a common scale κ: κ profiled (Brent's method in
    log κ over PRELOAD_SCALE_BOUNDS) at the stage file's values; the coarse grid (every
    combination of the axes' values) at that κ, κ profiled again at its best point; a grid of
    half the spacing about it (each axis' value times r^(−1/2), 1, r^(1/2), r its spacing);
    Nelder–Mead in the logarithms of the axes and κ together (at most max_nfev evaluations).
    Then SEARCH_POLISH_ROUNDS times: each record's own preload profiled (_profile_preload) and
    Nelder–Mead in the axes at those preloads (at most SEARCH_POLISH_NFEV evaluations).
    """
    from scipy.optimize import minimize, minimize_scalar

    if not axes or any(len(v) < 2 or min(v) <= 0.0 for v in axes.values()):
        raise IdentifyError(f"a structure's search needs two or more positive values per axis "
                            f"(got {axes})")
    corr = amplifier_correction([*records, *(monitors or [])])
    records = _drive_corrected(records, corr)
    names = tuple(axes)
    seen: dict[tuple[float, ...], float] = {}

    def at(values: tuple[float, ...]) -> Any:
        return type(stage).model_validate({**stage.model_dump(),
                                           **dict(zip(names, values, strict=True))})

    def chi2(values: tuple[float, ...], preloads: tuple[float, ...]) -> float:
        key = (*(float(v) for v in values), *preloads)
        if key not in seen:
            try:
                st = at(key[:len(names)])
            except ValueError:  # a point StageParams refuses
                seen[key] = math.inf
            else:
                seen[key] = _chi2_at_preloads(st, chain, records, preloads, k1_node)
        return seen[key]

    def scaled(kappa: float) -> tuple[float, ...]:
        return tuple(float(kappa * r.preload_estimate_n) for r in records)

    lo, hi = (math.log(b) for b in PRELOAD_SCALE_BOUNDS)

    def profile(values: tuple[float, ...]) -> float:
        """The κ of least χ² at these values."""
        res = minimize_scalar(lambda z: chi2(values, scaled(math.exp(z))), bounds=(lo, hi),
                              method="bounded",
                              options={"xatol": 2e-3, "maxiter": SEARCH_PROFILE_MAX_NFEV})
        return float(math.exp(res.x))

    kappa = profile(tuple(float(getattr(stage, n)) for n in names))
    best = min(itertools.product(*axes.values()), key=lambda v: chi2(v, scaled(kappa)))
    kappa = profile(best)
    fine = [(v / math.sqrt(ax[1] / ax[0]), v, v * math.sqrt(ax[1] / ax[0]))
            for v, ax in zip(best, axes.values(), strict=True)]
    best = min(itertools.product(*fine), key=lambda v: chi2(v, scaled(kappa)))

    def with_kappa(z: np.ndarray) -> float:
        return chi2(tuple(np.exp(z[:-1])), scaled(float(np.exp(np.clip(z[-1], lo, hi)))))

    res = minimize(with_kappa, np.log([*best, kappa]), method="Nelder-Mead",
                   options={"maxfev": max_nfev, "xatol": 1e-3, "fatol": 1e-3})
    if res.fun <= chi2(best, scaled(kappa)):
        best, kappa = tuple(np.exp(res.x[:-1])), float(np.exp(np.clip(res.x[-1], lo, hi)))
    preloads = scaled(kappa)
    for _ in range(SEARCH_POLISH_ROUNDS):
        st_best = at(best)
        preloads = tuple(_profile_preload(st_best, chain, r, p, k1_node)
                         for r, p in zip(records, preloads, strict=True))
        res = minimize(lambda z, pre=preloads: chi2(tuple(np.exp(z)), pre), np.log(best),
                       method="Nelder-Mead",
                       options={"maxfev": SEARCH_POLISH_NFEV, "xatol": 1e-3, "fatol": 1e-3})
        if res.fun <= chi2(best, preloads):
            best = tuple(np.exp(res.x))
    return SearchedStart({n: float(v) for n, v in zip(names, best, strict=True)},
                         chi2(best, preloads), len(seen), kappa, preloads)


def _profile_preload(stage: Any, chain: Any, rec: IdRecord, centre_n: float,
                     k1_node: int) -> float:
    """The preload of least χ² for one record at this stage, N: a grid of
    SEARCH_PRELOAD_POINTS over centre·(1 ± SEARCH_PRELOAD_SPAN) (the residual is rough in the
    preload: friction's dead band), then Brent's method within a step of the grid's best."""
    from scipy.optimize import minimize_scalar

    max_pre = float(stage.max_preload_n)

    def chi2(pre: float) -> float:
        return _chi2_at_preloads(stage, chain, [rec], (pre,), k1_node)

    grid = centre_n * (1.0 + SEARCH_PRELOAD_SPAN * np.linspace(-1.0, 1.0, SEARCH_PRELOAD_POINTS))
    costs = [chi2(float(p)) for p in grid]
    i = int(np.argmin(costs))
    step = float(grid[1] - grid[0])
    res = minimize_scalar(chi2, bounds=(float(grid[i]) - step, float(grid[i]) + step),
                          method="bounded", options={"xatol": 1e-3 * step, "maxiter": 12})
    best = float(res.x) if res.fun < costs[i] else float(grid[i])
    return min(max(best, 0.0), max_pre)


def check_structures(names: tuple[str, ...] | None) -> tuple[str, ...]:
    """The structures identification may try (None: all of STRUCTURES); unknown names refused."""
    if names is None:
        return tuple(STRUCTURES)
    bad = [n for n in names if n not in STRUCTURES]
    if bad:
        raise IdentifyError(f"--structure {bad[0]!r} is not a structure identification knows "
                            f"(allowed: {', '.join(STRUCTURES)}, all, none)")
    return tuple(names)


def identify(records: list[IdRecord], stage: Any, chain: Any,
             params: tuple[str, ...] = DEFAULT_PARAMS, holdout: list[IdRecord] | None = None,
             max_nfev: int | None = 30, loo: bool = True,
             band_hz: float | None = DEFAULT_BAND_HZ,
             structures: tuple[str, ...] | None = None) -> IdentificationResult:
    """Fit `params` to the records; standard errors; cross-validation (holdout, else LOO).

    structures: what the model may be given beyond `params` when they do not describe the
    records (names from STRUCTURES; None: all, (): none). When the fit's reduced χ² is above
    STRUCTURE_CHI2 each is fitted in turn (its parameters added, from its start: the table's,
    or for those in STRUCTURE_SEARCH one searched start per value of its SEARCH_BRANCH axis,
    search_start) and the one with the lowest reduced χ² is kept if that is at most
    STRUCTURE_GAIN of the default's;
    the result's notes say what was tried and what was kept. Everything else as _identify_one.
    """
    names = check_structures(structures)
    base = _identify_one(records, stage, chain, params, holdout, max_nfev, loo, band_hz)
    if base.reduced_chi2 <= STRUCTURE_CHI2 or not names:
        return base
    best, best_name, tried = base, "", []
    searched: list[str] = []
    for name in names:
        extra = {p: (getattr(stage, p) if v is None else v)
                 for p, v in STRUCTURES[name].items() if p not in params}
        if not extra:
            continue
        if "output_mode_frequency_hz" in extra and math.isnan(extra["output_mode_frequency_hz"]):
            peak = residual_peak_hz(base, records)
            if peak is None:
                tried.append(f"{name} (no residual peak above {MODE_SEARCH_MIN_HZ:g} Hz)")
                continue
            extra["output_mode_frequency_hz"] = peak
        starts: list[tuple[str, dict[str, float], float, tuple[float, ...] | None]] = [
            (name, extra, 1.0, None)]
        if name in STRUCTURE_SEARCH:
            starts = []
            axes = dict(STRUCTURE_SEARCH[name])
            branch = SEARCH_BRANCH.get(name)
            for b in (axes.pop(branch) if branch else (None,)):
                fixed = {} if b is None else {branch: float(b)}
                found = search_start(records, stage.model_copy(update=fixed), chain, axes,
                                     monitors=holdout)
                values = {**fixed, **found.values}
                label = name if b is None else f"{name} ({branch} {b:g})"
                starts.append((label, {**extra, **{p: v for p, v in values.items()
                                                   if p in extra}}, found.preload_scale,
                               found.preloads_n))
                searched.append(f"{label} started at " + ", ".join(
                    f"{p} {v:.4g}" for p, v in values.items())
                    + f", preload scale {found.preload_scale:.4g} (searched: "
                    f"{found.evaluations} points, reduced chi2 {found.reduced_chi2:.3g} at each "
                    "record's profiled preload)")
        for label, values, kappa, preloads in starts:
            start = type(stage).model_validate({**stage.model_dump(), **values})
            try:
                res = _identify_one(records, start, chain, (*params, *values), holdout,
                                    max_nfev, loo, band_hz, origin=stage, start_residuals=[
                                        r.start_residual_um_rms for r in base.cross_validation],
                                    preload_scale_start=kappa, preload_starts=preloads)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                # a structure that cannot be fitted is not kept; the default fit stands
                tried.append(f"{label} (not fitted: {str(exc).splitlines()[0]})")
                continue
            tried.append(f"{label} {res.reduced_chi2:.3g}")
            if res.reduced_chi2 < best.reduced_chi2:
                best, best_name = res, name
    summary = (f"reduced chi2 {base.reduced_chi2:.3g} with the default structure; tried "
               + ", ".join(tried) + "".join(f"; {t}" for t in searched))
    if best is base or best.reduced_chi2 > STRUCTURE_GAIN * base.reduced_chi2:
        base.notes.append(f"structure: default kept ({summary}; a structure is kept at "
                          f"<= {STRUCTURE_GAIN:g} of the default's)")
        return base
    best.notes.insert(1, f"structure: {best_name} added ({summary})")
    best.structure = [best_name]
    return best


def _identify_one(records: list[IdRecord], stage: Any, chain: Any, params: tuple[str, ...],
                  holdout: list[IdRecord] | None, max_nfev: int | None, loo: bool,
                  band_hz: float | None, origin: Any = None,
                  start_residuals: list[float] | None = None,
                  preload_scale_start: float = 1.0,
                  preload_starts: tuple[float, ...] | None = None) -> IdentificationResult:
    """One fit of `params` to the records; standard errors; cross-validation (holdout, else LOO).

    origin: the stage file the identification started from when `stage` is it with a
    structure's start values (its values are the fitted ones' `start` and its held-out
    prediction the one the identified stage must beat); None: `stage` itself.
    start_residuals: that held-out prediction when already made (the default structure's fit
    made it: the same records, the same starting stage), one per held-out record.
    preload_scale_start, preload_starts: where the common preload scale κ and each record's
    preload start, N (a structure's searched start's; 1 and None: the torque tool's estimates
    as they are).

    band_hz: the fit's band corner, Hz (DEFAULT_BAND_HZ: None, the whole band; BAND_HZ the
    one the method is designed at; None or 0: the whole band): the fitted residual
    is that of the measured and predicted displacement low-passed at this corner, against the
    noise floor in that band; the cross-validation is always in the whole band.

    stage, chain: where the fit starts (the stage file's StageParams and ChainParams). params:
    names from FITTABLE. With `k1` fitted, every record must be at a tested offset (0, 3.5 or
    7 mm, sim_device.model.params.TESTED_OFFSETS_MM): k1 is then fitted at each offset that has
    records, as one parameter per node (named ``k1`` when the records are at one offset, else
    k1_node_name(i), the stage file's list element), everything else shared; the nodes no
    record is at follow from the fitted ones (k1_table). A held-out record must be at an offset
    a fitted record is at.
    """
    if not records:
        raise IdentifyError("no records to fit (give at least one run record)")
    bad = [p for p in params if p not in FITTABLE]
    if bad:
        raise IdentifyError(f"--params {bad[0]!r} is not a parameter identification fits "
                            f"(allowed: {', '.join(FITTABLE)})")
    holdout = list(holdout or [])
    from sim_device.model.params import OFFSET_MAX_MM, OFFSET_MIN_MM, TESTED_OFFSETS_MM

    tested = ", ".join(f"{o:g}" for o in TESTED_OFFSETS_MM)
    for r in (*records, *holdout):
        if not (OFFSET_MIN_MM <= r.offset_mm <= OFFSET_MAX_MM):
            raise IdentifyError(f"{r.path}: offset {r.offset_mm:g} mm is outside the bolt's "
                                f"range (allowed: {OFFSET_MIN_MM:g}–{OFFSET_MAX_MM:g} mm)")
    offsets = sorted({r.offset_mm for r in records})
    k1_nodes: tuple[int, ...] = ()
    if "k1" in params:
        for r in records:
            if _k1_node(r.offset_mm) is None:
                raise IdentifyError(
                    f"{r.path}: offset {r.offset_mm:g} mm is not a tested offset where k1 is "
                    f"a parameter (allowed with k1 fitted: {tested} mm; or leave k1 out of "
                    "--params)")
        k1_nodes = tuple(sorted({int(_k1_node(o)) for o in offsets}))  # type: ignore[arg-type]
    for h in holdout:
        if h.offset_mm not in offsets:
            raise IdentifyError(f"{h.path}: held out at offset {h.offset_mm:g} mm, but no "
                                f"fitted record is (fitted at {offsets} mm): no overlap to "
                                "predict it from")
    k1_node = k1_nodes[0] if len(k1_nodes) == 1 else None
    node = k1_node if k1_node is not None else 0
    if len(k1_nodes) > 1:
        # one k1 per node that has records, in the place of `k1` (everything else shared)
        i = params.index("k1")
        params = (*params[:i], *(k1_node_name(n) for n in k1_nodes), *params[i + 1:])
    amp_notes: list[str] = []
    corr = amplifier_correction([*records, *holdout])
    if corr is not None:
        a, b = corr
        # copies: the caller's records are left as they were read
        records, holdout = _drive_corrected(records, corr), _drive_corrected(holdout, corr)
        g = float(records[0].chain.gain_v_per_v)
        amp_notes.append(f"the amplifier's settled gain read from its monitor: {a:.4f} x "
                         f"nominal, offset {b * g:+.3f} V at the PZT (the drive corrected)")
    band = check_band_hz(band_hz, records)
    if band is not None:
        # the fitted records' residual in the band, against their noise floor in it (measured
        # on each record's trajectory as the stage the fit starts from predicts it)
        banded = []
        for r in records:
            clean = simulate_um(stage, r, min(r.preload_estimate_n, float(stage.max_preload_n)),
                                chain.hysteresis_fraction)
            ratio = _band_noise_ratio(r, clean, band)
            banded.append(replace(r, band_hz=band, band_noise_um_rms=r.noise_um_rms * ratio))
        records = banded
        amp_notes.append(
            f"fitted in the band below {band:g} Hz (Butterworth order {BAND_ORDER}, zero phase, "
            "on the measured and predicted displacement); the noise floor in it "
            + ", ".join(f"{r.band_noise_um_rms / r.noise_um_rms:.2f}" for r in records)
            + " of each record's whole-band floor; the cross-validation in the whole band")
    t0 = time.monotonic()
    prob = _Problem(stage, chain, records, tuple(params), node, preload_scale_start,
                    preload_starts)
    sol = _solve(prob, prob.x0(), max_nfev)
    starts = 1
    if 2.0 * sol.cost / max(1, len(sol.fun) - len(sol.x)) > SECOND_START_CHI2:
        # not at the noise floor: a rig the model does not describe well has more than one
        # valley; a second start with fine steps, and the lower cost is kept
        fine = _Problem(stage, chain, records, tuple(params), node, preload_scale_start,
                        preload_starts)
        fine.H_LOG, fine.H_LIN, fine.H_PRE = 1e-3, 1e-4, 0.05
        sol2 = _solve(fine, fine.x0(), max_nfev)
        prob.nfev += fine.nfev
        starts = 2
        if sol2.cost < sol.cost:
            sol = sol2
    x = sol.x
    n_data = prob.n_data
    tau = float(np.average([_autocorr_time(sol.fun[prob.offs[j]:prob.offs[j + 1]])
                            for j in range(len(records))],
                           weights=[len(r.index) for r in records]))
    J_cov = _covariance_jac(prob, x)
    se_naive = _std_errors(J_cov, sol.fun, len(x), tau)
    se = _sandwich_se(J_cov, sol.fun, _cluster_ids(prob, len(sol.fun), CLUSTER_S))
    se = np.maximum(se, se_naive)
    # the correlation of the estimates (from the τ-inflated Gauss–Newton covariance), scaled to
    # the standard errors above, in the parameters' own units
    cov_n = np.linalg.pinv(J_cov.T @ J_cov)
    dn = np.sqrt(np.clip(np.diag(cov_n), 1e-300, None))
    corr = cov_n / np.outer(dn, dn)
    chi2 = float(np.dot(sol.fun, sol.fun)) / max(1, len(sol.fun) - len(x))
    fit_s = time.monotonic() - t0
    st, ch = prob.params(x)
    notes_k1: list[str] = []
    if "k1" in params and k1_node is not None:
        # The records are at one offset: k1 elsewhere keeps the shape of the stage file's
        # table (the paper's FNF table) scaled by what this rig showed at its offset. A stage
        # whose moving mass is not the criterion's M is identified with every stiffness scaled
        # by M/M_rig (docs/identification.md): leaving the other offsets unscaled would make
        # the stage inconsistent between offsets.
        ratio = st.stage_linear_stiffness_n_per_um[node] / stage.stage_linear_stiffness_n_per_um[node]
        k1_all = k1_table(stage, {node: st.stage_linear_stiffness_n_per_um[node]})
        # k2(Δy) = γ·(k1(Δy) − k1(0))^n (StageParams.hardening_coefficient): scaling every k1
        # by r scales k2 by r^n; γ·r^(1−n) makes it scale by r too, as every stiffness does.
        n_h = st.hardening_exponent
        st = type(st).model_validate({**st.model_dump(), "stage_linear_stiffness_n_per_um": k1_all,
                                      "hardening_coefficient":
                                      st.hardening_coefficient * (
                                          1.0 if "hardening_coefficient" in params
                                          else ratio ** (1.0 - n_h))})
        notes_k1.append(f"k1 at the other offsets and the hardening scaled by {ratio:.4f} (the "
                        "records' offset's change; the tables' shape kept)")
    elif len(k1_nodes) > 1:
        # Records at several offsets: k1 fitted at each of them; the nodes between or beyond
        # them followed from them during the fit (k1_table), and the hardening
        # k2(Δy) = γ·(k1(Δy) − k1(0))^n follows the fitted k1 through its law (γ the stage
        # file's unless fitted): the stage the fit evaluated is the one reported.
        others = [i for i in range(len(TESTED_OFFSETS_MM)) if i not in k1_nodes]
        k1v = st.stage_linear_stiffness_n_per_um
        notes_k1.append(
            "k1 fitted at " + ", ".join(f"{TESTED_OFFSETS_MM[i]:g}" for i in k1_nodes)
            + " mm" + ("; at " + ", ".join(f"{TESTED_OFFSETS_MM[i]:g} mm = {k1v[i]:.4g} N/um"
                                           for i in others)
                       + " from them with the table's shape" if others else "")
            + "; the hardening " + ("fitted" if "hardening_coefficient" in params else
                                    "by its law from the fitted k1 (γ the starting stage's)"))
    start = {n: _value(origin if origin is not None else stage, chain, n, node) for n in params}
    shifts = _choice_shifts(prob, x, J_cov, stage, chain, records, tuple(params), node)
    fitted = []
    for i, (name, v) in enumerate(prob.values(x).items()):
        scale = v if prob.specs[i].log else 1.0
        s_stat = se[i] * scale
        s_choice = float(np.sqrt(np.sum(shifts[:, i] ** 2))) * scale
        fitted.append(FittedValue(name, v, float(math.hypot(s_stat, s_choice)), start[name],
                                  UNITS["k1" if _node_of(name) is not None else name],
                                  s_choice))
    k = prob.n_glob
    sd_stat = np.asarray([se[i] * (f.value if prob.specs[i].log else 1.0)
                          for i, f in enumerate(fitted)])
    scale_v = np.asarray([f.value if prob.specs[i].log else 1.0 for i, f in enumerate(fitted)])
    sys_dev = shifts[:, :k] * scale_v  # one row per fixed choice, the parameters' units
    covariance = corr[:k, :k] * np.outer(sd_stat, sd_stat) + sys_dev.T @ sys_dev
    recs_fit = _records_fit(prob, x, _preload_se(prob, x, se, corr),
                            "fitted")
    notes = [f"{len(params)} parameters and {len(prob.pre_cols)} preloads fitted to "
             f"{n_data} samples of {len(records)} records; the sensor's zero, drift and "
             f"mains hum per record projected out; {starts} start(s)", *amp_notes, *notes_k1]
    if band_hz:
        notes.append(f"WARNING: fitted in the band below {band_hz:g} Hz (--band-hz): its "
                     "standard errors came out about half the whole band's and failed the "
                     "model-itself coverage check (docs/identification.md); prefer the whole "
                     "band unless the rig has dynamics above the model's band only")
    if holdout:
        kappa = math.exp(float(x[prob.scale_col])) if prob.scale_col is not None else 1.0
        cv = predict_records(st, ch, holdout, k1_node=node, preload_scale=kappa)
        cv_method = "held-out records"
        # the same records predicted by the stage the fit started from: identification must
        # earn its place (a plant the model's structure cannot describe can be fitted into a
        # worse stage than the one it started from)
        if start_residuals is None:
            start_residuals = [b.residual_um_rms for b in predict_records(
                origin if origin is not None else stage, chain, holdout, k1_node=node)]
        for row, b_rms in zip(cv, start_residuals, strict=True):
            row.start_residual_um_rms = b_rms
        worse = [r for r in cv if r.residual_um_rms > WORSE_FACTOR * r.start_residual_um_rms]
        if worse:
            notes.append("WARNING: the identified stage predicts " + ", ".join(
                f"{Path(r.path).name} ({r.residual_um_rms:.4f} um rms)" for r in worse)
                + " worse than the stage it started from (" + ", ".join(
                f"{r.start_residual_um_rms:.4f} um" for r in worse) + "): the model's "
                "structure does not describe this rig; keep the starting stage")
    elif loo and len(records) > 1:
        cv, cv_method = [], f"leave-one-record-out refits (at most {LOO_MAX_NFEV} evaluations)"
        for j in range(len(records)):
            rest = [r for k, r in enumerate(records) if k != j]
            sub = _Problem(stage, chain, rest, tuple(params), node)
            x_sub = np.concatenate([x[: prob.n_glob + (prob.scale_col is not None)],
                                    [x[prob.pre_cols[k]] for k in range(len(records))
                                     if k != j and k in prob.pre_cols]])
            s2 = _solve(sub, x_sub, LOO_MAX_NFEV)
            st_j, ch_j = sub.params(s2.x)
            kappa = math.exp(float(s2.x[sub.scale_col])) if sub.scale_col is not None else 1.0
            cv += predict_records(st_j, ch_j, [records[j]], k1_node=node, preload_scale=kappa)
    else:
        cv, cv_method = [], "none (one record and no --holdout)"
        notes.append("no cross-validation: give --holdout RUN.h5 or more than one record")
    inadequate = adequacy_warning(cv)
    if inadequate:
        notes.append(inadequate)
    return IdentificationResult(
        stage=st, chain=type(chain).model_validate(
            {**chain.model_dump(), "hysteresis_fraction": ch.hysteresis_fraction}),
        fitted=fitted, records=recs_fit, cross_validation=cv, cross_validation_method=cv_method,
        reduced_chi2=chi2, autocorrelation_time=tau, nfev=prob.nfev, success=bool(sol.success),
        fit_s=fit_s, k1_offset_mm=offsets[0],
        k1_offsets_mm=[float(TESTED_OFFSETS_MM[i]) for i in k1_nodes],
        preload_scale=math.exp(float(x[prob.scale_col])) if prob.scale_col is not None else 1.0,
        covariance=covariance, notes=notes, band_hz=band)


# ----------------------------------------------------------------------------------------------
# The stage file it writes (loadable by sim_device.model.params.load_stage_params)
# ----------------------------------------------------------------------------------------------


def render_params_toml(stage: Any, chain: Any, header: str) -> str:
    """A plain stage file ([stage], [chain]; loadable by load_model_params), under a comment."""
    lines = [f"# {header}", "", "[stage]"]
    lines += [f"{n} = {toml_value(getattr(stage, n))}" for n in type(stage).model_fields]
    lines += ["", "[chain]"]
    lines += [f"{n} = {toml_value(getattr(chain, n))}" for n in type(chain).model_fields]
    return "\n".join(lines) + "\n"


def render_identified_toml(result: IdentificationResult, generated: str) -> str:
    """The identified stage file: [stage], [chain] and an [identification] report."""
    fitted = {f.name for f in result.fitted}
    if "k1" in fitted or any(_node_of(n) is not None for n in fitted):
        fitted.add(K1_FIELD)
    names = ", ".join(Path(r.path).name for r in result.records)
    lines = [
        "# The lumped model's parameters IDENTIFIED FROM THIS RIG'S RECORDS by `stagelab "
        "identify`",
        f"# ({generated}) from: {names}",
        "# Time-domain least squares on the recorded signals (docs/identification.md); the",
        "# values not marked (identified) are the starting stage file's. Units are in the names.",
        "",
        "[stage]",
    ]
    for name in type(result.stage).model_fields:
        tag = " (identified)" if name in fitted else ""
        lines.append(f"{name} = {toml_value(getattr(result.stage, name))}" + (
            f"  #{tag}" if tag else ""))
    lines += ["", "[chain]"]
    for name in type(result.chain).model_fields:
        tag = "  # (identified)" if name in fitted else ""
        lines.append(f"{name} = {toml_value(getattr(result.chain, name))}{tag}")
    d = result.as_dict()
    lines += ["", "# What the fit found (not read back by the model).", "[identification]",
              f"record_files = {toml_value([Path(r.path).name for r in result.records])}",
              f"held_out_files = {toml_value([Path(r.path).name for r in result.cross_validation])}",
              f"cross_validation = {toml_value(result.cross_validation_method)}",
              f"reduced_chi2 = {toml_value(result.reduced_chi2)}",
              # the structures added to the model's default one (STRUCTURES; [] none)
              f"structure = {toml_value(list(result.structure))}",
              # the fit's band, Hz (0: the whole band); the cross-validation is the whole band's
              f"band_hz = {toml_value(float(result.band_hz or 0.0))}",
              f"autocorrelation_time_samples = {toml_value(result.autocorrelation_time)}",
              # k1 of [[identification.fitted]]: `k1` at k1_offset_mm, or one per node
              # (stage_linear_stiffness_n_per_um[i]) at k1_offsets_mm
              (f"k1_offsets_mm = {toml_value(result.k1_offsets_mm)}"
               if len(result.k1_offsets_mm) > 1 else
               f"k1_offset_mm = {toml_value(result.k1_offset_mm)}"),
              f"fit_s = {toml_value(result.fit_s)}",
              f"preload_scale = {toml_value(result.preload_scale)}",
              "# the estimates' correlation matrix, in the order of [[identification.fitted]]",
              f"correlation = {toml_value([[round(float(c), 6) for c in row] for row in d['correlation']])}",
              f"notes = {toml_value(result.notes)}"]
    for f in d["fitted"]:
        lines += ["", "[[identification.fitted]]",
                  *(f"{k} = {toml_value(v)}" for k, v in f.items() if v is not None)]
    for r in d["records"] + d["cross_validation"]["records"]:
        lines += ["", "[[identification.records]]",
                  *(f"{k} = {toml_value(Path(v).name if k == 'path' else v)}"
                    for k, v in r.items() if v is not None)]
    return "\n".join(lines) + "\n"
