"""The whole estimator: known answers on the built-in walk, statuses for hard frames, real silhouettes."""

import json
import logging

import jax

import numpy as np
import pytest
from jaxtyping import TypeCheckError

from jaxskel import batch, builtin, mocap, pipeline, render, skeleton
from jaxskel.camera import ring_rig
from jaxskel.cli import main
from jaxskel.config import DataConfig, ExperimentConfig
from jaxskel.graph import SkeletalGraph
from jaxskel.skeleton import JOINT_INDEX, JOINTS

# The paper's limb-error radius: a hand or foot farther than this from ground truth is an error.
LIMB_RADIUS_M = 0.10
REAL_SCENE = "infomcv_voxel_4cam"


@pytest.fixture(scope="module")
def walk():
    skel = builtin.builtin_skeleton()
    positions, names = mocap.forward_kinematics(skel, builtin.builtin_motion(seconds=1.0))
    rig = ring_rig(center_xy=tuple(positions[:, 0, :2].mean(0)), target=(*positions[:, 0, :2].mean(0), 1.0))
    estimator = pipeline.PoseEstimator(rig, skeleton.template_from_asf(skel))
    return estimator, rig, positions, names, skeleton.cmu_joints(positions, names)


def test_walk_frames_are_estimated_with_bone_lengths_kept(walk):
    estimator, rig, positions, names, truth = walk
    template_lengths = estimator.template.bone_lengths
    limb_errors = []
    for frame in range(0, positions.shape[0], 30):
        result = estimator(render.render_silhouettes(rig, positions[frame], names))
        assert result.joints is not None, result.status
        parent, child = np.array(skeleton.BONES).T
        lengths = np.linalg.norm(result.joints[child] - result.joints[parent], axis=1)
        np.testing.assert_allclose(lengths, template_lengths, atol=1e-3)  # 1 mm, issue 6
        ends = [JOINT_INDEX[j] for j in ("Head", "HandL", "HandR", "FootL", "FootR")]
        limb_errors.append(np.linalg.norm(result.joints[ends] - truth[frame, ends], axis=1))
        assert set(result.times_ms) == {"carve", "scoop", "match", "fit", "total"}
    limb_errors = np.array(limb_errors)
    # Head, hands and feet within the paper's 100 mm in (nearly) every frame of an easy walk.
    assert np.mean(limb_errors < LIMB_RADIUS_M) >= 0.95, np.round(limb_errors, 3)


def test_empty_silhouettes_give_a_status_not_an_exception(walk):
    estimator, rig, *_ = walk
    result = estimator(np.zeros((len(rig), *rig.image_shape), bool))
    assert result.status == "empty" and result.joints is None


def test_skeletal_graph_is_the_estimators_own_graph(walk):
    estimator, rig, positions, names, truth = walk
    silhouettes = render.render_silhouettes(rig, positions[15], names)
    staged, full = estimator.skeletal_graph(silhouettes), estimator(silhouettes)
    assert staged.status == full.carve_status == "ok"
    np.testing.assert_array_equal(staged.graph.positions, full.graph.positions)
    np.testing.assert_array_equal(staged.padded.parent[: staged.graph.n_nodes], staged.graph.parent)
    # the graph reaches the head, hands and feet of the walk (end nodes within the limb radius)
    ends = staged.graph.positions[staged.graph.end_nodes()]
    targets = truth[15, [JOINT_INDEX[j] for j in ("Head", "HandL", "HandR", "FootL", "FootR")]]
    assert np.linalg.norm(ends[:, None] - targets[None], axis=-1).min(axis=0).max() < LIMB_RADIUS_M
    empty = estimator.skeletal_graph(np.zeros_like(silhouettes))
    assert (empty.status, empty.scooped, empty.graph, empty.padded) == ("empty", None, None, None)


def test_second_frame_does_not_recompile(walk, caplog):
    estimator, rig, positions, names, _ = walk
    first, second = (render.render_silhouettes(rig, positions[f], names) for f in (0, 60))
    estimator(first)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        caplog.clear()
        estimator(second)
    compiles = [r.getMessage() for r in caplog.records if "ompil" in r.getMessage()]
    assert not compiles, compiles


