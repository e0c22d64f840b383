"""The initialisation from the labelled nodes (fit_init.py): InitParams reach it, the hanging
elbows' rule (an addition beyond the paper) switches off to the plain rule, floats are traced.

Known answers: the graph of a body whose arms lie against the torso (test_fit's
``_merged_arms_graph``: the trunk, the legs and, per arm, only a stub from the trunk to the hand),
with the fists raised in front of the chest, so that the arms' bends are not in the graph.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError
from test_fit import TEMPLATE, _merged_arms_graph

from jaxskel import fit, fit_init, skeleton
from jaxskel.errors import InputError
from jaxskel.skeleton import BONES, LABELLED_JOINTS

J = skeleton.JOINT_INDEX
ARMS = (("L", "ShoulderL", "ElbowL", "HandL"), ("R", "ShoulderR", "ElbowR", "HandR"))
# float32 joints against a float64 NumPy reference of the same construction
REF_ATOL = 1e-4


def _guard_pose():
    pose = np.asarray(TEMPLATE.rest_positions, np.float64).copy()
    for s, x in (("L", 0.12), ("R", -0.12)):
        pose[J["Hand" + s]] = (x, -0.25, 1.30)
    return pose


@pytest.fixture(scope="module")
def guard():
    graph, labelled = _merged_arms_graph(_guard_pose(), trunk_radius=0.12)
    return graph, labelled


def _off_trunk_nodes(graph, labelled):
    """The graph's nodes less those on the tree path between the Head and Pelvis labels' nodes,
    by a plain walk up the parent links."""
    pos = np.asarray(graph.positions, np.float64)
    mask = np.asarray(graph.mask)
    parent = np.asarray(graph.parent)

    def to_root(node):
        path = set()
        while node >= 0:
            path.add(int(node))
            node = parent[node]
        return path

    def node_of(label):
        d = np.linalg.norm(pos - labelled[LABELLED_JOINTS.index(label)], axis=1)
        return int(np.argmin(np.where(mask, d, np.inf)))

    trunk = to_root(node_of("Head")) ^ to_root(node_of("Pelvis"))
    keep = [i for i in np.flatnonzero(mask) if i not in trunk]
    return pos[keep]


def _plain_elbow(init, labelled, nodes, side, params):
    """The paper's rule, in NumPy: of ``n_bends`` turns of the template's bend about the
    shoulder-hand axis, the elbow whose upper arm and forearm samples lie closest (capped squared
    distances) to the nodes off the trunk. The torso here is the rest pose's, so the template's
    bend is the rest upper arm's direction. Returns the elbow and the two best costs."""
    shoulder, hand = init[J["Shoulder" + side]], labelled[LABELLED_JOINTS.index("Hand" + side)].astype(np.float64)
    rest = np.asarray(TEMPLATE.rest_positions, np.float64)
    lengths = dict(zip(BONES, TEMPLATE.bone_lengths, strict=True))
    l1 = lengths[(J["Shoulder" + side], J["Elbow" + side])]
    l2 = lengths[(J["Elbow" + side], J["Hand" + side])]
    d = np.linalg.norm(hand - shoulder)
    n = (hand - shoulder) / d
    a = (l1 * l1 - l2 * l2 + d * d) / (2 * d)
    h = np.sqrt(l1 * l1 - a * a)
    bend0 = rest[J["Elbow" + side]] - rest[J["Shoulder" + side]]
    bend0 = bend0 - np.dot(bend0, n) * n
    bend0 /= np.linalg.norm(bend0)
    k = params.samples_per_bone
    t = (np.arange(k) + 0.5) / k
    out = []
    for angle in np.arange(params.n_bends) * (2 * np.pi / params.n_bends):
        bend = bend0 * np.cos(angle) + np.cross(n, bend0) * np.sin(angle)  # bend0 is perpendicular to n
        elbow = shoulder + a * n + h * bend
        pts = np.concatenate([shoulder + t[:, None] * (elbow - shoulder), elbow + t[:, None] * (hand - elbow)])
        d2 = ((pts[:, None, :] - nodes[None, :, :]) ** 2).sum(-1).min(axis=1)
        out.append((np.minimum(d2, params.cost_cap).sum(), elbow))
    out.sort(key=lambda c: c[0])
    return out[0][1], out[0][0], out[1][0]


def test_hanging_elbows_off_gives_the_plain_initialisation(guard):
    """hang_arm_length=0: each arm takes the bend that lays it onto the graph (here onto its stub
    across the chest), as the paper's rule does, instead of hanging its elbow at the side of the
    hull; everything but the arms stays as it was, bit for bit."""
    graph, labelled = guard
    plain_params = fit_init.InitParams(hang_arm_length=0.0)
    hung = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, graph))
    plain = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, graph, init_params=plain_params))
    elbows, hands = [J["ElbowL"], J["ElbowR"]], [J["HandL"], J["HandR"]]
    others = [j for j in range(len(skeleton.JOINTS)) if j not in elbows + hands]
    np.testing.assert_array_equal(plain[others], hung[others])
    # the hands are placed from their elbows, on their labels either way (to float32's last digit)
    np.testing.assert_allclose(plain[hands], hung[hands], atol=1e-6)
    nodes = _off_trunk_nodes(graph, labelled)
    for side, _, elbow, _ in ARMS:
        expected, best, second = _plain_elbow(plain.astype(np.float64), labelled, nodes, side, plain_params)
        assert second - best > 1e-4  # a clear winner: the comparison is not at the mercy of float32
        np.testing.assert_allclose(plain[J[elbow]], expected, atol=REF_ATOL)
        # the hung elbow lies elsewhere, on its own side of the body and lower
        assert np.linalg.norm(hung[J[elbow]] - plain[J[elbow]]) > 0.05
        sign = 1.0 if side == "L" else -1.0
        assert sign * hung[J[elbow], 0] > sign * plain[J[elbow], 0] + 0.05
        assert hung[J[elbow], 2] < plain[J[elbow], 2]


