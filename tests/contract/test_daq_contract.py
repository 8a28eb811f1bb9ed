"""One contract for the Daq interface, run against every backend: the twin client over real
sockets to the simulated rig in another process (real model), and the in-process FakeDaq."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from fakes import FakeDaq

from drivers.config import RigConfig
from drivers.daq_twin import TwinDaq
from drivers.errors import DeviceError, LimitError
from drivers.interfaces import AcquisitionConfig, Daq
from sim_device.server import EmbeddedRig, start_embedded

WAVE_AO_V = np.concatenate([np.linspace(0.0, 2.5, 7_000), np.full(3_500, 2.5)])


class DaqContract:
    """Behaviour every Daq backend must show. Subclasses provide the `daq` fixture."""

    def test_is_a_daq(self, daq: Daq) -> None:
        assert isinstance(daq, Daq)

    def test_ranges_are_the_myrio_connectors(self, daq: Daq) -> None:
        assert (daq.ai_range("ai_sensor").low_v, daq.ai_range("ai_sensor").high_v) == (-10.0, 10.0)
        assert (daq.ai_range("ai_monitor").low_v, daq.ai_range("ai_monitor").high_v) == (0.0, 5.0)
        assert daq.ao_range("ao0").bits == 12 and daq.ao_range("ao0").high_v == 5.0

    def test_refuses_what_the_device_cannot_do(self, daq: Daq) -> None:
        with pytest.raises(LimitError, match="not in range"):
            daq.configure(AcquisitionConfig(300_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 1000))
        with pytest.raises(LimitError, match="not in range"):
            daq.write_ao_v("ao0", 5.5)
        with pytest.raises(LimitError):
            daq.load_waveform(np.array([0.0, -0.5]))
        with pytest.raises(DeviceError):
            daq.write_ao_v("ao7", 1.0)

    def test_single_point_write_then_read(self, daq: Daq) -> None:
        daq.write_ao_v("ao0", 2.5)  # 50 V at the PZT
        assert daq.read_ai_v("ai_monitor") == pytest.approx(50.0 / 30.0, abs=0.01)
        assert 1.0 < daq.read_ai_v("ai_sensor") < 9.0
        assert daq.status().ao_v["ao0"] == pytest.approx(2.5, abs=5.0 / 4095)

    def test_waveform_plays_hardware_timed_and_streams_every_sample(self, daq: Daq) -> None:
        daq.configure(AcquisitionConfig(100_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 1000))
        daq.load_waveform(WAVE_AO_V[:5000])
        daq.load_waveform(WAVE_AO_V[5000:], append=True)
        daq.start()
        blocks = []
        while (blk := daq.read_block(timeout_s=5.0)) is not None:
            blocks.append(blk)
        assert daq.read_block(timeout_s=0.1) is None
        assert [b.seq for b in blocks] == list(range(len(blocks)))
        assert [b.first_sample_index for b in blocks] == list(range(0, WAVE_AO_V.size, 1000))
        assert all(b.lost_samples == 0 and b.channels == ("ai_sensor", "ai_monitor") for b in blocks)
        ao = np.concatenate([b.ao_v[:, 0] for b in blocks if b.ao_v is not None])
        np.testing.assert_allclose(ao, WAVE_AO_V, atol=5.0 / 4095 / 2 + 1e-12)
        mon = np.concatenate([b.channel("ai_monitor") for b in blocks])
        assert mon[-1] == pytest.approx(50.0 / 30.0, abs=0.01)
        st = daq.status()
        assert not st.running and st.samples_played == WAVE_AO_V.size

    def test_stop_holds_and_safe_stop_ramps_to_zero(self, daq: Daq) -> None:
        daq.load_waveform(np.full(200_000, 2.0))
        daq.start()
        first = daq.read_block(timeout_s=5.0)
        assert first is not None and first.first_sample_index == 0
        daq.stop()
        assert daq.status().ao_v["ao0"] == pytest.approx(2.0, abs=0.002)
        daq.safe_stop(ramp_s=0.01)
        st = daq.status()
        assert not st.running and st.ao_v["ao0"] == 0.0


class TestTwinDaq(DaqContract):
    @pytest.fixture(scope="class")
    def rig(self) -> Iterator[EmbeddedRig]:
        with start_embedded(RigConfig(), "fast") as rig:
            yield rig

    @pytest.fixture
    def daq(self, rig: EmbeddedRig) -> Iterator[TwinDaq]:
        with TwinDaq(rig.endpoints, rig.config) as d:
            yield d
            d.configure(AcquisitionConfig(100_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 2000))


class TestFakeDaq(DaqContract):
    @pytest.fixture
    def daq(self) -> Iterator[FakeDaq]:
        d = FakeDaq(real_model=False)
        d.connect()
        yield d
        d.close()
