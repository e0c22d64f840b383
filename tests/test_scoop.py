"""Voxel scooping: known-answer shapes (cylinder, Y, bodies), pruning, loops, degenerate inputs,
and bookkeeping checked against SciPy (components, Dijkstra) and plain NumPy."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.measure import euler_number

from jaxskel.bench import scoop as bench
from jaxskel.errors import InputError
from jaxskel.graph import SkeletalGraph
from jaxskel.grid import GridSpec
from jaxskel.prune import PRUNE_CUT_GAP, cut_gaps, prune_graph, voxel_contacts
from jaxskel.scoop import STATUS_DISCONNECTED, STATUS_EMPTY, STATUS_OK, ScoopParams, head_crown, scoop_skeleton

GRID = GridSpec()  # the paper's grid: 96 x 96 x 128 voxels of 15 mm
VOX = GRID.voxel_size
BLOCKS = (1, 2)  # exact voxel connectivity and the default 2-voxel blocks

# The path from the root (the centre of the top voxel, half a voxel below the top face) to the
# bottom end node (inside the last scoop layer) may fall short of the axis length by up to the
# issue's two voxels.
AXIS_LENGTH_TOL = 2 * VOX
# Nodes of a straight cylinder whose axis runs through voxel centres lie on the axis up to the
# issue's half voxel (block boundaries make the first, cup-shaped layers slightly lopsided).
AXIS_OFFSET_TOL = 0.5 * VOX
# An end node is the centroid of the cap of voxels within one block of the farthest point of its
# limb; the cap's centroid lies within about two blocks of the apex of a rounded tip.
TIP_TOL = 4 * VOX
# Synthetic bodies: the hands' and feet's surface tips are 4-5 cm from the axis ends; end nodes
# sit inside the cap, within 5 cm of the surface tip.
BODY_TIP_TOL = 0.05


def _index_grid():
    return np.meshgrid(*(np.arange(s) for s in GRID.shape), indexing="ij")


def _cylinder(center_ij=(48, 48), radius=5, k0=10, k1=70):
    """Vertical cylinder of voxels whose axis runs through the centres of column ``center_ij``."""
    i, j, k = _index_grid()
    occ = ((i - center_ij[0]) ** 2 + (j - center_ij[1]) ** 2 <= radius**2) & (k >= k0) & (k < k1)
    axis_xy = GRID.index_to_world(np.array([center_ij[0], center_ij[1], 0]))[:2]
    return occ, axis_xy


def _capsule(occ, a, b, radius):
    """Adds a capsule between voxel-index points a and b (radius in voxels)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    lo = np.maximum(np.floor(np.minimum(a, b) - radius).astype(int), 0)
    hi = np.minimum(np.ceil(np.maximum(a, b) + radius).astype(int) + 1, GRID.shape)
    p = np.stack(np.meshgrid(*(np.arange(l, h) for l, h in zip(lo, hi)), indexing="ij"), axis=-1).astype(float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1) if ab @ ab > 0 else np.zeros(p.shape[:-1])  # a == b: a ball
    d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
    occ[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] |= d <= radius


def _is_tree(g):
    n = g.n_nodes
    e = g.edges()
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return len(e) == n - 1 and connected_components(adj, directed=False)[0] == 1


def _nearest(points, targets):
    return np.linalg.norm(points[:, None, :] - np.asarray(targets)[None, :, :], axis=-1).min(axis=0)


# ---------------------------------------------------------------------------------- known shapes
@pytest.mark.parametrize("block", BLOCKS)
def test_straight_cylinder_gives_a_centred_chain_of_the_axis_length(block):
    occ, axis_xy = _cylinder(radius=5, k0=10, k1=70)
    res = scoop_skeleton(occ, GRID, ScoopParams(block=block))
    g = res.graph
    assert res.status == STATUS_OK and res.n_scooped == res.n_voxels == occ.sum()
    assert g.branch_nodes().size == 0
    ends = g.end_nodes()
    assert len(ends) == 2 and ends[0] == 0
    assert g.path_length(ends[0], ends[1]) == pytest.approx(60 * VOX, abs=AXIS_LENGTH_TOL)
    offset = np.linalg.norm(g.positions[:, :2] - axis_xy, axis=1)
    assert offset.max() <= AXIS_OFFSET_TOL
    assert _is_tree(g) and g.n_nodes >= 5


