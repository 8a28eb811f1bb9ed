"""The torque-tool twin: a digital torque screwdriver with a data port, no sockets.

It answers in the configured preset's dialect (docs/serial-dialects.md) byte for byte what
drivers/torque.py parses, so the real driver runs unchanged against it through a ZeroMQ STREAM
socket. Its readings are consistent with the rig's true preload through the nut-factor relation

    T = K_true · F · d        (short-form torque–tension relation; d the screw's nominal diameter)

with K_true the screw's actual nut factor — fixed for the twin's lifetime, either configured
(`sim.true_nut_factor`) or drawn once from the nominal K and its scatter (seeded), because a real
screw's K is unknown within ±25 % — and every reading scattered by `sim.reading_rel_scatter`
(stick-slip, the operator's hand; seeded, so a run is reproducible). Readings are rounded to the
configured decimals in the configured display unit, as the tool's display would.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the config model is re-exported by drivers.config; no runtime dependency
    from drivers.config import TorqueToolConfig

# The tool's own unit conversion (its firmware), N·m per display unit; keys normalised as
# lower-case without separators. kgf = 9.80665 N, lbf = 4.4482216152605 N, ozf = lbf/16,
# in = 0.0254 m.
_NM_PER_UNIT = {
    "nm": 1.0, "mnm": 1.0e-3, "ncm": 1.0e-2, "cnm": 1.0e-2, "kgfcm": 9.80665e-2,
    "ozfin": 4.4482216152605 / 16.0 * 0.0254, "lbfin": 4.4482216152605 * 0.0254,
}


def _key(unit: str) -> str:
    return "".join(c for c in unit if c not in " ·.-*").lower()


class TorqueToolTwin:
    """Device logic of the torque screwdriver: readings from the true preload, in its dialect."""

    def __init__(self, config: TorqueToolConfig, seed: int) -> None:
        self.config = config
        self.terminator: bytes = config.request_terminator.encode("ascii")
        self._reply_term: bytes = (config.reply_terminator or "\r").encode("ascii")
        self._rng = np.random.default_rng(seed)
        pre = config.preload
        if config.sim.true_nut_factor is not None:
            self.true_nut_factor: float = float(config.sim.true_nut_factor)
        else:
            self.true_nut_factor = self._draw_nut_factor(
                pre.nut_factor, pre.nut_factor_rel_scatter, pre.nut_factor_distribution)
        self.screw_diameter_m: float = pre.screw_diameter_mm * 1.0e-3
        self.unit: str = config.unit or "Nm"
        self._nm_per_unit = _NM_PER_UNIT[_key(self.unit)]
        self.decimals: int = 3 if config.decimals is None else int(config.decimals)
        self.true_preload_n: float = 0.0
        self.peak_torque_nm: float = 0.0
        self.requests = 0

    def _draw_nut_factor(self, nominal: float, rel: float, distribution: str) -> float:
        """One screw's K: nominal·(1 + rel·U(−1, 1)) (rectangular) or nominal·(1 + rel·N(0, 1))."""
        if distribution == "rectangular":
            return float(nominal * (1.0 + rel * self._rng.uniform(-1.0, 1.0)))
        for _ in range(100):  # normal: redraw the (rare) non-physical tail below 0.25·K
            k = float(nominal * (1.0 + rel * self._rng.standard_normal()))
            if k > 0.25 * nominal:
                return k
        return float(nominal)

    # -- what the rig calls
    def set_true_preload_n(self, preload_n: float) -> None:
        """The screw was (re)tightened to `preload_n`; the tool captured the tightening peak."""
        if not (math.isfinite(preload_n) and preload_n >= 0.0):
            raise ValueError(f"preload_n of {preload_n!r} is not in range [0, inf) N")
        self.true_preload_n = float(preload_n)
        self.peak_torque_nm = self._reading_nm()

    def true_torque_nm(self) -> float:
        """T = K_true · F · d, N·m (no scatter)."""
        return self.true_nut_factor * self.true_preload_n * self.screw_diameter_m

    def _reading_nm(self) -> float:
        scatter = 1.0 + self.config.sim.reading_rel_scatter * self._rng.standard_normal()
        return max(0.0, self.true_torque_nm() * scatter)  # a torque tool shows no negative here

    # -- dialect
    def handle(self, line: bytes) -> bytes:
        """One request line (without terminator) -> the full reply bytes (never raises)."""
        self.requests += 1
        try:
            text = line.decode("ascii").strip()
        except UnicodeDecodeError:
            text = ""
        if text and text == self.config.request:
            return self._format(self._reading_nm(), peak=False)
        if text and text == (self.config.peak_request or self.config.request):
            return self._format(self.peak_torque_nm, peak=True)
        return (self.config.error_reply or "E").encode("ascii") + self._reply_term

    def _format(self, torque_nm: float, *, peak: bool) -> bytes:
        value = torque_nm / self._nm_per_unit
        if self.config.preset == "imada":
            # value with sign, unit, mode character (T = track / real time, P = peak)
            body = f"{value:+.{self.decimals}f}{self.unit}{'P' if peak else 'T'}"
        else:
            # Mark-10 style (and custom): value, space, unit
            body = f"{value:.{self.decimals}f} {self.unit}"
        return body.encode("ascii") + self._reply_term
