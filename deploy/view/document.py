"""The JSON document the page draws: where it comes from, the feeder, the state, playback."""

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


class Document(BaseModel):
    source: Literal["live", "recording"]
    status: str  # what the source is doing, in words ("following run r1 (train)", ...)
    feeder: Feeder | None = None
    state: Snapshot | None = None
    playback: Playback | None = None

    def encode(self) -> bytes:
        return self.model_dump_json().encode()