@pytest.mark.parametrize("block", BLOCKS)
def test_y_gives_one_branch_node_and_three_end_nodes_at_the_tips(block):
    occ = np.zeros(GRID.shape, bool)
    junction = np.array([48.0, 48.0, 60.0])
    tips = [junction + [0, 0, 30], junction + [24, 0, -20], junction + [-17, 17, -20]]
    for t in tips:
        _capsule(occ, junction, t, 4)
    tip_points = [GRID.index_to_world(t + 4 * (t - junction) / np.linalg.norm(t - junction)) for t in tips]
    raw = scoop_skeleton(occ, GRID, ScoopParams(block=block)).graph
    for g in (raw, prune_graph(raw)):
        assert g.branch_nodes().size == 1
        ends = g.end_nodes()
        assert len(ends) == 3
        assert np.all(_nearest(g.positions[ends], tip_points) <= TIP_TOL)
        # the branch node lies near the junction, not out in an arm (within a few radii)
        assert np.linalg.norm(g.positions[g.branch_nodes()[0]] - GRID.index_to_world(junction)) < 12 * VOX


@pytest.mark.parametrize("block", BLOCKS)
@pytest.mark.parametrize("tilt", [0.0, 60.0, 90.0])
def test_a_bent_head_is_rooted_at_its_crown_not_the_highest_voxel(block, tilt):
    # A torso with arms out sideways and a neck that leans forward (+y) by ``tilt`` degrees into a
    # head ball of radius R. The crown, the ball's point along the neck, is the head's tip; the
    # highest voxel lies 2 R sin(tilt / 2) from it (R = 10.5 cm at 90 degrees: 14.8 cm).
    occ = np.zeros(GRID.shape, bool)
    shoulders = np.array([48.0, 40.0, 80.0])
    _capsule(occ, shoulders, shoulders - [0, 0, 50], 8)  # torso
    _capsule(occ, shoulders, shoulders + [30, 0, -6], 3)  # arms
    _capsule(occ, shoulders, shoulders + [-30, 0, -6], 3)
    t = np.deg2rad(tilt)
    direction = np.array([0.0, np.sin(t), np.cos(t)])
    r = 7
    neck = shoulders + [0, 0, 8]  # the top of the torso
    centre = neck + 20 * direction
    _capsule(occ, neck, centre, 3)  # neck
    _capsule(occ, centre, centre, r)  # head
    crown = GRID.index_to_world(centre + r * direction)
    highest = GRID.index_to_world(
        np.array(np.unravel_index(np.flatnonzero(occ)[np.argmax(occ.nonzero()[2])], occ.shape))
    )
    assert np.linalg.norm(highest - crown) == pytest.approx(2 * r * VOX * np.sin(t / 2), abs=1.5 * VOX)
    res = scoop_skeleton(occ, GRID, ScoopParams(block=block))
    g = res.graph
    assert res.seed[2] == occ.nonzero()[2].max()  # scooping starts at the highest voxel
    assert np.count_nonzero(g.parent == 0) == 1  # the root is the head's end node
    # the root is within three voxels of the crown: the crown is measured from the neck's point
    # 0.16 m down the branch, which at 90 degrees lies below the neck's line, in the torso
    assert np.linalg.norm(g.positions[0] - crown) <= 3 * VOX
    if tilt == 0.0:  # upright: the crown is the highest voxel
        assert np.linalg.norm(g.positions[0] - highest) <= VOX
    # the graph runs from the crown down the head and neck without running back across the head: the
    # path to the shoulders' branch node is no longer than the body's centre line, crown -> head
    # centre -> neck -> shoulders (35 voxels; 35.4 for the upright head, whose graph follows it)
    branch = g.branch_nodes()
    fork = branch[np.argmin(np.linalg.norm(g.positions[branch] - GRID.index_to_world(shoulders), axis=1))]
    path = g.path_length(0, int(fork))
    assert np.linalg.norm(g.positions[0] - g.positions[fork]) <= path <= 1.1 * (r + 20 + 8) * VOX
    # the head's end node is the root: pruning keeps it where it is
    np.testing.assert_allclose(prune_graph(g).positions[0], g.positions[0])
    # with the crown switched off the root is the seed, the highest voxel (the paper's)
    off = scoop_skeleton(occ, GRID, ScoopParams(block=block, crown_radius=0.0))
    np.testing.assert_allclose(off.graph.positions[0], GRID.index_to_world(np.array(off.seed)))


