"""The named additions of jaxskel.rules, each on known answers and each switched off by its option."""

import dataclasses

import numpy as np
import pytest
from jaxtyping import TypeCheckError

from jaxskel import builtin, carve, render, rules, skeleton
from jaxskel.errors import InputError
from jaxskel.graph import SkeletalGraph
from jaxskel.prune import prune_graph
from jaxskel.skeleton import JOINT_INDEX, JOINTS


@pytest.mark.parametrize("angle", [0.0, 0.5, 2.0])
def test_chest_axis_is_the_long_axis_of_the_chest(angle):
    # voxel centres of a chest 0.36 m wide and 0.20 m deep, from the neck 0.40 m down, turned by
    # ``angle`` about z, around a neck at (1, 2, 1.5)
    step = 0.015
    x, y, z = np.meshgrid(
        np.arange(-0.18, 0.18, step), np.arange(-0.10, 0.10, step), np.arange(1.1, 1.5, step), indexing="ij"
    )
    c, s = np.cos(angle), np.sin(angle)
    neck = np.array([1.0, 2.0, 1.5])
    points = np.stack([c * x - s * y, s * x + c * y, z], -1).reshape(-1, 3) + [neck[0], neck[1], 0.0]
    axis = rules.chest_axis(points, neck)
    assert axis[2] == 0 and np.linalg.norm(axis) == pytest.approx(1.0)
    assert abs(axis @ [c, s, 0.0]) > np.cos(np.radians(1.0))
    # a round cross-section has no long axis; nor have a few voxels
    round_chest = points[np.linalg.norm(points[:, :2] - neck[:2], axis=1) < 0.10]
    np.testing.assert_array_equal(rules.chest_axis(round_chest, neck), np.zeros(3))
    np.testing.assert_array_equal(rules.chest_axis(points[:20], neck), np.zeros(3))
    with pytest.raises((InputError, TypeCheckError), match="voxels"):
        rules.chest_axis(points[:, :2], neck)


def test_chest_axis_of_a_carved_body_follows_its_shoulders(walk):
    estimator, rig, positions, names, truth = walk
    for frame in range(0, positions.shape[0], 30):
        result = estimator(render.render_silhouettes(rig, positions[frame], names))
        axis = rules.labels_chest_axis(result.graph, result.labels, result.grid)
        shoulders = truth[frame, JOINT_INDEX["ShoulderL"]] - truth[frame, JOINT_INDEX["ShoulderR"]]
        shoulders[2] = 0
        assert abs(axis @ shoulders) / np.linalg.norm(shoulders) > np.cos(np.radians(10.0))
    # a graph without voxels (from its padded form) has no chest: the shoulders then turn with the torso
    bare = SkeletalGraph.from_padded(result.graph.to_padded(128))
    np.testing.assert_array_equal(rules.labels_chest_axis(bare, result.labels, result.grid), np.zeros(3))


def _arm_pose(template):
    """Joints (15, 3) with the left arm bent 90 degrees in the x-z plane: shoulder at the origin,
    elbow straight down, hand forward (+y is never used by the arm), lengths the template's."""
    rest = template.rest_positions
    upper = np.linalg.norm(rest[JOINT_INDEX["ElbowL"]] - rest[JOINT_INDEX["ShoulderL"]])
    fore = np.linalg.norm(rest[JOINT_INDEX["HandL"]] - rest[JOINT_INDEX["ElbowL"]])
    joints = np.zeros((len(JOINTS), 3))
    joints[JOINT_INDEX["ShoulderR"]] = (-0.35, 0.0, 0.0)
    joints[JOINT_INDEX["ShoulderL"]] = (0.0, 0.0, 0.0)
    joints[JOINT_INDEX["ElbowL"]] = (0.0, 0.0, -upper)
    joints[JOINT_INDEX["HandL"]] = (fore, 0.0, -upper)
    return joints, upper, fore


