"""Communication graphs: builders, the expected Laplacian L̄ and its spectrum.

A graph is an undirected, unweighted edge list: an int array of shape (E, 2) with i < j, sorted and
unique (0-based agent ids).  a_ij = 1 on edges.  With drop probabilities p_e per edge, the expected
Laplacian of the random graph G̃ is L̄ = Σ_e (1 − p_e) (e_i − e_j)(e_i − e_j)ᵀ (Sec. algDes, lem3).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # scipy is imported where it is used: an agent process never needs it
    import scipy.sparse as sp

__all__ = [
    "algebraic_connectivity",
    "complete",
    "erdos_renyi",
    "expected_degrees",
    "expected_laplacian",
    "expected_laplacian_dense",
    "geometric",
    "geometric_points",
    "grid",
    "is_connected",
    "normalise_edges",
    "path",
    "ring",
    "star",
]

Edges = NDArray[np.int64]


def normalise_edges(pairs: NDArray[np.int64] | list[list[int]], n_agents: int) -> Edges:
    """Sorted unique (i < j) edges; raises ValueError on self-loops or ids out of range."""
    e = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if e.size and (e.min() < 0 or e.max() >= n_agents):
        raise ValueError(f"edge endpoints must be agent ids in [0, {n_agents - 1}]")
    if np.any(e[:, 0] == e[:, 1]):
        raise ValueError("self-loops are not allowed")
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0)


def path(n: int) -> Edges:
    """1–2–…–N (the paper's example graph for N = 4)."""
    i = np.arange(n - 1)
    return normalise_edges(np.stack([i, i + 1], axis=1), n)


def ring(n: int) -> Edges:
    i = np.arange(n)
    return normalise_edges(np.stack([i, (i + 1) % n], axis=1), n)


def star(n: int) -> Edges:
    """Agent 0 is the hub."""
    i = np.arange(1, n)
    return normalise_edges(np.stack([np.zeros_like(i), i], axis=1), n)


def complete(n: int) -> Edges:
    i, j = np.triu_indices(n, k=1)
    return normalise_edges(np.stack([i, j], axis=1), n)


def grid(rows: int, cols: int) -> Edges:
    """4-neighbour lattice; agent id = row * cols + col."""
    ids = np.arange(rows * cols).reshape(rows, cols)
    right = np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], axis=1)
    down = np.stack([ids[:-1, :].ravel(), ids[1:, :].ravel()], axis=1)
    return normalise_edges(np.concatenate([right, down]), rows * cols)


def erdos_renyi(n: int, prob: float, seed: int) -> Edges:
    """G(n, p): each pair is an edge with probability ``prob``."""
    i, j = np.triu_indices(n, k=1)
    keep = np.random.default_rng(seed).random(i.size) < prob
    return normalise_edges(np.stack([i[keep], j[keep]], axis=1), n)


def geometric_points(n: int, seed: int) -> NDArray[np.float64]:
    """The (n, 2) points of :func:`geometric`'s agents, agent i at row i."""
    pts = np.random.default_rng(seed).random((n, 2))
    return pts[np.argsort(pts[:, 0], kind="stable")]


def geometric(n: int, radius: float, seed: int) -> Edges:
    """Random geometric graph: n points uniform in the unit square, linked within ``radius``.

    Agents are numbered along the x axis, which keeps neighbours close in memory.
    """
    from scipy.spatial import cKDTree

    pts = geometric_points(n, seed)
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    return normalise_edges(pairs, n)


def _adjacency(edges: Edges, n_agents: int, weights: NDArray[np.float64]) -> sp.csr_matrix:
    import scipy.sparse as sp

    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return sp.csr_matrix((np.concatenate([weights, weights]), (rows, cols)), shape=(n_agents,) * 2)


def is_connected(edges: Edges, n_agents: int) -> bool:
    """Union–find over the edge list (numpy only, vectorised label propagation)."""
    if n_agents == 1:
        return True
    label = np.arange(n_agents)
    i, j = edges[:, 0], edges[:, 1]
    while True:
        # every node takes the smallest label among itself and its neighbours, then labels are
        # compressed along their chains; stop when no edge joins two labels
        low = np.minimum(label[i], label[j])
        new = label.copy()
        np.minimum.at(new, i, low)
        np.minimum.at(new, j, low)
        new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    return bool(np.all(label == label[0]))


def expected_degrees(edges: Edges, n_agents: int, drop_prob: NDArray[np.float64]) -> NDArray:
    """d̄_i = Σ_j (1 − p_ij) a_ij, the diagonal of L̄."""
    w = 1.0 - np.asarray(drop_prob, dtype=np.float64)
    return np.bincount(edges[:, 0], w, n_agents) + np.bincount(edges[:, 1], w, n_agents)


def expected_laplacian(
    edges: Edges, n_agents: int, drop_prob: NDArray[np.float64]
) -> sp.csr_matrix:
    """L̄ = E[L̃] (sparse): off-diagonal −(1 − p_ij) a_ij, diagonal d̄_i."""
    import scipy.sparse as sp

    w = 1.0 - np.asarray(drop_prob, dtype=np.float64)
    adj = _adjacency(edges, n_agents, w)
    return (sp.diags(expected_degrees(edges, n_agents, drop_prob)) - adj).tocsr()


def expected_laplacian_dense(
    edges: Edges, n_agents: int, drop_prob: NDArray[np.float64]
) -> NDArray[np.float64]:
    """L̄ as a dense array, numpy only: the same entries as :func:`expected_laplacian`."""
    w = 1.0 - np.asarray(drop_prob, dtype=np.float64)
    lap = np.zeros((n_agents, n_agents))
    lap[edges[:, 0], edges[:, 1]] = -w
    lap[edges[:, 1], edges[:, 0]] = -w
    lap[np.diag_indices(n_agents)] = expected_degrees(edges, n_agents, drop_prob)
    return lap


def algebraic_connectivity(laplacian: sp.csr_matrix) -> float:
    """λ2(L̄), second-smallest eigenvalue: dense up to 2,000 agents, else sparse shift-invert."""
    n = laplacian.shape[0]
    if n <= 2000:
        return float(np.linalg.eigvalsh(laplacian.toarray())[1])
    from scipy.sparse.linalg import eigsh

    # shift-invert just below zero: the two eigenvalues nearest −σ are λ1 = 0 and λ2
    vals = eigsh(laplacian.tocsc(), k=2, sigma=-1e-6, which="LM", return_eigenvectors=False)
    return float(np.sort(vals)[1])
