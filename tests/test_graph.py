"""SkeletalGraph: structure queries, path lengths against SciPy's Dijkstra, the padded round trip
(pruning: test_prune.py)."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from jaxskel.errors import InputError
from jaxskel.graph import PaddedGraph, SkeletalGraph

# Path lengths are sums of a few float64 norms: agreement to this is exact up to rounding.
PATH_TOL = 1e-9
# to_padded stores float32: positions of a few metres keep about 7 significant digits.
FLOAT32_TOL = 1e-6


def _graph_from_chains(chains, radius=0.05, step=0.03):
    """A tree given as chains: each (parent_node, direction, n_nodes) appends a straight run of nodes
    spaced ``step`` metres from the given node along ``direction``. Node 0 is at the origin."""
    positions, parent = [np.zeros(3)], [-1]
    for start, direction, n in chains:
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        prev = start
        for _ in range(n):
            positions.append(positions[prev] + step * d)
            parent.append(prev)
            prev = len(parent) - 1
    r = np.full(len(parent), radius)
    return SkeletalGraph(np.array(positions), np.array(parent), r)


def _scipy_distances(positions, parent):
    """All-pairs path lengths by SciPy's Dijkstra on the raw parent links (independent of the class)."""
    n = len(parent)
    child = np.flatnonzero(parent >= 0)
    w = np.linalg.norm(positions[child] - positions[parent[child]], axis=1)
    adj = coo_matrix((w, (child, parent[child])), shape=(n, n)).tocsr()
    return dijkstra(adj, directed=False)


# ---------------------------------------------------------------------------------- structure
def test_y_graph_degrees_ends_branches_edges():
    # root -> 4 nodes down to a junction (node 4), then two arms of 5 nodes each
    g = _graph_from_chains([(0, (0, 0, -1), 4), (4, (1, 0, -1), 5), (4, (-1, 0, -1), 5)])
    assert g.n_nodes == 15
    assert list(g.branch_nodes()) == [4]
    assert list(g.end_nodes()) == [0, 9, 14]
    deg = g.degree()
    assert deg[0] == 1 and deg[4] == 3 and deg.sum() == 2 * (g.n_nodes - 1)
    e = g.edges()
    assert e.shape == (14, 2) and np.all(e[:, 1] == g.parent[e[:, 0]])
    np.testing.assert_allclose(g.edge_lengths(), 0.03, atol=PATH_TOL)
    # the junction-to-tip path: 5 steps of 3 cm
    assert g.path_length(4, 9) == pytest.approx(0.15, abs=PATH_TOL)
    assert list(g.path(9, 14)) == [9, 8, 7, 6, 5, 4, 10, 11, 12, 13, 14]


def test_single_node_and_empty_graph():
    one = SkeletalGraph(np.zeros((1, 3)), np.array([-1]), np.zeros(1))
    assert list(one.end_nodes()) == [0] and one.branch_nodes().size == 0 and one.edges().shape == (0, 2)
    assert one.path_length(0, 0) == 0.0
    empty = SkeletalGraph(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0))
    assert empty.n_nodes == 0 and empty.end_nodes().size == 0 and empty.edges().shape == (0, 2)


def test_invalid_graphs_raise_input_error():
    with pytest.raises(InputError, match="node 0 must be the root"):
        SkeletalGraph(np.zeros((2, 3)), np.array([1, 0]), np.zeros(2))
    with pytest.raises(InputError, match="cycle"):
        SkeletalGraph(np.zeros((4, 3)), np.array([-1, 2, 3, 1]), np.zeros(4))
    with pytest.raises(InputError, match="parent in"):
        SkeletalGraph(np.zeros((3, 3)), np.array([-1, 0, 7]), np.zeros(3))
    with pytest.raises(InputError, match="finite"):
        SkeletalGraph(np.full((3, 3), np.nan), np.array([-1, 0, 1]), np.zeros(3))
    # inconsistent lengths: the runtime shape check (tests) or the constructor's own (InputError)
    with pytest.raises((InputError, TypeError)):
        SkeletalGraph(np.zeros((3, 3)), np.array([-1, 0, 1]), np.zeros(2))
    with pytest.raises(InputError, match="out of range"):
        SkeletalGraph(np.zeros((2, 3)), np.array([-1, 0]), np.zeros(2)).path_length(0, 5)