@pytest.mark.parametrize("pose,yaw", [("t", 45.0), ("walk", 0.0), ("walk", 60.0)])
def test_synthetic_body_gives_five_end_nodes_at_head_hands_feet(pose, yaw):
    occ, landmarks = bench.synthetic_body(pose, GRID, np.deg2rad(yaw))
    assert 20_000 <= occ.sum() <= 40_000
    res = scoop_skeleton(occ, GRID)
    g = prune_graph(res.graph)
    ends = g.end_nodes()
    assert len(ends) == 5
    assert ends[0] == 0  # the head is the root
    d = _nearest(g.positions[ends], list(landmarks.values()))
    assert np.all(d <= BODY_TIP_TOL), dict(zip(landmarks, d))
    # one end node per landmark
    owner = np.argmin(
        np.linalg.norm(g.positions[ends][:, None] - np.array(list(landmarks.values()))[None], axis=-1), axis=0
    )
    assert len(set(owner.tolist())) == 5
    assert _is_tree(g)


@pytest.mark.parametrize("block", BLOCKS)
@pytest.mark.parametrize("shift", [(1, 0, 0), (0, 3, 0), (1, 1, 1), (2, 0, 0)])
def test_graph_does_not_depend_on_where_the_grid_sits(block, shift):
    """The same voxels (in world space) on a grid placed ``shift`` voxels lower give the same
    graph: the carve places the grid on each frame's person, and that placement must not change
    the skeleton (blocks aligned to the grid's corner would give another graph for an odd shift)."""
    occ, _ = bench.synthetic_body("walk", GRID, np.deg2rad(60.0))
    shift = np.array(shift)
    moved_grid = GRID.with_origin(np.asarray(GRID.origin) - shift * VOX)
    # voxel i of the first grid is voxel i + shift of the moved one (the feet touch the floor, so
    # the moved grid reaches lower); the body stays clear of the top and sides
    moved = np.zeros_like(occ)
    moved[tuple(slice(s, None) for s in shift)] = occ[tuple(slice(0, n - s) for n, s in zip(occ.shape, shift))]
    assert moved.sum() == occ.sum()
    params = ScoopParams(block=block)
    first, second = scoop_skeleton(occ, GRID, params).graph, scoop_skeleton(moved, moved_grid, params).graph
    assert first.n_nodes == second.n_nodes
    np.testing.assert_array_equal(first.parent, second.parent)
    np.testing.assert_allclose(first.positions, second.positions, atol=1e-9)
    np.testing.assert_allclose(first.radius, second.radius, atol=1e-9)


def test_short_bump_is_pruned_long_arm_is_not():
    occ, _ = _cylinder(radius=5, k0=10, k1=80)
    # a bump 7.5 voxels (11 cm) out of a cylinder 11 voxels wide, and an arm 35 voxels (52 cm) out;
    # the branch lengths from the junction node on the axis are about 9 and 37 voxels, the pruning
    # threshold 1.5 x the junction's scoop radius (about 8.5 and 12 voxels) about 13 and 18 voxels
    _capsule(occ, (48, 48, 40), (58, 48, 40), 2.5)
    _capsule(occ, (48, 48, 60), (48, 85, 60), 3)
    bump_tip = GRID.index_to_world(np.array([60.5, 48, 40]))
    arm_tip = GRID.index_to_world(np.array([48.0, 88, 60]))
    g = scoop_skeleton(occ, GRID).graph
    raw_ends = g.positions[g.end_nodes()]
    assert len(raw_ends) == 4 and _nearest(raw_ends, [bump_tip])[0] <= TIP_TOL  # the bump made a branch
    p = prune_graph(g, min_end_nodes=0)  # the shape has 4 end nodes, fewer than the default 5
    ends = p.positions[p.end_nodes()]
    assert len(ends) == 3  # root, bottom, arm
    assert _nearest(ends, [arm_tip])[0] <= TIP_TOL
    assert _nearest(ends, [bump_tip])[0] > 4 * VOX
    assert _is_tree(p)


