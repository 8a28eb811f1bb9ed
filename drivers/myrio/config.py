"""`MyRioConfig`: how to reach the myRIO and what its FPGA personality calls things.

Kept apart from fpga.py (no dependency on drivers.config), so drivers/config.py's `RigConfig` can
hold a `myrio: MyRioConfig` section without an import cycle. docs/myrio-fpga.md documents every
name.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: myRIO-1900 FPGA top-level clock (40 MHz): the sample clock is this divided by SampleTicks.
FPGA_CLOCK_HZ = 40_000_000
#: Chunks a DAQ's waveform queue holds at most (FpgaDaq, the simulated rig): each is a numpy
#: array (about 150 B of bookkeeping on top of its samples), so a client appending tiny chunks
#: cannot exhaust memory below the sample budget (daq.max_queued_samples). Played chunks are
#: dropped, so a stream appended a lead ahead of playback holds a handful.
MAX_QUEUED_CHUNKS = 65_536


class MyRioConfig(BaseModel):
    """How to reach the myRIO and what its FPGA personality calls things (docs/myrio-fpga.md)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(default="daq", min_length=1)
    bitfile: str = Field(default="stagelab_myrio.lvbitx", min_length=1,
                         description="path of the compiled FPGA bitfile (.lvbitx)")
    resource: str = Field(default="rio://172.22.11.2/RIO0", min_length=1,
                          description="NI-RIO resource; 172.22.11.2 is the usual USB-network "
                                      "address (unverified)")
    fpga_clock_hz: int = Field(default=FPGA_CLOCK_HZ, ge=1_000_000, le=200_000_000)
    # FIFO layout fixed by the bitfile: which named channel sits at which interleave position
    ai_order: list[str] = Field(default_factory=lambda: ["ai_sensor", "ai_monitor"],
                                min_length=1, max_length=10)
    ao_order: list[str] = Field(default_factory=lambda: ["ao0"], min_length=1, max_length=6)
    ai_fifo: str = Field(default="AI_FIFO", min_length=1)
    ao_fifo: str = Field(default="AO_FIFO", min_length=1)
    fifo_depth_scans: int = Field(default=65_536, ge=1024, le=16_777_216,
                                  description="host-side DMA buffer per FIFO, scans")
    # registers
    reg_sample_ticks: str = "SampleTicks"
    reg_scan_count: str = "ScanCount"
    reg_start: str = "Start"
    reg_stop: str = "Stop"
    reg_running: str = "Running"
    reg_ao_underflow: str = "AoUnderflow"
    reg_ai_overflow: str = "AiOverflow"
    reg_ai_lost_scans: str = "AiLostScans"
    reg_scans_played: str = "ScansPlayed"
    ai_registers: dict[str, str] = Field(
        default_factory=lambda: {"ai_sensor": "C_AI0", "ai_monitor": "A_AI0"},
        description="single-point AI register per channel")
    ao_registers: dict[str, str] = Field(
        default_factory=lambda: {"ao0": "A_AO0"}, description="single-point AO register per channel")
    safe_ramp_steps: int = Field(default=20, ge=2, le=1000,
                                 description="single-point steps of the safe_stop ramp")

    @model_validator(mode="after")
    def _names(self) -> MyRioConfig:
        for kind, order, regs in (("ai", self.ai_order, self.ai_registers),
                                  ("ao", self.ao_order, self.ao_registers)):
            if len(set(order)) != len(order):
                raise ValueError(f"{kind}_order {order} repeats a channel")
            missing = [c for c in order if c not in regs]
            if missing:
                raise ValueError(f"{kind}_registers lacks a register for {missing}")
        return self

    def register_names(self) -> list[str]:
        return [self.reg_sample_ticks, self.reg_scan_count, self.reg_start, self.reg_stop,
                self.reg_running, self.reg_ao_underflow, self.reg_ai_overflow,
                self.reg_ai_lost_scans, self.reg_scans_played,
                *self.ai_registers.values(), *self.ao_registers.values()]


def sample_ticks(sample_rate_hz: float, fpga_clock_hz: int = FPGA_CLOCK_HZ) -> int:
    """FPGA clock ticks per scan for an exact rate; ValueError naming the neighbours otherwise.

    The FPGA derives the sample clock by counting its own clock: rate = f_clk / ticks, ticks an
    integer. A rate that is not f_clk / integer cannot be played exactly and is refused.
    """
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ValueError(f"sample_rate_hz of {sample_rate_hz:g} is not in range (0, "
                         f"{fpga_clock_hz:g}] Hz")
    ticks_f = fpga_clock_hz / sample_rate_hz
    ticks = round(ticks_f)
    if ticks < 1 or abs(ticks_f - ticks) > 1e-6 * ticks_f:
        lo = fpga_clock_hz / max(math.ceil(ticks_f), 1)
        hi = fpga_clock_hz / max(math.floor(ticks_f), 1)
        raise ValueError(f"sample_rate_hz of {sample_rate_hz:g} is not {fpga_clock_hz:g} Hz / an "
                         f"integer; nearest exact rates {lo:.6g} and {hi:.6g} Hz")
    return int(ticks)