def test_arrays_are_read_only():
    g = _graph_from_chains([(0, (0, 0, -1), 3)])
    with pytest.raises(ValueError):
        g.positions[0, 0] = 1.0


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 40), st.integers(0, 2**31 - 1), st.booleans())
def test_path_lengths_equal_scipy_dijkstra(n, seed, shuffled):
    rng = np.random.default_rng(seed)
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    positions = rng.normal(size=(n, 3))
    if shuffled:  # a valid tree whose parents do not all precede their children
        perm = np.concatenate([[0], 1 + rng.permutation(n - 1)])
        inv = np.argsort(perm)
        parent = np.where(parent[perm] >= 0, inv[np.maximum(parent[perm], 0)], -1)
        positions = positions[perm]
    g = SkeletalGraph(positions, parent, np.ones(n))
    ref = _scipy_distances(positions, parent)
    for a in range(n):
        for b in range(0, n, max(1, n // 7)):
            assert g.path_length(a, b) == pytest.approx(ref[a, b], abs=PATH_TOL)
    np.testing.assert_allclose(g.root_distances(), ref[0], atol=PATH_TOL)


# ---------------------------------------------------------------------------------- padded form
def test_to_padded_from_padded_round_trip():
    g = _graph_from_chains([(0, (0, 0, -1), 4), (4, (1, 0, -1), 5), (4, (-1, 0, -1), 5)])
    p = g.to_padded(max_nodes=32)
    assert isinstance(p, PaddedGraph)
    assert p.positions.shape == (32, 3) and p.positions.dtype == jnp.float32
    assert p.parent.dtype == jnp.int32 and p.mask.dtype == jnp.bool_ and p.radius.dtype == jnp.float32
    assert int(p.mask.sum()) == g.n_nodes and bool(p.mask[: g.n_nodes].all())
    assert np.all(np.asarray(p.parent[g.n_nodes :]) == -1)
    assert np.all(np.asarray(p.positions[g.n_nodes :]) == 0) and np.all(np.asarray(p.radius[g.n_nodes :]) == 0)
    back = SkeletalGraph.from_padded(p)
    np.testing.assert_array_equal(back.parent, g.parent)
    np.testing.assert_allclose(back.positions, g.positions, atol=FLOAT32_TOL)
    np.testing.assert_allclose(back.radius, g.radius, atol=FLOAT32_TOL)


def test_from_padded_renumbers_masked_rows():
    # real nodes at rows 0, 2, 5 (a chain 0 <- 2 <- 5); the others are padding
    pos = np.arange(18, dtype=np.float32).reshape(6, 3)
    padded = PaddedGraph(
        jnp.asarray(pos),
        jnp.array([-1, -1, 0, -1, -1, 2], jnp.int32),
        jnp.array([1, 0, 1, 0, 0, 1], bool),
        jnp.ones(6, jnp.float32),
    )
    g = SkeletalGraph.from_padded(padded)
    np.testing.assert_array_equal(g.parent, [-1, 0, 1])
    np.testing.assert_array_equal(g.positions, pos[[0, 2, 5]])
    bad = padded._replace(parent=jnp.array([-1, -1, 1, -1, -1, 2], jnp.int32))
    with pytest.raises(InputError, match="padding row"):
        SkeletalGraph.from_padded(bad)


def test_to_padded_too_many_nodes_names_the_count():
    g = _graph_from_chains([(0, (0, 0, -1), 300)])
    with pytest.raises(InputError, match="301 nodes"):
        g.to_padded()
    assert g.to_padded(max_nodes=301).mask.all()


def test_end_contacts_must_be_pairs_of_two_nodes():
    g = _graph_from_chains([(0, (0, 0, -1), 3)])
    for bad in (np.array([[1, 1]]), np.array([[0, 7]]), np.array([[-1, 2]])):
        with pytest.raises(InputError, match="end_contacts"):
            SkeletalGraph(g.positions, g.parent, g.radius, end_contacts=bad)
