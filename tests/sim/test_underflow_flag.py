"""The stream's underflow flag is per block, and a final load ends a streamed waveform cleanly.

The server in a thread with the linear plant, realtime pace on a fake clock: the whole waveform
falls due at once, so the rig produces its blocks in turns of MAX_BLOCKS_PER_TURN and several
blocks go out together, the one that ran dry among them. No sleeps.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from tests_support import wait_until

from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.interfaces import AiBlock
from sim_device.rig import linear_factory
from sim_device.server import ThreadedRig

BLOCK = 1000


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.t

    def advance(self, dt_s: float) -> None:
        with self._lock:
            self.t += dt_s


def _stream(final: bool) -> tuple[list[AiBlock], dict[str, object], bool]:
    """Play 10 blocks, append 10 more while playing (final or not), return what arrives."""
    clock = FakeClock()
    cfg = RigConfig.model_validate({"sim": {"block_samples": BLOCK, "fifo_blocks": 64},
                                    "watchdog": {"timeout_s": 5.0, "safe_state_max_s": 5.1}})
    with ThreadedRig(cfg, "realtime", plant_factory=linear_factory, clock=clock) as tr, \
            TwinDaq(tr.endpoints, tr.server.config) as daq:
        rate_hz = tr.rig.acq.sample_rate_hz
        daq.load_waveform(np.full(10 * BLOCK, 1.0))
        daq.start()
        if final:
            daq.load_waveform(np.full(10 * BLOCK, 2.0), append=True, final=True)
        else:  # the call a client without the final flag makes
            daq.load_waveform(np.full(10 * BLOCK, 2.0), append=True)
        clock.advance(30 * BLOCK / rate_hz)  # all of it due at once
        wait_until(lambda: tr.server.leases["daq"].last_seen >= clock())
        blocks = list(iter(lambda: daq.read_block(timeout_s=5.0), None))
        return blocks, daq.raw_status(), bool(getattr(daq, "load_marks_final", False))


def test_only_the_block_that_ran_dry_carries_the_underflow_flag() -> None:
    blocks, status, _ = _stream(final=False)
    assert sum(b.n_samples for b in blocks) == 20 * BLOCK
    flagged = [i for i, b in enumerate(blocks) if b.underflow]
    assert flagged == [len(blocks) - 1], f"underflow on blocks {flagged} of {len(blocks)}"
    assert status["underflow"] is True  # the DAQ's state stays sticky


@pytest.mark.timeout(30)
def test_a_final_load_ends_the_streamed_waveform_without_underflow() -> None:
    blocks, status, marks_final = _stream(final=True)
    assert marks_final  # the twin server says so in its hello
    assert sum(b.n_samples for b in blocks) == 20 * BLOCK
    assert not any(b.underflow for b in blocks)
    assert status["underflow"] is False