def test_elbow_turns_to_a_stub_at_the_arms_lengths():
    template = skeleton.template_from_asf(builtin.builtin_skeleton())
    joints, upper, fore = _arm_pose(template)
    shoulder, hand = joints[JOINT_INDEX["ShoulderL"]], joints[JOINT_INDEX["HandL"]]
    # The circle of elbows: centre on the shoulder-hand line, radius from the two lengths.
    span = np.linalg.norm(hand - shoulder)
    axis = (hand - shoulder) / span
    along = (upper**2 - fore**2 + span**2) / (2 * span)
    centre, radius = shoulder + along * axis, np.sqrt(upper**2 - along**2)
    # The stub: the point of the circle turned 60 degrees out of the arm's plane, 3 cm further out.
    down = joints[JOINT_INDEX["ElbowL"]] - centre
    down /= np.linalg.norm(down)
    side = np.cross(axis, down)
    expected = centre + radius * (np.cos(np.pi / 3) * down + np.sin(np.pi / 3) * side)
    stub = expected + 0.03 * (expected - centre) / radius
    moved = rules.elbows_from_stubs(joints, template, stub[None, :])
    np.testing.assert_allclose(moved[JOINT_INDEX["ElbowL"]], expected, atol=1e-9)
    assert np.linalg.norm(moved[JOINT_INDEX["ElbowL"]] - shoulder) == pytest.approx(upper, abs=1e-9)
    assert np.linalg.norm(moved[JOINT_INDEX["ElbowL"]] - hand) == pytest.approx(fore, abs=1e-9)
    others = [j for j in range(len(JOINTS)) if j != JOINT_INDEX["ElbowL"]]
    np.testing.assert_array_equal(moved[others], joints[others])  # nothing else moves
    # Of two stubs the better-fitting one wins: here the one on the circle itself.
    exact = centre + radius * (np.cos(-np.pi / 4) * down + np.sin(-np.pi / 4) * side)
    moved = rules.elbows_from_stubs(joints, template, np.stack([stub, exact]))
    np.testing.assert_allclose(moved[JOINT_INDEX["ElbowL"]], exact, atol=1e-9)


def test_elbow_ignores_stubs_that_are_not_its_own():
    template = skeleton.template_from_asf(builtin.builtin_skeleton())
    joints, upper, fore = _arm_pose(template)
    elbow = joints[JOINT_INDEX["ElbowL"]]
    shoulder, hand = joints[JOINT_INDEX["ShoulderL"]], joints[JOINT_INDEX["HandL"]]
    centre = shoulder + np.dot(elbow - shoulder, hand - shoulder) / np.dot(hand - shoulder, hand - shoulder) * (
        hand - shoulder
    )
    turned = centre + np.linalg.norm(elbow - centre) * np.array([0.0, -1.0, 0.0])  # on the circle, towards -y
    # 8 cm too far from the shoulder: outside the default tolerance of 6 cm, inside one of 10 cm.
    far = turned + 0.08 * (turned - shoulder) / np.linalg.norm(turned - shoulder)
    np.testing.assert_array_equal(rules.elbows_from_stubs(joints, template, far[None]), joints)
    assert not np.array_equal(
        rules.elbows_from_stubs(joints, template, far[None], rules.ElbowParams(tolerance=0.1)), joints
    )
    # Nearer the other shoulder (a bump on the chest): with any tolerance and reach, only a side
    # margin of 0 lets it move the elbow.
    chest = joints[JOINT_INDEX["ShoulderR"]] + np.array([0.1, -0.2, -0.1])
    loose = {"tolerance": 10.0, "reach": 10.0}
    np.testing.assert_array_equal(
        rules.elbows_from_stubs(joints, template, chest[None], rules.ElbowParams(**loose)), joints
    )
    assert not np.array_equal(
        rules.elbows_from_stubs(joints, template, chest[None], rules.ElbowParams(side_margin=0.0, **loose)), joints
    )
    # Farther than ``reach`` from the circle: 15 cm out from the axis, on the circle's plane.
    centre_far = centre + (turned - centre) * (1.0 + 0.15 / np.linalg.norm(turned - centre))
    wide = rules.ElbowParams(tolerance=10.0)
    np.testing.assert_array_equal(rules.elbows_from_stubs(joints, template, centre_far[None], wide), joints)
    # A stub it accepts, with the rule off (tolerance 0), and no stubs at all: unchanged.
    np.testing.assert_allclose(
        rules.elbows_from_stubs(joints, template, turned[None])[JOINT_INDEX["ElbowL"]], turned, atol=1e-9
    )
    off = rules.ElbowParams(tolerance=0.0)
    np.testing.assert_array_equal(rules.elbows_from_stubs(joints, template, turned[None], off), joints)
    np.testing.assert_array_equal(rules.elbows_from_stubs(joints, template, np.zeros((0, 3))), joints)
    with pytest.raises(InputError, match="ElbowParams.reach"):
        rules.ElbowParams(reach=-0.1)


