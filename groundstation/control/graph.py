"""Proximity network (4): edges between vehicles closer than r_c, recomputed every step."""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import shortest_path

from groundstation.control.types import FloatArray


def adjacency(position_m: FloatArray, r_comm_m: float) -> np.ndarray:
    """(n, n) boolean adjacency with d_ij < r_c and i ≠ j (4)."""
    q = np.asarray(position_m, dtype=float)
    diff = q[:, None, :] - q[None, :, :]
    dist = np.sqrt(np.einsum("ijm,ijm->ij", diff, diff))
    adj = dist < r_comm_m
    np.fill_diagonal(adj, False)
    return adj


def neighbour_sets(position_m: FloatArray, r_comm_m: float) -> list[tuple[int, ...]]:
    """N_i(k) for every vehicle, sorted; a neighbourhood may be empty."""
    adj = adjacency(position_m, r_comm_m)
    return [tuple(int(j) for j in np.flatnonzero(row)) for row in adj]


def edges(position_m: FloatArray, r_comm_m: float) -> tuple[tuple[int, int], ...]:
    """Undirected edges (i, j), i < j, of the proximity network (4)."""
    adj = adjacency(position_m, r_comm_m)
    ii, jj = np.nonzero(np.triu(adj, 1))
    return tuple((int(i), int(j)) for i, j in zip(ii, jj, strict=True))


def hop_diameter(position_m: FloatArray, r_comm_m: float) -> int:
    """Most hops between two connected vehicles of the proximity network (4).

    Consensus (23) moves a plan one hop per ADMM iteration, so this is how many
    iterations it takes news to cross the flock. Pairs in different components do not
    count; 0 for a flock without edges.
    """
    hops = shortest_path(adjacency(position_m, r_comm_m), unweighted=True, directed=False)
    finite = hops[np.isfinite(hops)]
    return int(finite.max()) if finite.size else 0