@pytest.mark.slow
def test_arms_off_trunk_off_scores_the_arms_against_every_node():
    """arms_off_trunk=False (with the hanging elbows off): the arms' bends are scored against every
    node of the graph, trunk included, as the paper's rule does; on (default), against the nodes
    off the trunk. Fists close in front of the chest, where the trunk's nodes lie within reach."""
    pose = np.asarray(TEMPLATE.rest_positions, np.float64).copy()
    for s, x in (("L", 0.06), ("R", -0.06)):
        pose[J["Hand" + s]] = (x, -0.20, 1.35)
    graph, labelled = _merged_arms_graph(pose, trunk_radius=0.12)
    every_node = np.asarray(graph.positions, np.float64)[np.asarray(graph.mask)]
    off_trunk = _off_trunk_nodes(graph, labelled)
    results = []
    for arms_off_trunk, nodes in ((False, every_node), (True, off_trunk)):
        params = fit_init.InitParams(hang_arm_length=0.0, arms_off_trunk=arms_off_trunk)
        init = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, graph, init_params=params))
        for side, _, elbow, _ in ARMS:
            expected, best, second = _plain_elbow(init.astype(np.float64), labelled, nodes, side, params)
            assert second - best > 1e-4
            np.testing.assert_allclose(init[J[elbow]], expected, atol=REF_ATOL)
        results.append(init)
    elbows = [J["ElbowL"], J["ElbowR"]]
    assert np.all(np.linalg.norm(results[0][elbows] - results[1][elbows], axis=1) > 0.05)


@pytest.mark.slow
def test_init_params_reach_the_initialisation(guard):
    """A deeper ``elbow_depth`` puts the hanging elbows deeper inside the hull; ``hang_arm_length``
    is the branch length, in arm lengths, below which an arm hangs; fit_from_labels passes
    ``init_params`` to its initialisation."""
    graph, labelled = guard
    nodes = np.asarray(graph.positions)[np.asarray(graph.mask)]
    radius = np.asarray(graph.radius)[np.asarray(graph.mask)]

    def depth(p):  # how far p lies inside the union of the scoop balls
        return np.max(radius - np.linalg.norm(nodes - p, axis=1))

    depths = []
    for target in (0.0, 0.05, 0.10):
        init = np.asarray(
            fit_init.init_joints_from_labels(
                labelled, TEMPLATE, graph, init_params=fit_init.InitParams(elbow_depth=target)
            )
        )
        depths.append([depth(init[J[e]]) for _, _, e, _ in ARMS])
    depths = np.array(depths)
    assert np.all(np.diff(depths, axis=0) > 0.02), depths
    assert np.all(np.abs(depths[0]) < 0.02)  # depth 0: at the outline

    # Each arm's branch off the trunk, its stub, is 0.28 m, half the arm's 0.55 m: the arms hang
    # for thresholds above a half, and take their bends from the graph (as with the rule off) below.
    elbows = [J["ElbowL"], J["ElbowR"]]

    def init_with(length):
        prm = fit_init.InitParams(hang_arm_length=length)
        return np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, graph, init_params=prm))[elbows]

    off, hung = init_with(0.0), init_with(0.7)
    np.testing.assert_array_equal(init_with(0.45), off)
    np.testing.assert_array_equal(init_with(0.55), hung)
    assert np.all(np.linalg.norm(hung - off, axis=1) > 0.05)

    # The pipeline's compiled call: the same initial joints as the initialisation alone.
    params = fit_init.InitParams(hang_arm_length=0.0)
    fit_params = fit.FitParams()
    init, res = fit.fit_from_labels(graph, TEMPLATE, labelled, params=fit_params, init_params=params)
    alone = fit_init.init_joints_from_labels(labelled, TEMPLATE, graph, init_params=params)
    np.testing.assert_allclose(init, alone, atol=1e-6)
    default, _ = fit.fit_from_labels(graph, TEMPLATE, labelled, params=fit_params)
    assert np.abs(np.asarray(default) - np.asarray(init)).max() > 0.05


@pytest.mark.slow
def test_float_init_params_do_not_recompile(guard):
    graph, labelled = guard
    f = fit_init._init_graph_jit
    fit_init.init_joints_from_labels(labelled, TEMPLATE, graph)
    size = f._cache_size()
    for prm in (
        fit_init.InitParams(elbow_depth=0.08, elbow_depth_weight=2.0),
        fit_init.InitParams(hang_arm_length=0.0),
        fit_init.InitParams(cost_cap=0.1**2, foot_side_weight=1.0, hand_side_weight=0.5),
    ):
        fit_init.init_joints_from_labels(labelled, TEMPLATE, graph, init_params=prm)
    assert f._cache_size() == size
    # counts set shapes: a new program
    fit_init.init_joints_from_labels(labelled, TEMPLATE, graph, init_params=fit_init.InitParams(n_bends=24))
    assert f._cache_size() == size + 1


def test_bad_init_params_raise_input_errors(guard):
    graph, labelled = guard
    with pytest.raises(InputError, match="n_bends"):
        fit_init.InitParams(n_bends=0)
    # Under the tests' type checker the annotations fire first; without it, the entry points' checks.
    with pytest.raises((InputError, TypeCheckError), match="init_params"):
        fit_init.init_joints_from_labels(labelled, TEMPLATE, graph, init_params=fit.FitParams())
    with pytest.raises((InputError, TypeCheckError), match="init_params"):
        fit.fit_from_labels(graph, TEMPLATE, jnp.asarray(labelled), init_params={"n_bends": 12})
