"""The assets of a network (Section IV, Table I, and the values the paper omits, each documented
in ``dso_service/assets/<network>.toml``, or in a feeder's own asset file or table): generators,
renewables and limits, apart from the pandapower network they are placed on, so that reading
them loads no pandapower."""

from __future__ import annotations

import tomllib
from importlib import resources
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from dso_service.network_names import NetworkName


class GenKind(BaseModel):
    """Cost (8), limits (9) and emission factor (20) shared by one kind of dispatchable unit."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    a: float = Field(ge=0, description="$/MW^2h")
    b: float = Field(ge=0, description="$/MWh")
    c: float = Field(ge=0, description="$/h")
    p_min_mw: float = Field(ge=0)
    p_max_mw: float = Field(gt=0)
    q_ratio: float = Field(ge=0, description="|q| <= q_ratio * p_max_mw")
    ef: float = Field(ge=0, description="t/MWh")


class ResKind(BaseModel):
    """Cost k_re (8) and emission factor of one kind of renewable unit."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    cost: float = Field(ge=0, description="k_re, $/MWh")
    ef: float = Field(ge=0, description="t/MWh")


class Unit(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    bus: str = Field(description="the bus's name in the network")
    kind: str = Field(description="a key of gen_kind (generators) or res_kind (renewables)")
    capacity_mw: float | None = Field(default=None, gt=0, description="renewable units only")


class AssetFile(BaseModel):
    """Schema of ``dso_service/assets/<network>.toml`` and of a feeder's assets."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    network: str = Field(
        pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="the network's name (logs, cache files)"
    )
    base_mva: float = Field(gt=0)
    v_min_pu: float = Field(gt=0)
    v_max_pu: float = Field(gt=0)
    p_grid_max_mw: float = Field(gt=0)
    voll_usd_per_mwh: float = Field(gt=0)
    line_max_i_ka: float | None = Field(
        None, gt=0, description="every line's ampacity for (18); None: each line's own max_i_ka"
    )
    trafo_max_loading_percent: float = Field(gt=0)
    gen_kind: dict[str, GenKind] = Field(description="cost (8) and limits of each generator kind")
    res_kind: dict[Literal["wind", "pv"], ResKind] = Field(
        description="cost and emission factor of each renewable kind (the profiles' two)"
    )
    gen: list[Unit]
    res: list[Unit]

    @model_validator(mode="after")
    def _units_have_costs(self) -> AssetFile:
        if self.v_min_pu >= self.v_max_pu:
            raise ValueError(f"v_min_pu {self.v_min_pu} must be below v_max_pu {self.v_max_pu}")
        for k, u in enumerate(self.gen):
            if u.kind not in self.gen_kind:
                raise ValueError(
                    f"gen[{k}] at bus {u.bus!r}: kind {u.kind!r} has no cost; add "
                    f"[gen_kind.{u.kind}] with a, b, c, p_min_mw, p_max_mw, q_ratio, ef "
                    f"(defined: {sorted(self.gen_kind)})"
                )
            if u.capacity_mw is not None:
                raise ValueError(
                    f"gen[{k}] at bus {u.bus!r}: capacity_mw is for renewable units; a "
                    f"generator's size is its kind's p_max_mw"
                )
        for k, u in enumerate(self.res):
            if u.kind not in self.res_kind:
                raise ValueError(
                    f"res[{k}] at bus {u.bus!r}: kind {u.kind!r} has no cost; add "
                    f"[res_kind.{u.kind}] with cost and ef (kinds with profiles: wind, pv)"
                )
            if u.capacity_mw is None:
                raise ValueError(f"res[{k}] at bus {u.bus!r}: capacity_mw is missing")
        return self


def load_assets(name: NetworkName) -> AssetFile:
    """``dso_service/assets/<name>.toml``, validated (without loading pandapower)."""
    text = (resources.files("dso_service") / "assets" / f"{name}.toml").read_text()
    assets = AssetFile.model_validate(tomllib.loads(text))
    if assets.network != name:
        raise ValueError(f"asset file for {name} names network {assets.network!r}")
    return assets