def test_batched_estimates_equal_single_frames(walk):
    estimator, rig, positions, names, _ = walk
    frames = np.stack([render.render_silhouettes(rig, positions[f], names) for f in (0, 40, 80)])
    batched = estimator.estimate_batch(frames)
    for k, result in enumerate(batched):
        single = estimator(frames[k])
        assert single.status == result.status
        np.testing.assert_allclose(single.joints, result.joints, atol=1e-5)


def test_estimate_command_on_the_real_four_camera_scene(silhouettes_dir, tmp_path):
    scene = silhouettes_dir / REAL_SCENE
    code = main(["estimate", "--rig", str(scene), "--silhouettes", str(scene), "--mask-glob", "bgmask_opening_contouring_*",
                 "--threshold", "127", "--up-axis=-z", "--head-at-top", "--out", str(tmp_path)])
    assert code == 0
    records = json.loads((tmp_path / "joints.json").read_text())
    assert len(records) == 1 and records[0]["joints"] is not None, records[0]["status"]
    joints = np.array([records[0]["joints"][j] for j in JOINTS])
    # No ground truth: a loose check (issue 6): the head is the highest joint, the feet near the floor.
    assert np.argmax(joints[:, 2]) == JOINT_INDEX["Head"]
    assert joints[JOINT_INDEX["FootL"], 2] < 0.2 and joints[JOINT_INDEX["FootR"], 2] < 0.2
    assert (tmp_path / "joints.csv").is_file() and (tmp_path / "figures" / "frame0.png").is_file()


def test_padded_sizes_are_powers_of_two_from_64_then_max_nodes():
    assert pipeline.padded_sizes(256) == (64, 128, 256)
    assert pipeline.padded_sizes(300) == (64, 128, 256, 300)
    assert pipeline.padded_sizes(40) == (40,)
    assert [pipeline.padded_size(n, 256) for n in (1, 64, 65, 128, 129, 256)] == [64, 64, 128, 128, 256, 256]


def test_labels_and_fit_do_not_depend_on_the_padded_size(walk):
    # The estimator pads each graph to the smallest size that holds it; padding rows are masked,
    # so the same graph padded to max_nodes must give the same labels and joints.
    from jaxskel import match

    estimator, rig, positions, names, _ = walk
    staged = estimator.skeletal_graph(render.render_silhouettes(rig, positions[45], names))
    small, full = staged.padded, staged.graph.to_padded(256)
    assert small.positions.shape[0] == pipeline.padded_size(staged.graph.n_nodes, 256) < 256
    labels = [match.label_graph(g, estimator.descriptors, estimator.options.match) for g in (small, full)]
    np.testing.assert_array_equal(labels[0].nodes, labels[1].nodes)
    assert labels[0].status == labels[1].status == "ok"
    grid = staged.carved.grid
    joints = [estimator._fit(staged.graph, g, lab, grid)[0] for g, lab in zip((small, full), labels)]
    np.testing.assert_allclose(joints[0], joints[1], atol=1e-4)


def test_jumping_jacks_frames_the_paper_grid_cuts_are_labelled_on_the_fallback_grid(cmu_dir):
    """13_29 frames 1300 and 1960: the raised or spread arms leave the paper's 96 x 96 x 128 grid
    (``outside_grid``) and a hand is then labelled more than 10 cm off. Carved again on the
    fallback grid, the whole hull fits and head, hands and feet are all within 10 cm."""
    import dataclasses

    from jaxskel import match

    config = ExperimentConfig(data=DataConfig(source="cmu", cmu_dir=str(cmu_dir), sequences=("13_29",)))
    skel, positions, names = batch.load_sequence("cmu", "13_29", str(cmu_dir), 4.0)
    rig = batch.sequence_rig(config, positions)
    template = skeleton.template_from_asf(skel)
    default = pipeline.PoseEstimator(rig, template)
    alone = pipeline.PoseEstimator(rig, template, dataclasses.replace(pipeline.PipelineOptions(), fallback_grid_shape=None))
    truth = skeleton.cmu_joints(positions, names)
    ends = [JOINT_INDEX[j] for j in skeleton.END_JOINTS]
    for frame in (1300, 1960):
        silhouettes = render.render_silhouettes(rig, positions[frame], names)

        def label_errors(estimator):
            staged = estimator.skeletal_graph(silhouettes)
            labels = match.label_graph(staged.padded, estimator.descriptors)
            nodes = labels.nodes[:5]
            found = np.where((nodes >= 0)[:, None], staged.graph.positions[np.maximum(nodes, 0)], np.inf)
            return staged, np.linalg.norm(found - truth[frame, ends], axis=1)

        cut, cut_errors = label_errors(alone)
        assert cut.status == "outside_grid" and cut.carved.grid.shape == (96, 96, 128)
        assert cut_errors.max() > LIMB_RADIUS_M, cut_errors
        whole, errors = label_errors(default)
        assert whole.status == "ok" and whole.carved.grid.shape == pipeline.FALLBACK_GRID_SHAPE
        assert np.all(errors < LIMB_RADIUS_M), (frame, errors)


