"""The names of the built-in feeders (``dso_service.feeder.feeder_of`` says what each is, and
a scenario may bring its own instead; ``dso_service.grid.load_grid`` builds them).

Kept apart from ``grid`` so that naming a network (the CLI's choices, the scenario and DSO
config schemas) does not import pandapower."""

from __future__ import annotations

from typing import Literal

NetworkName = Literal["ieee33", "ieee123"]
"""IEEE 33-bus (Baran & Wu) and IEEE 123-bus test feeders."""