def test_hand_on_hip_loop_still_gives_a_tree():
    occ, landmarks = bench.synthetic_body("loop", GRID)
    # the hull really is one piece with a tunnel (Euler number = pieces - tunnels + cavities = 0)
    assert ndimage.label(occ, np.ones((3, 3, 3)))[1] == 1
    assert euler_number(occ, connectivity=3) == 0
    g = scoop_skeleton(occ, GRID).graph
    assert _is_tree(g)
    p = prune_graph(g)
    assert _is_tree(p)
    d = _nearest(p.positions[p.end_nodes()], list(landmarks.values()))
    assert np.all(d <= BODY_TIP_TOL)


def test_ring_attached_to_a_cylinder_gives_a_tree():
    occ, _ = _cylinder(radius=5, k0=10, k1=80)
    # a torus in the xz plane beside the cylinder, fused to it at one side
    i, j, k = _index_grid()
    ring = (np.sqrt((i - 66.0) ** 2 + (k - 45.0) ** 2) - 14) ** 2 + (j - 48.0) ** 2 <= 3.0**2
    occ |= ring
    assert euler_number(occ, connectivity=3) == 0
    for block in BLOCKS:
        g = scoop_skeleton(occ, GRID, ScoopParams(block=block)).graph
        assert _is_tree(g)
        assert np.all(g.parent[1:] < np.arange(1, g.n_nodes))


@pytest.mark.parametrize("block", BLOCKS)
def test_cut_gaps_are_long_only_at_the_two_sides_of_a_cut_loop(block):
    # A ring standing in the xz plane, seeded at its top: the two fronts run down either side and
    # meet at the bottom, where scooping cuts the loop. The two ends there touch in the voxels and
    # lie the ring's centre-line circumference apart along the tree, less the scoops short of the
    # cut at each side and the shortcut past the top (within 0.1 m).
    i, j, k = _index_grid()
    ring = (np.sqrt((i - 48.0) ** 2 + (k - 45.0) ** 2) - 14) ** 2 + (j - 48.0) ** 2 <= 3.0**2
    circumference = 2 * np.pi * 14 * VOX
    g = scoop_skeleton(ring, GRID, ScoopParams(block=block)).graph
    bottom = [e for e in g.end_nodes() if e != 0]
    assert len(bottom) == 2 and np.all(g.positions[bottom, 2] < GRID.origin[2] + 50 * VOX)
    gaps = cut_gaps(g, bottom)
    assert np.all(gaps > circumference - 0.1) and np.all(gaps <= circumference)
    # The bottom of a straight cylinder is a limb's own tip: only its neighbours along the branch
    # touch it (one scoop, under 0.15 m here).
    occ, _ = _cylinder(radius=5, k0=10, k1=70)
    g = scoop_skeleton(occ, GRID, ScoopParams(block=block)).graph
    tip = [e for e in g.end_nodes() if e != 0]
    assert len(tip) == 1 and cut_gaps(g, tip)[0] < 0.15


