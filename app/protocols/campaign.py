"""A campaign: a sequence of drive protocols with operator steps between them.

Operator steps are what a person does at the rig between runs: set the offset Δy with the bolt,
tighten the preload screw, or read a message. On hardware the operator confirms each step (the
engine's `operator_step` callback) and the preload is then read from the torque tool; on the
simulated rig the engine carries the step out through sim control.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from app.protocols.base import ProtocolModel, ranged
from app.protocols.waveforms import Sine, Square, Staircase, Sweep, Triangle


class SetOffset(ProtocolModel):
    """Set the NSM offset Δy (the bolt), mm. The rig covers 0–7 mm."""

    kind: Literal["set_offset"] = "set_offset"
    offset_mm: Annotated[float, *ranged(0.0, 7.0, "mm")]

    def describe(self) -> str:
        return f"Set the offset Δy to {self.offset_mm:g} mm"


class SetPreload(ProtocolModel):
    """Tighten (or loosen) the preload screw to preload_n, N."""

    kind: Literal["set_preload"] = "set_preload"
    preload_n: Annotated[float, *ranged(0.0, 100.0, "N")]

    def describe(self) -> str:
        return f"Set the preload to {self.preload_n:g} N (tighten the screw, read the torque tool)"


class Message(ProtocolModel):
    """A message to the operator (confirm to go on)."""

    kind: Literal["message"] = "message"
    text: Annotated[str, Field(min_length=1, max_length=2000)]

    def describe(self) -> str:
        return self.text


OperatorStep = SetOffset | SetPreload | Message
DriveProtocol = Staircase | Square | Triangle | Sine | Sweep
CampaignItem = Annotated[
    Staircase | Square | Triangle | Sine | Sweep | SetOffset | SetPreload | Message,
    Field(discriminator="kind"),
]


class Campaign(ProtocolModel):
    """A sequence of protocols and operator steps, run in order."""

    kind: Literal["campaign"] = "campaign"
    name: str = "campaign"
    items: Annotated[list[CampaignItem], Field(min_length=1, max_length=1000)]
    #: stop the campaign at the first run that does not complete (aborted or failed)
    stop_on_failure: bool = True

    @property
    def label(self) -> str:
        return self.name

    def runs(self) -> list[DriveProtocol]:
        return [i for i in self.items if not isinstance(i, SetOffset | SetPreload | Message)]

    def plan(self) -> list[tuple[float | None, float | None, DriveProtocol]]:
        """Each run with the offset (mm) and preload (N) the steps before it set (None: unset)."""
        offset_mm: float | None = None
        preload_n: float | None = None
        out: list[tuple[float | None, float | None, DriveProtocol]] = []
        for item in self.items:
            if isinstance(item, SetOffset):
                offset_mm = item.offset_mm
            elif isinstance(item, SetPreload):
                preload_n = item.preload_n
            elif not isinstance(item, Message):
                out.append((offset_mm, preload_n, item))
        return out

    def estimated_duration_s(self) -> float:
        return sum(p.estimated_duration_s() for p in self.runs())
