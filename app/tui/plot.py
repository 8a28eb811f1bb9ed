"""A small braille plotting widget, vectorised with numpy, for the console's live view.

Each terminal cell holds a 2×4 braille dot matrix (U+2800–U+28FF), so a W×H plot area is a
(2W)×(4H) pixel image. Traces are rasterised as boolean pixel masks entirely in numpy:
- `envelope` layers take min/max per pixel column (see app.tui.live.minmax_columns) and fill the
  vertical span of each column, joined to its neighbour so a trace stays continuous;
- `points` layers set one pixel per (x, y) point (the displacement–voltage loop).
Masks are packed to braille code points with one weighted sum, and each row becomes a Strip of
a few Segments (runs of equal colour). A frame costs well under a millisecond of numpy plus one
Python loop over rows; benchmarks/console.py measures it against textual-plot's PlotWidget.

Markers (separation events) are drawn as highlighted columns across the full height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rich.segment import Segment
from rich.style import Style
from textual.geometry import Size
from textual.strip import Strip
from textual.widget import Widget

#: Braille dot bit for (row 0..3, column 0..1) of a cell (Unicode braille pattern layout).
_DOT_WEIGHTS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.uint32)

GUTTER = 8  # columns left of the plot for y labels


@dataclass
class Layer:
    """One trace: a boolean pixel mask (4H, 2W) and its colour (rich colour name)."""

    mask: np.ndarray
    color: str


def _to_px(v: np.ndarray, lo: float, hi: float, n_px: int) -> np.ndarray:
    """Map data values in [lo, hi] to pixel indices 0..n_px-1 (clamped to the plot edge)."""
    scale = (n_px - 1) / (hi - lo) if hi > lo else 0.0
    px = np.rint((v - lo) * scale).astype(np.int64)
    np.clip(px, 0, n_px - 1, out=px)
    return px


def envelope_mask(columns: np.ndarray, y_min: np.ndarray, y_max: np.ndarray, y_lo: float,
                  y_hi: float, px_w: int, px_h: int) -> np.ndarray:
    """Fill each pixel column between its min and max (y grows upwards on screen)."""
    mask = np.zeros((px_h, px_w), dtype=bool)
    if columns.size == 0:
        return mask
    lo = _to_px(y_min, y_lo, y_hi, px_h)
    hi = _to_px(y_max, y_lo, y_hi, px_h)
    if columns.size > 1:
        # Join neighbours: stretch each span to meet the previous column's span.
        lo2 = lo.copy()
        hi2 = hi.copy()
        lo2[1:] = np.minimum(lo[1:], hi[:-1])
        hi2[1:] = np.maximum(hi[1:], lo[:-1])
        lo, hi = lo2, hi2
    rows = np.arange(px_h)[:, None]
    span = (rows >= lo[None, :]) & (rows <= hi[None, :])
    mask[:, columns] = span
    return mask[::-1]  # row 0 is the top of the screen


def points_mask(x: np.ndarray, y: np.ndarray, x_lo: float, x_hi: float, y_lo: float,
                y_hi: float, px_w: int, px_h: int) -> np.ndarray:
    """Set one pixel per point."""
    mask = np.zeros((px_h, px_w), dtype=bool)
    if x.size == 0:
        return mask
    px = _to_px(x, x_lo, x_hi, px_w)
    py = _to_px(y, y_lo, y_hi, px_h)
    mask[px_h - 1 - py, px] = True
    return mask


def encode(mask: np.ndarray) -> np.ndarray:
    """Pack a (4H, 2W) mask into (H, W) braille offsets (0 = empty cell)."""
    h4, w2 = mask.shape
    cells = mask.reshape(h4 // 4, 4, w2 // 2, 2)
    return np.einsum("rdwc,dc->rw", cells.astype(np.uint32), _DOT_WEIGHTS)


def nice_range(lo: float, hi: float, pad: float = 0.05) -> tuple[float, float]:
    """Pad a data range a little; widen a flat one so it still plots."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return 0.0, 1.0
    if hi - lo < 1e-9:
        half = max(abs(hi) * 0.05, 0.5)
        return lo - half, hi + half
    span = hi - lo
    return lo - pad * span, hi + pad * span


def _fmt(value: float) -> str:
    if abs(value) >= 1000:
        return f"{value:.0f}"
    if abs(value) >= 10:
        return f"{value:.1f}"
    return f"{value:.2f}"


