"""The DAQ twin: the myRIO-1900's request logic over a SimRig, no sockets.

``handle(name, request, arrays) -> (result, arrays)`` validates a request against the device's
limits and state machine and acts on the rig; refusals raise drivers.errors exceptions whose
``code`` the server sends back in an ``error`` reply. The AI stream itself (blocks, credit) is the
server's business; this twin only starts, stops and reports.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers import wire
from drivers.errors import DeviceError, LimitError
from drivers.interfaces import AcquisitionConfig
from sim_device.rig import SimRig

Result = tuple[dict[str, Any], list[np.ndarray]]


class DaqTwin:
    """Device logic of the DAQ. COMMANDS need the control lease; the rest may be watched."""

    device = "daq"
    COMMANDS = frozenset({"daq.configure", "daq.write_ao", "daq.load_waveform", "daq.start",
                          "daq.stop", "daq.safe_stop"})
    QUERIES = frozenset({"daq.range", "daq.read_ai", "daq.status"})

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig

    def handle(self, name: str, request: wire.Request, arrays: list[np.ndarray]) -> Result:
        """Act on one decoded request; raise DeviceError (with a code) to refuse it."""
        rig = self.rig
        if isinstance(request, wire.DaqRange):
            r = (rig.ai_channel_range(request.channel) if request.direction == "ai"
                 else rig.ao_channel_range(request.channel))
            return {"low_v": r.low_v, "high_v": r.high_v, "bits": r.bits}, []
        if isinstance(request, wire.DaqConfigure):
            rig.configure(AcquisitionConfig(request.sample_rate_hz, request.ao_channels,
                                            request.ai_channels, request.block_samples))
            return self._config_result(), []
        if isinstance(request, wire.DaqReadAi):
            return {"voltage_v": rig.read_ai_v(request.channel)}, []
        if isinstance(request, wire.DaqWriteAo):
            rig.write_ao_v(request.channel, request.voltage_v)
            return {"ao_v": rig.ao_v()}, []
        if isinstance(request, wire.DaqLoadWaveform):
            if len(arrays) != 1:
                raise LimitError(self.device, "load_waveform", f"expected 1 array frame, got {len(arrays)}")
            arr = arrays[0]
            if arr.dtype != np.float64:
                raise LimitError(self.device, "load_waveform", f"waveform dtype {arr.dtype.str} "
                                 "refused, send <f8 volts")
            # total_samples: one past the last waveform index loaded (played chunks are
            # dropped, so this is not what the rig holds: daq.status says that, `queue`)
            total = rig.load_waveform(arr, append=request.append)
            return {"total_samples": total}, []
        if isinstance(request, wire.DaqStart):
            rig.start(request.start_sample_index)
            return {"total_samples": rig.remaining_samples()}, []
        if isinstance(request, wire.DaqStop):
            rig.stop("stopped")
            return {"ao_v": rig.ao_v()}, []
        if isinstance(request, wire.DaqSafeStop):
            rig.safe_stop(request.ramp_s)
            return {"ao_v": rig.ao_v()}, []
        if isinstance(request, wire.DaqStatus):
            return self.status(), []
        raise DeviceError(self.device, name, f"{name} is not a DAQ request", code=wire.E_UNKNOWN)

    def _config_result(self) -> dict[str, Any]:
        acq = self.rig.acq
        return {"sample_rate_hz": acq.sample_rate_hz, "ao_channels": list(acq.ao_channels),
                "ai_channels": list(acq.ai_channels), "block_samples": acq.block_samples}

    def status(self) -> dict[str, Any]:
        rig = self.rig
        return {"running": rig.playing, "samples_played": rig.samples_played,
                "samples_acquired": rig.samples_acquired, "underflow": rig.underflow,
                "overflow": False, "ao_v": rig.ao_v(), "config": self._config_result(),
                "watchdog": rig.state()["watchdog"],
                # the waveform queue: samples loaded and not yet played, within the budget
                "queue": rig.queue_state()}
