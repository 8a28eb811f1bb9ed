"""Block-size invariance and exact snapshot/restore of the time-domain model."""

from __future__ import annotations

import numpy as np
import pytest

from sim_device.model.params import ChainParams, StageParams
from sim_device.model.timedomain import BlockOutput, TimeDomainModel

FIELDS = list(BlockOutput.__dataclass_fields__)


def _drive(n: int, fs: float) -> np.ndarray:
    t = np.arange(n) / fs
    # A square 0/5 V at 200 Hz plus a sine: edges, separation and re-contact at 1 N.
    return np.where(np.sin(2 * np.pi * 200 * t) >= 0, 5.0, 0.0) + 0.3 * np.sin(2 * np.pi * 37 * t)


def _run_in_blocks(stage: StageParams, chain: ChainParams, drive: np.ndarray,
                   block: int) -> BlockOutput:
    m = TimeDomainModel(stage, chain, 100_000.0, 0.0, 1.0, seed=7)
    parts = [m.advance(drive[i:i + block]) for i in range(0, len(drive), block)]
    assert m.samples_done == len(drive)
    return BlockOutput.concatenate(parts)


@pytest.mark.parametrize("block", [1, 7, 1000, 65536])
def test_block_size_gives_bit_identical_samples(stage: StageParams, chain: ChainParams,
                                                block: int) -> None:
    drive = _drive(6000 if block == 1 else 70_000, 100_000.0)
    ref = _run_in_blocks(stage, chain, drive, len(drive))
    got = _run_in_blocks(stage, chain, drive, block)
    assert not ref.contact.all(), "the drive should separate at 1 N (else the test is weak)"
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_snapshot_restore_is_exact(stage: StageParams, chain: ChainParams) -> None:
    drive = _drive(20_000, 100_000.0)
    m = TimeDomainModel(stage, chain, 100_000.0, 3.5, 2.0, seed=3)
    m.advance(drive[:8000])
    snap = m.state_dict()
    first = m.advance(drive[8000:])
    m2 = TimeDomainModel(stage, chain, 100_000.0, 0.0, 0.0, seed=0)
    m2.load_state_dict(snap)
    second = m2.advance(drive[8000:])
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name), err_msg=name)