class BraillePlot(Widget):
    """A braille line/scatter plot; feed it with `set_frame`, it redraws on the next refresh."""

    DEFAULT_CSS = """
    BraillePlot { height: 1fr; min-height: 6; border: round $primary-darken-2; }
    """

    def __init__(self, *, x_label: str = "", y_label: str = "", id: str | None = None,
                 classes: str | None = None) -> None:
        super().__init__(id=id, classes=classes)
        self.x_label = x_label
        self.y_label = y_label
        self._strips: list[Strip] = []
        self._frame_size = Size(0, 0)
        self.frames_drawn = 0

    # -- geometry --------------------------------------------------------------------------
    def plot_cells(self) -> tuple[int, int]:
        """Cells available for the plot area (width, height) inside gutter and x-label row."""
        size = self.content_size
        return max(0, size.width - GUTTER), max(0, size.height - 1)

    # -- drawing ---------------------------------------------------------------------------
    def set_frame(self, layers: list[Layer], x_range: tuple[float, float],
                  y_range: tuple[float, float], markers: list[tuple[int, int]] | None = None,
                  note: str = "") -> None:
        """Compose a frame from layers (masks sized by `plot_cells()` ×(2, 4)) and refresh.

        markers: cell-column spans [c0, c1] highlighted over the full height (events).
        """
        w, h = self.plot_cells()
        self._frame_size = Size(w + GUTTER, h + 1)
        self._strips = self._compose_strips(layers, w, h, x_range, y_range, markers or [], note)
        self.frames_drawn += 1
        self.refresh()

    def _compose_strips(self, layers: list[Layer], w: int, h: int, x_range: tuple[float, float],
                        y_range: tuple[float, float], markers: list[tuple[int, int]],
                        note: str) -> list[Strip]:
        if w <= 0 or h <= 0:
            return []
        codes = np.zeros((h, w), dtype=np.uint32)
        owner = np.full((h, w), -1, dtype=np.int64)
        for i, layer in enumerate(layers):
            if layer.mask.shape != (4 * h, 2 * w):
                continue  # the widget was resized since the mask was made; skip this frame
            c = encode(layer.mask)
            owner[(owner < 0) & (c > 0)] = i
            codes |= c
        # Blank cells draw nothing, so their colour is free: give each the colour of the cell
        # before it (forward fill), so a row is a few long runs, not one Segment per gap.
        filled = owner >= 0
        idx = np.where(filled, np.arange(w)[None, :], 0)
        np.maximum.accumulate(idx, axis=1, out=idx)
        run_owner = np.take_along_axis(owner, idx, axis=1)
        marked = np.zeros(w, dtype=bool)
        for c0, c1 in markers:
            marked[max(0, c0) : min(w, c1 + 1)] = True
        chars = (codes + 0x2800).astype("<u4")
        chars[codes == 0] = ord(" ")
        styles = [Style(color=layer.color) for layer in layers]
        base = Style()
        marker_style = Style(bgcolor="dark_red")
        axis_style = Style(dim=True)
        y_lo, y_hi = y_range
        labels = {0: _fmt(y_hi), h - 1: _fmt(y_lo)}
        if h >= 5:
            labels[(h - 1) // 2] = _fmt((y_lo + y_hi) / 2)
        strips: list[Strip] = []
        key = run_owner * 2 + marked[None, :].astype(np.int64)  # run key: colour and marker
        for r in range(h):
            row_text = chars[r].tobytes().decode("utf-32-le")
            gutter = (labels.get(r, "")[: GUTTER - 2]).rjust(GUTTER - 2) + " ┤"
            segs = [Segment(gutter, axis_style)]
            bounds = np.flatnonzero(np.r_[True, key[r, 1:] != key[r, :-1], True])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                o = int(run_owner[r, a])
                style = styles[o] if o >= 0 else base
                if marked[a]:
                    style = style + marker_style
                segs.append(Segment(row_text[a:b], style))
            strips.append(Strip(segs, GUTTER + w))
        x_lo, x_hi = x_range
        left, right = _fmt(x_lo), _fmt(x_hi)
        mid = f"{self.x_label}  {note}".strip()
        room = w - len(left) - len(right)
        mid = mid[: max(0, room - 2)].center(max(0, room))
        strips.append(Strip([Segment(" " * GUTTER + left + mid + right, axis_style)],
                            GUTTER + w))
        return strips

    def render_line(self, y: int) -> Strip:
        if y < len(self._strips):
            return self._strips[y]
        return Strip.blank(self.content_size.width)
