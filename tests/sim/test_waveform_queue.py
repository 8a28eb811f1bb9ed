"""The simulated rig's DAQ keeps a streamed waveform as a queue of chunks, in bounded memory.

`daq.max_queued_samples` is a budget on samples loaded but not yet played, not on the
waveform's length (it once was: a 10-minute square at 50 kS/s aborted at 6 min 39 s with
"total samples of 2.0046e+07 is not in range [1, 2e+07]"). Played chunks are dropped; appends
never copy what is queued; a new (non-append) load replaces the queue.

- SimRig on its own: 10 000 chunks appended while playing, a handful held at any time;
- a load over the budget is refused naming the queued samples, the budget and what to do;
- start(i) resumes at an index still queued and refuses one already dropped;
- over the wire (ThreadedRig, fast pace, TwinDaq): a stream of 10× the budget ends `complete`,
  `daq.status` says what is queued.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.config import RigConfig
from drivers.daq_twin import CREDIT_WINDOW_BLOCKS, TwinDaq
from drivers.errors import LimitError
from drivers.interfaces import AcquisitionConfig
from sim_device.rig import SimRig, linear_factory
from sim_device.server import ThreadedRig

pytestmark = pytest.mark.timeout(120)
AO_LSB_V = 5.0 / 4095


def _config(budget: int, block: int = 500) -> RigConfig:
    return RigConfig.model_validate({"daq": {"max_queued_samples": budget},
                                     "sim": {"plant": "linear", "block_samples": block}})


def _ramp(first: int, n: int) -> np.ndarray:
    """A sawtooth over 0-4 V keyed by waveform index, so every sample's place can be checked."""
    return (np.arange(first, first + n) % 4000) * 1e-3


def _codes(v: np.ndarray) -> np.ndarray:
    return np.rint(v / AO_LSB_V).astype(np.uint16)


def test_the_old_name_is_still_taken_as_the_queue_budget() -> None:
    cfg = RigConfig.model_validate({"daq": {"max_waveform_samples": 5000}})
    assert cfg.daq.max_queued_samples == 5000


def test_ten_thousand_appended_chunks_play_in_a_bounded_queue() -> None:
    budget, chunk, lead, n_chunks = 2000, 20, 1500, 10_000
    total = chunk * n_chunks  # 200 000 samples: 100 × the queue budget
    rig = SimRig(_config(budget), linear_factory)
    rig.load_waveform(_ramp(0, chunk))
    loaded = chunk
    while loaded < lead:
        rig.load_waveform(_ramp(loaded, chunk), append=True)
        loaded += chunk
    rig.start(0)
    played, firsts = [], []
    most_samples = most_chunks = 0
    while rig.playing:
        blk = rig.advance_block()
        rig.outbox.clear()
        if blk.n_samples:
            firsts.append(blk.first_sample_index)
            played.append(blk.ao_codes[:, 0].copy())
        while loaded < total and rig.remaining_samples() < lead:
            last = loaded + chunk >= total
            rig.load_waveform(_ramp(loaded, chunk), append=True)
            rig.mark_final(last)
            loaded += chunk
            q = rig.queue_state()
            assert q["samples"] <= budget and q["end_sample_index"] == loaded, q
            most_samples, most_chunks = max(most_samples, q["samples"]), max(most_chunks,
                                                                              q["chunks"])
    assert blk.end and blk.reason == "complete" and not rig.underflow
    assert firsts == list(range(0, total, 500))
    np.testing.assert_array_equal(np.concatenate(played), _codes(_ramp(0, total)))
    # the queue held the lead and the chunk playing, never the run: played chunks were dropped
    assert most_samples <= lead + chunk, most_samples
    assert most_chunks <= lead // chunk + 2, most_chunks
    q = rig.queue_state()
    assert q["chunks"] == 1 and q["first_sample_index"] == total - chunk  # only the last kept
    assert rig.samples_played == total


