"""The live view: displacement against time (command overlaid) and the displacement–voltage loop.

A timer on the UI thread redraws at `refresh_hz` (default 12 Hz) from a `LiveBuffer` snapshot,
only when new data arrived (the loop plot every `loop_every`-th frame). Each frame: copy the newest window, min/max-decimate it per pixel
column, rasterise to braille (app.tui.plot). Separation events inside the window are red columns.
"""

from __future__ import annotations

import time

import numpy as np
from textual.app import ComposeResult
from textual.containers import Horizontal
from textual.widget import Widget

from app.tui.live import LiveBuffer, LiveSnapshot, minmax_columns
from app.tui.plot import BraillePlot, Layer, envelope_mask, nice_range, points_mask

DISPLACEMENT_COLOR = "bright_cyan"
COMMAND_COLOR = "yellow"
LOOP_COLOR = "bright_green"


class LiveView(Widget):
    """Two braille plots fed from a LiveBuffer at a bounded frame rate."""

    DEFAULT_CSS = """
    LiveView { height: 1fr; }
    LiveView Horizontal { height: 1fr; }
    LiveView #plot-time { width: 3fr; }
    LiveView #plot-loop { width: 2fr; }
    """

    def __init__(self, buffer: LiveBuffer, *, window_s: float = 2.0, refresh_hz: float = 12.0,
                 id: str | None = None) -> None:
        super().__init__(id=id)
        self.buffer = buffer
        self.window_s = window_s
        self.refresh_hz = refresh_hz
        self.drawing = True
        self._drawn_version = -1
        self.frames = 0
        self.loop_every = 3
        self.frame_ms_total = 0.0
        self.frame_ms_max = 0.0

    def compose(self) -> ComposeResult:
        with Horizontal():
            yield BraillePlot(x_label="t (s)", y_label="µm", id="plot-time")
            yield BraillePlot(x_label="amplifier (V)", y_label="µm", id="plot-loop")

    def on_mount(self) -> None:
        tp = self.query_one("#plot-time", BraillePlot)
        tp.border_title = "displacement µm vs time · command (yellow)"
        lp = self.query_one("#plot-loop", BraillePlot)
        lp.border_title = "hysteresis loop µm vs V"
        self.set_interval(1.0 / self.refresh_hz, self.tick)

    def tick(self) -> None:
        """Redraw if there is new data (called by the timer)."""
        if not self.drawing or self.buffer.version == self._drawn_version:
            return
        if self.query_one("#plot-time", BraillePlot).plot_cells()[0] <= 0:
            return  # hidden (another tab) or not laid out yet: draw when shown
        t0 = time.perf_counter()
        snap = self.buffer.snapshot(self.window_s)
        self._drawn_version = snap.version
        self.draw(snap)
        dt_ms = (time.perf_counter() - t0) * 1e3
        self.frames += 1
        self.frame_ms_total += dt_ms
        self.frame_ms_max = max(self.frame_ms_max, dt_ms)

    def on_resize(self) -> None:
        self._drawn_version = -1  # redraw at the new size on the next tick

    def on_show(self) -> None:
        self._drawn_version = -1

    def draw(self, snap: LiveSnapshot) -> None:
        self._draw_time(self.query_one("#plot-time", BraillePlot), snap)
        # The loop accumulates slowly: a third of the frame rate is plenty and saves the
        # compositor a third of its work (it dominates the cost of a frame).
        if self.frames % self.loop_every == 0:
            self._draw_loop(self.query_one("#plot-loop", BraillePlot), snap)

    def _draw_time(self, plot: BraillePlot, snap: LiveSnapshot) -> None:
        w, h = plot.plot_cells()
        if w <= 0 or h <= 0:
            return
        px_w, px_h = 2 * w, 4 * h
        if snap.empty:
            plot.set_frame([], (0.0, self.window_s), (0.0, 1.0), note="waiting for data")
            return
        t = snap.time_s
        x_hi = float(t[-1])
        x_lo = max(float(t[0]), x_hi - self.window_s)
        if x_hi <= x_lo:
            x_hi = x_lo + 1e-3
        cols, ((d_min, d_max), (c_min, c_max)) = minmax_columns(
            t, (snap.displacement_um, snap.command_v), x_lo, x_hi, px_w)
        y_lo, y_hi = nice_range(float(d_min.min()), float(d_max.max()))
        c_lo, c_hi = nice_range(float(c_min.min()), float(c_max.max()))
        # The command has its own scale (V), mapped onto the same plot height.
        layers = [Layer(envelope_mask(cols, d_min, d_max, y_lo, y_hi, px_w, px_h),
                        DISPLACEMENT_COLOR),
                  Layer(envelope_mask(cols, c_min, c_max, c_lo, c_hi, px_w, px_h),
                        COMMAND_COLOR)]
        markers = []
        for ev in snap.events:
            end_s = ev.end_s if ev.end_s is not None else x_hi
            if end_s < x_lo or ev.start_s > x_hi:
                continue
            c0 = int((max(ev.start_s, x_lo) - x_lo) / (x_hi - x_lo) * w)
            c1 = int((min(end_s, x_hi) - x_lo) / (x_hi - x_lo) * w)
            markers.append((c0, max(c0, c1)))
        note = f"cmd {c_lo:.0f}…{c_hi:.0f} V"
        plot.set_frame(layers, (x_lo, x_hi), (y_lo, y_hi), markers, note=note)

    def _draw_loop(self, plot: BraillePlot, snap: LiveSnapshot) -> None:
        w, h = plot.plot_cells()
        if w <= 0 or h <= 0:
            return
        px_w, px_h = 2 * w, 4 * h
        x = snap.loop_amplifier_v
        y = snap.loop_displacement_um
        if x.size == 0:
            plot.set_frame([], (0.0, 100.0), (0.0, 1.0), note="waiting for data")
            return
        finite = np.isfinite(x) & np.isfinite(y)
        x, y = x[finite], y[finite]
        x_lo, x_hi = nice_range(float(x.min()), float(x.max()))
        y_lo, y_hi = nice_range(float(y.min()), float(y.max()))
        layers = [Layer(points_mask(x, y, x_lo, x_hi, y_lo, y_hi, px_w, px_h), LOOP_COLOR)]
        plot.set_frame(layers, (x_lo, x_hi), (y_lo, y_hi))
