"""The assets of a network (Section IV, Table I, and the values the paper omits, each documented
in ``dso_service/assets/<network>.toml``): generators, renewables and limits, apart from the
pandapower network they are placed on, so that reading them loads no pandapower."""

from __future__ import annotations

import tomllib
from importlib import resources
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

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
    bus: str
    kind: str
    capacity_mw: float | None = Field(default=None, gt=0, description="renewable units only")


class AssetFile(BaseModel):
    """Schema of ``dso_service/assets/<network>.toml``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    network: str
    base_mva: float = Field(gt=0)
    v_min_pu: float = Field(gt=0)
    v_max_pu: float = Field(gt=0)
    p_grid_max_mw: float = Field(gt=0)
    voll_usd_per_mwh: float = Field(gt=0)
    line_max_i_ka: float = Field(gt=0)
    trafo_max_loading_percent: float = Field(gt=0)
    gen_kind: dict[Literal["diesel", "gas"], GenKind]
    res_kind: dict[Literal["wind", "pv"], ResKind]
    gen: list[Unit]
    res: list[Unit]


def load_assets(name: NetworkName) -> AssetFile:
    """``dso_service/assets/<name>.toml``, validated (without loading pandapower)."""
    text = (resources.files("dso_service") / "assets" / f"{name}.toml").read_text()
    assets = AssetFile.model_validate(tomllib.loads(text))
    if assets.network != name:
        raise ValueError(f"asset file for {name} names network {assets.network!r}")
    return assets
