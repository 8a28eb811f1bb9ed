"""What only the simulated rig needs around a run: settling after a sim step, the scenario in
force while a run plays, and the ground truth for the record. None of it is in the loop: the
truth per sample is a sink (app.run.sinks.SimTruthSink); these are pre- and post-run steps."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from drivers.errors import DeviceError
from drivers.interfaces import AcquisitionConfig

log = logging.getLogger(__name__)


def settle(session: Any, block_samples: int, stall_timeout_s: float, settle_s: float = 0.25,
           rate_hz: float = 20_000.0) -> None:
    """Let the simulated stage settle after sim control moved the bolt or the screw.

    The twin applies a new offset or preload at once, which rings the stage for about 0.1 s (it
    does not happen on hardware, where turning a screw takes seconds). The rig's clock only runs
    while a waveform plays, so play settle_s of 0 V (not recorded).
    """
    daq = session.daq
    daq.configure(AcquisitionConfig(sample_rate_hz=rate_hz, ao_channels=(session.ao_channel,),
                                    ai_channels=tuple(session.ai_channels),
                                    block_samples=block_samples))
    n = int(settle_s * rate_hz)
    daq.load_waveform(np.zeros(n), append=False)
    daq.start(0)
    for _ in range(n // max(1, block_samples) + 4):
        if daq.read_block(timeout_s=stall_timeout_s) is None:
            break


def scenario_before(session: Any) -> dict[str, Any] | None:
    """The scenario in force while the run plays (the record's ground truth), or None."""
    if not session.sim:
        return None
    try:
        return session.sim_scenario()
    except DeviceError as exc:
        log.warning("sim scenario before the run unknown: %s", exc)
        return None


def truth_after(session: Any, scenario: dict[str, Any] | None, link_lost: bool
                ) -> dict[str, Any] | None:
    """The ground truth for the record's sim group at the end of a run (never raises)."""
    if not session.sim:
        return None
    truth: dict[str, Any] | None
    try:
        truth = None if link_lost else session.sim_truth(at_start=scenario)
    except DeviceError as exc:
        truth = {**(scenario or {}), "error": f"ground truth at the end unavailable: {exc.message}"}
    if truth is None:
        truth = {**(scenario or {}),
                 "error": "ground truth at the end unavailable: the rig link was lost"}
    if "true_preload_n" not in truth and "preload_n" in truth:
        truth["true_preload_n"] = truth["preload_n"]
    return truth
