"""Live subscribers given to RunEngine.start see every block from the very first sample."""

from __future__ import annotations

import itertools
from pathlib import Path

from engine_fakes import ScriptedDetector, make_fake_rig, simple_analyzer

from app.engine import LiveBlock, RunEngine
from app.protocols import Staircase


def test_subscribers_passed_to_start_see_every_sample_once(tmp_path: Path) -> None:
    rig = make_fake_rig(um_per_v=2.0)
    clock = itertools.count()
    eng = RunEngine(rig.session, tmp_path, analysis_factory=simple_analyzer, block_samples=500,
                    detector_factory=lambda rate, ctx: ScriptedDetector(rate, None),
                    clock=lambda: next(clock) * 0.001)
    proto = Staircase(dwell_s=0.01, step_ramp_s=0.001, sample_rate_hz=20_000)
    n = proto.compile(proto.sample_rate_hz).n_samples
    blocks: list[LiveBlock] = []
    res = eng.start(proto, subscribers=[blocks.append]).wait(30)
    assert res.status == "complete"
    assert blocks and blocks[0].first_sample_index == 0
    starts = [b.first_sample_index for b in blocks]
    lengths = [len(b.time_s) for b in blocks]
    # contiguous, no gap, no duplicate, and the whole run
    assert all(s + k == nxt for s, k, nxt in zip(starts, lengths, starts[1:], strict=False))
    assert sum(lengths) == n
