"""Consensus averaging of critic parameters (53) with Metropolis-Hastings weights.

W_ij = 1 / (1 + max(d_i, d_j)) on the edges of the communication graph, W_ii = 1 - sum_j W_ij:
symmetric and doubly stochastic, so repeated mixing on a connected graph converges to the mean.
An agent mixes only what it heard from in time, re-normalising its row over those neighbours.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def metropolis_weights(adjacency: np.ndarray) -> np.ndarray:
    """Metropolis-Hastings weight matrix of a symmetric 0/1 adjacency (the diagonal is ignored)."""
    adj = np.asarray(adjacency, dtype=bool)
    if adj.ndim != 2 or adj.shape[0] != adj.shape[1]:
        raise ValueError(f"adjacency must be square, got shape {adj.shape}")
    adj = adj & ~np.eye(adj.shape[0], dtype=bool)
    if not np.array_equal(adj, adj.T):
        raise ValueError("adjacency must be symmetric")
    degree = adj.sum(axis=1)
    W = np.where(adj, 1.0 / (1.0 + np.maximum.outer(degree, degree)), 0.0)
    W[np.diag_indices_from(W)] = 1.0 - W.sum(axis=1)
    return W


def weights_row(
    agent_id: str, agent_ids: Sequence[str], edges: Sequence[tuple[str, str]]
) -> dict[str, float]:
    """Row ``agent_id`` of the Metropolis matrix of the undirected graph (agent_ids, edges),
    keyed by agent id: the own weight and every neighbour's (non-neighbours are left out)."""
    index = {a: k for k, a in enumerate(agent_ids)}
    if len(index) != len(agent_ids):
        raise ValueError("agent_ids must be unique")
    adj = np.zeros((len(agent_ids), len(agent_ids)), dtype=bool)
    for u, v in edges:
        if u not in index or v not in index:
            raise ValueError(f"edge ({u}, {v}) names an unknown agent")
        adj[index[u], index[v]] = adj[index[v], index[u]] = True
    row = metropolis_weights(adj)[index[agent_id]]
    return {a: float(row[k]) for a, k in index.items() if a == agent_id or adj[index[agent_id], k]}


def mix(
    own_id: str,
    own: np.ndarray,
    received: Mapping[str, np.ndarray],
    weights: Mapping[str, float],
) -> np.ndarray:
    """Consensus step (53) over the neighbours actually heard from.

    ``weights`` is this agent's row of W keyed by agent id (own weight included). Neighbours
    missing from ``received`` are dropped and the remaining weights re-normalised to sum 1.
    Raises ValueError naming the sender for a vector of the wrong shape, a non-finite vector or
    a sender that is not a neighbour. Senders are summed in id order, so the result does not
    depend on the order the vectors arrived in (floating-point sums are not associative).
    """
    own = np.asarray(own, dtype=float)
    total = weights[own_id] * own
    weight_sum = weights[own_id]
    for sender, vector in sorted(received.items()):
        if sender == own_id or sender not in weights:
            raise ValueError(f"received parameters from {sender!r}, not a neighbour of {own_id!r}")
        vector = np.asarray(vector, dtype=float)
        if vector.shape != own.shape:
            raise ValueError(
                f"parameters from {sender!r} have shape {vector.shape}, expected {own.shape}"
            )
        if not np.all(np.isfinite(vector)):
            raise ValueError(f"parameters from {sender!r} are not finite")
        total = total + weights[sender] * vector
        weight_sum += weights[sender]
    return total / weight_sum


def consensus_distance(vectors: Sequence[np.ndarray]) -> float:
    """Largest L2 distance of any vector to their mean (0 exactly at consensus)."""
    stacked = np.stack([np.asarray(v, dtype=float) for v in vectors])
    return float(np.linalg.norm(stacked - stacked.mean(axis=0), axis=1).max())
