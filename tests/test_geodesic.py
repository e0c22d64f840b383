"""Geodesic distances on the padded tree (geodesic.py, paper §3.2 eq. 1) against SciPy's Dijkstra.

The synthetic body graphs and the references are those of test_match.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_match import GEODESIC_TOL, _check_end_structure, adult_template, body_graph, dijkstra_matrix, pad, random_tree


@pytest.mark.parametrize("seed,n,max_nodes", [(0, 2, 8), (1, 17, 32), (2, 60, 64), (3, 150, 256), (4, 255, 256)])
def test_geodesic_matrix_equals_dijkstra_on_random_trees(seed, n, max_nodes):
    from jaxskel import geodesic

    graph = random_tree(np.random.default_rng(seed), n, max_nodes)
    got = np.asarray(geodesic.geodesic_matrix(graph))
    np.testing.assert_allclose(got[:n, :n], dijkstra_matrix(graph), atol=GEODESIC_TOL, rtol=0)
    assert np.all(np.isinf(got[n:, :])) and np.all(np.isinf(got[:, n:]))


@pytest.mark.parametrize("seed", range(4))
def test_end_nodes_and_distance_matrix_on_random_trees(seed):
    from jaxskel import geodesic

    rng = np.random.default_rng(seed)
    graph = random_tree(rng, int(rng.integers(5, 120)), 128)
    geo = geodesic.graph_geodesics(graph, max_end_nodes=64)
    _check_end_structure(graph, geo, 64)


@pytest.mark.parametrize("seed", range(4))
def test_geodesics_equal_dijkstra_on_body_graphs(seed):
    from jaxskel import geodesic

    rng = np.random.default_rng(100 + seed)
    graph, _ = body_graph(adult_template(), rng, jitter=0.005, spurious=seed, extreme=bool(seed % 2))
    n = int(np.sum(graph.mask))
    np.testing.assert_allclose(
        np.asarray(geodesic.geodesic_matrix(graph))[:n, :n], dijkstra_matrix(graph), atol=GEODESIC_TOL
    )
    _check_end_structure(graph, geodesic.graph_geodesics(graph), 16)


def test_too_many_end_nodes_keeps_the_longest_branches():
    from jaxskel import geodesic

    # A star: 12 spokes of lengths 0.01 .. 0.12 m from a hub 0.5 m below the root.
    positions, parent = [np.zeros(3), np.array([0, 0, -0.5])], [-1, 0]
    for k in range(12):
        direction = np.array([np.cos(k), np.sin(k), 0.0])
        positions.append(positions[1] + 0.01 * (k + 1) * direction)
        parent.append(1)
    graph = pad(np.array(positions), np.array(parent), 32)
    geo = geodesic.graph_geodesics(graph, max_end_nodes=5)
    assert int(geo.num_end_nodes) == 13 and int(geo.count) == 5
    kept = np.asarray(geo.end_nodes)
    assert kept[0] == 0  # the root is always kept
    np.testing.assert_array_equal(np.sort(kept[1:]), np.arange(10, 14))  # the four longest spokes
    np.testing.assert_allclose(np.asarray(geo.branch_length)[kept[1:]], 0.01 * (kept[1:] - 1), atol=GEODESIC_TOL)


def test_invalid_graphs_are_flagged_not_raised():
    from jaxskel import geodesic, match, template_graph

    good = random_tree(np.random.default_rng(0), 10, 16)
    assert bool(geodesic.graph_geodesics(good).valid)
    cycle = good._replace(parent=np.where(np.arange(16) == 1, 5, good.parent).astype(np.int32))
    cycle = cycle._replace(parent=np.where(np.arange(16) == 5, 1, cycle.parent).astype(np.int32))
    orphan = good._replace(parent=np.where(np.arange(16) == 4, -1, good.parent).astype(np.int32))
    to_padding = good._replace(parent=np.where(np.arange(16) == 4, 12, good.parent).astype(np.int32))
    for bad in (cycle, orphan, to_padding):
        assert not bool(geodesic.graph_geodesics(bad).valid)
        labels = match.label_graph(bad, template_graph.template_descriptors(adult_template()))
        assert labels.status == "invalid_graph" and np.all(labels.nodes == -1)
