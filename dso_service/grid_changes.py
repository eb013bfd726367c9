"""What-if changes to a network's assets (``lcdm replay --into dso --set KEY=VALUE``): voltage
limits, the grid import limit, the value of lost load and the cost coefficients (8) and
emission factors (20) of a kind of generator or renewable unit, applied to the loaded
:class:`~dso_service.grid.Grid` before the DSO builds its OPF. The network itself (buses,
branches, which unit sits where) is not changed here."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dso_service.grid import Grid


class GenKindChange(BaseModel):
    """New cost coefficients (8) or emission factor (20) of every generator of one kind."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    a: float | None = Field(None, ge=0, description="$/MW^2h")
    b: float | None = Field(None, ge=0, description="$/MWh")
    c: float | None = Field(None, ge=0, description="$/h")
    ef: float | None = Field(None, ge=0, description="t/MWh")


class ResKindChange(BaseModel):
    """New cost k_re (8) or emission factor of every renewable unit of one kind."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    cost: float | None = Field(None, ge=0, description="$/MWh")
    ef: float | None = Field(None, ge=0, description="t/MWh")


class GridChanges(BaseModel):
    """Changes to a network's assets; a field left None keeps the asset file's value."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    v_min_pu: float | None = Field(None, gt=0, description="lowest bus voltage allowed, p.u.")
    v_max_pu: float | None = Field(None, gt=0, description="highest bus voltage allowed, p.u.")
    p_grid_max_mw: float | None = Field(None, gt=0, description="grid import limit (11), MW")
    voll_usd_per_mwh: float | None = Field(None, gt=0, description="value of lost load")
    gen_kind: dict[str, GenKindChange] = Field(default_factory=dict)
    res_kind: dict[str, ResKindChange] = Field(default_factory=dict)

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> GridChanges:
        """From ``--set`` pairs with dotted keys (``v_min_pu``, ``gen_kind.diesel.b``);
        ValueError naming the key and the reason."""
        nested: dict[str, Any] = {}
        for key, value in settings.items():
            *path, last = key.split(".")
            node = nested
            for part in path:
                child = node.setdefault(part, {})
                if not isinstance(child, dict):
                    raise ValueError(f"--set {key}: {part} is a value, not a table")
                node = child
            node[last] = value
        try:
            return cls.model_validate(nested)
        except ValidationError as err:
            e = err.errors()[0]
            field = ".".join(str(p) for p in e["loc"])
            why = "not a grid field" if e["type"] == "extra_forbidden" else e["msg"]
            raise ValueError(f"--set {field}: {why}") from None

    @property
    def empty(self) -> bool:
        return self == GridChanges()


def changed_grid(grid: Grid, changes: GridChanges | None) -> Grid:
    """``grid`` with ``changes`` applied (the same object when there are none); ValueError
    naming the field for a kind the network has no unit of, or limits that cross."""
    if changes is None or changes.empty:
        return grid
    update: dict[str, Any] = {
        name: value
        for name in ("v_min_pu", "v_max_pu", "p_grid_max_mw", "voll_usd_per_mwh")
        if (value := getattr(changes, name)) is not None
    }
    if update.get("v_min_pu", grid.v_min_pu) >= update.get("v_max_pu", grid.v_max_pu):
        raise ValueError("--set v_min_pu: must be below v_max_pu")
    gen_fields = {"a": "gen_a_usd_per_mw2h", "b": "gen_b_usd_per_mwh", "c": "gen_c_usd_per_h",
                  "ef": "gen_ef_t_per_mwh"}  # fmt: skip
    res_fields = {"cost": "res_cost_usd_per_mwh", "ef": "res_ef_t_per_mwh"}
    for table, kinds, per_kind, fields in (
        ("gen_kind", grid.gen_kind, changes.gen_kind, gen_fields),
        ("res_kind", grid.res_kind, changes.res_kind, res_fields),
    ):
        for kind, change in per_kind.items():
            if kind not in kinds:
                raise ValueError(
                    f"--set {table}.{kind}: network {grid.name} has no unit of kind {kind} "
                    f"(it has {', '.join(sorted(set(kinds)))})"
                )
            mask = np.array([k == kind for k in kinds])
            for name, array in fields.items():
                if (value := getattr(change, name)) is not None:
                    new = np.array(update.get(array, getattr(grid, array)), dtype=float)
                    new[mask] = value
                    new.setflags(write=False)
                    update[array] = new
    return dataclasses.replace(grid, **update)
