"""Property tests (hypothesis): no NaN or runaway for admissible inputs; any block split is exact."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from sim_device.model.params import ChainParams, StageParams, load_model_params
from sim_device.model.timedomain import BlockOutput, TimeDomainModel

STAGE, CHAIN = load_model_params()
FS = 100_000.0


def _drive(kind: int, level_v: float, freq_hz: float, n: int) -> np.ndarray:
    t = np.arange(n) / FS
    if kind == 0:
        return np.full(n, level_v)
    if kind == 1:
        return level_v * (np.sin(2 * np.pi * freq_hz * t) >= 0)
    if kind == 2:
        return level_v * np.sin(2 * np.pi * freq_hz * t)
    rng = np.random.default_rng(int(freq_hz))  # seeded: a rough broadband drive
    return level_v * rng.uniform(-1.0, 1.0, n)


def _bound_um(stage: StageParams, chain: ChainParams) -> float:
    # Energy bound: the full free stroke at the rail, doubled for dynamic overshoot, through the
    # lever, plus the largest preload deflection — a generous "no runaway" envelope.
    x0 = stage.pzt_free_stroke_um_per_v * max(abs(chain.output_low_v), chain.output_high_v)
    return stage.lever_ratio * (2.0 * x0 + stage.max_preload_n / stage.stage_linear_stiffness_n_per_um[0])


@given(
    kind=st.integers(0, 3),
    level_v=st.floats(-10.0, 10.0),
    freq_hz=st.floats(1.0, 5000.0),
    offset_mm=st.floats(0.0, 7.0),
    preload_n=st.floats(0.0, 50.0),
    rate_hz=st.sampled_from([20_000.0, 100_000.0, 345_000.0, 500_000.0]),
)
def test_no_nan_no_runaway_limits_hold(kind: int, level_v: float, freq_hz: float,
                                       offset_mm: float, preload_n: float,
                                       rate_hz: float) -> None:
    m = TimeDomainModel(STAGE, CHAIN, rate_hz, offset_mm, preload_n, seed=1)
    out = m.advance(_drive(kind, level_v, freq_hz, 4000))
    for name in BlockOutput.__dataclass_fields__:
        assert np.all(np.isfinite(getattr(out, name))), name
    assert np.all(out.contact_force_n >= 0.0)
    assert np.all(out.amplifier_v >= CHAIN.output_low_v - 1e-9)
    assert np.all(out.amplifier_v <= CHAIN.output_high_v + 1e-9)
    assert np.all(np.abs(out.amplifier_current_a) <= CHAIN.current_limit_a * (1 + 1e-9))
    assert np.max(np.abs(out.displacement_um)) < _bound_um(STAGE, CHAIN)


@given(
    cuts=st.lists(st.integers(1, 2999), min_size=1, max_size=6, unique=True),
    preload_n=st.floats(0.0, 12.0),
    change_at=st.integers(0, 2999),
)
def test_any_block_split_gives_identical_samples(cuts: list[int], preload_n: float,
                                                 change_at: int) -> None:
    drive = _drive(1, 5.0, 180.0, 3000)

    def run(bounds: list[int]) -> BlockOutput:
        m = TimeDomainModel(STAGE, CHAIN, FS, 1.0, preload_n, seed=9)
        parts = []
        edges = [0, *bounds, len(drive)]
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            # An operator action at a fixed sample: the split must not change when it applies.
            if a <= change_at < b:
                parts.append(m.advance(drive[a:change_at]))
                m.set_preload_n(preload_n + 1.0)
                parts.append(m.advance(drive[change_at:b]))
            else:
                parts.append(m.advance(drive[a:b]))
        return BlockOutput.concatenate(parts)

    whole = run([])
    split = run(sorted(cuts))
    for name in BlockOutput.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(split, name), getattr(whole, name))
