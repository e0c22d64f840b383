"""SkeletalGraph: structure queries, path lengths against SciPy's Dijkstra, the padded round trip,
and pruning on hand-made trees with known answers."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from jaxskel.errors import InputError
from jaxskel.graph import PaddedGraph, SkeletalGraph, cut_gaps, drop_branch, prune_graph, voxel_contacts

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
    assert np.all(np.asarray(p.parent[g.n_nodes:]) == -1)
    assert np.all(np.asarray(p.positions[g.n_nodes:]) == 0) and np.all(np.asarray(p.radius[g.n_nodes:]) == 0)
    back = SkeletalGraph.from_padded(p)
    np.testing.assert_array_equal(back.parent, g.parent)
    np.testing.assert_allclose(back.positions, g.positions, atol=FLOAT32_TOL)
    np.testing.assert_allclose(back.radius, g.radius, atol=FLOAT32_TOL)


def test_from_padded_renumbers_masked_rows():
    # real nodes at rows 0, 2, 5 (a chain 0 <- 2 <- 5); the others are padding
    pos = np.arange(18, dtype=np.float32).reshape(6, 3)
    padded = PaddedGraph(jnp.asarray(pos), jnp.array([-1, -1, 0, -1, -1, 2], jnp.int32),
                         jnp.array([1, 0, 1, 0, 0, 1], bool), jnp.ones(6, jnp.float32))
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


# ---------------------------------------------------------------------------------- pruning
def _is_tree(g):
    n = g.n_nodes
    child = np.flatnonzero(g.parent >= 0)
    adj = coo_matrix((np.ones(child.size), (child, g.parent[child])), shape=(n, n))
    return child.size == n - 1 and connected_components(adj, directed=False)[0] == 1


def test_prune_removes_short_branch_keeps_long_one():
    # trunk of 20 nodes (0.6 m); at node 10 a 2-node stub (6 cm) and a 12-node arm (36 cm)
    g = _graph_from_chains([(0, (0, 0, -1), 20), (10, (1, 0, 0), 2), (10, (-1, 0, 0), 12)], radius=0.06)
    assert len(g.end_nodes()) == 4
    p = prune_graph(g, prune_factor=1.5, min_length=0.03, min_end_nodes=0)
    assert p.n_nodes == g.n_nodes - 2 and len(p.end_nodes()) == 3 and _is_tree(p)
    assert np.all(p.parent[1:] < np.arange(1, p.n_nodes))
    ends = p.positions[p.end_nodes()]
    # the arm's tip survives: 36 cm in -x from the junction at z = -0.30
    assert np.any(np.linalg.norm(ends - [-0.36, 0, -0.30], axis=1) < 1e-9)


def test_prune_threshold_scales_with_junction_radius():
    g = _graph_from_chains([(0, (0, 0, -1), 20), (10, (1, 0, 0), 4)], radius=0.05)  # stub of 12 cm
    assert prune_graph(g, prune_factor=2.0, min_length=0.0, min_end_nodes=0).n_nodes == g.n_nodes  # 12 cm >= 10 cm
    thick = SkeletalGraph(g.positions, g.parent, np.full(g.n_nodes, 0.1))
    assert prune_graph(thick, prune_factor=2.0, min_length=0.0, min_end_nodes=0).n_nodes == g.n_nodes - 4
    # the absolute minimum applies where the radius is small
    assert prune_graph(g, prune_factor=0.0, min_length=0.2, min_end_nodes=0).n_nodes == g.n_nodes - 4


def test_prune_repeats_until_none_left():
    # junction A (node 5) carries a 1-node and a 2-node stub; after both go, A is a plain chain node
    # and the branch below A continues; a second junction B (node 15) carries a 1-node stub
    g = _graph_from_chains([(0, (0, 0, -1), 20), (5, (1, 0, 0), 1), (5, (-1, 0, 0), 2), (15, (1, 1, 0), 1)])
    p = prune_graph(g, prune_factor=0.0, min_length=0.1, min_end_nodes=0)
    assert p.n_nodes == 20 + 1 and list(p.end_nodes()) == [0, 20] and p.branch_nodes().size == 0
    assert _is_tree(p)


def test_prune_never_removes_the_roots_branch_or_a_chain():
    chain = _graph_from_chains([(0, (0, 0, -1), 3)])
    assert prune_graph(chain, prune_factor=100.0, min_end_nodes=0).n_nodes == 4
    # the root's branch (root down to the junction at node 2) is short, the two arms long
    y = _graph_from_chains([(0, (0, 0, -1), 2), (2, (1, 0, -1), 10), (2, (-1, 0, -1), 10)])
    p = prune_graph(y, prune_factor=0.0, min_length=0.1, min_end_nodes=0)
    assert p.n_nodes == y.n_nodes and 0 in p.end_nodes()


def test_prune_keeps_min_end_nodes():
    # five long limbs and two stubs from the trunk: the stubs go, the limbs stay, whatever the length
    chains = [(0, (0, 0, -1), 20)] + [(10, d, 15) for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0))]
    chains += [(5, (1, 1, 0), 1), (15, (-1, 1, 0), 1)]
    g = _graph_from_chains(chains)
    assert len(g.end_nodes()) == 7  # root, trunk end, three limbs, two stubs
    p = prune_graph(g, prune_factor=0.0, min_length=1.0, min_end_nodes=5)
    assert len(p.end_nodes()) == 5 and p.n_nodes == g.n_nodes - 2
    # pruning purely by length takes the limbs (0.45 m < 1 m) too, one at a time, shortest first
    q = prune_graph(g, prune_factor=0.0, min_length=1.0, min_end_nodes=0)
    assert len(q.end_nodes()) == 2


def _tucked_arm_body():
    """Head (root, at the origin) down to a chest junction; on it an elbow stub hanging down 0.30 m,
    a hand rising 0.24 m and a long arm; the spine to the hips, two legs, and at the end of one leg
    an ankle junction with the foot pointing down 0.12 m and a stub beside the ankle 0.09 m. Every
    node's radius is 0.25 m, so with the default factor every branch under 0.625 m is short (the
    long arm, 0.60 m, too; it ranks last). Returns the graph and the end nodes by name."""
    chains = [
        (0, (0, 0, -1), 17),  # head to the chest junction, node 17 (z = -0.51)
        (17, (1, 0, -1), 10),  # elbow stub, end 27
        (17, (0, 1, 1), 8),  # hand held up, end 35
        (17, (-1, 0, 0), 20),  # the other arm, end 55
        (17, (0, 0, -1), 16),  # spine to the hip junction, node 71
        (71, (1, 0, -1), 30),  # leg, end 101
        (71, (-1, 0, -1), 30),  # leg to the ankle junction, node 131
        (131, (0, 0, -1), 4),  # the foot, end 135 (the lowest node)
        (131, (1, 0, 0), 3),  # stub beside the ankle, end 138
    ]
    g = _graph_from_chains(chains)
    g = SkeletalGraph(g.positions, g.parent, np.full(g.n_nodes, 0.25))
    ends = {"elbow": 27, "hand": 35, "arm": 55, "leg": 101, "foot": 135, "ankle_stub": 138}
    assert sorted(g.end_nodes()) == [0] + sorted(ends.values())
    return g, ends


def _kept(pruned, graph, ends):
    """Names of the end nodes of ``graph`` that are still end nodes of ``pruned``."""
    left = pruned.positions[pruned.end_nodes()]
    return {name for name, e in ends.items() if np.min(np.linalg.norm(left - graph.positions[e], axis=1)) < 1e-12}


def test_prune_removes_a_hanging_stub_on_the_upper_body_before_a_rising_one():
    g, ends = _tucked_arm_body()
    # ranks: ankle stub 0.09 (below the hips: length only), elbow 0.30 - 0.5 * 0.21 = 0.19, hand
    # 0.24 + 0.5 * 0.17 = 0.33: the stub goes, its leg then reaches the foot, then the elbow goes
    assert _kept(prune_graph(g), g, ends) == {"hand", "arm", "leg", "foot"}
    # by length alone the hand (0.24 m) goes before the elbow (0.30 m)
    assert _kept(prune_graph(g, rise_weight=0.0), g, ends) == {"elbow", "arm", "leg", "foot"}
    # with the rise counted below the hips too, the foot (0.12 - 0.5 * 0.12 = 0.06) goes before the
    # ankle stub (0.09): the leg then ends at the stub
    assert _kept(prune_graph(g, upper_body=0.0), g, ends) == {"hand", "arm", "leg", "ankle_stub"}


def _stub_at_a_cut():
    """Root chain down 0.3 m to a junction (node 10), two side branches there of 0.12 m (+x, end 14)
    and 0.09 m (-x, end 17), and a long branch down 0.9 m (end 47). Each node owns one voxel, all
    apart (none touches another), except that node 40, 0.69 m down the long branch, owns a second
    voxel beside end 14's: the two sides of a cut loop. Returns the graph and the node numbers of
    the ends."""
    g = _graph_from_chains([(0, (0, 0, -1), 10), (10, (1, 0, 0), 4), (10, (-1, 0, 0), 3), (10, (0, 0, -1), 30)])
    voxels = [(3 * i, 0, 0) for i in range(g.n_nodes)] + [(3 * 14 + 1, 0, 0)]
    owner = list(range(g.n_nodes)) + [40]
    g = SkeletalGraph(g.positions, g.parent, np.full(g.n_nodes, 0.05), np.array(voxels), np.array(owner))
    return g, {"cut": 14, "short": 17, "long": 47}


def test_cut_gaps_measure_the_path_to_the_farthest_touching_node():
    g, ends = _stub_at_a_cut()
    gaps = cut_gaps(g, [ends["cut"], ends["short"], ends["long"]])
    # end 14 touches node 40, 0.12 + 23 x 0.03 m along the tree; ends 17 and 47 touch no other node
    np.testing.assert_allclose(gaps, [0.12 + 23 * 0.03, 0.0, 0.0], atol=PATH_TOL)
    # without voxels (e.g. after the padded round trip) there is nothing to measure
    bare = SkeletalGraph(g.positions, g.parent, g.radius)
    np.testing.assert_array_equal(cut_gaps(bare, [ends["cut"]]), [0.0])


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 40), st.integers(0, 2**31 - 1))
def test_cut_gaps_equal_dijkstra_on_random_trees_with_random_contacts(n, seed):
    rng = np.random.default_rng(seed)
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    positions = rng.normal(size=(n, 3))
    # each node owns one voxel, three voxels apart from the next; then a few nodes own a second
    # voxel beside another node's first, so those two touch
    voxels, owner = [(3 * i, 0, 0) for i in range(n)], list(range(n))
    touching = set()
    for _ in range(int(rng.integers(0, 6))):
        a, b = (int(v) for v in rng.integers(0, n, 2))
        if a != b and all(a != t for t, _ in touching):  # one extra voxel per node: none shares a place
            voxels.append((3 * a, 1, 0))
            owner.append(b)
            touching.add((a, b))
    g = SkeletalGraph(positions, parent, np.ones(n), np.array(voxels).reshape(-1, 3), np.array(owner))
    ends = g.end_nodes()
    along = _scipy_distances(positions, parent)
    expected = np.zeros(ends.size)
    for k, e in enumerate(ends):  # a node's own neighbours along the tree own no voxel beside it here
        for a, b in touching:
            if e in (a, b):
                expected[k] = max(expected[k], along[a, b])
    np.testing.assert_allclose(cut_gaps(g, ends), expected, atol=PATH_TOL)
    # the same from the contacts given with the graph, as scooping gives them
    given_contacts = SkeletalGraph(positions, parent, np.ones(n), g.voxels, g.node_of_voxel, voxel_contacts(g, ends))
    np.testing.assert_allclose(cut_gaps(given_contacts, ends), expected, atol=PATH_TOL)
    both_ways = touching | {(b, a) for a, b in touching}
    assert {tuple(p) for p in voxel_contacts(g, ends)} == {(a, b) for a, b in both_ways if a in set(ends.tolist())}


def test_prune_keeps_the_end_contacts_of_the_remaining_ends():
    g, ends = _stub_at_a_cut()
    with_contacts = SkeletalGraph(g.positions, g.parent, g.radius, g.voxels, g.node_of_voxel,
                                  voxel_contacts(g, g.end_nodes()))
    for cut_weight in (0.0, 0.1):
        p = prune_graph(with_contacts, min_end_nodes=3, cut_weight=cut_weight)
        assert p.n_nodes < g.n_nodes
        np.testing.assert_array_equal(p.end_contacts, voxel_contacts(p, p.end_nodes()))
    # the voxels lie apart but for the cut: end 14 touches node 40, and node 40 is no end
    np.testing.assert_array_equal(with_contacts.end_contacts, [[14, 40]])


def test_end_contacts_must_be_pairs_of_two_nodes():
    g = _graph_from_chains([(0, (0, 0, -1), 3)])
    for bad in (np.array([[1, 1]]), np.array([[0, 7]]), np.array([[-1, 2]])):
        with pytest.raises(InputError, match="end_contacts"):
            SkeletalGraph(g.positions, g.parent, g.radius, end_contacts=bad)


def test_prune_removes_an_end_at_a_cut_loop_first():
    g, ends = _stub_at_a_cut()
    # both side branches are short (under 2.5 x 0.05 m); the root, the two side ends and the long
    # end make four end nodes, and pruning to three removes one side branch. By length (ranks
    # 0.12 and 0.09, the junction on the upper body but the branches level) the shorter goes.
    assert _kept(prune_graph(g, min_end_nodes=3, cut_weight=0.0), g, ends) == {"cut", "long"}
    # the cut end's rank drops by 0.1 m to 0.02: it goes first
    assert _kept(prune_graph(g, min_end_nodes=3), g, ends) == {"short", "long"}
    # a gap of 0.81 m is not a cut when the gap must exceed 0.9 m
    assert _kept(prune_graph(g, min_end_nodes=3, cut_gap=0.9), g, ends) == {"cut", "long"}


def test_prune_gives_voxels_of_removed_nodes_to_the_junction():
    g = _graph_from_chains([(0, (0, 0, -1), 10), (5, (1, 0, 0), 2)])
    voxels = np.arange(13 * 3).reshape(13, 3)
    g = SkeletalGraph(g.positions, g.parent, g.radius, voxels, np.arange(13) - np.array([1] + [0] * 12))
    p = prune_graph(g, prune_factor=0.0, min_length=0.1, min_end_nodes=0)
    assert p.n_nodes == 11
    # nodes 11 and 12 (the stub) hang from node 5; voxel 0 was dropped (-1) and stays so
    assert list(p.node_of_voxel[11:]) == [5, 5] and p.node_of_voxel[0] == -1
    np.testing.assert_array_equal(p.node_of_voxel[1:11], np.arange(1, 11))


def test_prune_rejects_bad_parameters():
    g = _graph_from_chains([(0, (0, 0, -1), 3)])
    for kwargs in ({"prune_factor": -1.0}, {"min_length": float("nan")}, {"min_end_nodes": -1},
                   {"rise_weight": -0.1}, {"rise_weight": float("inf")}, {"upper_body": 1.5},
                   {"cut_weight": -0.1}, {"cut_gap": float("nan")}):
        with pytest.raises(InputError):
            prune_graph(g, **kwargs)


def test_drop_branch_removes_one_end_branch_as_pruning_does():
    """Node 5 carries a 2-node stub (nodes 11, 12); dropping it leaves the trunk, gives the stub's
    voxels to node 5 and equals the pruning step that removes it. A chain's end (the root's own
    branch) and a node that is no end node are refused."""
    g = _graph_from_chains([(0, (0, 0, -1), 10), (5, (1, 0, 0), 2)])
    voxels = np.arange(13 * 3).reshape(13, 3)
    g = SkeletalGraph(g.positions, g.parent, g.radius, voxels, np.arange(13))
    dropped = drop_branch(g, 12)
    assert dropped.n_nodes == 11 and list(dropped.end_nodes()) == [0, 10] and _is_tree(dropped)
    assert list(dropped.node_of_voxel[11:]) == [5, 5]
    pruned = prune_graph(g, prune_factor=0.0, min_length=0.1, min_end_nodes=0)
    for a, b in ((dropped.positions, pruned.positions), (dropped.parent, pruned.parent),
                 (dropped.node_of_voxel, pruned.node_of_voxel)):
        np.testing.assert_array_equal(a, b)
    # with two limbs on node 5, dropping the long one keeps the stub
    two = _graph_from_chains([(0, (0, 0, -1), 10), (5, (1, 0, 0), 2), (5, (-1, 0, 0), 6)])
    kept = drop_branch(two, 18)
    assert kept.n_nodes == 13 and np.allclose(kept.positions[12], two.positions[12])
    with pytest.raises(InputError, match="root's own branch"):
        drop_branch(_graph_from_chains([(0, (0, 0, -1), 3)]), 3)  # a chain: no junction to stop at
    for bad in (0, 5, 13, -1):
        with pytest.raises(InputError, match="end node"):
            drop_branch(g, bad)
