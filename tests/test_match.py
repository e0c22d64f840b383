"""End-node labelling (match.py, label_graph) on synthetic, scooped and CMU graphs; and the synthetic
body graphs and independent references that test_geodesic, test_template_graph, test_dtw,
test_assign, test_sides and jaxskel/bench/match.py share.

References are independent of the code under test: SciPy's Dijkstra, a plain NumPy DTW written
here, dtaidistance, finite differences. Test graphs are sampled along the bones of posed skeletons
(nodes every ~3 cm, the root a short segment above the Head joint, each foot turning forward at the
ankle), which is what voxel scooping produces, minus its noise; noise is added on purpose.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxskel.graph import PaddedGraph
from jaxskel.skeleton import BONES, END_JOINTS, JOINT_INDEX, JOINTS, Template

# ------------------------------------------------------------------------------------------------
# Synthetic body graphs (also used by jaxskel/bench/match.py)

# A plausible adult (1.75 m) in a rest pose, z up, facing +x, the subject's left at +y.
ADULT_REST = {
    "Head": (0.0, 0.0, 1.63),
    "Neck": (0.0, 0.0, 1.45),
    "Pelvis": (0.0, 0.0, 0.97),
    "ShoulderL": (0.0, 0.18, 1.42),
    "ShoulderR": (0.0, -0.18, 1.42),
    "ElbowL": (0.0, 0.18, 1.12),
    "ElbowR": (0.0, -0.18, 1.12),
    "HandL": (0.0, 0.18, 0.76),
    "HandR": (0.0, -0.18, 0.76),
    "HipL": (0.0, 0.09, 0.92),
    "HipR": (0.0, -0.09, 0.92),
    "KneeL": (0.0, 0.09, 0.50),
    "KneeR": (0.0, -0.09, 0.50),
    "FootL": (0.16, 0.09, 0.02),
    "FootR": (0.16, -0.09, 0.02),
}
HEAD_TOP = 0.12  # the root sits this far above the Head joint (the crown; the voxel seed)
SHIN = 0.42  # knee to ankle; the foot then turns forward
FOOT = (0.17, -0.04)  # ankle to toe: forward and down, metres


def adult_template() -> Template:
    return Template(np.array([ADULT_REST[j] for j in JOINTS]), name="adult")


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _perp(v, ref):
    w = ref - np.dot(ref, v) * v
    return w / np.linalg.norm(w)


def random_pose(template: Template, rng: np.random.Generator, extreme: bool = False):
    """Keypoints of a random plausible pose: dict name -> (3,), body frame then a random yaw/offset.

    Returns the 15 joints plus ``HeadTop``, ``AnkleL``, ``AnkleR``. Lengths come from the template,
    except the leg below the knee (shin + forward-pointing foot, see SHIN and FOOT).
    """
    length = {c: np.linalg.norm(template.rest_positions[c] - template.rest_positions[p]) for p, c in BONES}
    L = lambda j: length[JOINT_INDEX[j]]  # noqa: E731
    deg = np.pi / 180
    lean = rng.uniform(-10, 70 if extreme else 35) * deg  # forward bend of the trunk
    side = rng.uniform(-15, 15) * deg
    trunk = _rot([0, 1, 0], lean) @ _rot([1, 0, 0], side)
    up, left, fwd = trunk @ [0, 0, 1.0], trunk @ [0, 1.0, 0], trunk @ [1.0, 0, 0]
    p = {"Pelvis": np.array([0, 0, 0.0])}
    p["Neck"] = p["Pelvis"] + L("Neck") * up
    head_dir = _rot(left, rng.uniform(-20, 25) * deg) @ up
    p["Head"] = p["Neck"] + L("Head") * head_dir
    p["HeadTop"] = p["Head"] + HEAD_TOP * head_dir
    twist = _rot(up, rng.uniform(-35, 35) * deg)  # shoulders turn against the hips
    for s, sign in (("L", 1.0), ("R", -1.0)):
        lat = twist @ (sign * left)
        p["Shoulder" + s] = p["Neck"] + L("Shoulder" + s) * _unit(lat - 0.1 * up)
        # upper arm: elevation theta from hanging down, azimuth phi from forward towards outwards
        theta = rng.uniform(0, 170 if extreme else 120) * deg
        phi = rng.uniform(-50, 120) * deg
        f_t = twist @ fwd
        arm = _unit(np.sin(theta) * (np.cos(phi) * f_t + np.sin(phi) * lat) - np.cos(theta) * up)
        p["Elbow" + s] = p["Shoulder" + s] + L("Elbow" + s) * arm
        hinge = _rot(arm, sign * rng.uniform(-60, 60) * deg) @ _perp(arm, twist @ left)
        flex = rng.uniform(0, 145) * deg
        p["Hand" + s] = p["Elbow" + s] + L("Hand" + s) * (_rot(hinge, -flex) @ arm)

        p["Hip" + s] = p["Pelvis"] + L("Hip" + s) * _unit(sign * left - 0.5 * up)
        if rng.uniform() < 0.2:
            theta, phi = rng.uniform(0, 25) * deg, np.pi  # extension (the back leg of a stride)
        else:
            theta, phi = rng.uniform(0, 110 if extreme else 80) * deg, rng.uniform(-20, 50) * deg
        ex, ey, ez = np.eye(3)
        thigh = _unit(np.sin(theta) * (np.cos(phi) * ex + np.sin(phi) * sign * ey) - np.cos(theta) * ez)
        p["Knee" + s] = p["Hip" + s] + L("Knee" + s) * thigh
        turn = _rot([0, 0, 1.0], sign * rng.uniform(-10, 30) * deg)  # foot turn-out
        knee_axis = _perp(thigh, turn @ ey)
        shin = _rot(knee_axis, rng.uniform(0, 130 if extreme else 100) * deg) @ thigh
        p["Ankle" + s] = p["Knee" + s] + SHIN * shin
        foot_dir = _rot(knee_axis, -(90 + rng.uniform(-35, 15)) * deg) @ shin
        p["Foot" + s] = p["Ankle" + s] + np.hypot(*FOOT) * foot_dir
    yaw = _rot([0, 0, 1.0], rng.uniform(0, 2 * np.pi))
    offset = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 1.0])
    return {k: yaw @ v + offset for k, v in p.items()}


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


# Keypoint tree of the sampled graph, rooted at the crown; the arms leave the torso at the neck and
# the legs at the pelvis, as in a scooped voxel body.
BODY_EDGES = (
    ("HeadTop", "Head"),
    ("Head", "Neck"),
    ("Neck", "ShoulderL"),
    ("ShoulderL", "ElbowL"),
    ("ElbowL", "HandL"),
    ("Neck", "ShoulderR"),
    ("ShoulderR", "ElbowR"),
    ("ElbowR", "HandR"),
    ("Neck", "Pelvis"),
    ("Pelvis", "HipL"),
    ("HipL", "KneeL"),
    ("KneeL", "AnkleL"),
    ("AnkleL", "FootL"),
    ("Pelvis", "HipR"),
    ("HipR", "KneeR"),
    ("KneeR", "AnkleR"),
    ("AnkleR", "FootR"),
)


def sample_tree(points: dict, edges, root: str, spacing: float = 0.03, jitter: float = 0.0, rng=None):
    """Sample nodes every ~``spacing`` along a tree of keypoints; returns positions, parent, keypoint->node.

    ``edges`` are (a, b) keypoint names (any orientation); the tree is re-rooted at ``root`` (node 0).
    ``jitter``: Gaussian noise (metres, per axis) on every node but the keypoints' own.
    """
    neighbours: dict = {}
    for a, b in edges:
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    positions, parent, node_of = [np.asarray(points[root], float)], [-1], {root: 0}
    stack = [root]
    while stack:
        a = stack.pop(0)
        for b in neighbours.get(a, []):
            if b in node_of:
                continue
            pa, pb = np.asarray(points[a], float), np.asarray(points[b], float)
            steps = max(1, int(round(np.linalg.norm(pb - pa) / spacing)))
            prev = node_of[a]
            for k in range(1, steps + 1):
                q = pa + (pb - pa) * k / steps
                if k < steps and jitter > 0:
                    q = q + rng.normal(0, jitter, 3)
                positions.append(q)
                parent.append(prev)
                prev = len(positions) - 1
            node_of[b] = prev
            stack.append(b)
    return np.array(positions), np.array(parent), node_of


def add_spurious_branches(positions, parent, count, rng, length=(0.05, 0.15), spacing=0.03, avoid=(), avoid_radius=0.2):
    """Attach ``count`` straight branches of random direction and length at random nodes.

    Nodes within ``avoid_radius`` (Euclidean) of the ``avoid`` nodes are not used as attachment points.
    """
    positions, parent = list(positions), list(parent)
    pos = np.array(positions)
    allowed = np.ones(len(positions), bool)
    allowed[0] = False
    for a in avoid:
        allowed &= np.linalg.norm(pos - pos[a], axis=1) > avoid_radius
    candidates = np.flatnonzero(allowed)
    for _ in range(count):
        at = int(rng.choice(candidates))
        direction = _unit(rng.normal(size=3))
        total = rng.uniform(*length)
        steps = max(1, int(round(total / spacing)))
        prev = at
        for k in range(1, steps + 1):
            positions.append(pos[at] + direction * total * k / steps)
            parent.append(prev)
            prev = len(positions) - 1
    return np.array(positions), np.array(parent)


def permute(positions, parent, rng):
    """Shuffle the nodes except the root; returns positions, parent and old->new index map."""
    n = len(parent)
    new_of_old = np.concatenate([[0], 1 + rng.permutation(n - 1)])
    old_of_new = np.argsort(new_of_old)
    new_parent = np.where(parent[old_of_new] >= 0, new_of_old[np.maximum(parent[old_of_new], 0)], -1)
    return positions[old_of_new], new_parent, new_of_old


def pad(positions, parent, max_nodes=256) -> PaddedGraph:
    n = len(parent)
    assert n <= max_nodes
    pos = np.zeros((max_nodes, 3), np.float32)
    pos[:n] = positions
    par = np.full(max_nodes, -1, np.int32)
    par[:n] = parent
    mask = np.zeros(max_nodes, bool)
    mask[:n] = True
    return PaddedGraph(positions=pos, parent=par, mask=mask, radius=np.zeros(max_nodes, np.float32))


def body_graph(template, rng, jitter=0.005, spurious=0, extreme=False, max_nodes=256):
    """A random posed body graph: (PaddedGraph, truth) with truth = node per LABELLED end joint."""
    points = random_pose(template, rng, extreme=extreme)
    positions, parent, node_of = sample_tree(points, BODY_EDGES, "HeadTop", jitter=jitter, rng=rng)
    truth = {"Head": 0, **{j: node_of[j] for j in END_JOINTS[1:]}, "Neck": node_of["Neck"], "Pelvis": node_of["Pelvis"]}
    if spurious:
        positions, parent = add_spurious_branches(
            positions, parent, spurious, rng, avoid=[truth[j] for j in END_JOINTS]
        )
    return pad(positions, parent, max_nodes), truth


def model_template_descriptors(template, **kwargs):
    """G' of ``template`` with the offsets that describe these synthetic graphs exactly: the root is
    HEAD_TOP above the Head joint and each leg runs knee-ankle-toe instead of knee-toe."""
    from jaxskel import template_graph

    straight = np.linalg.norm(
        template.rest_positions[JOINT_INDEX["FootL"]] - template.rest_positions[JOINT_INDEX["KneeL"]]
    )
    return template_graph.template_descriptors(
        template, head_offset=HEAD_TOP, foot_offset=SHIN + np.hypot(*FOOT) - straight, **kwargs
    )


# ------------------------------------------------------------------------------------------------
# Tolerances

# Geodesics are float32 sums of ~100 edges of a 2-3 m tree: a few float32 ulps of 3 m.
GEODESIC_TOL = 2e-5  # metres
# DTW sums up to ~100 local costs in float32, and the column recurrence subtracts prefix sums.
DTW_RTOL = 2e-5
DTW_ATOL = 2e-5
# Soft-DTW lies below the hard DTW by at most gamma * log(3) per cell on the optimal path.
# Central finite differences in float32 with step FD_STEP: truncation ~ step^2, rounding ~ 1e-7 / step.
FD_STEP = 1e-2
FD_TOL = 1e-2
# Neck and pelvis are nodes of a 3 cm chain and eq. 6 compares lengths only: within two nodes.
INTERIOR_TOL = 0.065  # metres


# ------------------------------------------------------------------------------------------------
# Independent references


def dtw_reference(a, b, cost=lambda x, y: abs(x - y)):
    """Plain dynamic programming of eqs. 2-3, float64."""
    n, m = len(a), len(b)
    w = np.full((n + 1, m + 1), np.inf)
    w[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            w[i, j] = cost(a[i - 1], b[j - 1]) + min(w[i - 1, j - 1], w[i - 1, j], w[i, j - 1])
    return w[n, m]


def dijkstra_matrix(graph: PaddedGraph):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    pos = np.asarray(graph.positions, np.float64)
    par = np.asarray(graph.parent)
    n = int(np.sum(graph.mask))
    child = np.flatnonzero(par[:n] >= 0)
    weight = np.linalg.norm(pos[child] - pos[par[child]], axis=1)
    adjacency = coo_matrix((weight, (child, par[child])), shape=(n, n))
    return dijkstra(adjacency, directed=False)


def random_tree(rng, n, max_nodes):
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    positions = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)  # need not follow the tree
    return pad(positions, parent, max_nodes)


def _check_end_structure(graph, geo, max_end_nodes):
    """End nodes, their order, D and node-to-end distances against Dijkstra and a degree count."""
    dist = dijkstra_matrix(graph)
    n = int(np.sum(graph.mask))
    par = np.asarray(graph.parent)[:n]
    degree = np.bincount(par[par >= 0], minlength=n) + (par >= 0)
    ends = np.flatnonzero((degree == 1) | (np.arange(n) == 0))  # the root is always an end node
    ends = ends[np.argsort(dist[0, ends], kind="stable")]
    count = int(geo.count)
    assert int(geo.num_end_nodes) == len(ends)
    assert count == min(len(ends), max_end_nodes)
    if len(ends) <= max_end_nodes:
        np.testing.assert_array_equal(np.asarray(geo.end_nodes)[:count], ends)
    kept = np.asarray(geo.end_nodes)[:count]
    assert np.all(np.diff(dist[0, kept]) >= -GEODESIC_TOL)  # ascending distance to the root
    np.testing.assert_allclose(np.asarray(geo.end_matrix)[:count, :count], dist[np.ix_(kept, kept)], atol=GEODESIC_TOL)
    np.testing.assert_allclose(np.asarray(geo.node_to_end)[:n, :count], dist[:, kept], atol=GEODESIC_TOL)
    np.testing.assert_allclose(np.asarray(geo.depth)[:n], dist[0], atol=GEODESIC_TOL)
    assert np.all(np.asarray(geo.end_nodes)[count:] == -1) and not np.any(np.asarray(geo.end_mask)[count:])
    assert bool(geo.valid)


# ------------------------------------------------------------------------------------------------
# Geodesics


def test_bad_arguments_raise_input_errors():
    from jaxskel import dtw, geodesic, match, template_graph
    from jaxskel.errors import InputError

    graph = random_tree(np.random.default_rng(0), 10, 16)
    # Wrong types: the package's InputError, or the annotations' check first under the test hook.
    with pytest.raises((InputError, TypeError)):
        match.label_graph((graph.positions, graph.parent), template_graph.template_descriptors(adult_template()))
    with pytest.raises((InputError, TypeError)):
        match.label_graph(graph, "adult")
    with pytest.raises(InputError, match="graph"):
        geodesic.graph_geodesics(graph._replace(positions=np.zeros((16, 2), np.float32)))
    with pytest.raises(InputError, match="cost"):
        match.MatchOptions(cost="manhattan")
    with pytest.raises(InputError, match="max_end_nodes"):
        match.MatchOptions(max_end_nodes=3)
    with pytest.raises(InputError, match="gamma"):
        match.MatchOptions(gamma=0.0)
    with pytest.raises((InputError, TypeError)):
        dtw.dtw_cost(np.zeros((2, 2)), np.zeros(3))
    with pytest.raises(InputError, match="a, b"):
        dtw.dtw_cost(np.zeros(0), np.zeros(3))


# ------------------------------------------------------------------------------------------------
# Template graph


# ------------------------------------------------------------------------------------------------
# DTW


# ------------------------------------------------------------------------------------------------
# Labelling


def _five(labels):
    return dict(zip(END_JOINTS, (int(v) for v in labels.nodes[:5])))


def _check_labels(labels, graph, truth, check_interior=True):
    assert labels.status == "ok", labels.status
    assert _five(labels) == {j: truth[j] for j in END_JOINTS}
    if check_interior:
        pos = np.asarray(graph.positions)
        for k, joint in ((5, "Neck"), (6, "Pelvis")):
            assert np.linalg.norm(pos[labels.nodes[k]] - pos[truth[joint]]) < INTERIOR_TOL, joint


@pytest.mark.parametrize("seed", range(6))
def test_labels_posed_body_graphs(seed):
    from jaxskel import match, template_graph

    template = adult_template()
    rng = np.random.default_rng(200 + seed)
    graph, truth = body_graph(template, rng, jitter=0.003, extreme=seed >= 3)
    labels = match.label_graph(graph, model_template_descriptors(template))
    _check_labels(labels, graph, truth)
    assert labels.spurious.size == 0 and labels.num_end_nodes == 5
    assert np.all(np.isfinite(labels.match_costs))
    np.testing.assert_allclose(labels.positions(graph)[0], np.asarray(graph.positions)[0])
    assert labels.node("HandL") == truth["HandL"]
    # the plain template (no offsets) labels the end nodes too, thanks to the scale normalisation
    assert _five(match.label_graph(graph, template_graph.template_descriptors(template))) == {
        j: truth[j] for j in END_JOINTS
    }


def test_soft_dtw_labels_with_negative_costs():
    """Soft-DTW costs may be negative (the soft minimum lies below every term); they must reach the
    assignment as they are, not as 'no match' (infinite)."""
    from jaxskel import match

    template = adult_template()
    graph, truth = body_graph(template, np.random.default_rng(201), jitter=0.003)
    td = model_template_descriptors(template)
    # gamma of 1 m puts each cell's soft minimum up to log(3) m below the hard one: the good matches
    # (hard cost near 0) go negative.
    labels = match.label_graph(graph, td, match.MatchOptions(gamma=1.0, reject_ratio=None))
    assert np.all(np.isfinite(labels.cost_matrix)), labels.cost_matrix
    assert np.all(labels.match_costs < 0), labels.match_costs
    assert set(_five(labels).values()) == {truth[j] for j in END_JOINTS}
    # small gamma: the hard DTW's labels, costs within gamma log(3) per cell of the hard costs
    soft = match.label_graph(graph, td, match.MatchOptions(gamma=1e-4))
    hard = match.label_graph(graph, td, match.MatchOptions())
    assert _five(soft) == _five(hard) == {j: truth[j] for j in END_JOINTS}
    np.testing.assert_allclose(soft.cost_matrix, hard.cost_matrix, atol=1e-4 * np.log(3) * 12 + 1e-4)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


def _labelled(graph, td, options=None):
    from jaxskel import match

    return match.label_graph(graph, td, options or match.MatchOptions())


@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10**6))
def test_labelling_is_invariant_to_node_order(seed):
    from jaxskel import template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    rng = np.random.default_rng(seed)
    graph, truth = body_graph(template, rng, jitter=0.003, spurious=int(rng.integers(0, 3)))
    n = int(np.sum(graph.mask))
    base = _labelled(graph, td)
    positions, parent, new_of_old = permute(np.asarray(graph.positions)[:n], np.asarray(graph.parent)[:n], rng)
    shuffled = _labelled(pad(positions, parent), td)
    assert shuffled.status == base.status
    np.testing.assert_array_equal(shuffled.nodes, np.where(base.nodes >= 0, new_of_old[np.maximum(base.nodes, 0)], -1))
    assert set(shuffled.spurious) == set(new_of_old[base.spurious])


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10**6))
def test_labelling_is_invariant_to_rotation_and_translation(seed):
    from jaxskel import template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    rng = np.random.default_rng(seed)
    graph, truth = body_graph(template, rng, jitter=0.003, extreme=True)
    base = _labelled(graph, td)
    _check_labels(base, graph, truth, check_interior=False)
    n = int(np.sum(graph.mask))
    moved = np.asarray(graph.positions, np.float64)[:n] @ _random_rotation(rng).T + rng.uniform(-3, 3, 3)
    labels = _labelled(pad(moved, np.asarray(graph.parent)[:n]), td)
    np.testing.assert_array_equal(labels.nodes[:5], base.nodes[:5])
    # eq. 6's argmin may move by a node: float32 lengths change in the last bits
    for k in (5, 6):
        assert np.linalg.norm(moved[labels.nodes[k]] - moved[base.nodes[k]]) < INTERIOR_TOL


@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10**6), count=st.integers(1, 3))
def test_labelling_is_invariant_to_spurious_branches(seed, count):
    """Up to three straight spurious branches of 5-15 cm (what pruning leaves: longer than the local
    thickness), attached anywhere on the body more than 20 cm from the ends of the head and limbs.

    Not every such graph keeps its labels: three spurs on one leg can outbid the foot (measured: 1 of
    400 graphs); the examples are derandomized so that the test is repeatable.
    """
    from jaxskel import template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    rng = np.random.default_rng(seed)
    graph, truth = body_graph(template, rng, jitter=0.003)
    base = _labelled(graph, td)
    _check_labels(base, graph, truth, check_interior=False)
    n = int(np.sum(graph.mask))
    positions, parent = add_spurious_branches(
        np.asarray(graph.positions)[:n], np.asarray(graph.parent)[:n], count, rng, avoid=[truth[j] for j in END_JOINTS]
    )
    labels = _labelled(pad(positions, parent), td)
    assert labels.status == "ok"
    np.testing.assert_array_equal(labels.nodes[:5], base.nodes[:5])
    assert labels.num_end_nodes == 5 + count and set(labels.spurious) == set(range(n, len(parent))) & set(
        labels.end_nodes
    )
    for k in (5, 6):
        assert np.linalg.norm(positions[labels.nodes[k]] - positions[base.nodes[k]]) < INTERIOR_TOL


def _drop_limb(template, rng, limb):
    chain = {"HandL": ["Neck", "ShoulderL", "ElbowL", "HandL"], "HandR": ["Neck", "ShoulderR", "ElbowR", "HandR"]}[limb]
    removed = set(zip(chain[:-1], chain[1:]))
    points = random_pose(template, rng)
    positions, parent, node_of = sample_tree(
        points, [e for e in BODY_EDGES if e not in removed], "HeadTop", jitter=0.003, rng=rng
    )
    truth = {"Head": 0, **{j: node_of.get(j, -1) for j in END_JOINTS[1:]}}
    return positions, parent, node_of, truth, points


@pytest.mark.parametrize("limb", ["HandL", "HandR"])
def test_too_few_end_nodes_labels_what_is_there(limb):
    """An arm held against the body leaves four end nodes: each gets its joint, the other hand is
    -1, and the single-hand left/right rule (compared with the neck) gives the right side."""
    from jaxskel import match, template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    for seed in range(4):
        positions, parent, _, truth, _ = _drop_limb(template, np.random.default_rng(300 + seed), limb)
        labels = match.label_graph(pad(positions, parent), td)
        assert labels.status == "too_few_end_nodes"
        assert _five(labels) == truth


def test_one_compilation_for_a_sequence():
    from jaxskel import assign, match, sides, template_graph

    template = adult_template()
    td = template_graph.template_descriptors(template)
    rng = np.random.default_rng(13)
    match.label_graph(body_graph(template, rng)[0], td)
    sizes = (assign.head_hypotheses._cache_size(), sides._sides_jit._cache_size())
    for k in range(3):
        graph, _ = body_graph(template, rng, spurious=k)
        match.label_graph(graph, td, match.MatchOptions(cost_param=0.01 * (k + 1), reject_ratio=0.5 + k))
    assert (assign.head_hypotheses._cache_size(), sides._sides_jit._cache_size()) == sizes


# ------------------------------------------------------------------------------------------------
# Scooped voxel bodies (scoop.py on the synthetic volumes of jaxskel/bench/scoop.py)


def _scooped_body(pose, yaw_deg):
    """A pruned scooped graph of a synthetic voxel body and its landmarks (head top, hand and foot
    tips). The painter puts the subject's left at +x and the toes at +y, a mirror image in a z-up
    right-handed world; the volume is mirrored in x here so that the body is anatomically right."""
    from jaxskel.bench import scoop as bench
    from jaxskel.grid import GridSpec
    from jaxskel.prune import prune_graph
    from jaxskel.scoop import scoop_skeleton

    grid = GridSpec()
    occupancy, landmarks = bench.synthetic_body(pose, grid, np.deg2rad(yaw_deg))
    mirror_x = 2 * grid.origin[0] + grid.shape[0] * grid.voxel_size
    landmarks = {k: np.array([mirror_x - v[0], v[1], v[2]]) for k, v in landmarks.items()}
    graph = prune_graph(scoop_skeleton(np.ascontiguousarray(occupancy[::-1]), grid).graph)
    return graph.to_padded(256), landmarks


# End nodes of a scooped limb sit inside its rounded tip: within 5 cm of the surface tip.
SCOOPED_TIP_TOL = 0.05


@pytest.mark.parametrize("pose,yaw", [("t", 45.0), ("walk", 0.0), ("walk", 200.0)])
def test_scooped_bodies_geodesics_and_labels(pose, yaw):
    from jaxskel import geodesic, match, template_graph

    graph, landmarks = _scooped_body(pose, yaw)
    n = int(np.sum(graph.mask))
    np.testing.assert_allclose(
        np.asarray(geodesic.geodesic_matrix(graph))[:n, :n], dijkstra_matrix(graph), atol=GEODESIC_TOL
    )
    _check_end_structure(graph, geodesic.graph_geodesics(graph), 16)
    labels = match.label_graph(graph, template_graph.template_descriptors(adult_template()))
    assert labels.status == "ok"
    found = labels.positions(graph)
    for k, joint in enumerate(END_JOINTS):
        assert np.linalg.norm(found[k] - landmarks[joint]) < SCOOPED_TIP_TOL, joint
    assert found[5][2] > found[6][2] + 0.3  # the neck well above the pelvis


def test_scooped_body_with_a_hand_on_the_hip():
    """The right hand on the hip closes a loop: no right-hand end node, only the bent elbow's. Its
    distance from the head is a hand's (0.86 of the bone-path template's head-to-hand path), so the
    default reach test (50 %: on real scooped hulls a hand's distance from the head ranges from 0.6
    to 1.8 times the template's) labels it HandR, and a strict one (10 %, bone paths) rejects it.
    The other four end joints keep their places and sides either way."""
    from jaxskel import match, template_graph

    graph, landmarks = _scooped_body("loop", 45.0)
    template = adult_template()
    loose = match.label_graph(graph, template_graph.template_descriptors(template))
    strict = match.label_graph(
        graph, template_graph.template_descriptors(template, paths="bones"), match.MatchOptions(reject_depth=0.1)
    )
    assert loose.status == "ok" and loose.node("HandR") >= 0 and loose.spurious.size == 0
    assert strict.status == "rejected" and strict.node("HandR") == -1
    assert list(strict.spurious) == [loose.node("HandR")]
    for labels in (loose, strict):
        found = labels.positions(graph)
        for k, joint in enumerate(END_JOINTS):
            if joint != "HandR":
                assert np.linalg.norm(found[k] - landmarks[joint]) < SCOOPED_TIP_TOL, joint


# ------------------------------------------------------------------------------------------------
# CMU motion capture

CMU_KEEP = {
    "lhipjoint",
    "lfemur",
    "ltibia",
    "lfoot",
    "rhipjoint",
    "rfemur",
    "rtibia",
    "rfoot",
    "lowerback",
    "upperback",
    "thorax",
    "lowerneck",
    "upperneck",
    "head",
    "lclavicle",
    "lhumerus",
    "lradius",
    "lwrist",
    "lhand",
    "rclavicle",
    "rhumerus",
    "rradius",
    "rwrist",
    "rhand",
}
CMU_TRUTH = {"Head": "head", "HandL": "lhand", "HandR": "rhand", "FootL": "lfoot", "FootR": "rfoot"}


def cmu_graph(skeleton, points: dict, rng, jitter=0.005, spurious=0):
    """A graph along one frame's ASF bones up to the template's end points (head top, knuckles,
    balls of the feet), rooted at the top of the head; truth = node per END_JOINT."""
    edges = [(b.parent, b.name) for b in skeleton.bones if b.name in CMU_KEEP]
    positions, parent, node_of = sample_tree(points, edges, "head", jitter=jitter, rng=rng)
    truth = {j: node_of[CMU_TRUTH[j]] for j in END_JOINTS}
    if spurious:
        positions, parent = add_spurious_branches(positions, parent, spurious, rng, avoid=list(truth.values()))
    return pad(positions, parent), truth


@pytest.mark.data
def test_labels_graphs_of_cmu_poses(cmu_dir):
    """Every 40th frame of 13_29 (jumping jacks, twists, bending, squats), noisy graphs."""
    from jaxskel import match, mocap, skeleton, template_graph

    skel, motion = mocap.load_cmu_trial(cmu_dir, "13_29")
    positions, names = mocap.forward_kinematics(skel, motion)
    td = template_graph.template_descriptors(skeleton.template_from_asf(skel))
    rng = np.random.default_rng(14)
    frames = range(0, positions.shape[0], 40)
    correct = 0
    for f in frames:
        graph, truth = cmu_graph(skel, dict(zip(names, positions[f])), rng, spurious=int(rng.integers(0, 4)))
        correct += _five(match.label_graph(graph, td)) == truth
    assert correct >= 0.98 * len(frames)


# ------------------------------------------------------------------------------------------------
# Real scooped hulls: CMU frames through the pipeline's own render -> carve -> scoop -> prune

# Frames of 13_29 (jumping jacks, twists, squats): standing; arms raised above the head (the
# highest voxel, the root, is the right hand); the frame whose hands the earlier defaults rejected;
# a twist whose arms the Hungarian puts on the wrong sides.
REAL_FRAMES = (0, 50, 690, 3750)
REAL_RAISED_HANDS = 50
REAL_SWAPPED_ARMS = 3750
# A label is right within the paper's Table 1 radius of its joint (metres).
LABEL_TOL = 0.10


@pytest.fixture(scope="module")
def scooped_cmu(cmu_dir):
    """(frame, pruned SkeletalGraph, padded graph, ground truth (15, 3)) for REAL_FRAMES, and the
    subject's template, made as PoseEstimator makes them (the evaluation ring rig, the carver's own
    grid placement, the default scoop and prune)."""
    import dataclasses

    from jaxskel import batch, carve, pipeline, render, scoop, skeleton
    from jaxskel.config import DataConfig, ExperimentConfig
    from jaxskel.prune import prune_graph

    config = ExperimentConfig(data=DataConfig(source="cmu", cmu_dir=str(cmu_dir), sequences=("13_29",)))
    skel, positions, names = batch.load_sequence("cmu", "13_29", str(cmu_dir), 4.0)
    rig = batch.sequence_rig(config, positions)
    options = pipeline.PipelineOptions()
    carver = carve.make_carver(rig, options.grid_shape, options.voxel_size)
    truth = skeleton.cmu_joints(positions, names)
    frames = []
    for f in REAL_FRAMES:
        carved = carve.carve_frame(render.render_silhouettes(rig, positions[f], names), carver)
        graph = prune_graph(
            scoop.scoop_skeleton(carved.occupancy, carved.grid, options.scoop).graph,
            **dataclasses.asdict(options.prune),
        )
        frames.append((f, graph, graph.to_padded(options.max_nodes), truth[f]))
    return frames, skeleton.template_from_asf(skel)


def _nearest_end_nodes(graph, truth):
    """The end node nearest each END_JOINT (the one a right label must pick) and its distance."""
    ends = np.flatnonzero(graph.degree() <= 1)
    d = np.linalg.norm(graph.positions[ends][:, None, :] - truth[[JOINT_INDEX[j] for j in END_JOINTS]][None], axis=-1)
    return ends[np.argmin(d, axis=0)], d.min(axis=0)


@pytest.mark.data
def test_scooped_cmu_frames_geodesics_equal_dijkstra(scooped_cmu):
    from jaxskel import geodesic

    for _, _, padded, _ in scooped_cmu[0]:
        n = int(np.sum(padded.mask))
        np.testing.assert_allclose(
            np.asarray(geodesic.geodesic_matrix(padded))[:n, :n], dijkstra_matrix(padded), atol=GEODESIC_TOL
        )
        _check_end_structure(padded, geodesic.graph_geodesics(padded), 16)


@pytest.mark.data
def test_scooped_cmu_frames_are_labelled_with_their_sides(scooped_cmu):
    """Each frame's graph has an end node within 10 cm of head, hands and feet; the defaults give
    each joint that node, sides included. On the raised-hands frame the root is a hand and the head
    is found by another hypothesis; on the twist the arms had to be swapped."""
    from jaxskel import match, template_graph

    frames, template = scooped_cmu
    td = template_graph.template_descriptors(template)
    for f, graph, padded, truth in frames:
        nearest, distance = _nearest_end_nodes(graph, truth)
        assert np.all(distance < LABEL_TOL), (f, distance)
        labels = match.label_graph(padded, td)
        assert labels.status == "ok", (f, labels.status)
        np.testing.assert_array_equal(labels.nodes[:5], nearest, err_msg=f"frame {f}")
        assert labels.spurious.size == labels.end_nodes.size - 5
        if f == REAL_RAISED_HANDS:
            assert nearest[0] != 0 and labels.hypothesis > 0  # the root is not the head
            assert labels.head_costs[labels.hypothesis] < 0.6 * labels.head_costs[0]
        else:
            assert nearest[0] == 0 and labels.hypothesis == 0
        if f == REAL_SWAPPED_ARMS:
            assert labels.swapped[0] and labels.side_margins[0] < 0
        # the neck above the pelvis, both on the trunk between the head and the feet
        neck, pelvis = graph.positions[labels.nodes[5]], graph.positions[labels.nodes[6]]
        assert neck[2] > pelvis[2] + 0.2
        assert np.linalg.norm(neck - truth[JOINT_INDEX["Neck"]]) < 0.15
        assert np.linalg.norm(pelvis - truth[JOINT_INDEX["Pelvis"]]) < 0.15


@pytest.mark.data
def test_scooped_cmu_frames_under_the_papers_options(scooped_cmu):
    """PAPER_OPTIONS with the bone-path template, on the same graphs: the feet are found and no
    match is rejected, but with the arms raised the root (a hand) is taken for the head."""
    from jaxskel import match, template_graph

    frames, template = scooped_cmu
    td = template_graph.template_descriptors(template, paths="bones")
    for f, graph, padded, truth in frames:
        nearest, _ = _nearest_end_nodes(graph, truth)
        labels = match.label_graph(padded, td, match.PAPER_OPTIONS)
        assert labels.status == "ok" and labels.hypothesis == 0 and labels.head_costs.shape == (1,)
        assert set(labels.nodes[3:5]) == set(nearest[3:5]), f
        if f == REAL_RAISED_HANDS:
            assert labels.node("Head") == 0 != nearest[0]


@pytest.mark.data
def test_straight_template_paths_fit_scooped_graphs_better(scooped_cmu):
    """D between the right end nodes against D' of either template, for head-hand, head-foot and
    foot-foot: a voxel graph crosses the trunk in a straight line, so the bone-path D' is too long
    on average (by 11 cm on these frames) and the straight-torso D' is not (hands held against the
    body shorten hand-hand and hand-foot paths beyond any template; raised arms leave the trunk at
    the top of the shoulder and lengthen head-hand: one frame here)."""
    from jaxskel import template_graph

    frames, template = scooped_cmu
    pairs = [(0, 1), (0, 2), (0, 3), (0, 4), (3, 4)]
    signed, absolute = {}, {}
    for paths in ("straight", "bones"):
        d_template = np.asarray(template_graph.template_descriptors(template, paths=paths).distances, np.float64)
        errors = []
        for _, graph, padded, truth in frames:
            nearest, _ = _nearest_end_nodes(graph, truth)
            d_graph = dijkstra_matrix(padded)[np.ix_(nearest, nearest)]
            errors += [d_graph[p] - d_template[p] for p in pairs]
        signed[paths], absolute[paths] = np.mean(errors), np.mean(np.abs(errors))
    assert signed["bones"] < -0.05 and abs(signed["straight"]) < 0.05, signed
    assert absolute["straight"] < absolute["bones"], absolute


def test_labelling_accuracy_scoring_rules():
    """experiments/labelling_accuracy.py's definitions on a hand-made frame: a label is right within
    10 cm of its joint; ignoring sides, within 10 cm of its mirror joint too; -1 is wrong; a frame
    is reachable when every end joint has an end node within 10 cm."""
    from _repo import load_repo_module

    experiment = load_repo_module("experiments", "labelling_accuracy")
    truth = np.array([ADULT_REST[j] for j in JOINTS])
    ends = [JOINT_INDEX[j] for j in END_JOINTS]
    positions = truth[ends] + np.array([[0.0, 0.0, 0.09], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.02], [0.02, 0, 0]])
    positions = np.vstack([positions, truth[JOINT_INDEX["Pelvis"]]])  # node 5: no end joint near
    right = experiment.score_frame(positions, np.arange(5), np.arange(5), truth)
    assert right["joints_lr"].all() and right["joints_any"].all() and right["reachable"]
    swapped = experiment.score_frame(positions, np.arange(5), np.array([0, 2, 1, 3, 4]), truth)
    assert list(swapped["joints_lr"]) == [True, False, False, True, True] and swapped["joints_any"].all()
    missing = experiment.score_frame(positions, np.arange(5), np.array([0, 1, -1, 3, 5]), truth)
    assert list(missing["joints_lr"]) == [True, True, False, True, False] and not missing["joints_any"][2]
    far = positions.copy()
    far[0, 2] += 0.02  # the head's end node 11 cm above the head joint
    assert not experiment.score_frame(far, np.arange(5), np.arange(5), truth)["reachable"]
    assert experiment.TOLERANCE == 0.10
    # A grid side of zero voxels is refused by the command line before any frame is rendered.
    with pytest.raises(SystemExit) as refused:
        experiment.main(["--grid", "0", "96", "128"])
    assert refused.value.code == 2
    with pytest.raises(SystemExit) as refused:
        experiment.main(["--cameras", "0"])
    assert refused.value.code == 2


@pytest.mark.slow
def test_labelling_accuracy_bound_before_pruning(cmu_dir):
    """The experiment's bound: a frame is reachable before pruning when the scooped graph has an end
    node within 10 cm of all five end joints. On two frames of a walk (16_11: every end node apart
    from the body) both graphs reach all five; the counts add up and the rig's size is the one asked
    for. Pruning only removes end nodes, so a joint reachable in the pruned graph (the head aside,
    which the pipeline moves to its crown) is reachable before it; the two frames of a punch below
    show a hand the hull has lost and one that pruning has lost."""
    from _repo import load_repo_module

    experiment = load_repo_module("experiments", "labelling_accuracy")
    result = experiment.run(step=300, sequences=["16_11"], cmu_dir=cmu_dir, progress=False, n_cameras=8)
    assert result["definition"]["n_cameras"] == 8
    bound = result["graph_quality"]["reachable_before_pruning"]
    assert len(result["frames"]) == 2 and bound["sequences"]["16_11"] == {"frames": 2, "reachable": 2}
    assert bound["frames"] == 2 and bound["share"] == 1.0 and bound["either_graph"] == 2
    assert bound["unreachable"] == dict.fromkeys(END_JOINTS, 0)
    for record in result["frames"]:
        assert record["reachable_before_pruning"] == [True] * 5 and record["default"]["reachable"]
    # 02_05 frame 440, a punch: the retracted right fist has merged with the chest in the hull, so
    # no graph has an end node near it, and no labelling can be right.
    punch = experiment.run(step=10_000, offset=440, sequences=["02_05"], cmu_dir=cmu_dir, progress=False)
    bound = punch["graph_quality"]["reachable_before_pruning"]
    assert [(f["frame"], f["reachable_before_pruning"]) for f in punch["frames"]] == [
        (440, [True, True, False, True, True])
    ]
    assert bound["frames"] == 0 and bound["either_graph"] == 0 and bound["unreachable"]["HandR"] == 1
    assert punch["total"]["default"]["correct_lr"] == 0
    # Frame 260: the scooped graph has an end node at the right hand, and pruning removed it.
    pruned = experiment.run(step=10_000, offset=260, sequences=["02_05"], cmu_dir=cmu_dir, progress=False)
    bound = pruned["graph_quality"]["reachable_before_pruning"]
    assert (
        pruned["frames"][0]["reachable_before_pruning"] == [True] * 5
        and not pruned["frames"][0]["default"]["reachable"]
    )
    assert (
        bound["frames"] == 1 and bound["either_graph"] == 1 and pruned["total"]["default"]["unreachable"]["HandR"] == 1
    )


def test_hull_variants_counts_voxels_outside_every_bone():
    """experiments/hull_variants.py's measure against a hand-made hull: points on the bones, and
    within a bone's radius plus the margin, are explained; a point beyond that, or far from the
    body, is not."""
    from _repo import load_repo_module

    study = load_repo_module("experiments", "hull_variants")
    joints = np.array([ADULT_REST[j] for j in JOINTS])
    elbow, hand = joints[JOINT_INDEX["ElbowL"]], joints[JOINT_INDEX["HandL"]]
    middle = (elbow + hand) / 2
    axis = (hand - elbow) / np.linalg.norm(hand - elbow)
    # a direction square to the forearm, and away from the torso (the left arm hangs at +y)
    side = np.cross(axis, [0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    side *= np.sign(side @ (middle - joints[JOINT_INDEX["Neck"]])) or 1.0
    reach = study.BONE_RADII["HandL"] + study.MARGIN
    on_bones = np.array([(joints[a] + joints[b]) / 2 for a, b in BONES])
    assert study.unexplained_voxels(joints, on_bones) == 0
    just_in, just_out = middle + (reach - 0.005) * side, middle + (reach + 0.005) * side
    assert study.unexplained_voxels(joints, np.vstack([on_bones, just_in])) == 0
    assert study.unexplained_voxels(joints, np.vstack([on_bones, just_out, [[5.0, 5.0, 5.0]]])) == 2
