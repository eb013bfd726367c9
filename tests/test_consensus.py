"""Metropolis weights and the consensus step (53) with re-normalisation over who was heard."""

from __future__ import annotations

import numpy as np
import pytest

from load_agent.consensus import consensus_distance, metropolis_weights, mix, weights_row


def adjacency(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    adj = np.zeros((n, n), dtype=bool)
    for u, v in edges:
        adj[u, v] = adj[v, u] = True
    return adj


def random_connected(rng: np.random.Generator, n: int) -> np.ndarray:
    """A random spanning tree plus a few random chords."""
    edges = [(k, int(rng.integers(k))) for k in range(1, n)]
    edges += [tuple(int(v) for v in rng.choice(n, 2, replace=False)) for _ in range(n // 2)]
    return adjacency(n, edges)


GRAPHS = {
    "path5": adjacency(5, [(0, 1), (1, 2), (2, 3), (3, 4)]),
    "star5": adjacency(5, [(0, k) for k in range(1, 5)]),
    "ring6": adjacency(6, [(k, (k + 1) % 6) for k in range(6)]),
    "complete4": ~np.eye(4, dtype=bool),
    "isolated": adjacency(4, [(0, 1), (1, 2)]),
    **{f"random{s}": random_connected(np.random.default_rng(s), 8) for s in range(3)},
}


@pytest.mark.parametrize("name", GRAPHS)
def test_metropolis_weights_symmetric_doubly_stochastic(name: str) -> None:
    adj = GRAPHS[name]
    W = metropolis_weights(adj)
    np.testing.assert_allclose(W, W.T, atol=0)
    np.testing.assert_allclose(W.sum(axis=0), 1.0, atol=1e-15)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-15)
    assert (W >= 0).all() and (np.diag(W) > 0).all()
    off_graph = ~adj & ~np.eye(len(adj), dtype=bool)
    assert (W[off_graph] == 0).all() and (W[adj] > 0).all()


def test_metropolis_values_on_a_path() -> None:
    # degrees 1, 2, 1: W01 = W12 = 1/(1+2); W00 = 1 - 1/3; W11 = 1 - 2/3
    W = metropolis_weights(GRAPHS["path5"][:3, :3])
    np.testing.assert_allclose(W, [[2 / 3, 1 / 3, 0], [1 / 3, 1 / 3, 1 / 3], [0, 1 / 3, 2 / 3]])


def test_metropolis_rejects_asymmetric_or_non_square() -> None:
    with pytest.raises(ValueError, match="symmetric"):
        metropolis_weights(np.array([[0, 1], [0, 0]]))
    with pytest.raises(ValueError, match="square"):
        metropolis_weights(np.zeros((2, 3)))


IDS = ["a", "b", "c", "d", "e", "f"]
EDGES = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("e", "f"), ("b", "e")]


def test_weights_row_is_the_metropolis_row_over_neighbours() -> None:
    row = weights_row("b", IDS, EDGES)
    assert set(row) == {"a", "b", "c", "e"}
    W = metropolis_weights(adjacency(6, [(IDS.index(u), IDS.index(v)) for u, v in EDGES]))
    assert row == pytest.approx({a: W[1, IDS.index(a)] for a in row})
    assert sum(row.values()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown"):
        weights_row("a", IDS, [("a", "z")])


def mixing_round(params: dict[str, np.ndarray], heard: dict[str, set[str]]) -> dict:
    rows = {a: weights_row(a, IDS, EDGES) for a in IDS}
    return {a: mix(a, params[a], {j: params[j] for j in heard[a]}, rows[a]) for a in IDS}


def test_repeated_mixing_converges_to_the_mean() -> None:
    rng = np.random.default_rng(0)
    params = {a: rng.normal(size=7) for a in IDS}
    mean = np.mean(list(params.values()), axis=0)
    rows = {a: weights_row(a, IDS, EDGES) for a in IDS}
    everyone = {a: set(rows[a]) - {a} for a in IDS}
    start = consensus_distance(list(params.values()))
    for _ in range(300):
        params = mixing_round(params, everyone)
    assert consensus_distance(list(params.values())) < 1e-9 * start
    for a in IDS:
        np.testing.assert_allclose(params[a], mean, atol=1e-9)


def test_renormalised_rows_stay_stochastic_and_still_reach_consensus() -> None:
    rng = np.random.default_rng(1)
    rows = {a: weights_row(a, IDS, EDGES) for a in IDS}
    one_hot = {a: np.eye(len(IDS))[k] for k, a in enumerate(IDS)}
    params = {a: rng.normal(size=3) for a in IDS}
    start = consensus_distance(list(params.values()))
    for _ in range(300):
        heard = {a: {j for j in rows[a] if j != a and rng.random() < 0.6} for a in IDS}
        for a in IDS:  # mixing one-hot vectors exposes the effective row of W
            effective = mix(a, one_hot[a], {j: one_hot[j] for j in heard[a]}, rows[a])
            assert effective.sum() == pytest.approx(1.0) and (effective >= 0).all()
            dropped = [IDS.index(j) for j in IDS if j != a and j not in heard[a]]
            assert (effective[dropped] == 0).all()
        params = mixing_round(params, heard)
    assert consensus_distance(list(params.values())) < 1e-6 * start


def test_nobody_heard_keeps_own_parameters() -> None:
    own = np.array([1.0, -2.0])
    assert np.array_equal(mix("a", own, {}, weights_row("a", IDS, EDGES)), own)


@pytest.mark.parametrize(
    ("vector", "match"),
    [
        (np.zeros(3), "'b' have shape"),
        (np.array([0.0, np.nan]), "'b' are not finite"),
        (np.array([np.inf, 0.0]), "'b' are not finite"),
    ],
)
def test_mix_rejects_bad_vectors_naming_the_neighbour(vector: np.ndarray, match: str) -> None:
    row = weights_row("a", IDS, EDGES)
    with pytest.raises(ValueError, match=match):
        mix("a", np.zeros(2), {"b": vector}, row)


def test_mix_rejects_a_sender_that_is_not_a_neighbour() -> None:
    with pytest.raises(ValueError, match="'d', not a neighbour"):
        mix("a", np.zeros(2), {"d": np.zeros(2)}, weights_row("a", IDS, EDGES))


def test_consensus_distance_is_the_largest_distance_to_the_mean() -> None:
    vectors = [np.array([0.0, 0.0]), np.array([2.0, 0.0]), np.array([1.0, 3.0])]
    # mean (1, 1): distances sqrt(2), sqrt(2), 2
    assert consensus_distance(vectors) == pytest.approx(2.0)
    assert consensus_distance([np.ones(4)] * 3) == 0.0


def test_mix_does_not_depend_on_arrival_order() -> None:
    rng = np.random.default_rng(7)
    ids = [str(i) for i in range(6)]
    weights = {a: 1.0 / 6 for a in ids}
    received = {a: rng.normal(size=1000) * 10.0 ** rng.integers(-3, 3) for a in ids[1:]}
    own = rng.normal(size=1000)
    a = mix("0", own, dict(received), weights)
    b = mix("0", own, dict(reversed(list(received.items()))), weights)
    assert np.array_equal(a, b)  # bit for bit
