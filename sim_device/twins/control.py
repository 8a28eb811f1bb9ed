"""Sim control: the operator's hands and the fault injector, as a twin with no sockets.

Turn the NSM bolt (offset Δy), tighten the preload screw, unplug the sensor, trip the amplifier,
stall the stream, clear the faults; and report the rig's ground-truth state.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers import wire
from drivers.errors import DeviceError
from sim_device.rig import SimRig

Result = tuple[dict[str, Any], list[np.ndarray]]


class ControlTwin:
    """Device logic of sim control. COMMANDS need the sim-control lease."""

    device = "sim_control"
    COMMANDS = frozenset({"sim.set_offset", "sim.set_preload", "sim.fault"})
    QUERIES = frozenset({"sim.state"})

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig

    def handle(self, name: str, request: wire.Request, arrays: list[np.ndarray]) -> Result:
        rig = self.rig
        if isinstance(request, wire.SimSetOffset):
            rig.set_offset_mm(request.offset_mm)
        elif isinstance(request, wire.SimSetPreload):
            rig.set_preload_n(request.preload_n)
        elif isinstance(request, wire.SimFault):
            rig.inject_fault(request.kind)
        elif not isinstance(request, wire.SimState):
            raise DeviceError(self.device, name, f"{name} is not a sim-control request",
                              code=wire.E_UNKNOWN)
        return rig.state(), []
