"""The bus contract's codec: round trips (property-based) and one test per rejection case."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import bus_schema as bs
from bus_schema import (
    MAX_CRITIC_PARAMS,
    MAX_DEMAND_MW,
    MAX_PAYLOAD_BYTES,
    Bid,
    BusResults,
    Critic,
    EpisodeStart,
    Ready,
    SchemaError,
    Signal,
    decode,
    encode,
)

RUN = "run-1"
SIGNAL_KEY = bs.signal_key(RUN)
BID_KEY = bs.bid_key(RUN, "12")
CRITIC_KEY = bs.critic_key(RUN, "17")
EPISODE_KEY = bs.episode_key(RUN)
BUSES_KEY = bs.buses_key(RUN)

FAST = settings(max_examples=40, deadline=None)


def finite(dtype: str, shape: tuple[int, ...], lo: float = -1e6, hi: float = 1e6) -> Any:
    """Finite arrays of ``dtype``: elements drawn at the dtype's own width (a 64-bit draw is not
    representable in float32), without subnormals (a NumPy built flush-to-zero turns them into 0,
    which newer hypothesis rejects)."""
    width = np.dtype(dtype).itemsize * 8
    elements = st.floats(lo, hi, allow_nan=False, allow_subnormal=False, width=width)
    return hnp.arrays(dtype, shape, elements=elements)


@st.composite
def signals(draw: st.DrawFn) -> Signal:
    n_envs = draw(st.integers(1, 5))
    A = draw(st.integers(1, 6))
    R = draw(st.integers(0, 4))
    horizon = draw(st.integers(1, 48))
    t = draw(st.integers(0, horizon))
    agents = draw(
        st.lists(st.from_regex(r"[0-9]{1,4}", fullmatch=True), min_size=A, max_size=A, unique=True)
    )
    cleared = None
    if t > 0:
        cleared = {
            "dlmp_usd_per_mwh": draw(finite("float64", (n_envs, A))),
            "ci_t_per_mwh": draw(finite("float64", (n_envs, A), 0.0, 2.0)),
            "demand_mw": draw(finite("float64", (n_envs, A), 0.0, MAX_DEMAND_MW)),
            "imputed": draw(hnp.arrays("bool", (n_envs, A))),
            "not_cleared": draw(hnp.arrays("bool", (n_envs,))),
            "shed_mw": draw(finite("float64", (n_envs, A), 0.0, 10.0)),
            "v_pu_min": draw(finite("float64", (n_envs,), 0.8, 1.1)),
        }
    forecast = None
    if t < horizon:
        forecast = {
            "hour_of_day": t % 24,
            "price_usd_per_mwh": draw(finite("float64", (n_envs,))),
            "grid_ci_t_per_mwh": draw(finite("float64", (n_envs,), 0.0, 2.0)),
            "res_avail_mw": draw(finite("float64", (n_envs, R), 0.0, 5.0)),
        }
    return Signal(
        run=RUN,
        episode=draw(st.integers(0, 10**6)),
        t=t,
        horizon=horizon,
        agent_ids=agents,
        cleared=cleared,
        forecast=forecast,
    )


def roundtrip(key: str, msg: bs.Message, **kw: Any) -> bs.Message:
    back = decode(key, encode(msg), **kw)
    assert type(back) is type(msg)
    assert back == msg
    return back


@FAST
@given(signals())
def test_signal_roundtrip(msg: Signal) -> None:
    back = roundtrip(SIGNAL_KEY, msg, n_envs=msg.n_envs)
    assert isinstance(back, Signal)
    assert back.agent_ids == msg.agent_ids
    if msg.cleared is not None:
        assert back.cleared is not None
        np.testing.assert_array_equal(back.cleared.dlmp_usd_per_mwh, msg.cleared.dlmp_usd_per_mwh)
        assert back.cleared.imputed.dtype == np.bool_
    if msg.forecast is not None:
        assert back.forecast is not None
        assert back.forecast.res_avail_mw.shape == msg.forecast.res_avail_mw.shape


@FAST
@given(
    st.integers(1, 8).flatmap(
        lambda n_envs: st.tuples(
            hnp.arrays("int64", (n_envs,), elements=st.integers(0, 364)),
            st.integers(0, 2**63 - 1),
            st.sampled_from(["train", "eval"]),
            st.integers(1, 168),
        )
    )
)
def test_episode_roundtrip(args: tuple[np.ndarray, int, str, int]) -> None:
    days, seed, split, horizon = args
    msg = EpisodeStart(run=RUN, episode=3, split=split, days=days, seed=seed, horizon=horizon)
    back = roundtrip(EPISODE_KEY, msg, n_envs=len(days))
    assert isinstance(back, EpisodeStart)
    assert back.days.dtype == np.int64
    np.testing.assert_array_equal(back.days, days)


@FAST
@given(st.integers(1, 16).flatmap(lambda n_envs: finite("float64", (n_envs,), 0.0, MAX_DEMAND_MW)))
def test_bid_roundtrip(demand: np.ndarray) -> None:
    back = roundtrip(BID_KEY, Bid(run=RUN, episode=0, t=5, demand_mw=demand), n_envs=len(demand))
    assert isinstance(back, Bid)
    assert back.demand_mw.tobytes() == demand.tobytes()
    assert back.demand_mw.flags.writeable


@FAST
@given(
    st.integers(1, 2000).flatmap(lambda n: finite("float32", (n,), -1e3, 1e3)), st.integers(0, 9)
)
def test_critic_roundtrip(params: np.ndarray, rnd: int) -> None:
    back = roundtrip(CRITIC_KEY, Critic(run=RUN, episode=2, round=rnd, params=params))
    assert isinstance(back, Critic)
    assert back.params.dtype == np.float32
    assert back.params.tobytes() == params.tobytes()


def test_ready_roundtrip_and_wire_names() -> None:
    msg = Ready(run=RUN, episode=7)
    wire = msgpack.unpackb(encode(msg))
    assert wire == {
        "schema": bs.SCHEMA_VERSION,
        "run": RUN,
        "episode": 7,
        "attempt": 0,
        "withdrawn": False,
    }
    roundtrip(bs.ready_key(RUN, "12"), msg)


def good_buses(n_envs: int = 2, n_bus: int = 128) -> BusResults:
    rng = np.random.default_rng(1)
    return BusResults(
        run=RUN,
        episode=1,
        t=4,
        vm_pu=rng.uniform(0.93, 1.05, (n_envs, n_bus)).astype(np.float32),
        dlmp_usd_per_mwh=rng.uniform(20, 80, (n_envs, n_bus)).astype(np.float32),
        ci_t_per_mwh=rng.uniform(0, 1, (n_envs, n_bus)).astype(np.float32),
        not_cleared=np.zeros(n_envs, bool),
    )


def test_bus_results_roundtrip_compact_and_checked_against_the_groups() -> None:
    msg = good_buses(n_envs=1)
    payload = encode(msg)
    assert len(payload) < 1800  # 128 buses (ieee123: 119): 3 x 128 float32 and ~220 bytes
    back = roundtrip(BUSES_KEY, msg, n_envs=1)
    assert isinstance(back, BusResults) and back.vm_pu.dtype == np.float32
    assert bs.message_type(BUSES_KEY) is BusResults
    assert bs.parse_key(BUSES_KEY) == bs.ParsedKey(RUN, "buses")
    with pytest.raises(SchemaError, match="field vm_pu: E = 1 but this run has E = 2"):
        decode(BUSES_KEY, payload, n_envs=2)
    with pytest.raises(SchemaError, match="field start: 0 is not the start of a group"):
        decode(BUSES_KEY, payload, groups={1: 1})


@pytest.mark.parametrize(
    ("name", "value", "field"),
    [
        ("dlmp_usd_per_mwh", np.zeros((2, 127), np.float32), "dlmp_usd_per_mwh"),
        ("ci_t_per_mwh", np.zeros((3, 128), np.float32), "ci_t_per_mwh"),
        ("not_cleared", np.zeros(3, bool), "not_cleared"),
        ("vm_pu", np.zeros((2, 0), np.float32), "vm_pu"),
        ("vm_pu", np.zeros(2, np.float32), "vm_pu"),  # rank 1
        ("vm_pu", np.zeros((2, 128)), "vm_pu"),  # float64, not the field's float32
        ("vm_pu", np.full((2, 128), -1.0, np.float32), "vm_pu"),
        ("dlmp_usd_per_mwh", np.full((2, 128), np.inf, np.float32), "dlmp_usd_per_mwh"),
    ],
)
def test_rejects_bus_results_of_bad_shapes_and_values(
    name: str, value: np.ndarray, field: str
) -> None:
    w = wire(good_buses())
    w[name] = arr(value)
    rejects(BUSES_KEY, pack(w), field)


def test_largest_critic_roundtrip() -> None:
    params = np.arange(MAX_CRITIC_PARAMS, dtype=np.float32)
    payload = encode(Critic(run=RUN, episode=0, round=0, params=params))
    assert len(payload) < MAX_PAYLOAD_BYTES
    back = decode(CRITIC_KEY, payload)
    assert isinstance(back, Critic) and back.params[-1] == params[-1]


# ---------------------------------------------------------------- rejections


def good_signal(n_envs: int = 2, A: int = 3, R: int = 2, t: int = 4) -> Signal:
    rng = np.random.default_rng(0)
    return Signal(
        run=RUN,
        episode=1,
        t=t,
        horizon=24,
        agent_ids=[str(12 + i) for i in range(A)],
        cleared={
            "dlmp_usd_per_mwh": rng.uniform(20, 80, (n_envs, A)),
            "ci_t_per_mwh": rng.uniform(0, 1, (n_envs, A)),
            "demand_mw": rng.uniform(0, 1, (n_envs, A)),
            "imputed": np.zeros((n_envs, A), bool),
            "not_cleared": np.zeros(n_envs, bool),
            "shed_mw": np.zeros((n_envs, A)),
            "v_pu_min": np.full(n_envs, 0.95),
        },
        forecast={
            "hour_of_day": t,
            "price_usd_per_mwh": rng.uniform(20, 80, n_envs),
            "grid_ci_t_per_mwh": rng.uniform(0, 1, n_envs),
            "res_avail_mw": rng.uniform(0, 1, (n_envs, R)),
        },
    )


def good_bid(n_envs: int = 2) -> Bid:
    return Bid(run=RUN, episode=1, t=4, demand_mw=np.full(n_envs, 0.5))


def wire(msg: bs.Message) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg))


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def arr(a: np.ndarray, **override: Any) -> dict[str, Any]:
    m = {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}
    m.update(override)
    return m


def rejects(key: str, payload: bytes, field: str, *, n_envs: int | None = None) -> SchemaError:
    with pytest.raises(SchemaError) as info:
        decode(key, payload, n_envs=n_envs)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.key == key and key in str(err)
    assert err.field == field and field in str(err), str(err)
    assert err.reason in str(err)
    return err


def test_rejects_bytes_that_are_not_msgpack() -> None:
    rejects(BID_KEY, b"\xc1\x00garbage", "payload")


def test_rejects_a_payload_that_is_not_a_map() -> None:
    rejects(BID_KEY, pack([1, 2, 3]), "payload")


def test_rejects_every_truncation() -> None:
    payload = encode(good_bid())
    for cut in range(len(payload)):
        err = rejects(BID_KEY, payload[:cut], "payload")
        assert cut == 0 or "truncated" in err.reason


def test_rejects_trailing_bytes() -> None:
    rejects(BID_KEY, encode(good_bid()) + b"\x00", "payload")


def test_rejects_an_unknown_schema_version() -> None:
    w = wire(good_bid())
    w["schema"] = bs.SCHEMA_VERSION + 1
    err = rejects(BID_KEY, pack(w), "schema")
    assert "version" in err.reason


def test_rejects_a_missing_schema_version() -> None:
    w = wire(good_bid())
    del w["schema"]
    rejects(BID_KEY, pack(w), "schema")


def test_rejects_a_missing_field() -> None:
    w = wire(good_bid())
    del w["t"]
    err = rejects(BID_KEY, pack(w), "t")
    assert "required" in err.reason.lower()


def test_rejects_a_missing_nested_field() -> None:
    w = wire(good_signal())
    del w["cleared"]["shed_mw"]
    rejects(SIGNAL_KEY, pack(w), "cleared.shed_mw")


def test_rejects_an_unknown_field() -> None:
    w = wire(good_bid())
    w["agent_utility"] = 3.0
    err = rejects(BID_KEY, pack(w), "agent_utility")
    assert "extra" in err.reason.lower()


def test_rejects_the_python_name_of_the_schema_field() -> None:
    w = wire(good_bid())
    w["schema_version"] = w["schema"]
    rejects(BID_KEY, pack(w), "schema_version")


def test_rejects_bool_data_other_than_zero_or_one() -> None:
    w = wire(good_signal(n_envs=2, A=3))
    w["cleared"]["imputed"]["data"] = b"\x00\x01\x02\x00\x00\x00"
    rejects(SIGNAL_KEY, pack(w), "cleared.imputed")


def test_rejects_a_wrongly_typed_scalar() -> None:
    w = wire(good_bid())
    w["episode"] = "1"
    rejects(BID_KEY, pack(w), "episode")


def test_rejects_nan_in_an_array() -> None:
    w = wire(good_signal())
    dlmp = good_signal().cleared.dlmp_usd_per_mwh.copy()
    dlmp[1, 2] = np.nan
    w["cleared"]["dlmp_usd_per_mwh"] = arr(dlmp)
    err = rejects(SIGNAL_KEY, pack(w), "cleared.dlmp_usd_per_mwh")
    assert "NaN" in err.reason


def test_rejects_inf_in_an_array() -> None:
    w = wire(good_signal())
    w["forecast"]["price_usd_per_mwh"] = arr(np.array([1.0, np.inf]))
    rejects(SIGNAL_KEY, pack(w), "forecast.price_usd_per_mwh")


def test_rejects_nan_in_critic_params() -> None:
    w = wire(Critic(run=RUN, episode=0, round=0, params=np.ones(4, np.float32)))
    w["params"] = arr(np.array([1.0, np.nan, 0.0, 0.0], np.float32))
    rejects(CRITIC_KEY, pack(w), "params")


def test_rejects_nan_as_a_scalar() -> None:
    w = wire(good_bid())
    w["t"] = float("nan")
    rejects(BID_KEY, pack(w), "t")


def test_rejects_negative_demand() -> None:
    w = wire(good_bid())
    w["demand_mw"] = arr(np.array([0.5, -0.01]))
    err = rejects(BID_KEY, pack(w), "demand_mw")
    assert "< 0" in err.reason


def test_rejects_demand_above_the_bound() -> None:
    w = wire(good_bid())
    w["demand_mw"] = arr(np.array([0.5, MAX_DEMAND_MW * 1.01]))
    rejects(BID_KEY, pack(w), "demand_mw")


def test_rejects_negative_cleared_demand() -> None:
    w = wire(good_signal())
    w["cleared"]["demand_mw"] = arr(-np.ones((2, 3)))
    rejects(SIGNAL_KEY, pack(w), "cleared.demand_mw")


def test_rejects_day_index_out_of_year() -> None:
    w = wire(EpisodeStart(run=RUN, episode=0, split="eval", days=[0, 1], seed=1))
    w["days"] = arr(np.array([0, 365], np.int64))
    rejects(EPISODE_KEY, pack(w), "days")


def test_rejects_arrays_of_inconsistent_days_in_cleared() -> None:
    w = wire(good_signal())
    w["cleared"]["ci_t_per_mwh"] = arr(np.zeros((3, 3)))
    rejects(SIGNAL_KEY, pack(w), "cleared.ci_t_per_mwh")


def test_rejects_voltage_of_wrong_length() -> None:
    w = wire(good_signal())
    w["cleared"]["v_pu_min"] = arr(np.ones(3))
    rejects(SIGNAL_KEY, pack(w), "cleared.v_pu_min")


def test_rejects_columns_that_do_not_match_agent_ids() -> None:
    w = wire(good_signal(A=3))
    w["agent_ids"] = ["12", "17"]
    rejects(SIGNAL_KEY, pack(w), "cleared.dlmp_usd_per_mwh")


def test_rejects_forecast_with_other_days_than_cleared() -> None:
    w = wire(good_signal(n_envs=2))
    w["forecast"] = wire(good_signal(n_envs=3))["forecast"]
    rejects(SIGNAL_KEY, pack(w), "forecast.price_usd_per_mwh")


def test_rejects_renewables_with_other_days() -> None:
    w = wire(good_signal(n_envs=2))
    w["forecast"]["res_avail_mw"] = arr(np.zeros((1, 2)))
    rejects(SIGNAL_KEY, pack(w), "forecast.res_avail_mw")


def test_rejects_signal_days_other_than_the_runs() -> None:
    rejects(SIGNAL_KEY, encode(good_signal(n_envs=2)), "cleared.dlmp_usd_per_mwh", n_envs=4)


def test_rejects_bid_days_other_than_the_runs() -> None:
    rejects(BID_KEY, encode(good_bid(n_envs=2)), "demand_mw", n_envs=3)


def test_rejects_array_data_of_the_wrong_length() -> None:
    w = wire(good_bid(n_envs=2))
    w["demand_mw"]["data"] = w["demand_mw"]["data"][:-1]
    err = rejects(BID_KEY, pack(w), "demand_mw")
    assert "bytes" in err.reason


def test_rejects_a_dtype_outside_the_whitelist() -> None:
    w = wire(good_bid(n_envs=2))
    w["demand_mw"] = arr(np.array([0.5, 0.5], np.float16))
    err = rejects(BID_KEY, pack(w), "demand_mw")
    assert "whitelist" in err.reason


def test_rejects_a_whitelisted_dtype_the_field_does_not_have() -> None:
    w = wire(good_bid(n_envs=2))
    w["demand_mw"] = arr(np.array([0.5, 0.5], np.float32))
    rejects(BID_KEY, pack(w), "demand_mw")


def test_rejects_a_wrong_rank() -> None:
    w = wire(good_bid(n_envs=2))
    w["demand_mw"] = arr(np.full((2, 1), 0.5))
    err = rejects(BID_KEY, pack(w), "demand_mw")
    assert "rank" in err.reason


def test_rejects_a_malformed_array_map() -> None:
    w = wire(good_bid(n_envs=2))
    w["demand_mw"]["order"] = "F"
    rejects(BID_KEY, pack(w), "demand_mw")


def test_rejects_an_oversized_payload_before_unpacking() -> None:
    err = rejects(CRITIC_KEY, b"\xc1" * (MAX_PAYLOAD_BYTES + 1), "payload")
    assert "MAX_PAYLOAD_BYTES" in err.reason


def test_rejects_too_many_critic_params() -> None:
    w = wire(Critic(run=RUN, episode=0, round=0, params=np.ones(1, np.float32)))
    w["params"] = arr(np.zeros(MAX_CRITIC_PARAMS + 1, np.float32))
    rejects(CRITIC_KEY, pack(w), "params")


def test_rejects_empty_critic_params() -> None:
    w = wire(Critic(run=RUN, episode=0, round=0, params=np.ones(1, np.float32)))
    w["params"] = arr(np.zeros(0, np.float32))
    rejects(CRITIC_KEY, pack(w), "params")


def test_rejects_an_unknown_key() -> None:
    key = bs.bid_key(RUN, "12").removesuffix("bid") + "reward"  # not a contract key
    rejects(key, encode(good_bid()), "key")


def test_every_key_builder_parses_back_to_its_parts() -> None:
    built = {
        bs.episode_key(RUN): bs.ParsedKey(RUN, "episode"),
        bs.signal_key(RUN): bs.ParsedKey(RUN, "signal"),
        bs.buses_key(RUN): bs.ParsedKey(RUN, "buses"),
        bs.bid_key(RUN, "12"): bs.ParsedKey(RUN, "bid", "12"),
        bs.ready_key(RUN, "17"): bs.ParsedKey(RUN, "ready", "17"),
        bs.critic_key(RUN, "a_1"): bs.ParsedKey(RUN, "critic", "a_1"),
        bs.alive_dso_key(RUN): bs.ParsedKey(RUN, "alive_dso"),
        bs.alive_agent_key(RUN, "25"): bs.ParsedKey(RUN, "alive_agent", "25"),
    }
    for key, parts in built.items():
        assert bs.parse_key(key) == parts, key
    assert bs.agent_of(bs.critic_key(RUN, "a_1")) == "a_1"
    assert bs.agent_of(bs.alive_agent_key(RUN, "25")) is None  # a token, not a message
    assert bs.alive_agent_of(bs.alive_agent_key(RUN, "25")) == "25"
    assert bs.alive_agent_of(bs.bid_key(RUN, "25")) is None
    assert bs.parse_key(bs.alive_dso_key(RUN)).is_liveliness
    assert not bs.parse_key(bs.bid_key(RUN, "12")).is_liveliness


def test_wildcard_expressions_and_foreign_keys_do_not_parse() -> None:
    for key in (
        bs.bid_key(RUN, bs.ANY_AGENT),
        bs.alive_agent_key(RUN, bs.ANY_AGENT),
        bs.dso_messages(RUN),
        bs.everything_alive(RUN),
        bs.everything(RUN),
        bs.signal_key(RUN) + "/extra",
        "other/" + bs.signal_key(RUN),
    ):
        assert bs.parse_key(key) is None, key


def test_rejects_a_message_of_another_run() -> None:
    other = bs.bid_key("run-2", "12")
    err = rejects(other, encode(good_bid()), "run")
    assert RUN in err.reason


def test_rejects_a_message_of_the_wrong_type_for_its_key() -> None:
    rejects(BID_KEY, encode(Ready(run=RUN, episode=1)), "t")


def test_rejects_cleared_results_at_hour_zero() -> None:
    w = wire(good_signal(t=4))
    w["t"] = 0
    rejects(SIGNAL_KEY, pack(w), "cleared")


def test_rejects_a_forecast_at_the_horizon() -> None:
    w = wire(good_signal(t=4))
    w["t"] = w["horizon"]
    rejects(SIGNAL_KEY, pack(w), "forecast")


def test_rejects_duplicate_agent_ids() -> None:
    w = wire(good_signal(A=3))
    w["agent_ids"] = ["12", "13", "12"]
    rejects(SIGNAL_KEY, pack(w), "agent_ids")


def test_python_construction_validates_too() -> None:
    with pytest.raises(ValueError, match="NaN"):
        Bid(run=RUN, episode=0, t=0, demand_mw=[np.nan])
    with pytest.raises(ValueError, match="schema version"):
        Ready(run=RUN, episode=0, schema=99)