@pytest.mark.parametrize("angle", [0.0, 0.5, 2.0])
def test_chest_axis_is_the_long_axis_of_the_chest(angle):
    # voxel centres of a chest 0.36 m wide and 0.20 m deep, from the neck 0.40 m down, turned by
    # ``angle`` about z, around a neck at (1, 2, 1.5)
    step = 0.015
    x, y, z = np.meshgrid(np.arange(-0.18, 0.18, step), np.arange(-0.10, 0.10, step), np.arange(1.1, 1.5, step), indexing="ij")
    c, s = np.cos(angle), np.sin(angle)
    neck = np.array([1.0, 2.0, 1.5])
    points = np.stack([c * x - s * y, s * x + c * y, z], -1).reshape(-1, 3) + [neck[0], neck[1], 0.0]
    axis = pipeline.chest_axis(points, neck)
    assert axis[2] == 0 and np.linalg.norm(axis) == pytest.approx(1.0)
    assert abs(axis @ [c, s, 0.0]) > np.cos(np.radians(1.0))
    # a round cross-section has no long axis; nor have a few voxels
    round_chest = points[np.linalg.norm(points[:, :2] - neck[:2], axis=1) < 0.10]
    np.testing.assert_array_equal(pipeline.chest_axis(round_chest, neck), np.zeros(3))
    np.testing.assert_array_equal(pipeline.chest_axis(points[:20], neck), np.zeros(3))
    with pytest.raises((pipeline.InputError, TypeCheckError), match="voxels"):
        pipeline.chest_axis(points[:, :2], neck)


def test_chest_axis_of_a_carved_body_follows_its_shoulders(walk):
    estimator, rig, positions, names, truth = walk
    for frame in range(0, positions.shape[0], 30):
        result = estimator(render.render_silhouettes(rig, positions[frame], names))
        axis = pipeline.labels_chest_axis(result.graph, result.labels, result.grid)
        shoulders = truth[frame, JOINT_INDEX["ShoulderL"]] - truth[frame, JOINT_INDEX["ShoulderR"]]
        shoulders[2] = 0
        assert abs(axis @ shoulders) / np.linalg.norm(shoulders) > np.cos(np.radians(10.0))
    # a graph without voxels (from its padded form) has no chest: the shoulders then turn with the torso
    bare = SkeletalGraph.from_padded(result.graph.to_padded(128))
    np.testing.assert_array_equal(pipeline.labels_chest_axis(bare, result.labels, result.grid), np.zeros(3))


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
    moved = pipeline.elbows_from_stubs(joints, template, stub[None, :])
    np.testing.assert_allclose(moved[JOINT_INDEX["ElbowL"]], expected, atol=1e-9)
    assert np.linalg.norm(moved[JOINT_INDEX["ElbowL"]] - shoulder) == pytest.approx(upper, abs=1e-9)
    assert np.linalg.norm(moved[JOINT_INDEX["ElbowL"]] - hand) == pytest.approx(fore, abs=1e-9)
    others = [j for j in range(len(JOINTS)) if j != JOINT_INDEX["ElbowL"]]
    np.testing.assert_array_equal(moved[others], joints[others])  # nothing else moves
    # Of two stubs the better-fitting one wins: here the one on the circle itself.
    exact = centre + radius * (np.cos(-np.pi / 4) * down + np.sin(-np.pi / 4) * side)
    moved = pipeline.elbows_from_stubs(joints, template, np.stack([stub, exact]))
    np.testing.assert_allclose(moved[JOINT_INDEX["ElbowL"]], exact, atol=1e-9)