@pytest.mark.parametrize("block", BLOCKS)
def test_root_fill_tells_a_crown_from_a_raised_fist(block):
    params = ScoopParams(block=block)
    radius = params.head_probe_radius / VOX  # the probe ball, in voxels
    # A head: a ball of the probe's radius on a neck. The ball around its top voxel holds the lens
    # of two such balls, one centred on the other's surface: 5/16 of the ball (less the half voxel
    # between the top voxel's centre and the surface).
    occ, _ = _cylinder(radius=3, k0=10, k1=90)
    _capsule(occ, (48, 48, 90 + radius), (48, 48, 90 + radius), radius)
    head = scoop_skeleton(occ, GRID, params)
    assert abs(head.root_fill - 5 / 16) < 0.03
    # A raised fist and forearm: a rod of radius 2 voxels. Within the probe of its top lie its top
    # 7 layers of 13 voxels each (layers 0-6 voxels down), 91 of the ball's 4/3 pi r^3 = 1241.
    occ, _ = _cylinder(radius=2, k0=10, k1=90)
    fist = scoop_skeleton(occ, GRID, params)
    np.testing.assert_allclose(fist.root_fill, 91 / (4 / 3 * np.pi * radius**3), rtol=1e-12)
    from jaxskel.match import MatchOptions

    assert fist.root_fill < MatchOptions().min_head_fill < head.root_fill
    assert np.isnan(scoop_skeleton(np.zeros(GRID.shape, bool), GRID).root_fill)


def head_remnant():
    """A head whose end node is a remnant below its top: a ball of radius 6 voxels centred on voxel
    (48, 48, 90) on a neck, and a raised arm (a rod at j = 62 up to k = 104, its top the root).
    The graph runs root (the arm's top) -> shoulder -> neck -> node 3, 4 voxels below the ball's
    centre and 10 (0.15 m) below its top voxel; the top half of the ball belongs to the arm's node,
    as when the arm's scoops take in the top of the head. Returns the graph and the top voxel."""
    i, j, k = _index_grid()
    occ = (i - 48) ** 2 + (j - 48) ** 2 + (k - 90) ** 2 <= 36
    occ |= ((i - 48) ** 2 + (j - 48) ** 2 <= 9) & (k >= 60) & (k < 86)
    occ |= ((i - 48) ** 2 + (j - 62) ** 2 <= 4) & (k >= 60) & (k <= 104)
    voxels = np.argwhere(occ)
    owner = np.where(voxels[:, 2] >= 90, 0, 3)
    nodes = np.array([(48, 62, 104), (48, 60, 70), (48, 48, 72), (48, 48, 86)])
    graph = SkeletalGraph(GRID.index_to_world(nodes), np.array([-1, 0, 1, 2]), np.full(4, 0.05), voxels, owner)
    return graph, np.array([48, 48, 96])


def test_head_crown_finds_the_top_of_a_head_whose_top_another_node_scooped():
    graph, top = head_remnant()
    crown = head_crown(graph, 3, GRID, 0.16)
    # the anchor lies 0.16 m down from node 3 on the axis; the top voxel is the ball's farthest
    assert np.linalg.norm(crown - GRID.index_to_world(top)) < 0.5 * VOX
    assert np.linalg.norm(graph.positions[3] - GRID.index_to_world(top)) == pytest.approx(10 * VOX)
    # no voxels, or no reach: the node stays where it is
    bare = SkeletalGraph(graph.positions, graph.parent, graph.radius)
    np.testing.assert_array_equal(head_crown(bare, 3, GRID, 0.16), graph.positions[3])
    np.testing.assert_array_equal(head_crown(graph, 3, GRID, 0.0), graph.positions[3])


def test_place_head_moves_only_a_head_labelled_away_from_the_root():
    from jaxskel.match import Labels
    from jaxskel.rules import place_head

    graph, top = head_remnant()

    def labels(head):
        return Labels(
            nodes=np.array([head, -1, -1, -1, -1, 2, 1]),
            end_nodes=np.array([0, 3]),
            spurious=np.zeros(0, np.int64),
            cost_matrix=np.zeros((2, 5)),
            match_costs=np.zeros(5),
            status="too_few_end_nodes",
            num_end_nodes=2,
        )

    placed = place_head(graph, labels(3), GRID, 0.16)
    assert np.linalg.norm(placed.positions[3] - GRID.index_to_world(top)) < 0.5 * VOX
    np.testing.assert_array_equal(placed.positions[:3], graph.positions[:3])
    np.testing.assert_array_equal(placed.node_of_voxel, graph.node_of_voxel)
    # the root is placed by scooping; an unlabelled head or no reach changes nothing
    for head, reach in ((0, 0.16), (-1, 0.16), (3, 0.0)):
        assert place_head(graph, labels(head), GRID, reach) is graph


