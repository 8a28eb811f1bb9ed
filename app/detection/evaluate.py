"""Score the detector against the simulated rig's ground truth over a labelled matrix of runs.

Each case drives the lumped model (sim_device.model.timedomain, in-process) with one protocol
waveform, converts its outputs the way the rig's DAQ would (sensor µm → V by the sensor's
sensitivity, saturation at the rails, 12-bit quantisation in the AI range; the amplifier monitor
through its ratio and its own 12-bit AI), feeds the detector block by block, and compares the
detected events with the true contact array. The detector never sees the truth.

Labels and matching rules (docs/detection.md):
- a true separation is a maximal run of contact == False; runs separated by less than
  `merge_gap_s` of contact (bounce chatter at re-contact) form one episode;
- an episode counts for recall if one of its runs lasts at least `min_separation_s` (0.2 ms);
- a detected event matches an episode when their intervals overlap, each widened by
  `match_tolerance_s`, **one to one**: an event is credited to one episode at most and an
  episode to one event (an event spanning two episodes gets credit for one); recall = matched
  scorable episodes / scorable episodes; precision = matched events (to an episode of any
  length) / events;
- severity: an episode is "deep" when its longest run lasts >= 0.5 ms or the true output gap
  (stage beyond the stack's end, ×lever) reaches 1 µm, "shallow" otherwise; recall is reported
  for each;
- false alarms: events in cases with no true separation at all, per 10⁴ drive cycles of those
  cases;
- latency: from the episode's true onset to the end of the block in which the detector raised
  its alarm (so the block length is included), p50 and p99 over the matched scorable episodes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np

from app.detection.detector import DetectorConfig, make_detector
from app.detection.events import DetectorContext, SeparationEvent

Waveform = Literal["square", "triangle", "sine", "sweep", "staircase"]


# ------------------------------------------------------------------------------------------------
# The cases
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One labelled run of the matrix. Voltages at the PZT (amplifier output), V."""

    waveform: Waveform
    drive_hz: float
    amplitude_v: float  # half peak-to-peak
    bias_v: float
    preload_n: float
    offset_mm: float
    noise_um_rms: float
    cycles: int
    seed: int
    preload_label: str  # far_below | near_below | near_above | far_above | paper_low | paper_10n

    @property
    def duration_s(self) -> float:
        return self.cycles * self.period_s

    @property
    def period_s(self) -> float:
        if self.waveform == "staircase":
            return staircase_period_s(self.amplitude_v, self.drive_hz)
        if self.waveform == "sweep":
            return 1.0 / SWEEP_START_HZ  # one "cycle" per start period; cycles counted below
        return 1.0 / self.drive_hz

    def n_drive_cycles(self) -> float:
        """Drive cycles in the run (the unit of the false-alarm rate)."""
        if self.waveform == "sweep":
            # linear chirp SWEEP_START_HZ → drive_hz: cycles = ∫f dt = mean frequency × duration
            return 0.5 * (SWEEP_START_HZ + self.drive_hz) * self.duration_s
        return float(self.cycles)

    def context(self, amplifier_gain_v_per_v: float, preload_estimate_n: float,
                sensor_range_um: tuple[float, float] | None = None) -> DetectorContext:
        return DetectorContext(
            sensor_range_um=sensor_range_um,
            offset_mm=self.offset_mm, preload_estimate_n=preload_estimate_n,
            preload_uncertainty_n=0.25 * preload_estimate_n, protocol_kind=self.waveform,
            drive_hz=self.drive_hz, amplitude_v=self.amplitude_v, bias_v=self.bias_v,
            amplifier_gain_v_per_v=amplifier_gain_v_per_v,
        )


SWEEP_START_HZ = 50.0
STAIRCASE_STEP_V = 10.0
LEAD_IN_S = 0.02  # ramp from 0 V and hold before the drive starts, s (the detector settles)
FADE_CYCLES = 3.0  # sine and sweep amplitudes fade in over this many cycles
PRELOAD_ESTIMATE_ERROR = 0.1  # relative rms error of the preload estimate handed to the detector


def staircase_period_s(amplitude_v: float, step_rate_hz: float) -> float:
    """One staircase cycle: up and down in STAIRCASE_STEP_V steps, each dwelling 1/step_rate."""
    n_up = max(1, int(round(2 * amplitude_v / STAIRCASE_STEP_V)))
    return 2 * n_up / step_rate_hz


