"""How one market clearing differs from another, hour by hour (``lcdm replay --into dso``
compares a fresh DSO's clearings with the recorded ones; ``lcdm verify`` its re-clearing).

Per hour and quantity of ``Signal.cleared``: the largest absolute difference and that divided
by the largest magnitude of either clearing that hour (0 when both are 0; at most 2: a
quantity recorded as 0.0 and now positive, shed load for one, is 1, not a division by a
solver's zero), over the days both cleared (a day the OPF did not clear carries no values;
the days whose ``not_cleared`` flag differs are counted instead), and the cells whose imputed
flag differs. An hour *differs* in a quantity past that quantity's ``ACCURACY``, the OPF's own:
two solves of one hour that differ only in a constraint neither binds (v_min 0.93 and 0.95
where the voltage stays above 0.955) agreed to 1.5e-3 $/MWh, 2e-8 t/MWh, 1e-10 MW and 1.3e-6
p.u. (ieee33, 51 hours; docs/experiments.md).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from pydantic import BaseModel, Field

from bus_schema import SignalCleared

QUANTITIES = {
    "dlmp": ("dlmp_usd_per_mwh", "$/MWh"),
    "ci": ("ci_t_per_mwh", "t/MWh"),
    "demand": ("demand_mw", "MW"),
    "shed": ("shed_mw", "MW"),
    "v_min": ("v_pu_min", "p.u."),
}
"""The compared quantities: DLMP and carbon intensity at each agent bus, the cleared demand
and shed load of each agent (the dispatch of the flexible loads), the network's lowest
voltage; name -> (SignalCleared field, unit)."""
ACCURACY = {"dlmp": 1e-2, "ci": 1e-6, "demand": 1e-9, "shed": 1e-6, "v_min": 1e-5}
"""An absolute difference past this is a difference (about 10x the OPF's noise, measured;
demand is copied from the bids, not solved for)."""


class Difference(BaseModel):
    abs: float = Field(description="largest absolute difference, in the quantity's unit")
    rel: float = Field(description="abs / largest magnitude of either (0 when both are 0)")


def difference(got: np.ndarray, recorded: np.ndarray) -> Difference:
    """Largest absolute and relative difference of two arrays of one shape."""
    if recorded.size == 0:
        return Difference(abs=0.0, rel=0.0)
    diff = float(np.max(np.abs(got - recorded)))
    scale = max(float(np.max(np.abs(recorded))), float(np.max(np.abs(got))))
    return Difference(abs=diff, rel=diff / scale if scale > 0 else 0.0)


class HourDiff(BaseModel):
    """One hour (of one group of days) of one attempt: the new clearing against the recorded."""

    episode: int
    attempt: int
    t: int
    start: int = Field(0, description="first day of the group of days (0: all E)")
    dlmp: Difference
    ci: Difference
    demand: Difference
    shed: Difference
    v_min: Difference
    imputed_differs: int = Field(description="(day, agent) cells whose imputed flag differs")
    not_cleared_differs: int = Field(description="days cleared in one and not the other")

    def differs(self, quantity: str) -> bool:
        """``quantity`` differs past the OPF's accuracy (``ACCURACY``)."""
        return bool(getattr(self, quantity).abs > ACCURACY[quantity])

    @property
    def zero(self) -> bool:
        return (
            all(getattr(self, q).abs == 0 for q in QUANTITIES)
            and self.imputed_differs == 0
            and self.not_cleared_differs == 0
        )


def hour_diff(key: tuple[int, int, int, int], new: SignalCleared, rec: SignalCleared) -> HourDiff:
    both = ~(new.not_cleared | rec.not_cleared)
    diffs = {
        name: difference(getattr(new, f)[both], getattr(rec, f)[both])
        for name, (f, _) in QUANTITIES.items()
    }
    episode, attempt, t, start = key
    return HourDiff(
        episode=episode,
        attempt=attempt,
        t=t,
        start=start,
        **diffs,
        imputed_differs=int(np.sum(new.imputed != rec.imputed)),
        not_cleared_differs=int(np.sum(new.not_cleared != rec.not_cleared)),
    )


class Worst(BaseModel):
    """One quantity over every compared hour."""

    abs: float
    rel: float
    hours_differing: int = Field(description="hours it differs in past the OPF's accuracy")


def compare_clearings(
    new: Mapping[tuple[int, int, int, int], SignalCleared],
    recorded: Mapping[tuple[int, int, int, int], SignalCleared],
) -> tuple[list[HourDiff], dict[str, Worst], list[tuple[int, int, int, int]]]:
    """Every hour both cleared, in order; each quantity's worst; the recorded hours the new
    clearing does not have."""
    hours = [hour_diff(k, new[k], recorded[k]) for k in sorted(recorded) if k in new]
    worst = {
        q: Worst(
            abs=max((getattr(h, q).abs for h in hours), default=0.0),
            rel=max((getattr(h, q).rel for h in hours), default=0.0),
            hours_differing=sum(h.differs(q) for h in hours),
        )
        for q in QUANTITIES
    }
    return hours, worst, [k for k in sorted(recorded) if k not in new]
