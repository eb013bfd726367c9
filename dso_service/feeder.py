"""A feeder of one's own: a pandapower network (a pandapower JSON file or a
``pandapower.networks`` function with its keyword arguments), the states of its switches, how
its buses are named, and its assets (docs/design.md#bring-a-feeder).

Validated without loading pandapower, so that a scenario or a DSO config naming one costs no
pandapower import; ``dso_service.grid.load_grid`` builds the network and checks what needs it
(radial, modelled elements, asset buses). Paths are resolved against the validation context's
``base_dir`` (the scenario file's folder), so a resolved feeder, as the DSO's config carries
it, holds an absolute path and its assets inline.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationInfo,
    model_validator,
)

from dso_service.assets import AssetFile, load_assets
from dso_service.network_names import NetworkName

FUNCTION_PREFIX = "pandapower.networks:"
"""A source naming a function of ``pandapower.networks`` (its version covers the function)."""

Scalar = bool | int | float | str


class Feeder(BaseModel):
    """A radial pandapower network and the assets the DSO places on it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    source: str = Field(
        description="a pandapower JSON file (relative to the scenario file) or "
        "'pandapower.networks:<function>'"
    )
    kwargs: dict[str, Scalar | list[Scalar]] = Field(
        default_factory=dict, description="keyword arguments of the function (function only)"
    )
    switches: dict[str, Literal["open", "closed"]] = Field(
        default_factory=dict,
        description="switch states over the network's own, by switch name (an unnamed switch "
        "by its pandapower index)",
    )
    bus_names: Literal["name", "index"] = Field(
        "name",
        description="buses (and so agent ids) named by pandapower's bus.name or by str(index)",
    )
    assets: AssetFile = Field(description="an asset TOML file beside the scenario, or inline")

    @model_validator(mode="before")
    @classmethod
    def _resolve_paths(cls, data: Any, info: ValidationInfo) -> Any:
        if not isinstance(data, dict):
            return data
        base = Path((info.context or {}).get("base_dir", "."))
        data = dict(data)
        source = data.get("source")
        if isinstance(source, str) and not source.startswith(FUNCTION_PREFIX):
            data["source"] = str((base / source).resolve())
        assets = data.get("assets")
        if isinstance(assets, str):
            path = (base / assets).resolve()
            if not path.is_file():
                raise ValueError(f"assets: no asset file {path}")
            try:
                data["assets"] = tomllib.loads(path.read_text())
            except tomllib.TOMLDecodeError as err:
                raise ValueError(f"assets: {path}: invalid TOML: {err}") from None
        return data

    @model_validator(mode="after")
    def _check_source(self) -> Feeder:
        if self.function is not None:
            if not self.function.isidentifier():
                raise ValueError(f"source {self.source!r}: {self.function!r} is not a name")
        elif not self.source.endswith(".json"):
            raise ValueError(
                f"source {self.source!r}: neither a pandapower JSON file (.json) nor "
                f"'{FUNCTION_PREFIX}<function>'"
            )
        elif not Path(self.source).is_file():
            raise ValueError(f"source: no pandapower JSON file {self.source}")
        elif self.kwargs:
            raise ValueError("kwargs: only a pandapower.networks function takes arguments")
        return self

    @property
    def function(self) -> str | None:
        """The ``pandapower.networks`` function's name, or None for a JSON file."""
        if self.source.startswith(FUNCTION_PREFIX):
            return self.source.removeprefix(FUNCTION_PREFIX)
        return None

    @property
    def name(self) -> str:
        return self.assets.network

    def __hash__(self) -> int:  # dict fields: hash the canonical dump (load_grid's cache key)
        return hash(self.model_dump_json())


def _builtin_name(v: object) -> object:
    if isinstance(v, str) and v not in get_args(NetworkName):
        raise ValueError(
            f"{v!r} is not a built-in network {get_args(NetworkName)}; bring a feeder as a "
            f"[network] table with source = a pandapower JSON file or "
            f"'{FUNCTION_PREFIX}<function>', and assets (docs/design.md#bring-a-feeder)"
        )
    return v


Network = Annotated[
    Annotated[NetworkName, Tag("name")] | Annotated[Feeder, Tag("feeder")],
    Discriminator(lambda v: "name" if isinstance(v, str) else "feeder"),
    BeforeValidator(_builtin_name),
]
"""What a scenario's and the DSO config's ``network`` holds: a built-in name or a feeder
(errors then name the one the input is, e.g. ``network.feeder.assets.gen_kind.gas.b``)."""


def feeder_of(network: Network) -> Feeder:
    """The feeder a built-in name stands for (``ieee33``: pandapower's ``case33bw`` with its
    buses named by index; ``ieee123``: ``dso_service/networks/ieee123.json``), or ``network``."""
    if isinstance(network, Feeder):
        return network
    if network == "ieee33":
        source = f"{FUNCTION_PREFIX}case33bw"
        return Feeder(source=source, bus_names="index", assets=load_assets(network))
    path = resources.files("dso_service") / "networks" / f"{network}.json"
    return Feeder(source=str(path), assets=load_assets(network))
