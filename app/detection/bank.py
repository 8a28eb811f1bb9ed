"""The model-bank separation detector: which preload explains the measured motion, and is that
model in contact right now?

The preload is the quantity the rig exists to study and the one the detector knows worst: the
torque tool's estimate scatters by ±25 % (nut factor), and near the separation threshold a 10 %
error decides whether the stage leaves the PZT or not. So the detector does not trust the
estimate: it runs the calibrated two-body model (sim_device.model — the model kernel's own
hysteresis and contact sub-step, not a copy) at a ladder of preloads around it, every member
driven by the MEASURED amplifier voltage, and weighs each member by how well its predicted
displacement matches the MEASURED one (a multiple-model estimator: log-likelihood of the
innovations, with forgetting, the estimate's uncertainty as the prior). The preload changes
the stage's operating point on its hardening spring, so it shows in every edge and every
plateau of the displacement long before the first separation; within a few cycles one member
dominates. Separation is then the posterior probability that the contact force is zero,
P(sep) = Σ_j w_j·[F_c,j = 0], and an event is reported while it is above `bank_onset_probability`.

A weak observer keeps every member on the measured path (slow drifts, the monitor's
quantisation), too weak to hide an edge's dynamics. It never reads the simulated rig's ground
truth. See docs/detection.md for the method, its evaluation and its limits (it is only as good as
the calibrated model: `fit_rms_um` in each event's evidence says how well the model fits).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.detection import bank_kernel as B
from app.detection.events import DetectorContext, EventBook, SeparationEvent, check_block
from app.identify import identification_table, identified_preload_scale

#: the bank's ladder never goes below this preload, N (the model's rest point at 0 N is soft)
MIN_MEMBER_PRELOAD_N = 0.02
#: the lead-in the members are primed with when the run does not start at 0 V, s
PRIME_S = 0.02
#: How much the bank leans on the model's own dynamics, by where its stage file comes from
#: (DetectorConfig.bank_observer_tau_s / bank_correlation_max_s = None). A stage identified on
#: this rig predicts its runs at the sensor's noise (docs/identification.md): a weak observer
#: (5 ms) leaves every edge's dynamics to the model, and what it still misses is slow, so the
#: likelihoods are deflated by the innovations' correlation time (up to 10 ms). A stage
#: calibrated to the paper's tables only is a few per cent off any real one — at 5 % its free
#: stroke alone puts the prediction 7 µm rms off a 100 V run, which the preload fit would absorb
#: (the fit doubles) — so a strong observer (0.1 ms) keeps every member on the measured path and
#: the members are weighed on how they move from there. Chosen on the tuning matrices
#: (eval-detector --quick, plant = model and --mismatch 0.05 / 0.1, and the identified plants),
#: docs/detection.md.
BANK_OBSERVER_TAU_S = {"identified": 5e-3, "tables": 1e-4}
BANK_CORRELATION_MAX_S = {"identified": 1e-2, "tables": 0.0}


def stage_provenance(stage_path: str | None) -> str:
    """'identified' for a stage file written by `stagelab identify` (it has [identification]),
    'tables' for any other (the shipped stage, calibrated to the paper's tables)."""
    return "identified" if identification_table(stage_path) is not None else "tables"


def member_preloads_n(estimate_n: float, step: float, span: float, max_n: float) -> np.ndarray:
    """The ladder: estimate·(1+step)^k for |k| ≤ K, K = ceil(ln span / ln(1+step)), in range.

    A ladder that reaches down to MIN_MEMBER_PRELOAD_N also gets a 0 N rung: a screw that is
    not tightened at all is a case of its own (the model's assembly clearance is open there).
    """
    centre = max(estimate_n, MIN_MEMBER_PRELOAD_N)
    n_side = max(1, math.ceil(math.log(span) / math.log1p(step)))
    ladder = centre * (1.0 + step) ** np.arange(-n_side, n_side + 1, dtype=np.float64)
    reaches_bottom = bool(ladder.min() < MIN_MEMBER_PRELOAD_N * (1.0 + step))
    ladder = ladder[(ladder >= MIN_MEMBER_PRELOAD_N) & (ladder <= max_n)]
    if reaches_bottom:
        ladder = np.concatenate([[0.0, MIN_MEMBER_PRELOAD_N], ladder])
    return np.unique(np.round(ladder, 6))


class BankDetector:
    """Streaming detector over a bank of calibrated two-body models (the engine's contract)."""

    def __init__(self, sample_rate_hz: float, context: DetectorContext, config: Any,
                 stage: Any = None, chain: Any = None):
        from sim_device.model import kernel as MK
        from sim_device.model.params import load_model_params
        from sim_device.model.timedomain import TimeDomainModel

        if not (1_000.0 <= sample_rate_hz <= 2_000_000.0) or math.isnan(sample_rate_hz):
            raise ValueError(
                f"sample_rate_hz: Value of {sample_rate_hz:g} Hz is not in range [1000, 2e+06] Hz")
        if context.preload_estimate_n is None:
            raise ValueError("the model bank needs a preload estimate (DetectorContext.preload_estimate_n)")
        self.sample_rate_hz = float(sample_rate_hz)
        self.context = context
        self.config = cfg = config
        if stage is None:
            stage, chain = load_model_params(cfg.stage_path)
        self.decimation = d = max(1, int(round(sample_rate_hz / cfg.bank_rate_hz)))
        fs_d = sample_rate_hz / d
        self.step_rate_hz = fs_d
        self.notes: list[str] = []
        offset_mm = context.offset_mm
        if offset_mm is None:
            offset_mm = 0.0
            self.notes.append("offset unknown: the model bank assumes Δy = 0 mm")
        est = float(context.preload_estimate_n)
        unc = context.preload_uncertainty_n
        # An identified stage file says how the torque tool's estimates map onto its own force
        # units (κ, app.identify): the ladder and the prior are centred on κ·F_est.
        kappa = identified_preload_scale(cfg.stage_path)
        if kappa != 1.0:
            est *= kappa
            unc = unc * kappa if unc is not None else None
            self.notes.append(f"preload estimate × {kappa:.3f} (the identified stage's scale of "
                              "the torque tool's estimates)")
        rel_unc = (unc / est) if (unc is not None and est > 0) else cfg.bank_prior_uncertainty
        rel_unc = max(rel_unc, 0.02)
        self.member_preloads_n = member_preloads_n(est, cfg.bank_step, cfg.bank_span,
                                                   stage.max_preload_n)
        quiet_chain = chain.model_copy(update={"sensor_noise_um_rms": 0.0})
        n_m = self.member_preloads_n.shape[0]
        self._mps = np.zeros((n_m, B.N_MP))
        self._qs = np.zeros((n_m, B.N_MS))
        sigma_ln = math.log1p(rel_unc)
        model = None
        for j, pre in enumerate(self.member_preloads_n):
            model = TimeDomainModel(stage, quiet_chain, fs_d, offset_mm, float(pre), seed=0)
            p, s = model._p, model._s
            mp = self._mps[j]
            dt = p[MK.P_DT]
            mp[B.M_DT] = dt
            mp[B.M_NSUB] = p[MK.P_NSUB]
            mp[B.M_KH] = p[MK.P_KH]
            mp[B.M_MBDT] = p[MK.P_MB] / dt
            mp[B.M_INVB] = 1.0 / (p[MK.P_MB] / dt + p[MK.P_CH])
            mp[B.M_KC] = p[MK.P_KC]
            mp[B.M_ALPHA] = p[MK.P_ALPHA]
            mp[B.M_NC] = p[MK.P_NC]
            mp[B.M_MSDT] = p[MK.P_M] / dt
            mp[B.M_CS] = p[MK.P_CS]
            mp[B.M_K1] = p[MK.P_K1]
            mp[B.M_K2] = p[MK.P_K2]
            mp[B.M_KS] = p[MK.P_KS]
            mp[B.M_FF] = p[MK.P_FF]
            mp[B.M_VF] = p[MK.P_VF]
            mp[B.M_FST] = p[MK.P_FST]
            mp[B.M_IVST] = p[MK.P_IVST]
            mp[B.M_SST] = p[MK.P_SST]
            mp[B.M_MODE_DT_M] = dt / p[MK.P_MR] if p[MK.P_MR] > 0.0 else 0.0
            mp[B.M_KR] = p[MK.P_KR]
            mp[B.M_CR] = p[MK.P_CR]
            mp[B.M_BASE] = p[MK.P_BASE]
            mp[B.M_LEVER] = p[MK.P_LEVER]
            mp[B.M_XREF] = p[MK.P_XREF]
            mp[B.M_UPREF] = p[MK.P_UPREF]
            mp[B.M_PRELOAD] = pre
            # prior: log-normal about the estimate with the estimate's relative uncertainty
            mp[B.M_PRIOR] = -0.5 * (math.log(max(pre, MIN_MEMBER_PRELOAD_N)
                                             / max(est, MIN_MEMBER_PRELOAD_N)) / sigma_ln) ** 2
            q = self._qs[j]
            q[B.Q_UB] = s[MK.S_UB]
            q[B.Q_VB] = s[MK.S_VB]
            q[B.Q_X0] = s[MK.S_X0]
            q[B.Q_US] = s[MK.S_US]
            q[B.Q_VS] = s[MK.S_VS]
            q[B.Q_UR] = s[MK.S_UR]
            q[B.Q_VR] = s[MK.S_VR]
            q[B.Q_Y] = q[B.Q_XPREV] = 0.0
            q[B.Q_FC] = 1.0
            q[B.Q_SEP_SINCE] = -1.0
            q[B.Q_LL] = mp[B.M_PRIOR]
            q[B.Q_ACTIVE] = 1.0
        assert model is not None  # the ladder always holds the estimate's own member
        mp0 = model._p
        # the hysteresis is the chain's (the same for every member): one copy of its plays
        self._z = np.ascontiguousarray(model._z, dtype=np.float64).copy()
        self._r = np.ascontiguousarray(model._r, dtype=np.float64).copy()
        self._w = np.ascontiguousarray(model._w, dtype=np.float64).copy()
        c = np.zeros(B.N_CFG)
        c[B.C_D] = d
        c[B.C_DLIN] = mp0[MK.P_D]
        c[B.C_LIN] = mp0[MK.P_LIN]
        c[B.C_HREF] = mp0[MK.P_HREF]
        # the stack's creep: its fraction and its lag's coefficient per bank step, 1 − e^(−T/τ)
        c[B.C_GCR] = stage.pzt_creep_fraction
        c[B.C_ACR] = 1.0 - math.exp(-1.0 / (fs_d * stage.pzt_creep_time_s))
        c[B.C_ASENS] = mp0[MK.P_ASENS]
        c[B.C_BSENS] = mp0[MK.P_BSENS]
        c[B.C_LAMBDA] = math.exp(-1.0 / (cfg.bank_memory_s * fs_d))
        provenance = stage_provenance(cfg.stage_path)
        tau_obs = (BANK_OBSERVER_TAU_S[provenance] if cfg.bank_observer_tau_s is None
                   else cfg.bank_observer_tau_s)
        corr_max = (BANK_CORRELATION_MAX_S[provenance] if cfg.bank_correlation_max_s is None
                    else cfg.bank_correlation_max_s)
        self.observer_tau_s, self.correlation_max_s = tau_obs, corr_max
        c[B.C_GAIN] = 0.0 if tau_obs <= 0.0 else min(1.0, 1.0 / (tau_obs * fs_d))
        c[B.C_TAU_MAX] = corr_max * fs_d
        c[B.C_S2_ALPHA] = min(1.0, 1.0 / (cfg.stats_tau_s * fs_d))
        c[B.C_S2_FLOOR] = cfg.noise_floor_um ** 2
        c[B.C_ON] = cfg.bank_onset_probability
        c[B.C_QUIET] = max(1.0, round(cfg.quiet_s * fs_d))
        c[B.C_WARM] = round(cfg.warmup_s * fs_d)
        c[B.C_MAX_EVENT] = max(2.0, round(cfg.max_event_s * fs_d))
        c[B.C_ZERO_DV] = cfg.bank_zero_dv
        c[B.C_WINDOW] = cfg.bank_window
        c[B.C_PRUNE_K] = round(cfg.bank_settle_s * fs_d)
        c[B.C_MIN_GAP] = cfg.bank_min_gap_um
        if context.sensor_range_um is not None:
            lo, hi = context.sensor_range_um
            margin = 0.01 * (hi - lo)
            c[B.C_Y_LOW], c[B.C_Y_HIGH] = lo + margin, hi - margin
        else:
            c[B.C_Y_LOW], c[B.C_Y_HIGH] = -math.inf, math.inf
        self._cfg = c
        st = np.zeros(B.N_ST)
        st[B.S_S2] = 0.1 ** 2
        st[B.S_FIT2] = 0.1 ** 2
        st[B.S_LO], st[B.S_HI] = 0.0, float(n_m - 1)
        st[B.S_MOVED_K] = -1.0
        st[B.S_TAU] = 1.0
        self._st = st
        self.evidence = "calibrated two-body model bank (preload fitted on the run)"
        self._primed = False
        self._next_index: int | None = None
        self._book = EventBook(sample_rate_hz, d)
        self.keep_trace = False
        self.trace: list[np.ndarray] = []
        self._trace_k = 0

    # -- what the console and the record can show --------------------------------------------
    @property
    def preload_fit_n(self) -> float:
        """The preload of the member that explains the run best so far, N."""
        return float(self.member_preloads_n[int(self._st[B.S_BEST])])

    @property
    def separation_probability(self) -> float:
        return float(self._st[B.S_PSEP])

    @property
    def fit_rms_um(self) -> float:
        """RMS innovation of the best member (model + sensor noise), µm."""
        return float(math.sqrt(self._st[B.S_FIT2]))

    @property
    def discarded_alarms(self) -> int:
        return 0

    # -- the contract ------------------------------------------------------------------------
    def _prime(self, y: np.ndarray, v: np.ndarray) -> None:
        """Bring the members to the run's first state.

        A run that does not start at 0 V: the members ride a raised-cosine ramp 0 → V(0)
        (PRIME_S) and a hold of the same length, so they stand where a stage driven there
        would, hysteresis included. The members' outputs are 0 µm at rest at 0 V, as the rig's
        sensor is zeroed there. For a sensor that is not (config.bank_zero_dv > 0) each
        member's output is offset onto the first measured sample and re-zeroed on the mean of
        the measurement while the drive rests at its first voltage. Off by default: at low
        noise the quantiser's error at rest is a fixed fraction of an LSB (0.08 µm on this
        rig's sensor), and taking it for the zero biased the preload fit by a rung.
        """
        # the first sample only: any split of the stream into blocks primes the same way
        v0 = float(v[0])
        y0 = float(y[0])
        if abs(v0) > 1e-9:
            n = max(2, int(PRIME_S * self.step_rate_hz))
            ramp = v0 * 0.5 * (1.0 - np.cos(np.pi * np.arange(1, n + 1) / n))
            seq = np.concatenate([ramp, np.full(n, v0)])
            B.bank_prime(seq, self._cfg, self._mps, self._qs, self._z, self._r, self._w)
        if self.config.bank_zero_dv > 0.0:
            for q in self._qs:
                off = y0 - q[B.Q_Y]
                q[B.Q_OFFSET] = off
                q[B.Q_Y] += off
                q[B.Q_XPREV] += off
        self._st[B.S_ZEROING] = 1.0 if self.config.bank_zero_dv > 0.0 else 0.0
        self._st[B.S_ZERO_N] = 0.0
        self._st[B.S_V_START] = v0
        self._primed = True

    def feed(self, first_sample_index: int, command_v: np.ndarray, displacement_um: np.ndarray,
             amplifier_v: np.ndarray) -> list[SeparationEvent]:
        """Process one block; return the events that became certain (onsets and completions)."""
        y, v = check_block(first_sample_index, self._next_index, command_v, displacement_um,
                           amplifier_v, self.context.amplifier_gain_v_per_v)
        n = y.shape[0]
        self._next_index = first_sample_index + n
        if n == 0:
            return []
        if not self._primed:
            self._prime(y, v)
        n_steps = n // self.decimation + 2
        out = np.zeros((2 * n_steps, B.N_OUT))
        trace = np.zeros((n_steps if self.keep_trace else 0, B.N_TRACE))
        k0 = int(self._st[B.S_K])
        n_out = B.bank_run_block(y, v, self._cfg, self._mps, self._qs, self._z, self._r,
                                 self._w, self._st, out, trace)
        if self.keep_trace:
            done = int(self._st[B.S_K]) - k0
            idx = (k0 + np.arange(done)) % max(1, trace.shape[0])
            self.trace.append(trace[idx].copy())
        return self._to_events(out[:n_out], first_sample_index + n)

    @property
    def events(self) -> list[SeparationEvent]:
        """The completed events, in order."""
        return self._book.events

    def finish(self) -> list[SeparationEvent]:
        """Close an event still open at the end of the stream and return it (completed)."""
        done = self._book.close_open(float(self._st[B.S_EV_LAST]) + 1.0,
                                     float(self._st[B.S_EV_GAP]))
        self._st[B.S_IN_EVENT] = 0.0
        return done

    def _to_events(self, rows: np.ndarray, block_end_index: int) -> list[SeparationEvent]:
        new: list[SeparationEvent] = []
        for row in rows:
            evidence: dict[str, float | str] = {
                "method": "model bank",
                "probability": round(float(row[B.O_PEAK]), 4),
                "preload_fit_n": float(self.member_preloads_n[int(row[B.O_BEST])]),
                "fit_rms_um": round(float(row[B.O_FIT]), 4),
                "alarm_s": self._book.time_of_step(float(row[B.O_ALARM_K]) + 1.0),
            }
            if row[B.O_KIND] == 1.0:
                new.append(self._book.onset(float(row[B.O_START_K]), float(row[B.O_GAP]),
                                            evidence, block_end_index))
            else:
                new.append(self._book.complete(float(row[B.O_START_K]),
                                               float(row[B.O_END_K]) + 1.0,
                                               float(row[B.O_GAP]), evidence, block_end_index))
        return new
