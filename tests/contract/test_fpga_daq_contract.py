"""The Daq contract (tests/contract/test_daq_contract.py's DaqContract) run against FpgaDaq on the
software FPGA of drivers/myrio/emulator.py with a linear-stage plant (PZT = AO × 20, monitor =
PZT / 30, sensor = 2.12 µm/V × PZT / 50 µm/V), directly and through the myRIO service with the
host's TwinDaq. NO myRIO IS HERE: this shows FpgaDaq and the service behave as every other Daq
backend over the documented FPGA interface, not that a real bitfile does."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from test_daq_contract import DaqContract

from drivers.config import RigConfig
from drivers.interfaces import AcquisitionConfig
from drivers.myrio.emulator import EmulatedFpga, emulated_nifpga, linear_stage_plant
from drivers.myrio.fpga import FpgaDaq, MyRioConfig


class TestFpgaDaqOnEmulatedFpga(DaqContract):
    @pytest.fixture
    def daq(self) -> Iterator[FpgaDaq]:
        config = RigConfig()
        myrio = MyRioConfig()
        fpga = EmulatedFpga(myrio, linear_stage_plant(gain_v_per_v=config.amplifier.gain_v_per_v,
                                                      monitor_ratio=config.amplifier.monitor_ratio))
        d = FpgaDaq(myrio, config.daq, hal=config.hal, nifpga_module=emulated_nifpga(fpga),
                    sleep=lambda s: None)
        d.connect()
        d.configure(AcquisitionConfig(100_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 2000))
        yield d
        d.close()


class TestTwinDaqThroughTheMyRioService(DaqContract):
    """The host's unchanged TwinDaq -> ZeroMQ -> DaqService (the myRIO service, in a thread) ->
    FpgaDaq -> emulated FPGA: the hardware path is the twin's protocol at another address."""

    @pytest.fixture
    def daq(self) -> Iterator[object]:
        import threading

        from drivers.config import EndpointsConfig
        from drivers.daq_twin import TwinDaq
        from drivers.myrio.service import DaqService

        config = RigConfig()
        myrio = MyRioConfig()
        fpga = EmulatedFpga(myrio, linear_stage_plant(gain_v_per_v=config.amplifier.gain_v_per_v,
                                                      monitor_ratio=config.amplifier.monitor_ratio))
        backend = FpgaDaq(myrio, config.daq, hal=config.hal,
                          nifpga_module=emulated_nifpga(fpga), sleep=lambda s: None)
        service = DaqService(backend, config, random_ports=True)
        ports = service.bind()
        thread = threading.Thread(target=service.serve, daemon=True)
        thread.start()
        client = TwinDaq(EndpointsConfig(daq_port=ports["daq"], daq_stream_port=ports["daq_stream"]),
                         config, timeout_s=5.0)
        try:
            client.connect()
            yield client
            client.close()
        finally:
            service.request_stop()
            thread.join(5.0)
            assert not thread.is_alive(), "the service did not stop within 5 s"
            service.close()