def waveform_v(case: Case, sample_rate_hz: float) -> np.ndarray:
    """The PZT voltage waveform of a case (V), after LEAD_IN_S at its starting level."""
    n = int(round(case.duration_s * sample_rate_hz))
    t = np.arange(n) / sample_rate_hz
    a, b, f = case.amplitude_v, case.bias_v, case.drive_hz
    lo = b - a
    if case.waveform == "square":
        v = np.where((t * f) % 1.0 < 0.5, b + a, lo)
    elif case.waveform == "triangle":
        ph = (t * f) % 1.0
        v = lo + 2 * a * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph)
    elif case.waveform == "sine":
        # The amplitude fades in over FADE_CYCLES (as a protocol would): a sine switched on at
        # full amplitude starts with a jerk that separates the stage by itself.
        env = np.minimum(1.0, t * f / FADE_CYCLES)
        v = b - a * env * np.cos(2 * np.pi * f * t)
    elif case.waveform == "sweep":
        # linear chirp from SWEEP_START_HZ to drive_hz, faded in like the sine
        k = (f - SWEEP_START_HZ) / max(case.duration_s, 1e-9)
        env = np.minimum(1.0, t * SWEEP_START_HZ / FADE_CYCLES)
        v = b - a * env * np.cos(2 * np.pi * (SWEEP_START_HZ * t + 0.5 * k * t * t))
    else:  # staircase 0 → 2a → 0 in STAIRCASE_STEP_V steps, one dwell of 1/f per step
        n_up = max(1, int(round(2 * a / STAIRCASE_STEP_V)))
        step = np.floor(t * f).astype(np.int64) % (2 * n_up)
        level = np.where(step < n_up, step + 1, 2 * n_up - step - 1)
        v = lo + level * (2 * a / n_up)
    # Lead-in: from rest at 0 V to the first level by a raised-cosine ramp over the first half of
    # LEAD_IN_S, then held (the model starts at rest at 0 V; a step would separate by itself).
    n_lead = int(round(LEAD_IN_S * sample_rate_hz))
    start_v = float(v[0]) if n else lo
    ramp = np.minimum(1.0, np.arange(n_lead) / max(1, n_lead // 2))
    lead = start_v * 0.5 * (1.0 - np.cos(np.pi * ramp))
    return np.concatenate([lead, v])


def truly_separates(case: Case, plant_factory: PlantFactory, sample_rate_hz: float,
                    gain_v_per_v: float = 20.0) -> bool:
    """Ground truth only (for placing the matrix's preloads): does this case ever separate?"""
    plant = plant_factory(case, sample_rate_hz)
    out = plant.advance(waveform_v(case, sample_rate_hz) / gain_v_per_v)
    return bool((~_get(out, "contact").astype(bool)).any())


def separation_threshold_n(case: Case, plant_factory: PlantFactory, sample_rate_hz: float,
                           low_n: float = 0.1, high_n: float = 40.0,
                           iterations: int = 14) -> float | None:
    """Bisect the smallest preload at which the case keeps contact throughout (ground truth).

    Returns 0.0 if it does not separate even at low_n, None if it still separates at high_n.
    """
    def at(pre: float) -> Case:
        return replace(case, preload_n=pre, noise_um_rms=0.0)

    if not truly_separates(at(low_n), plant_factory, sample_rate_hz):
        return 0.0
    if truly_separates(at(high_n), plant_factory, sample_rate_hz):
        return None
    lo, hi = low_n, high_n
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if truly_separates(at(mid), plant_factory, sample_rate_hz):
            lo = mid
        else:
            hi = mid
    return hi


#: (multiplier of the true threshold, label): far and near on both sides.
THRESHOLD_LADDER = ((0.4, "far_below"), (0.9, "near_below"), (1.1, "near_above"),
                    (2.0, "far_above"))


#: The held-out matrix's ladder: other multiples of the threshold than THRESHOLD_LADDER's.
HOLDOUT_LADDER = ((0.3, "far_below"), (0.8, "near_below"), (1.2, "near_above"),
                  (1.7, "far_above"))
#: The held-out matrix's first seed: far from the tuning matrices' (1, 2, ...).
HOLDOUT_SEED = 100_001
MATRICES = ("quick", "full", "holdout")


def build_holdout_matrix(plant_factory: PlantFactory | None = None,
                         sample_rate_hz: float = 100_000.0, seed: int = HOLDOUT_SEED,
                         drives_limit: int | None = None) -> list[Case]:
    """The held-out matrix: drives, amplitudes, offsets, noise levels, threshold multiples and
    seeds that neither tuning matrix (quick, full) has; never used for tuning, the one reported.

    Drives: squares at 70 Hz (0 ↔ 30 V) and 150 Hz (0 ↔ 24 V), a 150 Hz triangle 10–90 V, sines
    at 400 Hz (18 V) and 650 Hz (12 V) on 50 V, a 50 → 700 Hz sweep (10 V), a 300 steps/s
    staircase 0–80 V; Δy 1.5 and 5.5 mm; noise 0.015 and 0.05 µm; preloads at 0.3, 0.8, 1.2 and
    1.7 × each drive's true threshold on the plant. drives_limit: only the first N drives (tests).
    """
    drives: list[tuple[Waveform, float, float, float, int]] = [
        ("square", 70.0, 15.0, 15.0, 8),
        ("square", 150.0, 12.0, 12.0, 15),
        ("triangle", 150.0, 40.0, 50.0, 15),
        ("sine", 400.0, 18.0, 50.0, 40),
        ("sine", 650.0, 12.0, 50.0, 60),
        ("sweep", 700.0, 10.0, 50.0, 15),
        ("staircase", 300.0, 40.0, 40.0, 2),
    ][:drives_limit]
    return _around_thresholds(drives, [1.5, 5.5], [0.015, 0.05], 1, HOLDOUT_LADDER,
                              plant_factory, sample_rate_hz, seed)


def _around_thresholds(drives: list[tuple[Waveform, float, float, float, int]],
                       offsets: list[float], noises: list[float], cycles_scale: int,
                       ladder: tuple[tuple[float, str], ...], plant_factory: PlantFactory | None,
                       sample_rate_hz: float, seed: int) -> list[Case]:
    """Cases for every drive × offset × noise at the ladder's multiples of its true threshold."""
    cases: list[Case] = []
    s = seed
    fallback = (0.5, 2.0, 10.0, 20.0)
    for wf, f, a, b, cyc in drives:
        for dy in offsets:
            probe = Case(wf, f, a, b, 0.0, dy, 0.0, cyc * cycles_scale, 0, "probe")
            thr = (separation_threshold_n(probe, plant_factory, sample_rate_hz)
                   if plant_factory is not None else None)
            if thr is None:
                pres = [(p, "fixed") for p in fallback]
            elif thr == 0.0:
                pres = [(0.5, "never_separates"), (10.0, "never_separates")]
            else:
                pres = [(max(0.05, m * thr), label) for m, label in ladder]
            for pre, label in pres:
                for nz in noises:
                    s += 1
                    cases.append(Case(wf, f, a, b, round(pre, 3), dy, nz, cyc * cycles_scale, s,
                                      label))
    return cases


def build_named_matrix(name: str, plant_factory: PlantFactory | None = None,
                       sample_rate_hz: float = 100_000.0, seed: int | None = None) -> list[Case]:
    """quick | full (the tuning matrices) | holdout (never tuned on, the one reported)."""
    if name not in MATRICES:
        raise ValueError(f"matrix: Value of {name!r} is not one of {', '.join(MATRICES)}")
    if name == "holdout":
        return build_holdout_matrix(plant_factory, sample_rate_hz,
                                    HOLDOUT_SEED if seed is None else seed)
    return build_matrix(name == "quick", plant_factory, sample_rate_hz,
                        seed=1 if seed is None else seed)


def build_matrix(quick: bool, plant_factory: PlantFactory | None = None,
                 sample_rate_hz: float = 100_000.0, seed: int = 1) -> list[Case]:
    """The labelled matrix: waveform × drive × amplitude × preload × offset × noise.

    With a plant factory, each drive's true separation threshold is found by bisection on the
    ground truth (at each offset) and the preloads are placed around it (THRESHOLD_LADDER);
    without one, a fixed preload ladder is used. The paper's conditions (square and triangle,
    0 ↔ 100 V at 20 Hz, 0.5 N and 10 N) are always in.
    """
    offsets = [0.0, 7.0] if quick else [0.0, 3.5, 7.0]
    noises = [0.02, 0.1] if quick else [0.01, 0.02, 0.1]
    cycles_scale = 1 if quick else 4
    cases: list[Case] = []
    s = seed

    def add(wf: Waveform, f: float, a: float, b: float, pre: float, label: str, cyc: int,
            dys: list[float]) -> None:
        nonlocal s
        for dy in dys:
            for nz in noises:
                s += 1
                cases.append(Case(wf, f, a, b, round(pre, 3), dy, nz, cyc * cycles_scale, s, label))

    # The paper's conditions: square and triangle at 100 V (0 ↔ 100 V), low preload and 10 N.
    for wf in ("square", "triangle"):
        add(wf, 20.0, 50.0, 50.0, 0.5, "paper_low", 4, offsets)
        add(wf, 20.0, 50.0, 50.0, 10.0, "paper_10n", 4, offsets)
    # Every waveform around its own threshold.
    drives: list[tuple[Waveform, float, float, float, int]] = [
        ("square", 100.0, 20.0, 20.0, 10),
        ("triangle", 100.0, 50.0, 50.0, 10),
        ("sine", 300.0, 20.0, 50.0, 30),
        ("sine", 500.0, 15.0, 50.0, 40),
        ("sweep", 1000.0, 8.0, 50.0, 20),
        ("staircase", 500.0, 50.0, 50.0, 2),
    ]
    if not quick:
        drives += [("sine", 200.0, 25.0, 50.0, 20), ("sine", 800.0, 10.0, 50.0, 60),
                   ("square", 50.0, 10.0, 10.0, 6), ("triangle", 300.0, 30.0, 50.0, 20)]
    fallback = (0.5, 2.0, 10.0, 20.0)
    for wf, f, a, b, cyc in drives:
        for dy in offsets:
            probe = Case(wf, f, a, b, 0.0, dy, 0.0, cyc * cycles_scale, 0, "probe")
            thr = (separation_threshold_n(probe, plant_factory, sample_rate_hz)
                   if plant_factory is not None else None)
            if thr is None:
                for pre in fallback:
                    add(wf, f, a, b, pre, "fixed", cyc, [dy])
            elif thr == 0.0:
                add(wf, f, a, b, 0.5, "never_separates", cyc, [dy])
                add(wf, f, a, b, 10.0, "never_separates", cyc, [dy])
            else:
                for m, label in THRESHOLD_LADDER:
                    add(wf, f, a, b, max(0.05, m * thr), label, cyc, [dy])
    return cases


# ------------------------------------------------------------------------------------------------
# The plant and the DAQ's view of it
# ------------------------------------------------------------------------------------------------
class Plant(Protocol):
    def advance(self, amp_input_v: np.ndarray) -> Any:
        """Return an object (or dict) with amplifier_v, sensor_um, contact arrays."""
        ...


PlantFactory = Callable[[Case, float], Plant]


def _get(out: Any, name: str) -> np.ndarray:
    return np.asarray(out[name] if isinstance(out, dict) else getattr(out, name))


@dataclass(frozen=True)
class DaqView:
    """How the rig's DAQ turns the model's outputs into what the detector sees."""

    ao_low_v: float = 0.0
    ao_high_v: float = 5.0
    sensor_um_per_v: float = 25.0
    sensor_zero_v: float = 0.0
    sensor_ai_low_v: float = -10.0
    sensor_ai_high_v: float = 10.0
    sensor_range_low_um: float = -50.0
    sensor_range_high_um: float = 250.0
    monitor_ratio: float = 1.0 / 30.0
    monitor_ai_low_v: float = 0.0
    monitor_ai_high_v: float = 5.0
    bits: int = 12
    gain_v_per_v: float = 20.0

    @staticmethod
    def _quantise(x_v: np.ndarray, low: float, high: float, bits: int) -> np.ndarray:
        # A converter: saturate at the range ends, then round to the nearest of 2^bits codes.
        lsb = (high - low) / (2**bits - 1)
        return low + np.round((np.clip(x_v, low, high) - low) / lsb) * lsb

    def ao(self, pzt_v: np.ndarray) -> np.ndarray:
        return self._quantise(pzt_v / self.gain_v_per_v, self.ao_low_v, self.ao_high_v, self.bits)

    def displacement_um(self, sensor_um: np.ndarray) -> np.ndarray:

        # The sensor's output stage saturates at its range ends (the rails), then the AI
        # converter quantises what it sees.
        um = np.clip(sensor_um, self.sensor_range_low_um, self.sensor_range_high_um)
        volts = um / self.sensor_um_per_v + self.sensor_zero_v
        q = self._quantise(volts, self.sensor_ai_low_v, self.sensor_ai_high_v, self.bits)
        return (q - self.sensor_zero_v) * self.sensor_um_per_v

    def amplifier_v(self, amplifier_v: np.ndarray) -> np.ndarray:
        q = self._quantise(amplifier_v * self.monitor_ratio, self.monitor_ai_low_v,
                           self.monitor_ai_high_v, self.bits)
        return q / self.monitor_ratio


def daq_view_from_rig(rig_path: str | None = None) -> DaqView:
    """Read the sensor scaling, the AI ranges and the monitor ratio from configs/rig.toml."""
    from drivers.config import load_rig_config

    rig = load_rig_config(rig_path)
    s_rng = rig.daq.ai_range(rig.sensor.ai_channel)
    monitor = [n for n, ch in rig.daq.ai.items() if ch.source == "amplifier_monitor"]
    m_rng = rig.daq.ai_range(monitor[0]) if monitor else s_rng
    ao_rng = rig.daq.ao_range(rig.daq.amplifier_ao_channel)
    return DaqView(
        ao_low_v=ao_rng.low_v, ao_high_v=ao_rng.high_v,
        sensor_um_per_v=rig.sensor.sensitivity_um_per_v, sensor_zero_v=rig.sensor.zero_v,
        sensor_ai_low_v=s_rng.low_v, sensor_ai_high_v=s_rng.high_v,
        sensor_range_low_um=rig.sensor.range_low_um, sensor_range_high_um=rig.sensor.range_high_um,
        monitor_ratio=rig.amplifier.monitor_ratio, monitor_ai_low_v=m_rng.low_v,
        monitor_ai_high_v=m_rng.high_v, bits=rig.daq.bits,
        gain_v_per_v=rig.amplifier.gain_v_per_v,
    )


#: How `mismatched_stage` moves each parameter, as a multiple of the mismatch fraction m:
#: the plant's value is the calibrated one × (1 + sign·m). Signs chosen so that the errors do
#: not cancel in the static gain (heavier, softer, more damped and more frictional stage, a
#: stronger stroke), the shape of a real calibration error rather than a lucky one.
MISMATCH_SIGNS = {
    "stage_mass_kg": +1.0,
    "mount_stiffness_n_per_um": -1.0,
    "lever_input_stiffness_n_per_um": -1.0,
    "stage_damping_ratio": +1.0,
    "stage_friction_n": +1.0,
    "base_mass_kg": +1.0,
    "pzt_free_stroke_um_per_v": +0.5,
}


def mismatched_stage(stage: Any, fraction: float) -> Any:
    """The plant that is NOT the detector's model: MISMATCH_SIGNS applied with m = fraction."""
    if not (0.0 <= fraction <= 0.3):
        raise ValueError(f"mismatch: Value of {fraction:g} is not in range [0, 0.3]")
    if fraction == 0.0:
        return stage
    update = {name: getattr(stage, name) * (1.0 + sign * fraction)
              for name, sign in MISMATCH_SIGNS.items()}
    return stage.model_copy(update=update)


def model_plant_factory(stage_path: str | None = None, stage: Any = None,
                        chain: Any = None, mismatch: float = 0.0, variant: str = "none",
                        variant_params: Any = None) -> PlantFactory:
    """Plants from the calibrated lumped model (sim_device.model), one per case.

    stage_path: the model's config (default configs/stage.toml); or pass StageParams/ChainParams.
    mismatch: the plant's parameters moved away from the calibrated ones (mismatched_stage) —
    the detector keeps the calibrated model, as it would on a real rig. variant: a structural
    variant the model does not have (sim_device/variants.py, docs/plants.md), with its
    [sim.variants] tables (defaults when None); "none" is the model itself.
    """
    from sim_device.model.params import ChainParams, load_model_params
    from sim_device.variants import make_variant

    if stage is None:
        stage, chain = load_model_params(stage_path)
    chain = chain if chain is not None else ChainParams()
    stage = mismatched_stage(stage, mismatch)
    make_variant(variant, stage, chain, 100_000.0, 0.0, 0.0, 0, variant_params)  # refuse now

    def make(case: Case, sample_rate_hz: float) -> Plant:
        ch = chain.model_copy(update={"sensor_noise_um_rms": case.noise_um_rms})
        return make_variant(variant, stage, ch, sample_rate_hz, case.offset_mm, case.preload_n,
                            case.seed, variant_params)

    return make


# ------------------------------------------------------------------------------------------------
# Labels, matching, scores
# ------------------------------------------------------------------------------------------------
#: Severity: an episode is "deep" when its longest run lasts at least DEEP_SEPARATION_S or its
#: true output gap reaches DEEP_GAP_UM; "shallow" otherwise.
DEEP_SEPARATION_S = 0.5e-3
DEEP_GAP_UM = 1.0


@dataclass
class Episode:
    start: int  # sample index of the first separated sample
    end: int  # one past the last separated sample
    longest_run: int  # samples
    max_gap_um: float = float("nan")  # largest true output gap (stage beyond the stack's end), µm


def true_episodes(contact: np.ndarray, merge_gap: int,
                  gap_um: np.ndarray | None = None) -> list[Episode]:
    """Maximal runs of contact == False, merged across contact gaps shorter than merge_gap.

    gap_um: the true output gap per sample (true_gap_um), for each episode's max_gap_um.
    """
    sep = ~np.asarray(contact, dtype=bool)
    edges = np.diff(np.concatenate([[0], sep.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    eps: list[Episode] = []
    for s, e in zip(starts, ends, strict=True):
        g = float(np.max(gap_um[s:e])) if gap_um is not None else float("nan")
        if eps and s - eps[-1].end < merge_gap:
            eps[-1].end = int(e)
            eps[-1].longest_run = max(eps[-1].longest_run, int(e - s))
            eps[-1].max_gap_um = max(eps[-1].max_gap_um, g) if gap_um is not None else g
        else:
            eps.append(Episode(int(s), int(e), int(e - s), g))
    return eps


def true_gap_um(contact: np.ndarray, pzt_um: np.ndarray, displacement_um: np.ndarray,
                lever: float, rest_compression_um: float | None = None) -> np.ndarray:
    """The true output gap per sample, µm (0 in contact): lever·(u_s − u_e) while separated.

    pzt_um − displacement_um/lever is the contact spring's compression change from its rest
    compression δ_p (timedomain.py), so u_e − u_s = that + δ_p. Without δ_p (a plant that does
    not say) the compression is taken as zero at the last sample in contact before each
    separation (off by that sample's compression, a fraction of a µm at the interface).
    """
    c = np.asarray(pzt_um, dtype=np.float64) - np.asarray(displacement_um) / lever
    sep = ~np.asarray(contact, dtype=bool)
    gap = np.zeros(c.shape[0])
    if rest_compression_um is not None:
        gap[sep] = np.maximum(0.0, -lever * (c[sep] + rest_compression_um))
        return gap
    edges = np.diff(np.concatenate([[0], sep.astype(np.int8), [0]]))
    for s, e in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
        ref = c[s - 1] if s > 0 else c[s]
        gap[s:e] = np.maximum(0.0, lever * (ref - c[s:e]))
    return gap


def rest_contact_compression_um(plant: Any) -> float | None:
    """The plant's contact compression at its 0 V operating point, µm (None when unknown)."""
    known = getattr(plant, "rest_contact_compression_um", None)
    if known is not None:
        return float(known)
    op = getattr(plant, "operating", None)
    if op is None or not hasattr(op, "pzt_end_um"):
        return None
    return float(op.pzt_end_um - op.stage_um)


def is_deep(ep: Episode, sample_rate_hz: float) -> bool:
    """>= DEEP_SEPARATION_S longest run, or >= DEEP_GAP_UM true output gap."""
    return (ep.longest_run >= round(DEEP_SEPARATION_S * sample_rate_hz)
            or (not math.isnan(ep.max_gap_um) and ep.max_gap_um >= DEEP_GAP_UM))


def match_one_to_one(eps: list[Episode], spans: list[tuple[int, int]], tol: int,
                     first: list[int] | None = None) -> dict[int, int]:
    """A one-to-one matching of episodes to event spans that overlap (each widened by tol).

    Episodes in time order (those listed in `first` before the others: the scorable ones), each
    takes the unmatched overlapping event that ends first (for intervals, greedy by earliest end
    gives a largest matching). Returns {episode index: event index}.
    """
    order_first = sorted(first or [], key=lambda i: eps[i].start)
    order = order_first + sorted((i for i in range(len(eps)) if i not in set(order_first)),
                                 key=lambda i: eps[i].start)
    taken: set[int] = set()
    out: dict[int, int] = {}
    for i in order:
        ep = eps[i]
        cands = [j for j, sp in enumerate(spans) if j not in taken
                 and sp[0] <= ep.end + tol and sp[1] >= ep.start - tol]
        if cands:
            j = min(cands, key=lambda j: (spans[j][1], spans[j][0]))
            taken.add(j)
            out[i] = j
    return out


@dataclass
class CaseResult:
    case: dict[str, Any]
    n_episodes: int
    n_scorable: int
    n_matched: int
    n_events: int
    n_true_events: int
    false_alarms: int  # events in a case with no true separation
    cycles: float
    separation_free: bool
    latencies_ms: list[float] = field(default_factory=list)
    alarm_latencies_ms: list[float] = field(default_factory=list)
    missed_longest_ms: list[float] = field(default_factory=list)
    unobservable: int = 0  # episodes spent mostly with the sensor at a rail
    saturated_fraction: float = 0.0
    n_scorable_deep: int = 0
    n_matched_deep: int = 0
    n_scorable_shallow: int = 0
    n_matched_shallow: int = 0
    n_scorable_long: int = 0  # by duration alone: longest run >= DEEP_SEPARATION_S
    n_matched_long: int = 0
    scorable_gaps_um: list[float] = field(default_factory=list)


def score_case(case: Case, events: list[SeparationEvent], contact: np.ndarray,
               sample_rate_hz: float, *, min_separation_s: float, merge_gap_s: float,
               match_tolerance_s: float, saturated: np.ndarray | None = None,
               gap_um: np.ndarray | None = None) -> CaseResult:
    """Match the detected events of one case with its true episodes, one to one.

    saturated: per-sample flags of the sensor at a rail; an episode spent mostly there cannot be
    seen by any sensor-based detector: it is counted apart (`unobservable`), not in the recall.
    gap_um: the true output gap per sample (true_gap_um), for the severity split (without it,
    severity is by duration only).
    """
    fs = sample_rate_hz
    eps = true_episodes(contact, max(1, int(round(merge_gap_s * fs))), gap_um)
    unobservable = 0
    if saturated is not None and saturated.any():
        keep = []
        for ep in eps:
            if saturated[ep.start:ep.end].mean() > 0.5:
                unobservable += 1
            else:
                keep.append(ep)
        eps_all, eps = eps, keep
    else:
        eps_all = eps
    tol = int(round(match_tolerance_s * fs))
    min_run = int(round(min_separation_s * fs))
    done = [e for e in events if e.complete]
    spans = [(e.start_sample, e.end_sample if e.end_sample is not None else e.start_sample)
             for e in done]

    res = CaseResult(asdict(case), len(eps), 0, 0, len(done), 0, 0, case.n_drive_cycles(),
                     len(eps_all) == 0, unobservable=unobservable,
                     saturated_fraction=float(saturated.mean()) if saturated is not None else 0.0)
    # One to one, over every episode (the unobservable ones too: an event there is not false),
    # the scorable ones served first.
    scorable = [i for i, ep in enumerate(eps_all) if ep in eps and ep.longest_run >= min_run]
    matching = match_one_to_one(eps_all, spans, tol, first=scorable)
    for i in sorted(scorable, key=lambda i: eps_all[i].start):
        ep = eps_all[i]
        deep = is_deep(ep, fs)
        long = ep.longest_run >= round(DEEP_SEPARATION_S * fs)
        res.n_scorable_long += long
        if not math.isnan(ep.max_gap_um):
            res.scorable_gaps_um.append(ep.max_gap_um)
        res.n_scorable += 1
        res.n_scorable_deep += deep
        res.n_scorable_shallow += not deep
        if i in matching:
            res.n_matched += 1
            res.n_matched_deep += deep
            res.n_matched_shallow += not deep
            res.n_matched_long += long
            ev = done[matching[i]]
            res.latencies_ms.append(max(0.0, (ev.detected_at_sample - ep.start) / fs * 1e3))
            alarm_s = float(ev.evidence.get("alarm_s", ev.start_s))
            res.alarm_latencies_ms.append(max(0.0, (alarm_s * fs - ep.start) / fs * 1e3))
        else:
            res.missed_longest_ms.append(ep.longest_run / fs * 1e3)
    res.n_true_events = len(matching)
    if not eps_all:
        res.false_alarms = len(done)
    return res


def run_case(case: Case, plant_factory: PlantFactory, daq: DaqView, sample_rate_hz: float,
             block_samples: int, config: DetectorConfig | None = None,
             preload_estimate_n: float | None = None,
             preload_error: float = PRELOAD_ESTIMATE_ERROR
             ) -> tuple[list[SeparationEvent], np.ndarray, np.ndarray]:
    """Drive one case through the plant and the detector.

    Returns (events, true contact per sample, sensor-at-a-rail flags per sample).
    """
    events, contact, sat, _ = run_case_with_gap(case, plant_factory, daq, sample_rate_hz,
                                                block_samples, config, preload_estimate_n,
                                                preload_error)
    return events, contact, sat


def run_case_with_gap(case: Case, plant_factory: PlantFactory, daq: DaqView,
                      sample_rate_hz: float, block_samples: int,
                      config: DetectorConfig | None = None,
                      preload_estimate_n: float | None = None,
                      preload_error: float = PRELOAD_ESTIMATE_ERROR, tool_bias: float = 1.0
                      ) -> tuple[list[SeparationEvent], np.ndarray, np.ndarray, np.ndarray | None]:
    """Drive one case through the plant and the detector (run_case, with the true gap).

    Returns (events, true contact per sample, sensor-at-a-rail flags per sample, the true output
    gap per sample — None for a plant that reports no pzt_um).
    """
    plant = plant_factory(case, sample_rate_hz)
    pzt_v = waveform_v(case, sample_rate_hz)
    if preload_estimate_n is None:
        # The detector gets a torque-tool ESTIMATE, not the true preload: relative error drawn
        # per case (deterministic, from the case's seed), preload_error rms.
        rng = np.random.default_rng(case.seed + 7919)
        # tool_bias: the torque tool's own systematic error (its readings / the true preload),
        # as the rig's tool shows it (eval-detector --identify measures it on the plant)
        est = max(0.0, case.preload_n * tool_bias
                  * (1.0 + preload_error * rng.standard_normal()))
    else:
        est = preload_estimate_n
    ctx = case.context(daq.gain_v_per_v, est,
                       (daq.sensor_range_low_um, daq.sensor_range_high_um))
    det = make_detector(sample_rate_hz, ctx, config)
    events: list[SeparationEvent] = []
    contact_parts: list[np.ndarray] = []
    sat_parts: list[np.ndarray] = []
    pzt_parts: list[np.ndarray] = []
    disp_parts: list[np.ndarray] = []
    for i in range(0, pzt_v.shape[0], block_samples):
        ao = daq.ao(pzt_v[i:i + block_samples])
        out = plant.advance(ao)
        contact_parts.append(_get(out, "contact").astype(bool))
        if (isinstance(out, dict) and "pzt_um" in out) or hasattr(out, "pzt_um"):
            pzt_parts.append(_get(out, "pzt_um"))
            disp_parts.append(_get(out, "displacement_um"))
        sensor_um = _get(out, "sensor_um")
        sat_parts.append((sensor_um <= daq.sensor_range_low_um)
                         | (sensor_um >= daq.sensor_range_high_um))
        y = daq.displacement_um(sensor_um)
        amp = daq.amplifier_v(_get(out, "amplifier_v"))
        events += det.feed(i, ao, y, amp)
    events += det.finish()
    contact = np.concatenate(contact_parts)
    gap = None
    if pzt_parts:
        lever = float(getattr(getattr(plant, "stage", None), "lever_ratio", 10.8))
        gap = true_gap_um(contact, np.concatenate(pzt_parts), np.concatenate(disp_parts), lever,
                          rest_contact_compression_um(plant))
    return events, contact, np.concatenate(sat_parts), gap


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def evaluate(cases: Iterable[Case], plant_factory: PlantFactory, daq: DaqView, *,
             sample_rate_hz: float = 100_000.0, block_samples: int = 100,
             config: DetectorConfig | None = None, min_separation_s: float = 0.2e-3,
             merge_gap_s: float = 1.0e-3, match_tolerance_s: float = 0.5e-3,
             progress: Callable[[int, int], None] | None = None,
             preload_error: float = PRELOAD_ESTIMATE_ERROR,
             tool_bias: float = 1.0) -> dict[str, Any]:
    """Run every case and return the scores, the per-case results and the matrix.

    tool_bias: the torque tool's systematic error in its estimates (run_case_with_gap)."""
    case_list = list(cases)
    t0 = time.perf_counter()
    results: list[CaseResult] = []
    for n, case in enumerate(case_list):
        events, contact, sat, gap = run_case_with_gap(case, plant_factory, daq, sample_rate_hz,
                                                      block_samples, config,
                                                      preload_error=preload_error,
                                                      tool_bias=tool_bias)
        results.append(score_case(case, events, contact, sample_rate_hz,
                                  min_separation_s=min_separation_s, merge_gap_s=merge_gap_s,
                                  match_tolerance_s=match_tolerance_s, saturated=sat,
                                  gap_um=gap))
        if progress is not None:
            progress(n + 1, len(case_list))
    scorable = sum(r.n_scorable for r in results)
    matched = sum(r.n_matched for r in results)
    n_events = sum(r.n_events for r in results)
    true_events = sum(r.n_true_events for r in results)
    free_cycles = sum(r.cycles for r in results if r.separation_free)
    false_alarms = sum(r.false_alarms for r in results)
    lat = [x for r in results for x in r.latencies_ms]
    alat = [x for r in results for x in r.alarm_latencies_ms]
    per_waveform: dict[str, dict[str, Any]] = {}
    for r in results:
        w = per_waveform.setdefault(r.case["waveform"], {"scorable": 0, "matched": 0, "events": 0,
                                                          "true_events": 0, "false_alarms": 0})
        w["scorable"] += r.n_scorable
        w["matched"] += r.n_matched
        w["events"] += r.n_events
        w["true_events"] += r.n_true_events
        w["false_alarms"] += r.false_alarms
    hardest = sorted(
        (r for r in results if r.n_scorable and r.n_matched < r.n_scorable),
        key=lambda r: r.n_matched / r.n_scorable,
    )[:8]
    # The paper's conditions: separation flagged at low preload, none at 10 N.
    paper = {}
    for label in ("paper_low", "paper_10n"):
        for wf in ("square", "triangle"):
            rs = [r for r in results if r.case["preload_label"] == label and r.case["waveform"] == wf]
            if rs:
                paper[f"{wf}_{label}"] = {
                    "runs": len(rs), "runs_flagged": sum(1 for r in rs if r.n_events > 0),
                    "runs_truly_separated": sum(1 for r in rs if r.n_episodes > 0),
                }
    gaps = [g for r in results for g in r.scorable_gaps_um]
    deep = sum(r.n_scorable_deep for r in results)
    deep_m = sum(r.n_matched_deep for r in results)
    shallow = sum(r.n_scorable_shallow for r in results)
    shallow_m = sum(r.n_matched_shallow for r in results)
    return {
        "recall": matched / scorable if scorable else None,
        "recall_deep": deep_m / deep if deep else None,
        "recall_shallow": shallow_m / shallow if shallow else None,
        "scorable_deep": deep, "matched_deep": deep_m,
        "scorable_shallow": shallow, "matched_shallow": shallow_m,
        "recall_long": (sum(r.n_matched_long for r in results)
                        / max(1, sum(r.n_scorable_long for r in results))
                        if any(r.n_scorable_long for r in results) else None),
        "recall_short": ((matched - sum(r.n_matched_long for r in results))
                         / (scorable - sum(r.n_scorable_long for r in results))
                         if scorable > sum(r.n_scorable_long for r in results) else None),
        "scorable_long": sum(r.n_scorable_long for r in results),
        "scorable_gap_um_p10_p50": [_pct(gaps, 10), _pct(gaps, 50)],
        "precision": true_events / n_events if n_events else None,
        "false_alarms_per_1e4_cycles": (false_alarms / free_cycles * 1e4) if free_cycles else None,
        "latency_ms_p50": _pct(lat, 50),
        "latency_ms_p99": _pct(lat, 99),
        "alarm_latency_ms_p50": _pct(alat, 50),
        "alarm_latency_ms_p99": _pct(alat, 99),
        "scorable_separations": scorable,
        "matched_separations": matched,
        "detected_events": n_events,
        "false_alarms": false_alarms,
        "separation_free_cycles": free_cycles,
        "unobservable_separations": sum(r.unobservable for r in results),
        "cases_with_sensor_at_a_rail": sum(1 for r in results if r.saturated_fraction > 0),
        "paper_conditions": paper,
        "per_waveform": per_waveform,
        "hardest_cases": [
            {**{k: r.case[k] for k in ("waveform", "drive_hz", "amplitude_v", "preload_n",
                                       "offset_mm", "noise_um_rms", "preload_label")},
             "scorable": r.n_scorable, "matched": r.n_matched,
             "missed_longest_ms": [round(x, 3) for x in r.missed_longest_ms[:5]]}
            for r in hardest
        ],
        "rules": {
            "sample_rate_hz": sample_rate_hz, "block_samples": block_samples,
            "block_ms": block_samples / sample_rate_hz * 1e3,
            "min_separation_ms": min_separation_s * 1e3, "merge_gap_ms": merge_gap_s * 1e3,
            "match_tolerance_ms": match_tolerance_s * 1e3,
            "matching": "one to one (an event is credited to one episode at most)",
            "deep": f"longest run >= {DEEP_SEPARATION_S * 1e3:g} ms or true output gap >= "
                    f"{DEEP_GAP_UM:g} um",
            "preload_estimate_error_rms": preload_error,
            "torque_tool_bias": tool_bias,
            "detector_method": (config or DetectorConfig()).method,
            "latency": "true onset → end of the block in which the alarm was raised",
        },
        "matrix": {
            "cases": len(case_list),
            "waveforms": sorted({c.waveform for c in case_list}),
            "drive_hz": sorted({c.drive_hz for c in case_list}),
            "amplitude_v": sorted({c.amplitude_v for c in case_list}),
            "preload_n": sorted({c.preload_n for c in case_list}),
            "preload_labels": sorted({c.preload_label for c in case_list}),
            "offset_mm": sorted({c.offset_mm for c in case_list}),
            "noise_um_rms": sorted({c.noise_um_rms for c in case_list}),
            "simulated_s": round(sum(c.duration_s + LEAD_IN_S for c in case_list), 3),
        },
        "elapsed_s": round(time.perf_counter() - t0, 2),
    }


def nan_to_none(x: float | None) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def score_record(path: str, *, min_separation_s: float = 0.2e-3, merge_gap_s: float = 1.0e-3,
                 match_tolerance_s: float = 0.5e-3) -> dict[str, Any]:
    """Score a simulated run's record: its separation events against its own ground truth.

    The record's `/entry/sim/contact` (rows with unknown truth count as contact, and are
    reported) and its separation events, matched one to one by the rules above. For a record
    of `stagelab run --sim` (any `[sim] variant`); a record without truth is refused.
    """
    from app.recorder import read_run

    run = read_run(path)
    if run.sim is None:
        raise ValueError(f"{path}: no ground truth (not a simulated run)")
    fs = float(run.attrs["sample_rate_hz"])
    contact = np.asarray(run.sim["contact"])
    known = np.asarray(run.sim["contact_known"], dtype=bool)
    first = int(np.asarray(run.data["sample_index"])[0]) if len(run.data["sample_index"]) else 0
    events: list[SeparationEvent] = []
    for i, e in enumerate(x for x in run.events if x["kind"] == "separation"):
        start = int(round(float(e["start_s"]) * fs)) - first
        end_s = float(e["end_s"])
        end = int(round(end_s * fs)) - first if math.isfinite(end_s) else start
        events.append(SeparationEvent(start_s=float(e["start_s"]), end_s=end_s,
                                      severity=float(e["severity"]), evidence={},
                                      detected_at_sample=start, event_id=i,
                                      start_sample=start, end_sample=end))
    case = Case("square", 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1, 0, "record")
    res = score_case(case, events, (contact == 1) | ~known, fs,
                     min_separation_s=min_separation_s, merge_gap_s=merge_gap_s,
                     match_tolerance_s=match_tolerance_s)
    return {"file": str(path), "status": run.status, "truth_unknown_samples": int((~known).sum()),
            "separated_samples": int((contact == 0).sum()), "episodes": res.n_episodes,
            "scorable": res.n_scorable, "matched": res.n_matched, "events": res.n_events,
            "events_matching_a_separation": res.n_true_events}
