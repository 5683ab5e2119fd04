"""What the dashboard logs past ``dashboard.aggregate_above`` agents, and where the graph's nodes
are drawn.  Pure numpy: :class:`dat_runtime.dashboard.sink.RerunSink` logs what these return.

- :func:`bands`: per step, the min, p5, p50, p95 and max over agents (numpy's linear
  interpolation between order statistics; NaN, an external sensor's unknown value, left out).
- :func:`worst`: per step, the k agents of largest |error|, largest first (ties: lower id first).
- :func:`heat_blocks`: the stage × agent heat map with the agents cut into ``columns`` blocks of
  consecutive ids (sizes differ by at most one, the larger first), each block's mean.
- :func:`layout`: node positions, in the graph view's units.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dat_runtime.config import GeometricGraph, GraphConfig, GridGraph
from dat_runtime.core import graph as graphs
from dat_runtime.core.params import Params

__all__ = ["BANDS", "bands", "worst", "block_bounds", "heat_blocks", "layout", "LAYOUT_SPAN"]

BANDS = ("min", "p5", "p50", "p95", "max")
_PERCENTILES = (0.0, 5.0, 50.0, 95.0, 100.0)

LAYOUT_SPAN = 250.0
"""The width of the graph's layout in the graph view's units (its height is at most this): about
the panel's width in pixels, so that the labels, whose size is in these units, read."""


def bands(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, N) values → (K, 5): the :data:`BANDS` of each row (NaN where a row is all NaN)."""
    out = np.full((values.shape[0], len(_PERCENTILES)), np.nan)
    ok = np.isfinite(values).any(axis=1)
    if ok.any():
        out[ok] = np.nanpercentile(values[ok], _PERCENTILES, axis=1).T
    return out


def worst(err: NDArray[np.float64], k: int) -> NDArray[np.int64]:
    """(K, N) errors → (K, min(k, N)) agent ids, by |error| largest first; NaN ranks last."""
    mag = np.where(np.isfinite(err), np.abs(err), -1.0)
    return np.argsort(-mag, axis=1, kind="stable")[:, : min(k, err.shape[1])]


def block_bounds(n_agents: int, columns: int) -> NDArray[np.int64]:
    """The ``min(columns, n_agents) + 1`` block edges of :func:`heat_blocks`."""
    b = min(columns, n_agents)
    size, extra = divmod(n_agents, b)
    sizes = np.full(b, size) + (np.arange(b) < extra)
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def heat_blocks(stages: NDArray[np.float64], columns: int) -> NDArray[np.float64]:
    """(N, n) stages of one step → (n, B): the mean of each block of agents, stage by stage."""
    edges = block_bounds(stages.shape[0], columns)
    sums = np.add.reduceat(stages, edges[:-1], axis=0)
    return (sums / np.diff(edges)[:, None]).T


def layout(graph: GraphConfig | None, params: Params) -> NDArray[np.float64]:
    """(N, 2) node positions spanning :data:`LAYOUT_SPAN` across: a geometric graph's own points,
    a grid's lattice, otherwise the Laplacian's spectral layout (its 2nd and 3rd eigenvectors,
    which for a graph with no position unfolds a path along a curve and a ring on a circle)."""
    n = params.n_agents
    if isinstance(graph, GeometricGraph):
        pts = graphs.geometric_points(graph.agents, graph.seed)
        pts = pts * [1.0, -1.0]  # the viewer's y axis points down
    elif isinstance(graph, GridGraph):
        ids = np.arange(n)
        pts = np.stack([ids % graph.cols, ids // graph.cols], axis=1).astype(float)
    elif n <= 3000:
        lap = np.zeros((n, n))
        i, j = params.edges[:, 0], params.edges[:, 1]
        lap[i, j] = lap[j, i] = -1.0
        lap[np.arange(n), np.arange(n)] = -lap.sum(axis=1)
        _, vecs = np.linalg.eigh(lap)
        pts = vecs[:, 1:3] if n > 2 else np.stack([np.arange(n), np.zeros(n)], axis=1)
        pts = pts * np.where(pts[0] > 0, -1.0, 1.0)  # agent 0 on the left and at the top
    else:  # too large for a dense eigendecomposition: a circle in id order
        a = 2 * np.pi * np.arange(n) / n
        pts = np.stack([np.cos(a), np.sin(a)], axis=1)
    pts = pts - pts.min(axis=0)
    width = max(float(pts.max(axis=0).max()), 1e-12)
    return pts * (LAYOUT_SPAN / width)
