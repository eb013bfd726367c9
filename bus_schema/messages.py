"""Message models of the bus contract (docs/design.md#messages).

Every message carries ``schema`` (the contract version, :data:`SCHEMA_VERSION`) and ``run``.
Arrays are numpy arrays in the models; on the wire they are msgpack maps
``{"dtype": str, "shape": [..], "data": bytes}`` (little-endian, C order), see :func:`ndarray`.
Shapes use E = parallel days of an episode, A = agents, R = renewable units (sgen), B = the
network's buses (in its bus order).

The models check everything a receiver relies on (ranges, finiteness, shapes, internal
consistency), so a model that exists is valid whether it came from the bus or from Python.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    SerializationInfo,
    field_validator,
    model_validator,
)

from bus_schema.keys import check_agent, check_run

SCHEMA_VERSION = 4
"""Version of this contract; a message with any other ``schema`` is rejected (2: a cleared
hour says which days the OPF did not clear, ``not_cleared``; 3: the days are cleared in groups,
``EpisodeStart.group_sizes``, ``Signal.start`` and ``Bid.start``; 4: every episode message
names its ``attempt``, a repeated Signal names whom the DSO still waits for
(``Signal.waiting_for``), the last Signal says whether the attempt is ``void``, and an agent
that cannot follow an attempt says so, ``Ready.withdrawn``)."""

MAX_DEMAND_MW = 50.0
"""Upper bound of one agent's demand in one day-hour, MW (the ieee33 agents peak near 1 MW,
the ieee123 ones near 2 MW; 50 MW is far above any feeder-connected aggregate)."""

MAX_CRITIC_PARAMS = 5_000_000
"""Most critic parameters one Critic message may carry (float32, 20 MB)."""

MAX_HORIZON_H = 168
"""Longest episode horizon, hours (one week)."""

DAYS_PER_YEAR = 365
"""Day indices run 0..364 (the profile year)."""

WIRE_DTYPES = ("float32", "float64", "int64", "bool")
"""The only dtypes an array may have on the wire."""

_INT64_MAX = 2**63 - 1


def group_starts(sizes: list[int]) -> list[int]:
    """First day (index into E) of each consecutive group of days of the given sizes."""
    return [int(a) for a in np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)]


class FieldError(ValueError):
    """A violation inside a model that belongs to a named (sub)field, e.g. a shape mismatch
    found by a model validator. The codec reads ``field`` to report the exact field."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def _from_wire(value: dict[Any, Any], dtype: str) -> np.ndarray:
    """Rebuild an array from its wire map, strictly: exact keys, dtype and byte count."""
    if set(value) != {"dtype", "shape", "data"}:
        raise ValueError(f"array map must have exactly dtype, shape, data; got {sorted(value)}")
    wire_dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(wire_dtype, str) or wire_dtype not in WIRE_DTYPES:
        raise ValueError(f"dtype {wire_dtype!r} not in the whitelist {list(WIRE_DTYPES)}")
    if wire_dtype != dtype:
        raise ValueError(f"dtype {wire_dtype} but this field is {dtype}")
    if not isinstance(shape, list) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        raise ValueError(f"shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise ValueError(f"data must be bytes, got {type(data).__name__}")
    le = np.dtype(dtype).newbyteorder("<")
    expected = math.prod(shape) * le.itemsize
    if len(data) != expected:
        raise ValueError(f"data has {len(data)} bytes, shape {shape} of {dtype} needs {expected}")
    if dtype == "bool" and data and max(data) > 1:
        raise ValueError("bool data must be bytes 0 or 1")
    return np.frombuffer(data, dtype=le).astype(dtype).reshape(shape)


def _to_wire(arr: np.ndarray, info: SerializationInfo) -> Any:
    """Wire map in python mode (what msgpack packs); a plain list in JSON mode (logs, audit)."""
    if info.mode == "json":
        return arr.tolist()
    le = arr.dtype.newbyteorder("<")
    return {
        "dtype": arr.dtype.name,
        "shape": list(arr.shape),
        "data": np.ascontiguousarray(arr, dtype=le).tobytes(),
    }


def ndarray(
    dtype: str,
    ndim: int,
    *,
    ge: float | None = None,
    le: float | None = None,
    min_len: int = 0,
    max_len: int | None = None,
) -> Any:
    """Annotated numpy array type of a fixed dtype and rank.

    Accepts the wire map (strict: exact dtype, byte count) or, from Python, an array or
    nested list cast with ``same_kind`` casting. Floats must be finite; ``ge``/``le`` bound
    every element; ``min_len``/``max_len`` bound the first dimension.
    """
    if dtype not in WIRE_DTYPES or ndim < 1:
        raise ValueError(f"unsupported array type {dtype}[{ndim}]")
    np_dtype = np.dtype(dtype)

    def validate(value: Any) -> np.ndarray:
        if isinstance(value, dict):
            arr = _from_wire(value, dtype)
        else:
            src = np.asarray(value)
            if src.dtype != np_dtype and not np.can_cast(src.dtype, np_dtype, "same_kind"):
                raise ValueError(f"cannot cast {src.dtype} to {dtype}")
            arr = np.array(src, dtype=np_dtype, copy=True)
        if arr.ndim != ndim:
            raise ValueError(f"rank {arr.ndim} (shape {list(arr.shape)}) but must be {ndim}")
        n = arr.shape[0]
        if n < min_len or (max_len is not None and n > max_len):
            raise ValueError(f"length {n} outside [{min_len}, {max_len}]")
        if np_dtype.kind == "f" and not np.isfinite(arr).all():
            raise ValueError("contains NaN or inf")
        if ge is not None and arr.size and arr.min() < ge:
            raise ValueError(f"element {arr.min()} < {ge}")
        if le is not None and arr.size and arr.max() > le:
            raise ValueError(f"element {arr.max()} > {le}")
        return arr

    return Annotated[
        np.ndarray,
        PlainValidator(validate),
        PlainSerializer(_to_wire, when_used="always"),
    ]


def _check_shape(field: str, arr: np.ndarray, shape: tuple[int, ...], names: str) -> None:
    if arr.shape != shape:
        raise FieldError(field, f"shape {list(arr.shape)} but must be {names} = {list(shape)}")


class _Model(BaseModel):
    """Strict base: unknown fields forbidden, equality by wire form (arrays by bytes)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.model_dump(by_alias=True) == other.model_dump(by_alias=True)

    __hash__ = None  # type: ignore[assignment]


class Message(_Model):
    """Common part of every message: the contract version and the run id."""

    schema_version: int = Field(
        default=SCHEMA_VERSION, alias="schema", description="contract version (wire: schema)"
    )
    run: str = Field(description="run id, as in the key lcdm/<run>/...")

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"unknown schema version {v}, this side speaks {SCHEMA_VERSION}")
        return v

    @field_validator("run")
    @classmethod
    def _valid_run(cls, v: str) -> str:
        if v == "*":
            raise ValueError("a message's run cannot be the wildcard")
        return check_run(v)


Episode = Annotated[int, Field(ge=0, le=_INT64_MAX, description="episode counter, from 0")]
Attempt = Annotated[
    int,
    Field(
        ge=0,
        le=_INT64_MAX,
        description="run of the episode: the DSO's starts of it so far, from 0; a higher "
        "attempt of the same episode replaces a lower one",
    ),
]
Hour = Annotated[int, Field(ge=0, le=MAX_HORIZON_H, description="hour index within an episode")]
Horizon = Annotated[int, Field(ge=1, le=MAX_HORIZON_H, description="hours per episode (24)")]


class EpisodeStart(Message):
    """``dso/episode``: the DSO starts an episode of E parallel days."""

    episode: Episode
    attempt: Attempt = 0
    split: Literal["train", "eval"] = Field(description="training days or held-out test days")
    days: ndarray("int64", 1, ge=0, le=DAYS_PER_YEAR - 1, min_len=1) = Field(
        description="[E] day-of-year indices 0..364 of the E parallel days"
    )
    seed: int = Field(ge=0, le=_INT64_MAX, description="episode seed (agents' sampling)")
    horizon: Horizon = 24
    group_sizes: list[Annotated[int, Field(ge=1)]] | None = Field(
        None,
        description="sizes of the consecutive groups of days the DSO clears apart (sum E); "
        "None: one group of all E days",
    )

    @model_validator(mode="after")
    def _groups_cover_days(self) -> EpisodeStart:
        if self.group_sizes is not None and sum(self.group_sizes) != self.n_envs:
            raise FieldError(
                "group_sizes", f"sum {sum(self.group_sizes)} but E = len(days) = {self.n_envs}"
            )
        return self

    @property
    def n_envs(self) -> int:
        return int(self.days.shape[0])

    @property
    def groups(self) -> list[tuple[int, int]]:
        """(start, size) of every group of days, in day order."""
        sizes = self.group_sizes or [self.n_envs]
        return list(zip(group_starts(sizes), sizes, strict=True))

    envs_field: ClassVar[str] = "days"


class SignalCleared(_Model):
    """``Signal.cleared``: the wire form of one hour's market clearing, E days x A agent buses."""

    dlmp_usd_per_mwh: ndarray("float64", 2, min_len=1) = Field(
        description="[E, A] DLMP at each agent bus, $/MWh (dual of the bus balance (12))"
    )
    ci_t_per_mwh: ndarray("float64", 2, min_len=1) = Field(
        description="[E, A] nodal carbon intensity at each agent bus, t/MWh ((26))"
    )
    demand_mw: ndarray("float64", 2, ge=0.0, le=MAX_DEMAND_MW, min_len=1) = Field(
        description="[E, A] cleared (bid or imputed) demand of each agent, MW, in [0, 50]"
    )
    imputed: ndarray("bool", 2, min_len=1) = Field(
        description="[E, A] True where this hour's bid of that agent was imputed"
    )
    not_cleared: ndarray("bool", 1, min_len=1) = Field(
        description="[E] True where the OPF did not clear that day's hour (infeasible or "
        "failed): its prices, intensities, shed and voltage are not values; leave it out"
    )
    shed_mw: ndarray("float64", 2, min_len=1) = Field(
        description="[E, A] load shed at each agent bus, MW"
    )
    v_pu_min: ndarray("float64", 1, min_len=1) = Field(
        description="[E] lowest bus voltage magnitude in the network that hour, p.u."
    )

    @model_validator(mode="after")
    def _consistent(self) -> SignalCleared:
        shape = self.dlmp_usd_per_mwh.shape
        for name in ("ci_t_per_mwh", "demand_mw", "imputed", "shed_mw"):
            _check_shape(name, getattr(self, name), shape, "(E, A) of dlmp_usd_per_mwh")
        _check_shape("v_pu_min", self.v_pu_min, shape[:1], "(E,)")
        _check_shape("not_cleared", self.not_cleared, shape[:1], "(E,)")
        return self


class Forecast(_Model):
    """The public forecast for one hour, for E days."""

    hour_of_day: int = Field(ge=0, le=23, description="hour of day 0..23 of the forecast hour")
    price_usd_per_mwh: ndarray("float64", 1, min_len=1) = Field(
        description="[E] wholesale (grid import) price, $/MWh"
    )
    grid_ci_t_per_mwh: ndarray("float64", 1, ge=0.0, min_len=1) = Field(
        description="[E] carbon intensity of grid imports, t/MWh"
    )
    res_avail_mw: ndarray("float64", 2, ge=0.0, min_len=1) = Field(
        description="[E, R] available output of each renewable unit (sgen order), MW"
    )

    @model_validator(mode="after")
    def _consistent(self) -> Forecast:
        n = self.price_usd_per_mwh.shape[0]
        _check_shape("grid_ci_t_per_mwh", self.grid_ci_t_per_mwh, (n,), "(E,)")
        if self.res_avail_mw.shape[0] != n:
            raise FieldError(
                "res_avail_mw",
                f"shape {list(self.res_avail_mw.shape)} but E must be {n}",
            )
        return self


class Signal(Message):
    """``dso/signal``: cleared results of hour t-1 and the forecast for hour t, for the group
    of days that begins at ``start`` (all E days with one group)."""

    episode: Episode
    attempt: Attempt = 0
    t: Hour
    horizon: Horizon
    start: int = Field(
        0,
        ge=0,
        lt=DAYS_PER_YEAR,
        description="first day (index into EpisodeStart.days) of "
        "the group this signal covers; its arrays have that group's size in place of E",
    )
    agent_ids: list[str] = Field(
        min_length=1, description="agent ids in the order of the A columns of `cleared`"
    )
    cleared: SignalCleared | None = Field(
        description="results of hour t-1; None exactly when t == 0"
    )
    forecast: Forecast | None = Field(
        description="forecast for hour t; None exactly when t == horizon"
    )
    waiting_for: list[str] = Field(
        default_factory=list,
        description="a repeat of this signal: the agents the DSO still waits for in its slot "
        "(their bid for hour t, or their Ready after the last hour); empty on the first put",
    )
    void: bool = Field(
        False,
        description="last signal only (t == horizon): the attempt is void, learn nothing from it",
    )

    @field_validator("agent_ids")
    @classmethod
    def _valid_agents(cls, v: list[str]) -> list[str]:
        for a in v:
            check_agent(a)
            if a == "*":
                raise ValueError("agent id cannot be the wildcard")
        if len(set(v)) != len(v):
            raise ValueError(f"duplicate agent ids in {v}")
        return v

    @model_validator(mode="after")
    def _waiting_for_known(self) -> Signal:
        if unknown := sorted(set(self.waiting_for) - set(self.agent_ids)):
            raise FieldError("waiting_for", f"agents {unknown} are not in agent_ids")
        if self.void and self.t != self.horizon:
            raise FieldError("void", f"only the last signal (t == horizon) can void, t = {self.t}")
        return self

    @model_validator(mode="after")
    def _consistent(self) -> Signal:
        if self.t > self.horizon:
            raise FieldError("t", f"t = {self.t} beyond horizon {self.horizon}")
        if (self.cleared is None) != (self.t == 0):
            raise FieldError("cleared", f"must be None exactly when t == 0 (t = {self.t})")
        if (self.forecast is None) != (self.t == self.horizon):
            raise FieldError("forecast", f"must be None exactly when t == horizon (t = {self.t})")
        if self.cleared is None and self.forecast is None:
            raise FieldError("cleared", "a signal must carry cleared results or a forecast")
        n_agents = len(self.agent_ids)
        if self.cleared is not None:
            shape = self.cleared.dlmp_usd_per_mwh.shape
            if shape[1] != n_agents:
                raise FieldError(
                    "cleared.dlmp_usd_per_mwh",
                    f"shape {list(shape)} but A = len(agent_ids) = {n_agents}",
                )
        if self.cleared is not None and self.forecast is not None:
            e_c = self.cleared.dlmp_usd_per_mwh.shape[0]
            e_f = self.forecast.price_usd_per_mwh.shape[0]
            if e_c != e_f:
                raise FieldError(
                    "forecast.price_usd_per_mwh",
                    f"E = {e_f} but cleared results have E = {e_c}",
                )
        return self

    @property
    def n_envs(self) -> int:
        if self.cleared is not None:
            return int(self.cleared.dlmp_usd_per_mwh.shape[0])
        assert self.forecast is not None
        return int(self.forecast.price_usd_per_mwh.shape[0])

    @property
    def envs_field(self) -> str:
        """Name of the field whose first dimension is E (for error messages)."""
        return (
            "cleared.dlmp_usd_per_mwh" if self.cleared is not None else "forecast.price_usd_per_mwh"
        )


class Bid(Message):
    """``agent/<id>/bid``: one agent's total demand for hour t, each day of the group that
    begins at ``start`` (all E days with one group)."""

    episode: Episode
    attempt: Attempt = 0
    t: Annotated[int, Field(ge=0, lt=MAX_HORIZON_H, description="hour index of the bid")]
    start: int = Field(
        0, ge=0, lt=DAYS_PER_YEAR, description="first day of the group (as Signal.start)"
    )
    demand_mw: ndarray("float64", 1, ge=0.0, le=MAX_DEMAND_MW, min_len=1) = Field(
        description="[E] total demand of the agent in hour t, MW, in [0, MAX_DEMAND_MW]"
    )

    @property
    def n_envs(self) -> int:
        return int(self.demand_mw.shape[0])

    envs_field: ClassVar[str] = "demand_mw"


class Ready(Message):
    """``agent/<id>/ready``: the agent finished its update and consensus for the attempt, or
    (``withdrawn``) it cannot follow the attempt and is not to be waited for in it."""

    episode: Episode
    attempt: Attempt = 0
    withdrawn: bool = Field(False, description="not in this attempt: do not wait for it")


class Critic(Message):
    """``agent/<id>/critic``: flat reward-critic parameters for consensus round ``round``."""

    episode: Episode
    round: int = Field(ge=0, le=_INT64_MAX, description="consensus round within the episode")
    params: ndarray("float32", 1, min_len=1, max_len=MAX_CRITIC_PARAMS) = Field(
        description="[n] flat float32 critic parameters, 1 <= n <= MAX_CRITIC_PARAMS"
    )


class BusResults(Message):
    """``dso/buses``: the public per-bus results of one cleared hour of the group of days that
    begins at ``start``, at every bus of the network (its bus order; names as pandapower's
    ``res_bus``), for whoever draws the feeder (``lcdm view``, a recording). Float32: what a
    map of the feeder needs, 1.7 kB for one day-hour of ieee123 (119 buses). The agents' own
    results are on the Signal; this adds nothing private of anyone's
    (docs/design.md#access-control)."""

    episode: Episode
    attempt: Attempt = 0
    t: Annotated[int, Field(ge=0, lt=MAX_HORIZON_H, description="the hour cleared (a Bid's t)")]
    start: int = Field(
        0, ge=0, lt=DAYS_PER_YEAR, description="first day of the group (as Signal.start)"
    )
    vm_pu: ndarray("float32", 2, ge=0.0, min_len=1) = Field(
        description="[E, B] voltage magnitude at each bus, p.u."
    )
    dlmp_usd_per_mwh: ndarray("float32", 2, min_len=1) = Field(
        description="[E, B] DLMP at each bus, $/MWh (dual of the bus balance (12))"
    )
    ci_t_per_mwh: ndarray("float32", 2, min_len=1) = Field(
        description="[E, B] nodal carbon intensity at each bus, t/MWh ((26))"
    )
    not_cleared: ndarray("bool", 1, min_len=1) = Field(
        description="[E] True where the OPF did not clear that day's hour: its values are 0, "
        "not values"
    )

    @model_validator(mode="after")
    def _consistent(self) -> BusResults:
        shape = self.vm_pu.shape
        if shape[1] < 1:
            raise FieldError("vm_pu", f"shape {list(shape)}: no bus")
        for name in ("dlmp_usd_per_mwh", "ci_t_per_mwh"):
            _check_shape(name, getattr(self, name), shape, "(E, B) of vm_pu")
        _check_shape("not_cleared", self.not_cleared, shape[:1], "(E,)")
        return self

    @property
    def n_envs(self) -> int:
        return int(self.vm_pu.shape[0])

    envs_field: ClassVar[str] = "vm_pu"


AnyMessage = EpisodeStart | Signal | Bid | Ready | Critic | BusResults