def test_pruned_ends_are_the_end_nodes_pruning_removed():
    # A trunk from the root with two long arms and a 3 cm bump: pruning removes the bump alone.
    positions = np.array(
        [
            [0, 0, 1.7],
            [0, 0, 1.4],
            [0.4, 0, 1.4],
            [-0.4, 0, 1.4],
            [0, 0, 0.9],
            [0.2, 0, 0.0],
            [-0.2, 0, 0.0],
            [0, 0.03, 1.4],
        ],
        dtype=float,
    )
    parent = np.array([-1, 0, 1, 1, 1, 4, 4, 1])
    graph = SkeletalGraph(positions, parent, np.full(8, 0.05), np.zeros((0, 3), int), np.zeros(0, int))
    pruned = prune_graph(graph, min_end_nodes=0)
    assert pruned.n_nodes == 7
    np.testing.assert_array_equal(rules.pruned_ends(graph, pruned), positions[[7]])
    np.testing.assert_array_equal(rules.pruned_ends(graph, graph), np.zeros((0, 3)))


def test_chest_axis_off_gives_no_axis(walk):
    estimator, rig, positions, names, _ = walk
    result = estimator(render.render_silhouettes(rig, positions[0], names))
    assert np.linalg.norm(rules.labels_chest_axis(result.graph, result.labels, result.grid)) == pytest.approx(1.0)
    off = rules.labels_chest_axis(result.graph, result.labels, result.grid, rules.ChestParams(enabled=False))
    np.testing.assert_array_equal(off, np.zeros(3))
    assert off.dtype == np.float32


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"slab": (0.3, 0.1)}, "ChestParams.slab"),
        ({"radius": 0.0}, "ChestParams.radius"),
        ({"min_voxels": 2}, "ChestParams.min_voxels"),
        ({"min_elongation": 0.5}, "ChestParams.min_elongation"),
        ({"enabled": 1}, "enabled"),
    ],
)
def test_chest_params_name_a_bad_value(bad, match):
    with pytest.raises((InputError, TypeCheckError), match=match):
        rules.ChestParams(**bad)


def test_place_head_off_or_at_the_root_keeps_the_graph(walk):
    estimator, rig, positions, names, _ = walk
    result = estimator(render.render_silhouettes(rig, positions[0], names))
    graph, labels = result.graph, result.labels
    assert labels.nodes[0] == 0  # an upright walk: the root is the head
    assert rules.place_head(graph, labels, result.grid, 0.16) is graph
    elsewhere = dataclasses.replace(labels, nodes=np.array([int(labels.nodes[1]), *labels.nodes[1:]]))
    assert rules.place_head(graph, elsewhere, result.grid, 0.0) is graph  # off
    moved = rules.place_head(graph, elsewhere, result.grid, 0.16)
    assert moved is not graph and moved.positions.shape == graph.positions.shape


def test_recarve_if_cut_carves_again_only_a_cut_frame_and_only_when_on(walk):
    estimator, rig, positions, names, _ = walk
    silhouettes = render.render_silhouettes(rig, positions[0], names)
    carved = carve.carve_frame(silhouettes, estimator.carver)
    assert carved.status == "ok"

    def never():
        raise AssertionError("the fallback carver was asked for on a frame the grid holds")

    assert rules.recarve_if_cut(silhouettes, carved, never) is carved
    cut = carved._replace(status="cut")
    assert rules.recarve_if_cut(silhouettes, cut, None) is cut  # off
    again = rules.recarve_if_cut(silhouettes, cut, estimator.fallback_carver)
    assert again.status == "ok" and again.grid.shape == rules.FALLBACK_GRID_SHAPE
