"""The proximity network (4): d_ij < r_c, undirected, possibly disconnected."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from groundstation.control.graph import adjacency, edges, hop_diameter, neighbour_sets


def test_edge_at_exactly_r_c_is_not_an_edge() -> None:
    # Distances 7 (exactly representable), 7 - 1e-9 and 7 + 1e-9 from vehicle 0.
    q = np.array([[0.0, 0.0], [7.0, 0.0], [0.0, 7.0 - 1e-9], [-(7.0 + 1e-9), 0.0]])
    assert edges(q, 7.0) == ((0, 2),)
    assert neighbour_sets(q, 7.0)[0] == (2,)
    assert neighbour_sets(q, 7.0)[1] == ()


def test_isolated_vehicle_has_an_empty_neighbourhood() -> None:
    q = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [50.0, 50.0, 10.0]])
    sets = neighbour_sets(q, 7.0)
    assert sets == [(1, 2), (0, 2), (0, 1), ()]
    assert all(3 not in e for e in edges(q, 7.0))


def test_a_vehicle_is_never_its_own_neighbour_even_when_coincident() -> None:
    q = np.array([[1.0, 1.0], [1.0, 1.0]])  # distance 0 < r_c
    adj = adjacency(q, 7.0)
    assert not adj[0, 0] and not adj[1, 1]
    assert adj[0, 1] and adj[1, 0]
    assert edges(q, 7.0) == ((0, 1),)


def test_single_vehicle() -> None:
    assert neighbour_sets(np.zeros((1, 2)), 7.0) == [()]
    assert edges(np.zeros((1, 2)), 7.0) == ()


@settings(max_examples=100, deadline=None)
@given(
    q=st.integers(min_value=1, max_value=9).flatmap(
        lambda n: arrays(np.float64, (n, 2), elements=st.floats(-20.0, 20.0))
    ),
    r_c=st.floats(min_value=0.1, max_value=30.0),
)
def test_network_matches_the_definition(q: np.ndarray, r_c: float) -> None:
    n = q.shape[0]
    sets = neighbour_sets(q, r_c)
    expected_edges = tuple(
        (i, j) for i, j in itertools.combinations(range(n), 2) if np.linalg.norm(q[i] - q[j]) < r_c
    )
    assert edges(q, r_c) == expected_edges
    for i in range(n):
        assert i not in sets[i]
        assert list(sets[i]) == sorted(sets[i])
        for j in sets[i]:
            assert i in sets[j]  # undirected
            assert np.linalg.norm(q[i] - q[j]) < r_c
    # Edges and neighbourhoods describe the same graph.
    from_sets = {(i, j) for i in range(n) for j in sets[i] if i < j}
    assert from_sets == set(expected_edges)
    adj = adjacency(q, r_c)
    np.testing.assert_array_equal(adj, adj.T)


def test_hop_diameter_of_a_chain_and_of_two_components() -> None:
    chain = np.array([[5.0 * i, 0.0] for i in range(6)])  # 5 m apart, r_c = 7 m
    assert hop_diameter(chain, 7.0) == 5
    assert hop_diameter(chain, 11.0) == 3  # every second vehicle is a neighbour too
    apart = np.vstack([chain[:3], chain[:2] + np.array([100.0, 0.0])])  # a 3-chain and a pair
    assert hop_diameter(apart, 7.0) == 2
    assert hop_diameter(np.array([[0.0, 0.0], [50.0, 0.0]]), 7.0) == 0