@pytest.mark.parametrize("block", BLOCKS)
@pytest.mark.parametrize("pose", ["t", "walk", "loop"])
def test_end_contacts_from_blocks_equal_those_of_the_voxels(block, pose):
    occ, _ = bench.synthetic_body(pose, GRID)
    g = scoop_skeleton(occ, GRID, ScoopParams(block=block)).graph
    expected = voxel_contacts(g, g.end_nodes())
    assert expected.shape[0] >= g.end_nodes().size  # every end touches at least its parent
    np.testing.assert_array_equal(g.end_contacts, expected)
    bare = SkeletalGraph(g.positions, g.parent, g.radius, g.voxels, g.node_of_voxel)
    np.testing.assert_array_equal(cut_gaps(g, g.end_nodes()), cut_gaps(bare, g.end_nodes()))
    pruned = prune_graph(g)
    np.testing.assert_array_equal(pruned.end_contacts, voxel_contacts(pruned, pruned.end_nodes()))


def test_on_a_hand_on_hip_body_only_the_cut_stub_is_a_cut_end():
    occ, landmarks = bench.synthetic_body("loop", GRID)
    g = scoop_skeleton(occ, GRID).graph
    ends = g.end_nodes()
    gaps = cut_gaps(g, ends)
    near_tip = _nearest(g.positions[ends], list(landmarks.values()))  # per landmark: its nearest end
    tips = [ends[np.argmin(np.linalg.norm(g.positions[ends] - p, axis=1))] for p in landmarks.values()]
    assert np.all(near_tip <= BODY_TIP_TOL)
    others = [e for e in ends if e not in tips]
    assert len(others) == 1  # the stub where the loop through the hand on the hip was cut
    assert gaps[list(ends).index(others[0])] > PRUNE_CUT_GAP
    assert all(gaps[list(ends).index(t)] < PRUNE_CUT_GAP for t in tips)


# ---------------------------------------------------------------------------------- degenerate inputs
def test_empty_grid():
    res = scoop_skeleton(np.zeros(GRID.shape, bool), GRID)
    assert res.status == STATUS_EMPTY and res.seed is None
    assert res.graph.n_nodes == 0 and res.n_voxels == 0 and res.n_scooped == 0
    assert res.discarded_components == ()


@pytest.mark.parametrize("block", BLOCKS)
def test_single_voxel(block):
    occ = np.zeros(GRID.shape, bool)
    occ[0, 95, 127] = True  # a grid corner: neighbour look-ups must not wrap around
    res = scoop_skeleton(occ, GRID, ScoopParams(block=block))
    g = res.graph
    assert res.status == STATUS_OK and res.seed == (0, 95, 127) and res.n_scooped == 1
    assert g.n_nodes == 1 and list(g.end_nodes()) == [0] and g.radius[0] == 0.0
    np.testing.assert_allclose(g.positions[0], GRID.index_to_world(np.array([0, 95, 127])))
    assert g.to_padded().mask.sum() == 1


@pytest.mark.parametrize("block", BLOCKS)
def test_several_components_keep_the_seeds_and_report_the_rest(block):
    occ, _ = _cylinder(radius=5, k0=10, k1=70)
    occ[10:14, 10:14, 10:14] = True  # a cube far away (64 voxels)
    occ[70:73, 48, 20] = True  # a stick 3 voxels beyond the cylinder's surface (gap of 16)
    occ[48, 48, 75] = True  # a speck 6 voxels above the top face
    labels, n = ndimage.label(occ, np.ones((3, 3, 3)))
    sizes = np.bincount(labels.ravel())[1:]
    assert n == 4
    res = scoop_skeleton(occ, GRID, ScoopParams(block=block))
    # the speck is the highest voxel: the seed is in it (documented), everything else is discarded
    assert res.seed == (48, 48, 75) and res.status == STATUS_DISCONNECTED
    assert res.n_scooped == 1 and res.graph.n_nodes == 1
    assert res.discarded_components == tuple(sorted((int(s) for s in sizes if s != 1), reverse=True))
    occ[48, 48, 75] = False
    res = scoop_skeleton(occ, GRID, ScoopParams(block=block))
    assert res.status == STATUS_DISCONNECTED and res.n_discarded_components == 2
    assert res.discarded_components == (64, 3)
    assert res.n_scooped == res.n_voxels - 67 == res.graph.voxels.shape[0]
    assert len(res.graph.end_nodes()) == 2


