"""The streaming separation detector: fed block by block, reports events as soon as it is sure.

    det = make_detector(sample_rate_hz, DetectorContext(...))
    for block in blocks:
        events = det.feed(first_sample_index, command_v, displacement_um, amplifier_v)
    events += det.finish()

It uses only the measured signals (amplifier monitor, or the command × gain when the monitor is
missing, and the measured displacement) — never the simulated rig's ground truth. The work per
block is one compiled pass (app/detection/kernel.py); see docs/detection.md for the method.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from app.detection import kernel as K
from app.detection.events import DetectorContext, EventBook, SeparationEvent, check_block


@runtime_checkable
class Detector(Protocol):
    """What the run engine feeds (names fixed by the engine's contract)."""

    def feed(
        self,
        first_sample_index: int,
        command_v: np.ndarray,
        displacement_um: np.ndarray,
        amplifier_v: np.ndarray,
    ) -> list[SeparationEvent]: ...

    def finish(self) -> list[SeparationEvent]: ...


class DetectorConfig(BaseModel):
    """The detector's tuning, with the range each value may take (validated, never clipped)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    decimated_rate_hz: float = Field(
        default=20_000.0, ge=2_000.0, le=100_000.0,
        description="rate the contact model runs at after boxcar decimation, Hz",
    )
    ar_order: int = Field(default=3, ge=2, le=6, description="ARX output lags")
    input_lags: int = Field(default=3, ge=1, le=6, description="ARX amplifier-voltage lags")
    play_radii_fraction: tuple[float, ...] = Field(
        default=(0.1, 0.3), description="play-operator radii as fractions of the drive's peak-to-peak V"
    )
    rls_memory_s: float = Field(default=0.2, ge=0.005, le=100.0, description="RLS forgetting time, s")
    evidence_tau_s: float = Field(
        default=0.25e-3, ge=2e-5, le=0.05, description="leak time of the v/g evidence integrators, s"
    )
    stats_tau_s: float = Field(default=0.02, ge=1e-3, le=10.0, description="noise statistics memory, s")
    onset_threshold: float = Field(
        default=5.0, ge=1.0, le=100.0, description="online-ARX score that raises an alarm"
    )
    reference_onset_threshold: float = Field(
        default=3.0, ge=1.0, le=100.0,
        description="held-contact reference score that raises a (to be confirmed) alarm",
    )
    end_threshold: float = Field(default=3.0, ge=0.5, le=100.0, description="|ε| below this is quiet")
    quiet_s: float = Field(default=0.3e-3, ge=2e-5, le=0.1, description="quiet time that ends an event, s")
    learn_gate: float = Field(default=4.0, ge=1.0, le=100.0, description="|ε| above this is not learned")
    one_step_scale: float = Field(default=1.5, ge=0.1, le=100.0, description="ε / this joins the score")
    output_error_tau_s: float = Field(
        default=1e-3, ge=5e-5, le=1.0, description="anchoring time of the output-error simulation, s"
    )
    output_error_scale: float = Field(
        default=100.0, ge=0.1, le=100.0,
        description="r_oe/σ / this joins the score (100: off — the equation-error fit's static "
        "gain is too loose for a long simulation on slow drives)",
    )
    impact_scale: float = Field(default=2.5, ge=0.1, le=100.0, description="|ε| / this joins the score")
    use_arx_evidence: bool | None = Field(
        default=None, description="let the online ARX residuals raise alarms; None: only when the "
        "held-contact reference is unavailable (they raise false alarms on fast drives, where "
        "the reference is far better)",
    )
    use_reference: bool = Field(
        default=True, description="use the calibrated model with the contact held closed as evidence"
    )
    reference_observer_tau_s: float = Field(
        default=0.5e-3, ge=1e-4, le=10.0,
        description="time constant of the observer keeping the reference on the measured path, s",
    )
    reference_timing_floor: float = Field(
        default=0.25, ge=0.0, le=10.0,
        description="reference error allowed as a fraction of its own step (decimation timing)",
    )
    rearm_max_s: float = Field(
        default=3e-3, ge=0.0, le=1.0, description="longest re-acquisition of the reference after an event, s"
    )
    reference_rate_hz: float = Field(
        default=100_000.0, ge=10_000.0, le=2_000_000.0,
        description="the reference steps at the sample rate divided down to at least this, Hz",
    )
    free_pzt_trust_s: float = Field(
        default=0.5e-3, ge=0.0, le=1.0,
        description="events shorter than this resync the reference on the free PZT's predicted "
        "state; longer ones on the quasi-static contact (the free prediction drifts), s",
    )
    reference_stat_gate: float = Field(
        default=2.0, ge=1.0, le=100.0,
        description="the reference residual is clipped at this many σ in its variance estimate",
    )
    shadow_pzt: bool = Field(
        default=False,
        description="start the gap observer's PZT from its free motion since the change point "
        "(a shadow PZT snapped to the reference while it agrees), not from the held contact",
    )
    shadow_max_s: float = Field(
        default=1e-3, ge=0.0, le=0.1,
        description="the shadow PZT is used only if it has run free at most this long, s",
    )
    reference_velocity_gain: float = Field(
        default=1.0, ge=0.0, le=4.0,
        description="the reference observer's velocity gain, as c in L2 = c·g²·f_s (g: its "
        "position gain per step; 0: positions only)",
    )
    gap_through_sensor_filter: bool = Field(
        default=True,
        description="the gap observer compares the measured stage with the PZT end passed "
        "through the same sensor filter and averaged over the same raw samples",
    )
    hold_until_confirmed: bool = Field(
        default=True,
        description="keep the reference's contact held through an alarm until the gap observer "
        "(a shadow PZT flying free from the alarm) confirms it; an unconfirmed alarm then "
        "leaves the reference untouched instead of resyncing it",
    )
    resync_at_close: bool = Field(
        default=False,
        description="restart the held-contact reference the moment the gap observer's gap "
        "closes (the free PZT's state at re-contact), not after the quiet time",
    )
    method: Literal["bank", "held_reference"] = Field(
        default="bank",
        description="bank: the calibrated two-body model at a ladder of preloads, weighted by how "
        "well each explains the measured motion (app/detection/bank.py); held_reference: the "
        "first method, one held-contact reference at the preload estimate plus a gap observer "
        "(this module's kernel). Without a preload estimate or a calibrated model both fall "
        "back to the online ARX residuals",
    )
    bank_rate_hz: float = Field(
        default=100_000.0, ge=10_000.0, le=1_000_000.0,
        description="the bank steps at the sample rate divided down to at least this, Hz",
    )
    bank_step: float = Field(
        default=0.03, ge=0.005, le=0.5,
        description="relative step between neighbouring preloads of the bank's ladder",
    )
    bank_span: float = Field(
        default=5.0, ge=1.01, le=20.0,
        description="the ladder reaches from estimate/span to estimate·span (wide: the active "
        "window walks along it, so a badly wrong estimate is still found; only the first "
        "bank_settle_s steps all rungs)",
    )
    bank_prior_uncertainty: float = Field(
        default=0.25, ge=0.01, le=2.0,
        description="relative uncertainty of the preload estimate when the context gives none",
    )
    bank_memory_s: float = Field(
        default=0.2, ge=1e-3, le=100.0,
        description="forgetting time of the members' log-likelihoods, s",
    )
    bank_observer_tau_s: float | None = Field(
        default=None, ge=0.0, le=100.0,
        description="time constant of the observer keeping each member on the measured path, s "
        "(0: none; None: BANK_OBSERVER_TAU_S by the stage file's provenance — weak for a stage "
        "identified on this rig, strong for one calibrated to the paper's tables only)",
    )
    bank_correlation_max_s: float | None = Field(
        default=None, ge=0.0, le=1.0,
        description="the members' log-likelihoods are deflated by the best member's innovation "
        "correlation time, up to this, s (0: off, innovations taken as independent; None: "
        "BANK_CORRELATION_MAX_S by the stage file's provenance)",
    )
    bank_zero_dv: float = Field(
        default=0.0, ge=0.0, le=20.0,
        description="for a sensor not zeroed at rest: while the amplifier voltage stays within "
        "this of its first value, V, the bank zeroes its outputs on the measurement and learns "
        "nothing (0: off, the sensor reads 0 µm at rest at 0 V)",
    )
    bank_window: int = Field(
        default=4, ge=0, le=100,
        description="after bank_settle_s only the members within this many rungs of the best "
        "one are stepped (0: all, always); the cost of the bank scales with it",
    )
    bank_settle_s: float = Field(
        default=0.02, ge=0.0, le=100.0,
        description="time from the start of the run after which the bank keeps only its "
        "active window, s",
    )
    bank_min_gap_um: float = Field(
        default=0.2, ge=0.0, le=100.0,
        description="an event opens once the best member's contact has opened by this much "
        "(output µm); near the threshold a model a rung off lifts by hundredths of a µm where "
        "the stage stays put",
    )
    bank_onset_probability: float = Field(
        default=0.5, gt=0.0, lt=1.0,
        description="posterior probability of separation that opens an event",
    )
    confirm_gap_um: float = Field(
        default=2.0, ge=0.0, le=100.0,
        description="gap (output µm) the gap observer must see before an alarm is reported",
    )
    stage_path: str | None = Field(default=None, description="model config (default configs/stage.toml)")
    warmup_s: float = Field(default=5e-3, ge=0.0, le=10.0, description="no alarm before this, s")
    excitation_v_per_s: float = Field(
        default=600.0, gt=0.0, le=1e7, description="mean |dV/dt| above which the input teaches the model"
    )
    excitation_hold_s: float = Field(
        default=10e-3, ge=0.0, le=1.0, description="learning continues this long after the input stops, s"
    )
    mature_s: float = Field(default=10e-3, ge=0.0, le=1.0, description="excited learning before alarms, s")
    event_learning_weight: float = Field(
        default=0.1, ge=0.0, le=1.0, description="learning weight inside events (a false alarm must not "
        "freeze the model that caused it)"
    )
    max_event_s: float = Field(default=0.05, ge=1e-3, le=10.0, description="longest event, s")
    cooldown_s: float = Field(
        default=1e-3, ge=0.0, le=1.0,
        description="after an event: no new alarm and reduced learning while the models resync, s",
    )
    relative_error_floor: float = Field(
        default=0.0, ge=0.0, le=1.0,
        description="model error allowed as a fraction of the predicted step (nonlinearity)",
    )
    noise_floor_um: float = Field(default=0.01, ge=1e-5, le=10.0, description="floor of the innovation σ, µm")
    prior_weight: float = Field(
        default=0.15, ge=0.0, le=0.5,
        description="how much the criterion's prior moves the onset threshold (fraction)",
    )
    default_span_v: float = Field(default=100.0, gt=0.0, le=200.0, description="span used without context, V")


def _span_v(context: DetectorContext, cfg: DetectorConfig) -> float:
    if context.amplitude_v is not None and context.amplitude_v > 0:
        return 2.0 * context.amplitude_v
    return cfg.default_span_v


class StreamingDetector:
    """Online contact model + one-sided residual evidence + onset/end state machine."""

    def __init__(self, sample_rate_hz: float, context: DetectorContext,
                 config: DetectorConfig | None = None, prior_factor: float = 1.0):
        if not (1_000.0 <= sample_rate_hz <= 2_000_000.0) or math.isnan(sample_rate_hz):
            raise ValueError(
                f"sample_rate_hz: Value of {sample_rate_hz:g} Hz is not in range [1000, 2e+06] Hz"
            )
        self.sample_rate_hz = float(sample_rate_hz)
        self.context = context
        self.config = cfg = config or DetectorConfig()
        self.decimation = d = max(1, int(round(sample_rate_hz / cfg.decimated_rate_hz)))
        fs_d = sample_rate_hz / d
        self.decimated_rate_hz = fs_d
        na, nb = cfg.ar_order, cfg.input_lags
        span = _span_v(context, cfg)
        self.radii_v = np.array([f * span for f in cfg.play_radii_fraction], dtype=np.float64)
        npl = len(self.radii_v)
        npar = na + nb + npl
        leak = math.exp(-1.0 / (cfg.evidence_tau_s * fs_d))
        c = np.zeros(K.N_CFG)
        c[K.C_D] = d
        c[K.C_LAMBDA] = math.exp(-1.0 / (cfg.rls_memory_s * fs_d))
        c[K.C_LEAK] = leak
        c[K.C_STAT_ALPHA] = min(1.0, 1.0 / (cfg.stats_tau_s * fs_d))
        c[K.C_H_ON] = cfg.onset_threshold * prior_factor
        c[K.C_H_END] = cfg.end_threshold
        c[K.C_QUIET] = max(1.0, round(cfg.quiet_s * fs_d))
        c[K.C_GATE] = cfg.learn_gate
        c[K.C_WARM] = round(cfg.warmup_s * fs_d)
        c[K.C_EPS_SCALE] = cfg.one_step_scale
        c[K.C_S2_FLOOR] = cfg.noise_floor_um**2
        c[K.C_P_TRACE_MAX] = 1e8
        c[K.C_NA] = na
        c[K.C_NB] = nb
        c[K.C_NPLAY] = npl
        c[K.C_COOLDOWN] = round(cfg.cooldown_s * fs_d)
        c[K.C_MAX_EVENT] = max(2.0, round(cfg.max_event_s * fs_d))
        c[K.C_EXC_DV] = cfg.excitation_v_per_s / fs_d
        c[K.C_EXC_HOLD] = round(cfg.excitation_hold_s * fs_d)
        c[K.C_MATURE] = round(cfg.mature_s * fs_d)
        c[K.C_EXC_ALPHA] = min(1.0, 1.0 / (1e-3 * fs_d))
        c[K.C_EVENT_WEIGHT] = cfg.event_learning_weight
        c[K.C_OE_GAIN] = min(1.0, 1.0 / (cfg.output_error_tau_s * fs_d))
        c[K.C_OE_SCALE] = cfg.output_error_scale
        c[K.C_IMPACT_SCALE] = cfg.impact_scale
        # the reference's score is compared with the same C_H_ON: scale it to its own threshold
        c[K.C_REF_SCALE] = cfg.reference_onset_threshold / cfg.onset_threshold
        c[K.C_REF_GAIN] = min(1.0, 1.0 / (cfg.reference_observer_tau_s * fs_d))
        c[K.C_FS_D] = fs_d
        c[K.C_REL_FLOOR] = cfg.relative_error_floor
        c[K.C_REF_REL] = cfg.reference_timing_floor
        c[K.C_REARM_MAX] = round(cfg.rearm_max_s * fs_d)
        c[K.C_CONFIRM_GAP] = cfg.confirm_gap_um
        c[K.C_FREE_TRUST] = round(cfg.free_pzt_trust_s * fs_d)
        c[K.C_REF_STAT_GATE] = cfg.reference_stat_gate
        c[K.C_SHADOW_ON] = 1.0 if cfg.shadow_pzt else 0.0
        c[K.C_CLOSE_RESYNC] = 1.0 if cfg.resync_at_close else 0.0
        c[K.C_SHADOW_MAX] = round(cfg.shadow_max_s * fs_d)
        c[K.C_REF_VGAIN] = cfg.reference_velocity_gain
        c[K.C_GAP_FILTERED] = 1.0 if cfg.gap_through_sensor_filter else 0.0
        c[K.C_HOLD] = 1.0 if cfg.hold_until_confirmed else 0.0
        self.notes: list[str] = []
        self._ref_arrays = self._build_reference(context, cfg, fs_d, c)
        arx = cfg.use_arx_evidence
        if arx is None:
            arx = c[K.C_REF_ON] < 0.5
        c[K.C_ARX_ON] = 1.0 if arx else 0.0
        parts = (["held-contact reference"] if c[K.C_REF_ON] > 0.5 else []) + (
            ["online ARX residuals"] if arx else [])
        #: which evidence raises alarms in this run (for the record and the console)
        self.evidence = " + ".join(parts) or "none"
        # Rails: a sample within a hundredth of the range of a rail counts as saturated.
        if context.sensor_range_um is not None:
            lo, hi = context.sensor_range_um
            margin = 0.01 * (hi - lo)
            c[K.C_Y_LOW], c[K.C_Y_HIGH] = lo + margin, hi - margin
        else:
            c[K.C_Y_LOW], c[K.C_Y_HIGH] = -math.inf, math.inf
        st_last_excited = -1e9
        self._cfg = c
        st = np.zeros(K.N_STATE)
        st[K.S_S2] = 0.05**2
        st[K.S_OE_R2] = 0.1**2
        st[K.S_LAST_EXCITED] = st_last_excited
        # Start the evidence RMS at their values for white unit-variance ε:
        # var(v) = 1/(1−λ²); var(g) = Σ(j+1)²λ^{2j} = (1+λ²)/(1−λ²)³.
        lam2 = leak * leak
        st[K.S_SV2] = 1.0 / (1.0 - lam2)
        st[K.S_SG2] = (1.0 + lam2) / (1.0 - lam2) ** 3
        self._st = st
        st[K.S_REF_PREV] = self._ref_arrays[1][K.Q_Y]
        st[K.S_REF_OUT] = self._ref_arrays[1][K.Q_Y]
        self._yh = np.zeros(na)
        self._vh = np.zeros(max(1, nb - 1))
        self._sh = np.zeros(na)
        self._play = np.zeros(npl)
        self._theta = np.zeros(npar)
        self._p = np.eye(npar) * 1e3
        self._primed = False
        self._next_index: int | None = None
        self._book = EventBook(sample_rate_hz, d)
        #: diagnostics: per decimated step (e µm, ε, v/σ_v, g/σ_g, y µm, ŷ µm) when enabled
        self.keep_trace = False
        self.trace: list[np.ndarray] = []
        self._trace_k = 0

    def _build_reference(self, context: DetectorContext, cfg: DetectorConfig, fs_d: float,
                         c: np.ndarray) -> tuple[np.ndarray, ...]:
        """The held-contact reference's arrays (empty, and the evidence off, if unavailable)."""
        empty = (np.zeros(0), np.zeros(K.N_REF_STATE), np.zeros(0), np.zeros(0), np.zeros(0))
        if not cfg.use_reference:
            return empty
        if context.preload_estimate_n is None:
            self.notes.append("held-contact reference off: no preload estimate")
            return empty
        from app.detection.reference import load_reference

        if context.offset_mm is None:
            self.notes.append("offset unknown: the held-contact reference assumes Δy = 0 mm")

        try:
            group = max(1, int(self.sample_rate_hz // cfg.reference_rate_hz))
            c[K.C_REF_GROUP] = group
            ref = load_reference(self.sample_rate_hz / group, context.offset_mm or 0.0, context.preload_estimate_n,
                                 cfg.stage_path)
        except (OSError, ValueError, AttributeError) as exc:  # no/bad stage.toml: run without
            text = str(exc)
            self.notes.append("held-contact reference off: "
                              + (text if len(text) <= 200 else text[:200] + "…"))
            return empty
        q = np.zeros(K.N_REF_STATE)
        q[: ref.state.shape[0]] = ref.state
        q[K.F_S2] = 0.1**2
        c[K.C_REF_ON] = 1.0
        params = ref.params.copy()
        params[K.R_GAP_SHADOW] = 1.0 if cfg.hold_until_confirmed else 0.0
        return (params, q, ref.plays, ref.thresholds_v, ref.weights)

    # -- helpers ---------------------------------------------------------------------------
    def _time_of_step(self, k: float) -> float:
        return k * self.decimation / self.sample_rate_hz

    def _prime(self, y0: float, v0: float) -> None:
        # Start the histories at the first sample so the first predictions are not wild.
        self._st[K.S_Y_PREV] = y0
        self._st[K.S_OE_Y] = y0
        self._st[K.S_V_PREV] = v0
        self._play[:] = v0
        self._primed = True

    # -- the contract ----------------------------------------------------------------------
    def feed(self, first_sample_index: int, command_v: np.ndarray, displacement_um: np.ndarray,
             amplifier_v: np.ndarray) -> list[SeparationEvent]:
        """Process one block; return the events that became certain (onsets and completions).

        first_sample_index: index of the block's first sample from the run's start; blocks must
        be contiguous (a gap raises ValueError — the engine reports lost samples itself).
        command_v (AO V), displacement_um (µm), amplifier_v (V at the PZT): same length.
        """
        y, v = check_block(first_sample_index, self._next_index, command_v, displacement_um,
                           amplifier_v, self.context.amplifier_gain_v_per_v)
        n = y.shape[0]
        self._next_index = first_sample_index + n
        if n == 0:
            return []
        if not self._primed:
            self._prime(float(y[0]), float(v[0]))
        n_steps = n // self.decimation + 2
        out = np.zeros((2 * n_steps, K.N_OUT))  # at most two reports per decimated step
        trace = np.zeros((n_steps if self.keep_trace else 0, 11))
        n_out = K.run_block(y, v, self._st, self._cfg, self._yh, self._vh, self._sh, self.radii_v,
                            self._play, self._theta, self._p, out, trace, *self._ref_arrays)
        if self.keep_trace:
            done = int(self._st[K.S_K]) - self._trace_k
            self._trace_k += done
            self.trace.append(trace[:done].copy())
        return self._to_events(out[:n_out], first_sample_index + n)

    @property
    def discarded_alarms(self) -> int:
        """Alarms the gap observer did not confirm (never reported), for diagnostics."""
        return int(self._st[K.S_DISCARDED])

    @property
    def events(self) -> list[SeparationEvent]:
        """The completed events, in order."""
        return self._book.events

    def finish(self) -> list[SeparationEvent]:
        """Close an event still open at the end of the stream and return it (completed)."""
        done = self._book.close_open(float(self._st[K.S_EV_LAST_ACTIVE]) + 1.0,
                                     float(self._st[K.S_EV_MAX_GAP]))
        self._st[K.S_IN_EVENT] = 0.0
        return done

    def _to_events(self, rows: np.ndarray, block_end_index: int) -> list[SeparationEvent]:
        new: list[SeparationEvent] = []
        for row in rows:
            start_k = float(row[K.O_START_K])
            evidence: dict[str, float | str] = {
                "score": float(row[K.O_PEAK_SCORE]),
                "max_innovation": float(row[K.O_MAX_EPS]),
                "alarm_s": self._time_of_step(float(row[K.O_ALARM_K]) + 1),
            }
            if row[K.O_KIND] == 1.0:
                new.append(self._book.onset(start_k, float(row[K.O_GAP_UM]), evidence,
                                            block_end_index))
            else:
                # An impact at re-contact shows as a strongly negative innovation.
                evidence["impact_innovation"] = float(row[K.O_MIN_EPS])
                new.append(self._book.complete(start_k, float(row[K.O_END_K]) + 1,
                                               float(row[K.O_GAP_UM]), evidence,
                                               block_end_index))
        return new


def make_detector(sample_rate_hz: float, context: DetectorContext | None = None,
                  config: DetectorConfig | None = None) -> Detector:
    """Build the detector for a run (the engine's entry point).

    sample_rate_hz: the DAQ's sample rate, Hz, [1e3, 2e6]. context: what is known before the run
    (all optional). The criterion's prediction for this drive and preload estimate moves the
    onset threshold a little (config.prior_weight): lower when separation is predicted.
    """
    from app.detection.criterion import criterion_check

    ctx = context or DetectorContext()
    cfg = config or DetectorConfig()
    prior = 1.0
    check = criterion_check(ctx)
    if check.predicted_separation is True:
        prior = 1.0 - cfg.prior_weight
    elif check.predicted_separation is False:
        prior = 1.0 + cfg.prior_weight
    if cfg.method == "bank" and cfg.use_reference and ctx.preload_estimate_n is not None:
        from app.detection.bank import BankDetector

        try:
            return BankDetector(sample_rate_hz, ctx, cfg)
        except (OSError, ValueError, AttributeError) as exc:  # no/bad stage.toml: fall back
            fallback = StreamingDetector(sample_rate_hz, ctx, cfg, prior_factor=prior)
            text = str(exc)
            fallback.notes.append("model bank off: " + (text if len(text) <= 200 else text[:200] + "…"))
            return fallback
    return StreamingDetector(sample_rate_hz, ctx, cfg, prior_factor=prior)
