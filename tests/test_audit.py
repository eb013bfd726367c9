"""The audit's search for private values in a payload (``deploy.recording.audit._leaks``) on encoded
messages: float64 and float32 hits, and a float32 coincidence among dense critic weights."""

from __future__ import annotations

import numpy as np

from bus_schema import Critic, encode
from deploy.recording import audit

P_TR_MW = 0.0837  # a private load size, as in an agent's private config


def _found(payload: bytes) -> set[str]:
    values = audit.PrivateValues()
    values.add("agent-17", P_TR_MW, "p_tr_mw", float32=True)
    bits = values.bits()
    patterns = np.array(sorted(bits), dtype="<u8")
    return audit._leaks(payload, values, bits, patterns, values.sorted_values())


def _critic(params: np.ndarray) -> bytes:
    return encode(Critic(run="r", episode=0, round=0, params=params.astype(np.float32)))


def test_a_float32_coincidence_among_dense_weights_is_not_a_leak() -> None:
    weights = np.random.default_rng(0).normal(0.0, 0.1, 20000)
    weights[123] = P_TR_MW  # one weight lands on the value, as one did in a real run
    assert _found(_critic(weights)) == set()


def test_a_lone_float32_value_is_a_leak() -> None:
    params = np.array([5.0, -3.0, 2.5, P_TR_MW, 7.0])  # no other weight within 10% of it
    assert _found(_critic(params)) == {"agent-17 p_tr_mw"}


def test_the_float64_encoding_is_found_among_dense_weights_too() -> None:
    weights = np.random.default_rng(0).normal(0.0, 0.1, 20000).astype(np.float32)
    payload = _critic(weights) + np.array([P_TR_MW], "<f8").tobytes()
    assert _found(payload) == {"agent-17 p_tr_mw"}