def test_a_load_over_the_queue_budget_is_refused_with_the_reason() -> None:
    rig = SimRig(_config(2000), linear_factory)
    with pytest.raises(LimitError, match=r"0 samples queued \(loaded, not yet played\) \+ 2001 "
                       r"in this load exceed the queue budget of 2000 samples "
                       r"\(daq.max_queued_samples\): stream a long waveform a lead ahead"):
        rig.load_waveform(np.full(2001, 1.0))
    rig.load_waveform(np.full(1500, 1.0))
    with pytest.raises(LimitError, match=r"1500 samples queued .* \+ 600 in this load exceed"):
        rig.load_waveform(np.full(600, 1.0), append=True)
    assert rig.queue_state()["samples"] == 1500  # refused: nothing loaded
    rig.start(0)
    rig.advance_block()
    rig.advance_block()  # 1000 played: the chunk playing still counts whole
    with pytest.raises(LimitError, match="1500 samples queued"):
        rig.load_waveform(np.full(600, 1.0), append=True)
    rig.load_waveform(np.full(500, 1.0), append=True)


def test_resume_at_a_queued_index_and_refusal_at_a_dropped_one() -> None:
    rig = SimRig(_config(5000), linear_factory)
    rig.load_waveform(_ramp(0, 1000))
    rig.load_waveform(_ramp(1000, 1000), append=True)
    rig.start(0)
    for _ in range(3):  # 1500 played: the first chunk [0, 1000) is dropped
        rig.advance_block()
    rig.stop()
    assert rig.queue_state()["first_sample_index"] == 1000
    with pytest.raises(LimitError, match=r"start_sample_index 400 was played and dropped from "
                       r"the waveform queue, which holds samples 1000..1999 .* load the "
                       r"waveform again"):
        rig.start(400)
    rig.start(1200)  # still queued: a resume plays on from there
    assert rig.remaining_samples() == 800
    blocks = []
    while rig.playing:
        blocks.append(rig.advance_block())
    assert [b.first_sample_index for b in blocks] == [1200, 1700]
    np.testing.assert_array_equal(np.concatenate([b.ao_codes[:, 0] for b in blocks]),
                                  _codes(_ramp(1200, 800)))
    # a waveform loaded whole stays whole once played: it may be started again anywhere in it
    rig.load_waveform(_ramp(0, 3000))
    rig.start(0)
    while rig.playing:
        rig.advance_block()
    rig.start(2500)
    assert rig.advance_block().first_sample_index == 2500


def test_a_new_load_replaces_the_queue() -> None:
    rig = SimRig(_config(5000), linear_factory)
    rig.load_waveform(_ramp(0, 1000))
    rig.load_waveform(_ramp(1000, 500), append=True)
    assert rig.load_waveform(np.full(300, 2.0)) == 300
    assert rig.queue_state() == {"first_sample_index": 0, "end_sample_index": 300,
                                 "samples": 300, "chunks": 1, "budget_samples": 5000}


def test_a_stream_of_ten_times_the_budget_completes_over_the_wire() -> None:
    block = 500
    # the fast-paced rig runs ahead of the reader by up to the credit window: the lead covers it
    lead = CREDIT_WINDOW_BLOCKS * block + 4000
    chunk, budget = 4000, 30_000
    total = 10 * budget
    cfg = _config(budget, block)
    with ThreadedRig(cfg, "fast", plant_factory=linear_factory) as tr, \
            TwinDaq(tr.endpoints, cfg, timeout_s=5.0) as daq:
        daq.configure(AcquisitionConfig(100_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), block))
        daq.load_waveform(_ramp(0, lead))
        loaded = lead
        daq.start()
        n, firsts, most_queued = 0, [], 0
        played = []
        while (b := daq.read_block(timeout_s=5.0)) is not None:
            if b.n_samples:
                firsts.append(b.first_sample_index)
                assert b.ao_v is not None
                played.append(b.ao_v[:, 0])
            n += b.n_samples
            acquired = b.first_sample_index + b.n_samples
            if loaded < total and loaded - acquired < lead:
                k = min(chunk, total - loaded)
                daq.load_waveform(_ramp(loaded, k), append=True, final=loaded + k >= total)
                loaded += k
                q = daq.raw_status()["queue"]
                most_queued = max(most_queued, q["samples"])
                assert q["samples"] <= budget and q["end_sample_index"] == loaded, q
        assert n == total and daq.lost_samples == 0
        assert daq.end_reason == "complete", daq.end_reason
        assert firsts == list(range(0, total, block))
        np.testing.assert_allclose(np.concatenate(played), _codes(_ramp(0, total)) * AO_LSB_V,
                                   atol=1e-9)
        st = daq.raw_status()
        assert not st["underflow"] and st["queue"]["chunks"] == 1, st
    # the lead ahead and the chunk playing (the first is the lead itself), never the run
    assert most_queued <= 2 * lead + chunk, most_queued
