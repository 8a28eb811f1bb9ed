"""The acquisition loop of one run: load the waveform in chunks, play it, pass every block on.

It knows the DAQ, the amplifier and the sensor conversion, and hands each block to a SinkSet; it
knows no sink by name. It returns when the waveform has played, and raises Stop (a decision:
abort, over-range, trip, stall, gap), SinkFailed (a required sink failed) or whatever a device
or a part raised — the engine then has the supervisor bring the rig to the safe state.

Memory is bounded by the lead and the block size, never by the run's length: the waveform is
generated from the compiled protocol's pieces just before it is loaded (`CompiledProtocol.samples`)
and every block is passed through the sinks once and dropped.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from app.protocols import CompiledProtocol
from app.run.sinks import RunContext, SinkSet
from app.run.types import Block, Stop
from drivers.errors import StreamError, StreamStalled
from drivers.interfaces import AcquisitionConfig, AiBlock

log = logging.getLogger(__name__)

#: Blocks a DAQ may play ahead of the reader (the twin's fast-pace credit window is 16).
RUN_AHEAD_BLOCKS = 24
#: Longest single wait for a block, s: the loop reports progress (the lease) between waits.
READ_SLICE_S = 0.1


class AcquisitionLoop:
    """The streaming loop of one run (worker thread only).

    handle: the RunHandle (abort and pause flags, progress). settings: the engine (block size,
    timeouts, lead, policies, clock). progress: called on every turn (the supervisor's lease).
    """

    def __init__(self, handle: Any, compiled: CompiledProtocol, sinks: SinkSet,
                 ctx: RunContext, *, ao_low_v: float, ao_high_v: float,
                 progress: Callable[[], None], poll_record: Callable[[], None]) -> None:
        self.h = handle
        self.eng = handle.engine
        self.s = handle.engine.session
        self.c = compiled
        self.sinks = sinks
        self.ctx = ctx
        self.ao_low_v, self.ao_high_v = ao_low_v, ao_high_v
        self.report_progress = progress
        self.poll_record = poll_record
        self.rate = compiled.sample_rate_hz
        self.n = compiled.n_samples
        self.gain = self.s.gain_v_per_v()
        self.acquired = 0  # next sample index expected from the DAQ
        self.loaded = 0  # AO samples loaded so far (waveform index)
        self.limit = self.n  # load no further than this (a segment boundary when pausing)
        self.last_seq: int | None = None
        self.last_command_v = 0.0
        self._next_amp_poll = 0.0
        self._t_run0 = self.eng.clock()
        self._paused_s = 0.0
        self.gap_samples = 0
        self.link_lost = False
        self.started = False  # the DAQ was told to play (the safe stop matters from here)
        # A DAQ that takes load_waveform(final=True) (the twin and the myRIO service say so in
        # their hello) ends a streamed waveform at its final load as "complete" and flags an
        # underflow only on the block that really ran dry; with any other the loop tells the two
        # apart itself.
        self.final_aware = bool(self.s.daq.load_marks_final)
        self._final_at = -1  # `loaded` when the last load was marked final

    # -- AO loading -------------------------------------------------------------------------

    def _lead(self) -> int:
        """AO samples kept loaded ahead of acquisition.

        At least `lead_s` of samples and more than the blocks a fast-paced twin may run ahead on
        credit (RUN_AHEAD_BLOCKS), so playback never reaches the end of the loaded part unless
        the engine means it to (a pause at a segment boundary).
        """
        return max(int(self.eng.lead_s * self.rate), RUN_AHEAD_BLOCKS * self.eng.block_samples)

    def ao_chunk(self, start: int, end: int) -> np.ndarray:
        """AO volts for waveform samples [start, end): PZT V / amplifier gain.

        The whole waveform's range was checked against the AO range before the run; the clip
        only removes rounding.
        """
        return np.clip(self.c.samples(start, end) / self.gain, self.ao_low_v, self.ao_high_v)

    def _load(self, start: int, end: int, append: bool) -> None:
        """Load waveform samples [start, end); marked final when loading stops there (the limit:
        the end or a pause boundary)."""
        final = self.final_aware and end >= self.limit
        chunk = self.ao_chunk(start, end)
        self.report_progress()
        self.s.daq.load_waveform(chunk, append=append, final=final)
        self.report_progress()
        self._final_at = end if final else -1
        self.loaded = end

    def _load_more(self) -> None:
        target = min(self.limit, self.acquired + 2 * self._lead())
        if self.loaded < target and self.loaded - self.acquired < self._lead():
            self._load(self.loaded, target, append=True)

    def _start_at(self, index: int) -> None:
        """Load up to the lead and start playing at waveform index `index` (start or resume).

        Waveform indices count from the first (non-append) load; a resume appends the next part
        and starts there (the DAQ seeks to start_sample_index in the loaded waveform).
        """
        self.acquired = index
        self.ctx.acquired = index
        self.last_seq = None  # the DAQ restarts its block sequence at every start
        self.limit = self._limit_for_pause() if self.h._pause.is_set() else self.n
        if self.limit <= index:  # pause asked right at this boundary: play the next segment
            self.limit = self.c.next_boundary(index + 1)
        end = min(self.limit, index + 2 * self._lead())
        if index == 0:
            self._load(0, end, append=False)
        elif end > self.loaded:
            self._load(self.loaded, end, append=True)
        self.started = True
        self.s.daq.start(start_sample_index=index)

    def _limit_for_pause(self) -> int:
        at = max(self.loaded, self.acquired)
        if self.final_aware and at == self.loaded and self._final_at != self.loaded:
            # loaded up to a boundary without the final mark: pause at the next one, which the
            # next load reaches and marks (playback running dry here would be an underflow)
            at += 1
        return self.c.next_boundary(at)

    # -- the loop ---------------------------------------------------------------------------

    def run(self, *, enable_amplifier: Callable[[], None]) -> None:
        """Play the waveform and pass every block on; return when it has all played.

        enable_amplifier: called when the amplifier is not enabled (the supervisor refuses it
        while an emergency stop is latched). The sinks are started before (SinkSet.start): what
        they load (the analysis' modules, the detector's compiled kernels) is loaded before the
        lease follows the loop.
        """
        s = self.s
        s.daq.configure(AcquisitionConfig(
            sample_rate_hz=self.rate, ao_channels=(s.ao_channel,),
            ai_channels=tuple(s.ai_channels), block_samples=self.eng.block_samples))
        self.report_progress()
        amp = s.amplifier.state()
        if amp.tripped:
            raise Stop("failed", f"amplifier tripped before the run: {amp.detail}")
        if not amp.enabled:
            enable_amplifier()
        self.report_progress()
        self.h._set(state="running")
        self._start_at(0)
        while True:
            self.report_progress()
            self._poll_control()
            block = self._read()
            if block is None:
                if self.acquired >= self.n:
                    break
                if self.h._aborting() is not None:
                    # ended by an emergency stop from another thread (its safe stop)
                    raise Stop("aborted", self.h._aborting() or "aborted")
                if self.loaded >= self.limit and self.limit < self.n:
                    self._hold_paused()
                    continue
                ds = s.daq.status()
                raise Stop("failed", f"the DAQ ended the waveform at sample {self.acquired} "
                           f"of {self.n} with {self.loaded} loaded (played "
                           f"{ds.samples_played}, underflow {ds.underflow}"
                           + (f", {ds.detail}" if ds.detail else "") + ")")
            self._handle_block(block)
            if self.h._pause.is_set():
                if self.limit == self.n:
                    self.limit = self._limit_for_pause()
            elif self.limit < self.n and self.loaded < self.limit:
                self.limit = self.n  # resumed before the boundary was reached
            self._load_more()
        st = s.amplifier.state()  # a trip in the last poll interval must not pass unseen
        if st.tripped:
            raise Stop("aborted", "amplifier tripped during the run"
                       + (f": {st.detail}" if st.detail else ""))

    def root_cause(self, reason: str) -> str:
        """Name an amplifier trip as the cause when it shows up first as another symptom.

        A trip drops the PZT voltage at once; the stage then rings past the sensor's range
        before the next amplifier poll. One extra poll at the stop says which came first.
        """
        if "amplifier" in reason:
            return reason
        try:
            st = self.s.amplifier.state()
        except Exception as exc:  # only a better reason is at stake
            log.warning("amplifier state at the stop: %s", exc)
            return reason
        return f"amplifier tripped ({reason})" if st.tripped else reason

    def _poll_control(self) -> None:
        reason = self.h._aborting()
        if reason is not None:
            raise Stop("aborted", reason)
        now = self.eng.clock()
        if now >= self._next_amp_poll:
            self._next_amp_poll = now + 1.0 / self.eng.amplifier_poll_hz
            st = self.s.amplifier.state()
            if st.tripped:
                raise Stop("aborted", f"amplifier tripped at t = {self.acquired / self.rate:.3f} s"
                           + (f": {st.detail}" if st.detail else ""))

    def _read(self) -> AiBlock | None:
        """The next block, waiting up to stall_timeout_s in slices of READ_SLICE_S.

        Between slices the loop reports progress, so a slow stream (a low sample rate, a long
        block) keeps the lease while a frozen loop does not (drivers.interfaces.ProgressWatched).
        """
        deadline = self.eng.clock() + self.eng.stall_timeout_s
        while True:
            wait_s = min(READ_SLICE_S, max(0.0, deadline - self.eng.clock()))
            try:
                return self.s.daq.read_block(timeout_s=wait_s)
            except StreamStalled as exc:
                if self.eng.clock() < deadline:
                    self.report_progress()
                    self._poll_control()
                    continue
                raise Stop("aborted", f"stream stalled at t = {self.acquired / self.rate:.3f} s: "
                           f"no block within {self.eng.stall_timeout_s:g} s ({exc.message})"
                           ) from None
            except StreamError as exc:
                raise Stop("aborted", f"stream stalled or broken at t = "
                           f"{self.acquired / self.rate:.3f} s: {exc.message}") from None

    def _hold_paused(self) -> None:
        """Played up to a segment boundary: hold there until resume or abort.

        The record is polled while holding, so the rows buffered before the pause reach the file
        within its flush interval (a live viewer sees them; a crash keeps them).
        """
        self.h._set(state="paused", segment=f"paused before sample {self.limit}")
        t_pause = self.eng.clock()
        while self.h._pause.is_set():
            self.report_progress()
            self.poll_record()
            if self.h._abort_event.wait(0.05):
                raise Stop("aborted", self.h._aborting() or "aborted")
        self._paused_s += self.eng.clock() - t_pause
        self.h._set(state="running")
        self._start_at(self.limit)

    def convert(self, b: AiBlock) -> Block:
        """An AiBlock in physical units (sensor V → µm, monitor V → amplifier V)."""
        s = self.s
        first, n = b.first_sample_index, b.n_samples
        sensor_v = b.channel(s.sensor_channel)
        over = np.asarray(s.sensor.over_range(sensor_v))
        displacement_um = np.asarray(s.sensor.volts_to_um(sensor_v), dtype=np.float64)
        amplifier_v = b.channel(s.monitor_channel) / s.monitor_ratio() \
            if s.monitor_channel is not None else np.full(n, np.nan)
        if b.ao_v is not None:
            command_v = np.asarray(b.ao_v, dtype=np.float64).reshape(n, -1)[:, 0] * self.gain
        else:
            command_v = self.c.samples(first, first + n)
            if command_v.size < n:  # played past the waveform (a tail): the held last value
                command_v = np.concatenate([command_v, np.full(n - command_v.size, np.nan)])
        time_s = np.arange(first, first + n) / self.rate
        # Without a monitor channel the detector gets the commanded PZT voltage in its place.
        det_amp_v = amplifier_v if s.monitor_channel is not None else command_v
        return Block(first, self.rate, time_s, command_v, amplifier_v, displacement_um,
                     det_amp_v, sensor_v, over)

    def _handle_block(self, b: AiBlock) -> None:
        first, n = b.first_sample_index, b.n_samples
        if self.last_seq is not None and b.seq != self.last_seq + 1:
            self._gap(f"block sequence jumped from {self.last_seq} to {b.seq}", first)
        self.last_seq = b.seq
        # Playback running dry where the engine stopped loading on purpose (the end of the
        # waveform, or a pause boundary) is the intended end, not an underflow. A final-aware
        # DAQ is told so with the last load and flags only a real underflow, on the block that
        # ran dry. Any other DAQ streaming an appended waveform cannot tell the two apart: once
        # all the engine meant to load is loaded, its flag says nothing was lost.
        underflow = b.underflow if self.final_aware else b.underflow and self.loaded < self.limit
        if first != self.acquired or b.lost_samples or b.overflow or underflow:
            lost = max(b.lost_samples, first - self.acquired)
            flags = ", ".join(f for f, on in (("overflow", b.overflow),
                                              ("underflow", underflow)) if on)
            self._gap(f"{lost} samples lost before index {first}"
                      + (f" ({flags})" if flags else ""), first)
        if n == 0:
            self.acquired = max(self.acquired, first)
            self.ctx.acquired = self.acquired
            return
        blk = self.convert(b)
        self.last_command_v = float(blk.command_v[-1])
        self._progress(first + n)  # the live view sees the progress of the block it gets
        self.sinks.block(blk)
        self.acquired = first + n  # recorded: a stop from here on continues after this block
        self.ctx.acquired = self.acquired
        if blk.over_range.any():
            k = int(np.argmax(blk.over_range))
            raise Stop("aborted", f"sensor over range at t = {(first + k) / self.rate:.4f} s "
                       f"({blk.sensor_v[k]:.3f} V)")

    def _gap(self, what: str, first: int) -> None:
        self.gap_samples += max(0, first - self.acquired)
        t = first / self.rate
        abort = self.eng.on_stream_gap == "abort"
        if abort or first <= self.acquired:
            # The recorder logs an index jump itself when the block is appended; a block that
            # will not be appended (abort) or a flag without a jump is logged here.
            self.ctx.record_event("gap", self.acquired / self.rate, t,
                                  float(max(0, first - self.acquired)), what)
        if abort:
            raise Stop("aborted", f"stream gap: {what}")
        log.warning("stream gap: %s", what)

    def _progress(self, at: int) -> None:
        fraction = min(1.0, at / self.n)
        elapsed = self.eng.clock() - self._t_run0 - self._paused_s
        remaining = (elapsed / fraction - elapsed) if fraction > 0 else self.c.duration_s
        remaining += self.h._later_s  # the campaign's runs still to come (nominal durations)
        self.h._set(fraction=fraction, remaining_s=max(0.0, remaining),
                    segment=self.c.segment_at(min(at, self.n - 1)).label)

    # -- after the safe stop ------------------------------------------------------------------

    def drain_tail(self, ramp_s: float, append: Callable[[Block], None]) -> None:
        """Record what the DAQ still sends after the safe stop (no sinks but the record).

        Never raises: the ramp was asked for; its tail is only a record.
        """
        deadline = self.eng.clock() + ramp_s + 1.0
        while self.eng.clock() < deadline:
            try:
                b = self.s.daq.read_block(timeout_s=min(0.5, ramp_s + 0.2))
            except Exception as exc:  # the tail is only a record
                log.warning("after the safe stop: %s", exc)
                return
            if b is None:
                return
            if b.n_samples and b.first_sample_index >= self.acquired:
                try:
                    append(self.convert(b))
                except Exception as exc:
                    log.warning("tail after the safe stop not recorded: %s", exc)
                    return
                self.acquired = b.first_sample_index + b.n_samples
                self.ctx.acquired = self.acquired