def test_bad_inputs_raise_the_packages_errors():
    with pytest.raises(InputError, match="does not match grid.shape"):
        scoop_skeleton(np.zeros((10, 10, 10), bool), GRID)
    with pytest.raises((InputError, TypeError)):  # the runtime shape/dtype check or our own
        scoop_skeleton(np.zeros(GRID.shape, np.uint8), GRID)
    with pytest.raises(InputError, match="block"):
        ScoopParams(block=3)
    with pytest.raises(InputError, match="step_factor"):
        ScoopParams(step_factor=-1.0)
    with pytest.raises(InputError, match="min_component_voxels"):
        ScoopParams(min_component_voxels=0)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(InputError, match="crown_radius"):
            ScoopParams(crown_radius=bad)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(InputError, match="head_probe_radius"):
            ScoopParams(head_probe_radius=bad)


def test_accepts_jax_arrays():
    import jax.numpy as jnp

    occ, _ = _cylinder(radius=3, k0=10, k1=30)
    a = scoop_skeleton(occ, GRID).graph
    b = scoop_skeleton(jnp.asarray(occ), GRID).graph
    np.testing.assert_array_equal(a.parent, b.parent)
    np.testing.assert_array_equal(a.positions, b.positions)


# ---------------------------------------------------------------------------------- bookkeeping
@pytest.mark.parametrize("block", BLOCKS)
def test_voxel_assignment_and_radius_against_numpy(block):
    occ, _ = bench.synthetic_body("walk", GRID, 0.3)
    g = scoop_skeleton(occ, GRID, ScoopParams(block=block)).graph
    # every occupied voxel of the (single) component is listed once, in the grid's own indices
    np.testing.assert_array_equal(np.sort(np.ravel_multi_index(g.voxels.T, GRID.shape)), np.flatnonzero(occ))
    # dropped (too-small frontier components) are few; every node scooped something
    dropped = g.node_of_voxel < 0
    assert dropped.mean() < 0.01
    assert np.all(np.bincount(g.node_of_voxel[~dropped], minlength=g.n_nodes) > 0)
    # radius = distance from the node to the farthest voxel it scooped
    world = GRID.index_to_world(g.voxels)
    for node in range(0, g.n_nodes, 3):
        mine = world[g.node_of_voxel == node]
        assert g.radius[node] == pytest.approx(np.linalg.norm(mine - g.positions[node], axis=1).max(), abs=1e-5)
    # nodes lie in or right next to the hull
    assert np.all(_nearest(world, g.positions) <= VOX)


