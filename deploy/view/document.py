"""The JSON document the page draws: where it comes from, the feeder, the state, playback, and
a second recording's state beside it."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from deploy.view.feeder import Feeder
from deploy.view.state import Snapshot


class Playback(BaseModel):
    """Where a recording's playback is: seconds into the recording, of its duration."""

    position_s: float
    duration_s: float
    rate: float
    playing: bool


class Shown(BaseModel):
    """A second source shown beside the first (``lcdm view A --compare B``) at its position."""

    label: str
    state: Snapshot


class Document(BaseModel):
    source: Literal["live", "recording"]
    status: str  # what the source is doing, in words ("following run r1 (train)", ...)
    feeder: Feeder | None = None
    state: Snapshot | None = None
    playback: Playback | None = None
    label: str | None = None  # what ``state`` is, when another source is shown beside it
    beside: Shown | None = None

    def encode(self) -> bytes:
        return self.model_dump_json().encode()
