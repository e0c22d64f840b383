"""Pruning (jaxskel.prune) on hand-made trees with known answers: the paper's rule alone, then each
addition (the rise on the upper body, the ends at cut loops) and the bounds, and the cut gaps
against SciPy's Dijkstra."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from test_graph import PATH_TOL, _graph_from_chains, _scipy_distances

from jaxskel.errors import InputError
from jaxskel.graph import SkeletalGraph
from jaxskel.prune import cut_gaps, drop_branch, prune_graph, voxel_contacts


def _is_tree(g):
    n = g.n_nodes
    child = np.flatnonzero(g.parent >= 0)
    adj = coo_matrix((np.ones(child.size), (child, g.parent[child])), shape=(n, n))
    return child.size == n - 1 and connected_components(adj, directed=False)[0] == 1


# The parameter values that switch off every addition to the paper's pruning.
PAPER_PRUNING = dict(min_length=0.0, min_end_nodes=0, rise_weight=0.0, cut_weight=0.0)


def _paper_pruning(graph, prune_factor, min_length=0.0, min_end_nodes=0):
    """The nodes left by the paper's pruning, written plainly from scratch each round: among the end
    branches (end node up to the nearest junction, degree >= 3) shorter than
    ``max(min_length, prune_factor * radius[junction])``, remove the shortest; repeat until none is
    short or ``min_end_nodes`` end nodes are left. A branch that meets the root first stays."""
    parent, n = graph.parent, graph.n_nodes
    alive = np.ones(n, bool)
    while True:
        degree = np.zeros(n, int)
        for i in np.flatnonzero(alive[1:]) + 1:
            degree[i] += 1
            degree[parent[i]] += 1
        ends = [i for i in range(1, n) if alive[i] and degree[i] == 1]
        if len(ends) + (degree[0] <= 1) <= min_end_nodes:
            return np.flatnonzero(alive)
        short = []
        for e in ends:
            branch, j = [e], parent[e]
            while j != 0 and degree[j] < 3:
                branch.append(j)
                j = parent[j]
            length = sum(np.linalg.norm(graph.positions[k] - graph.positions[parent[k]]) for k in branch)
            if degree[j] >= 3 and length < max(min_length, prune_factor * graph.radius[j]):
                short.append((length, branch))
        if not short:
            return np.flatnonzero(alive)
        alive[min(short, key=lambda s: s[0])[1]] = False


def test_plain_paper_pruning_on_a_hand_made_tree():
    """A trunk of 20 nodes 3 cm apart. Junction A (node 5, radius 5 cm: threshold 12.5 cm) carries
    stubs of 9 and 6 cm: both short, both go, the shorter first. Junction B (node 15, radius 2 cm:
    threshold 5 cm) carries a 6 cm stub: not short, it stays. Junction C (node 18, radius 4 cm:
    threshold 10 cm) carries a 3 cm stub and the trunk's last 6 cm: the stub goes, then the trunk's
    end branch runs up to B, 15 cm against B's 5 cm, and stays."""
    g = _graph_from_chains(
        [(0, (0, 0, -1), 20), (5, (1, 0, 0), 3), (5, (-1, 0, 0), 2), (15, (1, 0, 0), 2), (18, (0, 1, 0), 1)]
    )
    radius = np.full(g.n_nodes, 0.02)
    radius[[5, 18]] = 0.05, 0.04
    g = SkeletalGraph(g.positions, g.parent, radius)
    a1, a2, b1, c1 = [21, 22, 23], [24, 25], [26, 27], [28]
    p = prune_graph(g, prune_factor=2.5, **PAPER_PRUNING)
    kept = np.setdiff1d(np.arange(g.n_nodes), a1 + a2 + c1)
    np.testing.assert_array_equal(p.positions, g.positions[kept])
    np.testing.assert_array_equal(p.radius, g.radius[kept])
    assert list(p.end_nodes()) == [0, 20, 22] and list(p.branch_nodes()) == [15]  # b1's end is node 22 now
    np.testing.assert_array_equal(p.positions[21:], g.positions[b1])
    np.testing.assert_array_equal(_paper_pruning(g, 2.5), kept)


@pytest.mark.parametrize("body,min_end_nodes", [("tucked_arms", 5), ("stub_at_a_cut", 3)])
def test_the_additions_switched_off_give_the_paper_pruning(body, min_end_nodes):
    """On graphs where the rise and the cut-loop rule change which short branches go first (the
    least number of ends stops pruning before all are gone), rise_weight=0 and cut_weight=0 give
    the plain rule's answer: shortest first."""
    g, _ = _tucked_arm_body() if body == "tucked_arms" else _stub_at_a_cut()
    for factor in (1.0, 2.5, 4.0):
        for ends in (0, min_end_nodes):
            p = prune_graph(g, prune_factor=factor, **{**PAPER_PRUNING, "min_end_nodes": ends})
            np.testing.assert_array_equal(p.positions, g.positions[_paper_pruning(g, factor, 0.0, ends)])
    # with the additions on, another graph
    on = prune_graph(g, min_length=0.0, min_end_nodes=min_end_nodes)
    off = g.positions[_paper_pruning(g, 2.5, 0.0, min_end_nodes)]
    assert on.positions.shape != off.shape or not np.array_equal(on.positions, off)


@settings(max_examples=40, deadline=None)
@given(
    st.integers(3, 60), st.integers(0, 2**31 - 1), st.floats(0.0, 4.0), st.sampled_from([0.0, 0.05]), st.integers(0, 6)
)
def test_paper_pruning_equals_the_plain_rule_on_random_trees(n, seed, factor, min_length, min_end_nodes):
    rng = np.random.default_rng(seed)
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    positions = np.zeros((n, 3))
    for i in range(1, n):
        positions[i] = positions[parent[i]] + rng.normal(scale=0.05, size=3)
    g = SkeletalGraph(positions, parent, rng.uniform(0.005, 0.05, n))
    p = prune_graph(
        g, prune_factor=factor, min_length=min_length, min_end_nodes=min_end_nodes, rise_weight=0.0, cut_weight=0.0
    )
    kept = _paper_pruning(g, factor, min_length, min_end_nodes)
    np.testing.assert_array_equal(p.positions, g.positions[kept])
    assert _is_tree(p)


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
    with_contacts = SkeletalGraph(
        g.positions, g.parent, g.radius, g.voxels, g.node_of_voxel, voxel_contacts(g, g.end_nodes())
    )
    for cut_weight in (0.0, 0.1):
        p = prune_graph(with_contacts, min_end_nodes=3, cut_weight=cut_weight)
        assert p.n_nodes < g.n_nodes
        np.testing.assert_array_equal(p.end_contacts, voxel_contacts(p, p.end_nodes()))
    # the voxels lie apart but for the cut: end 14 touches node 40, and node 40 is no end
    np.testing.assert_array_equal(with_contacts.end_contacts, [[14, 40]])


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
    for kwargs in (
        {"prune_factor": -1.0},
        {"min_length": float("nan")},
        {"min_end_nodes": -1},
        {"rise_weight": -0.1},
        {"rise_weight": float("inf")},
        {"upper_body": 1.5},
        {"cut_weight": -0.1},
        {"cut_gap": float("nan")},
    ):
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
    for a, b in (
        (dropped.positions, pruned.positions),
        (dropped.parent, pruned.parent),
        (dropped.node_of_voxel, pruned.node_of_voxel),
    ):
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