def test_end_node_path_lengths_equal_scipy_dijkstra():
    occ, landmarks = bench.synthetic_body("t", GRID)
    g = prune_graph(scoop_skeleton(occ, GRID).graph)
    n = g.n_nodes
    child = np.flatnonzero(g.parent >= 0)
    w = np.linalg.norm(g.positions[child] - g.positions[g.parent[child]], axis=1)
    ref = dijkstra(coo_matrix((w, (child, g.parent[child])), shape=(n, n)).tocsr(), directed=False)
    ends = g.end_nodes()
    for a in ends:
        for b in ends:
            assert g.path_length(a, b) == pytest.approx(ref[a, b], rel=1e-12, abs=1e-12)
    # hand to hand along the graph is about the span between the hand tips, 1.64 m
    hands = [ends[np.argmin(np.linalg.norm(g.positions[ends] - landmarks[h], axis=1))] for h in ("HandL", "HandR")]
    assert g.path_length(*hands) == pytest.approx(1.64, abs=0.1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_block_connectivity_is_exact_voxel_connectivity(seed):
    # scattered voxels make many components, many of them sharing 2-voxel blocks or touching only
    # across block faces, edges and corners: the components must still be those of the voxels
    rng = np.random.default_rng(seed)
    occ = np.zeros(GRID.shape, bool)
    occ[20:44, 30:54, 40:64] = rng.random((24, 24, 24)) < 0.12
    labels, n = ndimage.label(occ, np.ones((3, 3, 3)))
    sizes = np.bincount(labels.ravel())[1:]
    for block in BLOCKS:
        res = scoop_skeleton(occ, GRID, ScoopParams(block=block))
        seed_size = sizes[labels[res.seed] - 1]
        assert res.n_discarded_components == n - 1
        assert sorted(res.discarded_components) == sorted(np.delete(sizes, labels[res.seed] - 1).tolist())
        assert res.graph.voxels.shape[0] == seed_size


def test_parts_one_voxel_apart_stay_apart():
    # two parallel vertical bars (x = 44..47 and 49..52) joined at the top (z >= 70), with a
    # one-voxel gap (x = 48) below: the two legs of this inverted U are two branches
    occ = np.zeros(GRID.shape, bool)
    i, j, k = _index_grid()
    occ |= (np.abs(i - 45.5) <= 2) & (np.abs(j - 48) <= 2) & (k >= 20) & (k < 80)
    occ |= (np.abs(i - 50.5) <= 2) & (np.abs(j - 48) <= 2) & (k >= 20) & (k < 80)
    occ |= (i == 48) & (np.abs(j - 48) <= 2) & (k >= 70) & (k < 80)  # the bridge at the top
    for block in BLOCKS:
        g = scoop_skeleton(occ, GRID, ScoopParams(block=block)).graph
        assert len(g.end_nodes()) == 3 and g.branch_nodes().size == 1
        assert g.positions[g.branch_nodes()[0], 2] > GRID.index_to_world(np.array([0, 0, 60]))[2]


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(BLOCKS), st.floats(0.05, 0.6))
def test_invariants_on_random_blobs(seed, block, density):
    # a random blob (smoothed noise, so that it has limbs, holes and loops) anywhere in the grid
    rng = np.random.default_rng(seed)
    noise = ndimage.gaussian_filter(rng.random((24, 24, 24)), 1.5)
    occ = np.zeros(GRID.shape, bool)
    corner = rng.integers(0, [72, 72, 104])
    occ[corner[0] : corner[0] + 24, corner[1] : corner[1] + 24, corner[2] : corner[2] + 24] = noise > np.quantile(
        noise, 1 - density
    )
    res = scoop_skeleton(occ, GRID, ScoopParams(block=block))
    g = res.graph
    labels, n = ndimage.label(occ, np.ones((3, 3, 3)))
    own = labels[res.seed]
    assert res.n_voxels == occ.sum() and res.n_discarded_components == n - 1
    assert g.voxels.shape[0] == np.count_nonzero(labels == own) == res.n_voxels - sum(res.discarded_components)
    assert np.all(labels[tuple(g.voxels.T)] == own)
    assert res.n_scooped == np.count_nonzero(g.node_of_voxel >= 0)
    assert _is_tree(g) and np.all(g.parent[1:] < np.arange(1, g.n_nodes))
    assert np.all(np.isfinite(g.positions)) and np.all(g.radius >= 0)
    seed_world = GRID.index_to_world(np.array(res.seed))
    assert res.seed[2] == occ.nonzero()[2].max()
    if np.count_nonzero(g.parent == 0) == 1:  # an end: at the crown, within about crown_radius of the seed
        assert np.linalg.norm(g.positions[0] - seed_world) <= ScoopParams().crown_radius + VOX
    else:
        np.testing.assert_allclose(g.positions[0], seed_world)
    p = prune_graph(g)
    assert _is_tree(p) and len(p.end_nodes()) >= min(5, len(g.end_nodes()))
