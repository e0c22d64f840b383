"""The whole estimator: known answers on the built-in walk, statuses for hard frames, real silhouettes."""

import json
import logging

import jax
import numpy as np
import pytest

from jaxskel import batch, builtin, match, pipeline, render, rules, skeleton, template_graph
from jaxskel.camera import ring_rig
from jaxskel.cli import main
from jaxskel.config import DataConfig, ExperimentConfig
from jaxskel.skeleton import JOINT_INDEX, JOINTS

# The paper's limb-error radius: a hand or foot farther than this from ground truth is an error.
LIMB_RADIUS_M = 0.10
REAL_SCENE = "infomcv_voxel_4cam"


def test_walk_frames_are_estimated_with_bone_lengths_kept(walk):
    estimator, rig, positions, names, truth = walk
    template_lengths = estimator.template.bone_lengths
    limb_errors = []
    for frame in range(0, positions.shape[0], 30):
        result = estimator(render.render_silhouettes(rig, positions[frame], names))
        assert result.joints is not None, result.status
        parent, child = np.array(skeleton.BONES).T
        lengths = np.linalg.norm(result.joints[child] - result.joints[parent], axis=1)
        np.testing.assert_allclose(lengths, template_lengths, atol=1e-3)  # 1 mm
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
    code = main(
        [
            "estimate",
            "--rig",
            str(scene),
            "--silhouettes",
            str(scene),
            "--mask-glob",
            "bgmask_opening_contouring_*",
            "--threshold",
            "127",
            "--up-axis=-z",
            "--head-at-top",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    records = json.loads((tmp_path / "joints.json").read_text())
    assert len(records) == 1 and records[0]["joints"] is not None, records[0]["status"]
    joints = np.array([records[0]["joints"][j] for j in JOINTS])
    # No ground truth: a loose check: the head is the highest joint, the feet near the floor.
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
    joints = [estimator._fit(staged, staged.graph, g, lab)[0] for g, lab in zip((small, full), labels)]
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
    alone = pipeline.PoseEstimator(
        rig, template, dataclasses.replace(pipeline.PipelineOptions(), fallback_grid_shape=None)
    )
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
        assert whole.status == "ok" and whole.carved.grid.shape == rules.FALLBACK_GRID_SHAPE
        assert np.all(errors < LIMB_RADIUS_M), (frame, errors)


def test_elbows_section_of_a_config_reaches_the_estimator(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("name: c\nelbows:\n  tolerance: 0.0\n")
    from jaxskel.config import ConfigError, load_config

    options = batch.pipeline_options(load_config(config))
    assert options.elbows == rules.ElbowParams(tolerance=0.0)
    config.write_text("name: c\nelbows:\n  reach: -1\n")
    with pytest.raises((ConfigError, pipeline.InputError), match="reach"):
        batch.pipeline_options(load_config(config))
    config.write_text("name: c\nelbows:\n  radius: 1\n")
    with pytest.raises((ConfigError, pipeline.InputError), match="radius"):
        batch.pipeline_options(load_config(config))


def test_chest_section_of_a_config_reaches_the_estimator(tmp_path):
    from jaxskel.config import load_config

    config = tmp_path / "c.yaml"
    config.write_text("name: c\nchest:\n  enabled: false\n  slab: [0.04, 0.3]\n")
    options = batch.pipeline_options(load_config(config))
    assert options.chest == rules.ChestParams(enabled=False, slab=(0.04, 0.3))


def test_paper_options_switch_every_addition_off():
    paper = pipeline.PAPER_OPTIONS
    assert pipeline.PipelineOptions.paper() is paper and pipeline.PRESETS["paper"] is paper
    assert paper.fallback_grid_shape is None  # the paper's grid alone
    assert paper.scoop.crown_radius == 0  # the root stays at the highest voxel; no head moved to a crown
    assert paper.prune.rise_weight == 0 and paper.prune.cut_weight == 0  # pruned by length
    assert paper.match == match.PAPER_OPTIONS
    assert paper.template.paths == "bones"
    assert not paper.chest.enabled and paper.elbows.tolerance == 0
    assert paper.fit.girdle_prior_weight == 0 and not paper.fit.branches
    # the grid and the parameters of the paper's own steps are the default method's
    default = pipeline.PipelineOptions()
    assert (paper.grid_shape, paper.voxel_size, paper.carve) == (default.grid_shape, default.voxel_size, default.carve)
    assert (
        paper.scoop.step_factor == default.scoop.step_factor and paper.prune.prune_factor == default.prune.prune_factor
    )


def test_paper_method_estimates_the_walk_with_bone_lengths_kept(walk):
    _, rig, positions, names, truth = walk
    template = skeleton.template_from_asf(builtin.builtin_skeleton())
    estimator = pipeline.PoseEstimator(rig, template, pipeline.PAPER_OPTIONS)
    bones = template_graph.template_descriptors(template, paths="bones")
    np.testing.assert_array_equal(estimator.descriptors.distances, bones.distances)
    result = estimator(render.render_silhouettes(rig, positions[0], names))
    assert result.status == "ok" and result.grid.shape == pipeline.PAPER_OPTIONS.grid_shape
    assert np.all(np.linalg.norm(result.joints[:, None] - truth[0][None], axis=-1).min(0) < 0.3)


def test_estimate_pose_keeps_the_estimator_of_the_same_objects(walk, monkeypatch):
    estimator, rig, positions, names, _ = walk
    silhouettes = render.render_silhouettes(rig, positions[0], names)
    first = pipeline.estimate_pose(silhouettes, rig, estimator.template)
    kept = pipeline._LastEstimator.estimator
    second = pipeline.estimate_pose(silhouettes, rig, estimator.template)
    assert pipeline._LastEstimator.estimator is kept  # not rebuilt
    np.testing.assert_array_equal(first.joints, second.joints)
    other = ring_rig(center_xy=tuple(positions[:, 0, :2].mean(0)), target=(*positions[:, 0, :2].mean(0), 1.0))
    pipeline.estimate_pose(silhouettes, other, estimator.template)
    assert pipeline._LastEstimator.estimator is not kept and pipeline._LastEstimator.estimator.rig is other