def test_elbow_ignores_stubs_that_are_not_its_own():
    template = skeleton.template_from_asf(builtin.builtin_skeleton())
    joints, upper, fore = _arm_pose(template)
    elbow = joints[JOINT_INDEX["ElbowL"]]
    shoulder, hand = joints[JOINT_INDEX["ShoulderL"]], joints[JOINT_INDEX["HandL"]]
    centre = shoulder + np.dot(elbow - shoulder, hand - shoulder) / np.dot(hand - shoulder, hand - shoulder) * (hand - shoulder)
    turned = centre + np.linalg.norm(elbow - centre) * np.array([0.0, -1.0, 0.0])  # on the circle, towards -y
    # 8 cm too far from the shoulder: outside the default tolerance of 6 cm, inside one of 10 cm.
    far = turned + 0.08 * (turned - shoulder) / np.linalg.norm(turned - shoulder)
    np.testing.assert_array_equal(pipeline.elbows_from_stubs(joints, template, far[None]), joints)
    assert not np.array_equal(pipeline.elbows_from_stubs(joints, template, far[None], pipeline.ElbowParams(tolerance=0.1)), joints)
    # Nearer the other shoulder (a bump on the chest): with any tolerance and reach, only a side
    # margin of 0 lets it move the elbow.
    chest = joints[JOINT_INDEX["ShoulderR"]] + np.array([0.1, -0.2, -0.1])
    loose = {"tolerance": 10.0, "reach": 10.0}
    np.testing.assert_array_equal(pipeline.elbows_from_stubs(joints, template, chest[None], pipeline.ElbowParams(**loose)), joints)
    assert not np.array_equal(
        pipeline.elbows_from_stubs(joints, template, chest[None], pipeline.ElbowParams(side_margin=0.0, **loose)), joints)
    # Farther than ``reach`` from the circle: 15 cm out from the axis, on the circle's plane.
    centre_far = centre + (turned - centre) * (1.0 + 0.15 / np.linalg.norm(turned - centre))
    wide = pipeline.ElbowParams(tolerance=10.0)
    np.testing.assert_array_equal(pipeline.elbows_from_stubs(joints, template, centre_far[None], wide), joints)
    # A stub it accepts, with the rule off (tolerance 0), and no stubs at all: unchanged.
    np.testing.assert_allclose(pipeline.elbows_from_stubs(joints, template, turned[None])[JOINT_INDEX["ElbowL"]], turned, atol=1e-9)
    off = pipeline.ElbowParams(tolerance=0.0)
    np.testing.assert_array_equal(pipeline.elbows_from_stubs(joints, template, turned[None], off), joints)
    np.testing.assert_array_equal(pipeline.elbows_from_stubs(joints, template, np.zeros((0, 3))), joints)
    with pytest.raises(pipeline.InputError, match="ElbowParams.reach"):
        pipeline.ElbowParams(reach=-0.1)


def test_pruned_ends_are_the_end_nodes_pruning_removed():
    # A trunk from the root with two long arms and a 3 cm bump: pruning removes the bump alone.
    positions = np.array([[0, 0, 1.7], [0, 0, 1.4], [0.4, 0, 1.4], [-0.4, 0, 1.4], [0, 0, 0.9],
                          [0.2, 0, 0.0], [-0.2, 0, 0.0], [0, 0.03, 1.4]], dtype=float)
    parent = np.array([-1, 0, 1, 1, 1, 4, 4, 1])
    graph = SkeletalGraph(positions, parent, np.full(8, 0.05), np.zeros((0, 3), int), np.zeros(0, int))
    pruned = pipeline.prune_graph(graph, min_end_nodes=0)
    assert pruned.n_nodes == 7
    np.testing.assert_array_equal(pipeline.pruned_ends(graph, pruned), positions[[7]])
    np.testing.assert_array_equal(pipeline.pruned_ends(graph, graph), np.zeros((0, 3)))


def test_elbows_section_of_a_config_reaches_the_estimator(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("name: c\nelbows:\n  tolerance: 0.0\n")
    from jaxskel.config import ConfigError, load_config

    options = batch.pipeline_options(load_config(config))
    assert options.elbows == pipeline.ElbowParams(tolerance=0.0)
    config.write_text("name: c\nelbows:\n  reach: -1\n")
    with pytest.raises((ConfigError, pipeline.InputError), match="reach"):
        batch.pipeline_options(load_config(config))
    config.write_text("name: c\nelbows:\n  radius: 1\n")
    with pytest.raises((ConfigError, pipeline.InputError), match="radius"):
        batch.pipeline_options(load_config(config))
