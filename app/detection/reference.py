"""The calibrated model with the contact held closed: what the stage would do if it never left.

Evidence for the detector: the calibrated lumped model (sim_device.model, parameters from
configs/stage.toml, written by `stagelab model calibrate` from the measured tables), driven by
the MEASURED amplifier voltage, with the stack/stage contact made bilateral (it may pull). While
the real stage is in contact it moves as this reference does (up to calibration and preload
errors, which an observer absorbs); once it leaves the stack it follows its own free dynamics and
the measured output departs from the reference.

It uses the calibrated parameters and the preload ESTIMATE (torque tool) — never the simulated
rig's ground truth. The parameters are the model's own parameter vector (a TimeDomainModel built
at the detector's decimated rate, indices from sim_device.model.kernel), and the equations are
the model's own: app/detection/kernel.py's reference_step calls the model kernel's
`pi_free_stroke` and `contact_substep` with `held=True` (the contact spring may pull:
F_c = k_c·δ + k_c·α·|δ|·δ̇, δ = u_b + x0 − u_s). tests/detection/test_on_the_model.py checks that
the reference tracks the model sample for sample while in contact.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.detection import kernel as K

#: The reference's parameters, by the name of the model's parameter-vector index
#: (sim_device/model/kernel.py P_*) they are copied from, into this module's layout (kernel R_*).
_FROM_MODEL = {
    "P_DT": K.R_DT, "P_NSUB": K.R_NSUB, "P_D": K.R_D, "P_LIN": K.R_LIN, "P_HREF": K.R_HREF,
    "P_KH": K.R_KH, "P_MB": K.R_MB, "P_CH": K.R_CH, "P_KC": K.R_KC, "P_NC": K.R_NC, "P_ALPHA": K.R_ALPHA,
    "P_M": K.R_M, "P_CS": K.R_CS, "P_K1": K.R_K1, "P_K2": K.R_K2, "P_KS": K.R_KS,
    "P_FF": K.R_FF, "P_VF": K.R_VF, "P_FST": K.R_FST, "P_IVST": K.R_IVST, "P_SST": K.R_SST, "P_BASE": K.R_BASE, "P_LEVER": K.R_LEVER,
    "P_XREF": K.R_XREF, "P_ASENS": K.R_ASENS, "P_BSENS": K.R_BSENS,
}
_STATE_FROM_MODEL = {"S_UB": K.Q_UB, "S_VB": K.Q_VB, "S_US": K.Q_US, "S_VS": K.Q_VS,
                     "S_X0": K.Q_X0}


class HeldContactReference:
    """The reference's parameter vector, state and hysteresis, taken from the model itself.

    step_rate_hz: the rate it is stepped at (the detector's decimated rate), Hz.
    offset_mm: Δy; preload_n: the preload ESTIMATE, N.
    """

    def __init__(self, stage: Any, chain: Any, step_rate_hz: float, offset_mm: float,
                 preload_n: float):
        from sim_device.model import kernel as model_kernel
        from sim_device.model.timedomain import TimeDomainModel

        missing = [n for n in (*_FROM_MODEL, *_STATE_FROM_MODEL) if not hasattr(model_kernel, n)]
        if missing:
            raise ValueError(f"the model's kernel layout changed (no {', '.join(missing)}): the "
                             "held-contact reference mirrors an older one")
        model = TimeDomainModel(stage, chain, step_rate_hz, offset_mm, preload_n, seed=0)
        # The model's own parameter vector and rest state at the preload's operating point.
        self.params = np.zeros(K.N_RPAR)
        for name, mine in _FROM_MODEL.items():
            self.params[mine] = model._p[getattr(model_kernel, name)]
        # An output mode (StageParams.output_mode_*) rides on the stage here as a rigid mass:
        # the reference has no state for it (the bank, the default method, integrates it).
        self.params[K.R_M] += model._p[model_kernel.P_MR]
        # the whole state vector reference_step writes (mechanics, sensor, shadow PZT, filter)
        self.state = np.zeros(K.N_REF_STATE)
        for name, mine in _STATE_FROM_MODEL.items():
            self.state[mine] = model._s[getattr(model_kernel, name)]
        self.state[K.Q_Y] = (self.params[K.R_LEVER]
                             * (self.state[K.Q_US] - self.params[K.R_XREF]) * 1e6)
        self.state[K.Q_XPREV] = self.state[K.Q_Y]
        self.state[K.Q_SUP] = self.state[K.Q_UB]
        end = self.state[K.Q_UB] + self.state[K.Q_X0]  # the stack's end
        pzt_um = self.params[K.R_LEVER] * (end - self.params[K.R_XREF]) * 1e6
        self.state[K.Q_PY] = self.state[K.Q_PXPREV] = pzt_um  # the PZT end through the filter
        self.plays = np.ascontiguousarray(model._z, dtype=np.float64).copy()
        self.thresholds_v = np.ascontiguousarray(model._r, dtype=np.float64).copy()
        self.weights = np.ascontiguousarray(model._w, dtype=np.float64).copy()


def load_reference(step_rate_hz: float, offset_mm: float, preload_n: float,
                   stage_path: str | None = None) -> HeldContactReference:
    """Build the reference from configs/stage.toml (or stage_path)."""
    from sim_device.model.params import load_model_params

    stage, chain = load_model_params(stage_path)
    return HeldContactReference(stage, chain, step_rate_hz, offset_mm, preload_n)
