"""Robustness: hard frames through the whole estimator give a documented status and never
an exception; a config run repeats byte for byte; property-based invariants of carving, labelling
and fitting.

Hard frames are exact renders (:mod:`jaxskel.render`) of the built-in skeleton posed by editing its
procedural walk (arm angles) or by moving/scaling its points, sometimes with extra convex solids
(boxes) in the scene. The known answers are the posed skeleton's own joints and the template's bone
lengths. Where the method fails a reasonable expectation, the test asserts what it really does and
a ``strict`` xfail states the expectation (so that fixing the code turns it into a failure to
notice and the xfail can go).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from jaxskel import body, builtin, carve, fit, fit_init, match, mocap, pipeline, render, rules, skeleton, template_graph
from jaxskel.camera import Rig, look_at_camera, ring_rig
from jaxskel.graph import PaddedGraph
from jaxskel.grid import GridSpec
from jaxskel.mocap import Motion
from jaxskel.skeleton import BONES, END_JOINTS, JOINT_INDEX, LABELLED_JOINTS, Template

REPO = pathlib.Path(__file__).resolve().parents[1]

# The paper's Table 1 radius: a joint farther than this from the truth is an error.
LABEL_TOL = 0.10  # m
# Returned joints keep the template's bone lengths.
BONE_LENGTH_TOL = 1e-3  # m
# Every status pipeline.py's module docstring documents (the labelling ones are match.STATUSES).
DOCUMENTED_STATUSES = (
    "ok",
    "empty",
    "outside_grid",
    "extra_volume",
    "too_many_nodes",
    "invalid_graph",
    "too_few_end_nodes",
    "too_many_end_nodes",
    "rejected",
    "fit_failed",
)
ENDS = [JOINT_INDEX[j] for j in END_JOINTS]
HEAD = JOINT_INDEX["Head"]
FEET = [JOINT_INDEX["FootL"], JOINT_INDEX["FootR"]]
HANDS = [JOINT_INDEX["HandL"], JOINT_INDEX["HandR"]]
_PARENT, _CHILD = np.array(BONES).T


def bone_lengths(joints):
    joints = np.asarray(joints, np.float64)
    return np.linalg.norm(joints[_CHILD] - joints[_PARENT], axis=1)


def test_every_status_used_here_is_documented():
    for status in DOCUMENTED_STATUSES:
        assert f"``{status}``" in pipeline.__doc__, status
    assert set(match.STATUSES) <= set(DOCUMENTED_STATUSES)


# ------------------------------------------------------------------------------------------------
# Hard frames through PoseEstimator


class Scene:
    """The built-in skeleton's first walk frame, the ring rig of tests/test_pipeline.py centred on
    it, the estimator, and helpers to pose, render and estimate (results cached per case)."""

    def __init__(self):
        self.skel = builtin.builtin_skeleton()
        self.motion = builtin.builtin_motion(seconds=0.05)
        positions, self.names = mocap.forward_kinematics(self.skel, self.motion)
        self.points = positions[0]
        centre = tuple(self.points[0, :2])
        self.rig = ring_rig(center_xy=centre, target=(*centre, 1.0))
        self.template = skeleton.template_from_asf(self.skel)
        self.estimator = pipeline.PoseEstimator(self.rig, self.template)
        self._cache = {}

    def posed(self, humerus_rx=None, humerus_ry=0.0, humerus_rz=0.0, radius_rx=None):
        """Frame 0 with both arms re-posed (ASF degrees; ry and rz mirrored for the right arm)."""
        column = {c: k for k, c in enumerate(self.skel.channels)}
        values = np.array(self.motion.values)
        for side, sign in (("l", 1.0), ("r", -1.0)):
            if humerus_rx is not None:
                values[:, column[(f"{side}humerus", "rx")]] = humerus_rx
            values[:, column[(f"{side}humerus", "ry")]] += sign * humerus_ry
            values[:, column[(f"{side}humerus", "rz")]] += sign * humerus_rz
            if radius_rx is not None:
                values[:, column[(f"{side}radius", "rx")]] = radius_rx
        positions, _ = mocap.forward_kinematics(self.skel, Motion(values, self.motion.channels, self.motion.frame_rate))
        return positions[0]

    def parts(self, points):
        return body.body_polytopes(points, self.names)

    def truth(self, points):
        return skeleton.cmu_joints(points, self.names)

    def estimate(self, key, silhouettes_fn):
        if key not in self._cache:
            self._cache[key] = self.estimator(silhouettes_fn())
        return self._cache[key]


@pytest.fixture(scope="module")
def scene():
    return Scene()


def box(lo, hi):
    """An axis-aligned box (metres) as a convex part for the renderer."""
    corners = [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    return body.polytope(np.array(corners, np.float64))


def check_frame(result, template):
    """What every hard frame must give: a documented status; any joints finite, with the template's bone lengths."""
    assert result.status in DOCUMENTED_STATUSES, result.status
    if result.joints is not None:
        assert result.joints.shape == (15, 3) and np.all(np.isfinite(result.joints))
        np.testing.assert_allclose(bone_lengths(result.joints), template.bone_lengths, atol=BONE_LENGTH_TOL)


def errors(result, truth, joints):
    return np.linalg.norm(result.joints[joints] - truth[joints], axis=1)


# Arms raised (ASF degrees of both humeri and forearms): the hands, not the head, are the highest
# voxels, so the scooping root (graph node 0) is a hand.
RAISED = {
    # upper arms out sideways, forearms straight up ("hands up"): hands 7-15 cm above the head top
    "goal_post": dict(humerus_rx=0.0, humerus_ry=90.0, humerus_rz=90.0, radius_rx=-90.0),
    # upper arms forward and up, forearms bent back over the head
    "forearms_over_head": dict(humerus_rx=-160.0, radius_rx=-100.0),
    # elbows forward at face height, hands resting just above and behind the head
    "hands_on_the_head": dict(humerus_rx=-140.0, radius_rx=-110.0),
}


def _raised(scene, pose):
    points = scene.posed(**RAISED[pose])
    return points, scene.estimate(("raised", pose), lambda: render.render_silhouettes(scene.rig, points, scene.names))


@pytest.mark.parametrize("pose", sorted(RAISED))
def test_raised_hands_give_joints_and_switch_the_head_hypothesis(scene, pose):
    points, result = _raised(scene, pose)
    truth = scene.truth(points)
    named = dict(zip(scene.names, points))
    # the premise: a finger tip is the highest point, and scooping started in a hand
    assert max(named["lfingers"][2], named["rfingers"][2]) > named["head"][2] + 0.02
    root = result.graph.positions[0]
    assert np.linalg.norm(truth[HANDS] - root, axis=1).min() < LABEL_TOL < np.linalg.norm(truth[HEAD] - root)
    check_frame(result, scene.template)
    assert result.status == "ok" and result.joints is not None
    # match.py's head hypotheses: the root (a hand) was not kept as the head
    assert result.labels.hypothesis > 0
    assert np.all(errors(result, truth, FEET) < LABEL_TOL)


@pytest.mark.parametrize(
    "pose",
    [
        "goal_post",
        "forearms_over_head",
        pytest.param(
            "hands_on_the_head",
            marks=pytest.mark.xfail(
                strict=True,
                raises=AssertionError,
                reason=(
                    "the hands resting on the head merge with it: no end node lies within 26 cm of the head, and "
                    "the end node by the forward-pointing left elbow (10 cm from it, 26 cm from the head) is "
                    "labelled Head; status stays 'ok'"
                ),
            ),
        ),
    ],
)
def test_raised_hands_head_and_hands_are_labelled(scene, pose):
    points, result = _raised(scene, pose)
    truth = scene.truth(points)
    assert errors(result, truth, [HEAD])[0] < LABEL_TOL
    assert np.all(errors(result, truth, HANDS) < LABEL_TOL)


def _two_people(scene, dx):
    other = scene.points.copy()
    other[:, 0] += dx
    return scene.estimate(
        ("two", dx),
        lambda: (
            render.render_silhouettes(scene.rig, scene.points, scene.names)
            | render.render_silhouettes(scene.rig, other, scene.names)
        ),
    )


def test_second_person_in_the_capture_area_is_extra_volume(scene):
    """A second body 1.5 m to the side (both inside the capture area, OR-ed silhouettes): the fine
    grid goes on the largest connected piece of the coarse carve (equal bodies: the one nearer the
    capture area's centre, here the first), the other is ``extra_volume``, left out, and the first
    person is complete."""
    result = _two_people(scene, 1.5)
    truth = scene.truth(scene.points)
    capture = scene.estimator.carver.capture
    assert (
        capture.origin[0] + capture.extent[0] > scene.points[0, 0] + 1.5 + 0.2
    )  # the second body is (nearly all) in it
    check_frame(result, scene.template)
    assert result.status == "extra_volume"
    assert np.all(errors(result, truth, ENDS) < LABEL_TOL)


def test_second_person_outside_the_capture_area_is_ignored(scene):
    """3 m to the side the second body lies outside the capture area (carve.capture_grid: the rig's
    common field of view), so carving never sees it: ``ok``, the first person complete."""
    result = _two_people(scene, 3.0)
    truth = scene.truth(scene.points)
    check_frame(result, scene.template)
    assert result.status == "ok"
    assert np.all(errors(result, truth, ENDS) < LABEL_TOL)


def test_object_hanging_above_the_grid_is_extra_volume(scene):
    """A lamp above the head (2.20-2.35 m, above the 1.92 m fine grid plus one coarse block, inside
    the 2.4 m capture area): ``extra_volume``, the lamp left out, the person complete."""
    lamp = box(
        (-0.2 + scene.points[0, 0], -0.2 + scene.points[0, 1], 2.20),
        (0.2 + scene.points[0, 0], 0.2 + scene.points[0, 1], 2.35),
    )
    result = scene.estimate("lamp", lambda: render.render_parts(scene.rig, scene.parts(scene.points) + [lamp]))
    truth = scene.truth(scene.points)
    check_frame(result, scene.template)
    assert result.status == "extra_volume" and result.carve_status == "extra_volume"
    assert np.all(errors(result, truth, ENDS) < LABEL_TOL)


# Boxes attached to the body: (parts it leans on, axis and direction it sticks out along, its
# extent along the two other axes and its height, relative to the pelvis in x and y; metres). The
# subject faces -y: +y is behind it, +x its left.
ATTACHED = {
    "chair_seat_behind_the_legs": (("thigh_l", "thigh_r", "shin_l", "shin_r"), 1, +1, (-0.22, 0.22), (0.0, 0.45), 0.40),
    "backpack": (("torso",), 1, +1, (-0.15, 0.15), (1.00, 1.40), 0.15),
    "box_against_the_left_leg": (("thigh_l", "shin_l", "foot_l"), 0, +1, (-0.28, 0.12), (0.0, 0.40), 0.40),
}
# Each box reaches this far into the parts it leans on, so that its hull and the body's are one.
OVERLAP = 0.03  # m


def _attached(scene, name):
    """The frame with box ``name`` of ATTACHED leaning on the body, the box, and its estimate."""
    parts = scene.parts(scene.points)
    by_name = dict(zip(body.PART_NAMES, parts))
    leans_on, axis, sign, across, (z0, z1), depth = ATTACHED[name]
    vertices = np.concatenate([by_name[p].vertices for p in leans_on])
    vertices = vertices[(vertices[:, 2] >= z0) & (vertices[:, 2] <= z1)]
    surface = sign * (sign * vertices[:, axis]).max()  # the parts' farthest reach along the axis, at the box's height
    lo, hi = np.zeros(3), np.zeros(3)
    lo[axis], hi[axis] = sorted((surface - sign * OVERLAP, surface + sign * depth))
    other = 1 - axis
    lo[other], hi[other] = scene.points[0, other] + np.array(across)
    lo[2], hi[2] = z0, z1
    solid = box(lo, hi)
    result = scene.estimate(("attached", name), lambda: render.render_parts(scene.rig, parts + [solid]))
    return (lo + hi) / 2, result


@pytest.mark.parametrize("name", sorted(ATTACHED))
def test_box_attached_to_the_body_gives_a_status_and_exact_bone_lengths(scene, name):
    from scipy import ndimage

    centre, result = _attached(scene, name)
    # the premise: the box's hull is part of the body's (one 26-connected piece with the scooping seed)
    pieces, _ = ndimage.label(result.occupancy, np.ones((3, 3, 3)))
    box_voxel, seed_voxel = (tuple(result.grid.world_to_index(p)) for p in (centre, result.graph.positions[0]))
    assert pieces[box_voxel] > 0 and pieces[box_voxel] == pieces[seed_voxel]
    check_frame(result, scene.template)
    assert result.joints is not None, result.status
    # the head is far from every box: it is still found
    assert errors(result, scene.truth(scene.points), [HEAD])[0] < LABEL_TOL


@pytest.mark.parametrize(
    "name",
    [
        "backpack",
        pytest.param(
            "box_against_the_left_leg",
            marks=pytest.mark.xfail(
                strict=True,
                raises=AssertionError,
                reason=(
                    "a box corner on the floor becomes an end node and is labelled FootR, the right foot FootL, and the "
                    "hands are swapped (58 cm off each); status stays 'ok'"
                ),
            ),
        ),
        pytest.param(
            "chair_seat_behind_the_legs",
            marks=pytest.mark.xfail(
                strict=True,
                raises=AssertionError,
                reason=(
                    "the left foot, stepping back under the seat, merges with it: the fitted left foot is 53 cm "
                    "off; status stays 'ok'"
                ),
            ),
        ),
    ],
)
def test_box_attached_to_the_body_keeps_the_end_joints(scene, name):
    _, result = _attached(scene, name)
    assert np.all(errors(result, scene.truth(scene.points), ENDS) < LABEL_TOL)


@pytest.mark.parametrize("adduction,expected", [(-6.0, "ok"), (-12.0, "too_few_end_nodes")])
def test_arms_against_the_torso(scene, adduction, expected):
    """Hanging arms turned in by ``adduction`` degrees: touching the hips (-6: the hands still stick
    out, ``ok``), or pressed into the torso (-12: no hand end nodes, ``too_few_end_nodes``; the
    hands come from the template's initial pose and the fit)."""
    points = scene.posed(humerus_rx=0.0, humerus_rz=adduction, radius_rx=0.0)
    result = scene.estimate(("arms_in", adduction), lambda: render.render_silhouettes(scene.rig, points, scene.names))
    truth = scene.truth(points)
    check_frame(result, scene.template)
    assert result.status == expected and result.joints is not None
    assert (result.labels.num_end_nodes < 5) == (expected == "too_few_end_nodes")
    assert errors(result, truth, [HEAD])[0] < LABEL_TOL
    assert np.all(errors(result, truth, FEET) < LABEL_TOL)


def _scaled(scene, factor):
    points = scene.points.copy()
    points[:, :2] = (points[:, :2] - points[0, :2]) * factor + points[0, :2]
    points[:, 2] *= factor
    return points


LARGER_THAN_THE_PAPER_GRID = ["taller_than_the_grid", "wider_than_the_grid"]


def _larger(scene, case, scale=1.15):
    """A body scaled to 2.0 m (the paper's grid is 1.92 m tall) or arms straight out sideways (1.7 m
    span; the grid is 1.44 m wide)."""
    if case == "taller_than_the_grid":
        return _scaled(scene, scale)
    return scene.posed(humerus_rx=0.0, humerus_rz=90.0, radius_rx=0.0)


@pytest.fixture(scope="module")
def paper_grid_alone(scene):
    """The scene's estimator without the fallback grid: the paper's grid alone."""
    options = dataclasses.replace(pipeline.PipelineOptions(), fallback_grid_shape=None)
    return pipeline.PoseEstimator(scene.rig, scene.template, options)


@pytest.mark.parametrize("case", LARGER_THAN_THE_PAPER_GRID)
def test_person_larger_than_the_paper_grid_is_outside_grid_on_it_alone(scene, paper_grid_alone, case):
    """The hull reaches the paper grid's top or side: ``outside_grid``, and the frame goes on."""
    points = _larger(scene, case)
    result = paper_grid_alone(render.render_silhouettes(scene.rig, points, scene.names))
    check_frame(result, scene.template)
    assert result.status == "outside_grid" and result.carve_status == "outside_grid"
    assert result.grid.shape == (96, 96, 128)
    occupancy = result.occupancy
    faces = occupancy[:, :, -1] if case == "taller_than_the_grid" else np.concatenate([occupancy[0], occupancy[-1]])
    assert faces.any()
    assert result.joints is not None
    assert np.all(errors(result, scene.truth(points), FEET) < LABEL_TOL)


@pytest.mark.parametrize("case", LARGER_THAN_THE_PAPER_GRID)
def test_person_larger_than_the_paper_grid_is_carved_whole_on_the_fallback_grid(scene, paper_grid_alone, case):
    """The same frames with the default options: carved again on the 128 x 128 x 144 grid of the
    same 15 mm voxels, which holds the whole hull (no voxel on its faces): the hull is the paper
    grid's and more, voxel for voxel where both grids reach, and head, hands and feet are found."""
    points = _larger(scene, case)
    silhouettes = render.render_silhouettes(scene.rig, points, scene.names)
    result = scene.estimate(("large", case), lambda: silhouettes)
    check_frame(result, scene.template)
    assert result.carve_status == "ok" and result.status == "ok"
    assert result.grid.shape == rules.FALLBACK_GRID_SHAPE and result.grid.voxel_size == 0.015
    occupancy = result.occupancy
    assert not (occupancy[[0, -1]].any() or occupancy[:, [0, -1]].any() or occupancy[:, :, -1].any())
    # Both grids lie on the capture area's voxel lattice: the paper grid's voxels are the same
    # world voxels, carved by the same rule.
    cut = paper_grid_alone(silhouettes)
    offset = np.rint((np.asarray(cut.grid.origin) - np.asarray(result.grid.origin)) / 0.015).astype(int)
    assert np.all(offset >= 0) and np.all(offset + np.array(cut.grid.shape) <= np.array(result.grid.shape)), offset
    x, y, z = offset
    inside = occupancy[x : x + 96, y : y + 96, z : z + 128]
    np.testing.assert_array_equal(inside, cut.occupancy)
    assert occupancy.sum() > cut.occupancy.sum()
    # The labelled end nodes (the fit keeps the template's bone lengths, which the scaled body's are not).
    labelled = pipeline.labelled_positions(result)[[LABELLED_JOINTS.index(j) for j in END_JOINTS]]
    truth = scene.truth(points)[[JOINT_INDEX[j] for j in END_JOINTS]]
    assert np.all(np.linalg.norm(labelled - truth, axis=1) < LABEL_TOL)


def test_person_larger_than_the_fallback_grid_is_outside_grid(scene):
    """Scaled to 2.3 m the body is taller than the fallback grid too (2.16 m): ``outside_grid``, on
    the fallback grid, and the frame goes on."""
    points = _larger(scene, "taller_than_the_grid", scale=1.32)
    result = scene.estimate(
        ("large", "taller_than_the_fallback"), lambda: render.render_silhouettes(scene.rig, points, scene.names)
    )
    check_frame(result, scene.template)
    assert result.status == "outside_grid" and result.carve_status == "outside_grid"
    assert result.grid.shape == rules.FALLBACK_GRID_SHAPE
    assert result.occupancy[:, :, -1].any()


def _shifted(scene, dx):
    points = scene.points.copy()
    points[:, 0] += dx
    return points, scene.estimate(("shift", dx), lambda: render.render_silhouettes(scene.rig, points, scene.names))


def test_person_crossing_the_capture_areas_side_is_still_carved_whole(scene):
    """Moved 2.0 m to the side the body straddles the capture area's side (x = 1.725 m): the coarse
    carve sees its inner part, the fine grid (which may extend past the capture area) holds all of it."""
    points, result = _shifted(scene, 2.0)
    capture = scene.estimator.carver.capture
    side = capture.origin[0] + capture.extent[0]
    assert points[:, 0].min() - 0.1 < side < points[:, 0].max()
    check_frame(result, scene.template)
    assert result.status == "ok"
    assert np.all(errors(result, scene.truth(points), ENDS) < LABEL_TOL)


def test_person_just_outside_the_capture_area_is_empty_although_every_camera_sees_it(scene):
    """Moved 2.1 m to the side the body is seen whole by all ten cameras, but it lies just beyond
    the capture area's side (carve.capture_grid: floor points every camera sees up to 2.4 m): the
    coarse carve finds nothing, ``empty``, no joints (the xfail below expects an estimate)."""
    points, result = _shifted(scene, 2.1)
    assert render.render_silhouettes(scene.rig, points, scene.names).sum(axis=(1, 2)).min() > 1000
    capture = scene.estimator.carver.capture
    assert points[:, 0].min() > capture.origin[0] + capture.extent[0]
    check_frame(result, scene.template)
    assert result.status == "empty" and result.joints is None


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason=(
        "moved 2.1 m to the side the body is seen whole by all ten cameras but lies just outside the "
        "capture area (carve.capture_grid keeps floor points every camera sees up to 2.4 m), so the "
        "coarse carve is empty and the frame is 'empty' with no joints instead of being estimated"
    ),
)
def test_person_just_outside_the_capture_area_but_seen_by_every_camera_is_estimated(scene):
    points, result = _shifted(scene, 2.1)
    assert result.status != "empty" and result.joints is not None
    assert np.all(errors(result, scene.truth(points), ENDS) < LABEL_TOL)


def test_plain_walk_frame_keeps_shoulders_and_hips_on_their_sides(scene):
    """The initialisation's search for the torso's turn once put ShoulderL at the right shoulder on
    this frame (status 'ok'); with all four limbs labelled the labels' left-right axis now holds."""
    result = scene.estimate("walk", lambda: render.render_silhouettes(scene.rig, scene.points, scene.names))
    truth = scene.truth(scene.points)
    for left, right in (("ShoulderL", "ShoulderR"), ("HipL", "HipR")):
        l, r = JOINT_INDEX[left], JOINT_INDEX[right]
        assert np.linalg.norm(result.joints[l] - truth[l]) < np.linalg.norm(result.joints[l] - truth[r]), left


def test_plain_walk_frame_status_and_ends(scene):
    """The same plain walk frame: status and end joints."""
    result = scene.estimate("walk", lambda: render.render_silhouettes(scene.rig, scene.points, scene.names))
    check_frame(result, scene.template)
    assert result.status == "ok"
    assert np.all(errors(result, scene.truth(scene.points), ENDS) < LABEL_TOL)


# ------------------------------------------------------------------------------------------------
# Determinism of a config run


def _run_args(out):
    return [
        "run",
        str(REPO / "configs" / "demo.yaml"),
        "--set",
        "report_timing=false",
        "--set",
        "data.max_frames=6",
        "--workers",
        "1",
        "--quiet",
        "--out",
        str(out),
    ]


def _frames_without_times(path):
    rows = list(csv.reader(path.open()))
    keep = [k for k, name in enumerate(rows[0]) if not name.startswith("ms_")]
    assert len(keep) < len(rows[0])  # the stage times are the columns dropped
    return [[row[k] for k in keep] for row in rows]


@pytest.mark.slow
def test_demo_config_runs_are_byte_identical(tmp_path):
    """The demo config (6 frames) in this process and in a fresh process with another hash seed:
    metrics.json and the tables byte for byte, the per-frame table up to its stage
    times (ms_* columns)."""
    from jaxskel.cli import main

    first, second = tmp_path / "first", tmp_path / "second"
    assert main(_run_args(first)) == 0
    env = dict(os.environ, PYTHONHASHSEED="12345")
    code = "import sys; from jaxskel.cli import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run(
        [sys.executable, "-c", code, *_run_args(second)], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    for name in ("metrics.json", "table1.md", "table1.csv", "errors.txt"):
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    metrics = json.loads((first / "metrics.json").read_text())
    assert metrics["sequences"]["builtin"]["evaluated"] == 6
    assert _frames_without_times(first / "frames" / "builtin.csv") == _frames_without_times(
        second / "frames" / "builtin.csv"
    )


# ------------------------------------------------------------------------------------------------
# Properties

# Fixed shapes across examples, so that each kernel compiles once.
CARVE_SHAPE = (16, 16, 12)
CARVE_IMAGE = (48, 64)  # (H, W)
N_CAMERAS = 4


def _small_rig(rng, centre):
    """Cameras 1.5-2.5 m around ``centre``, all looking near it, each with a little lens distortion."""
    cameras = []
    for k in range(N_CAMERAS):
        azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(-0.3, 0.8)
        eye = centre + rng.uniform(1.5, 2.5) * np.array(
            [np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)]
        )
        dist = (rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05), 0.0, 0.0, 0.0)
        cameras.append(
            look_at_camera(
                eye,
                centre + rng.normal(scale=0.05, size=3),
                width=CARVE_IMAGE[1],
                height=CARVE_IMAGE[0],
                fov_deg=rng.uniform(30, 45),
                name=f"p{k}",
                dist=dist,
            )
        )
    return Rig(tuple(cameras))


def _blobs(rng, shape, threshold):
    H, W = shape
    coarse = rng.random((N_CAMERAS, H // 4 + 1, W // 4 + 1))
    return np.kron(coarse, np.ones((4, 4)))[:, :H, :W] > threshold


@pytest.mark.slow
@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), min_views=st.integers(1, N_CAMERAS), removed=st.floats(0.1, 0.9))
def test_carving_is_monotone_in_the_silhouettes(seed, min_views, removed):
    """S subset of S' gives hull(S) subset of hull(S'), for the JAX kernels and the NumPy reference;
    S' holds a box at the grid's centre (so its hull is never empty) and random blobs, S drops a
    random fraction of S' (blobs of pixels)."""
    rng = np.random.default_rng(seed)
    voxel = float(rng.uniform(0.02, 0.04))
    origin = rng.uniform(-0.5, 0.5, 3)
    grid = GridSpec(shape=CARVE_SHAPE, voxel_size=voxel, origin=tuple(origin))
    centre = origin + np.asarray(grid.extent) / 2
    rig = _small_rig(rng, centre)
    core = render.render_parts(rig, [box(centre - 2 * voxel, centre + 2 * voxel)])
    larger = core | _blobs(rng, CARVE_IMAGE, 0.5)
    smaller = larger & ~_blobs(rng, CARVE_IMAGE, 1.0 - removed)
    assert not np.any(smaller & ~larger)
    for hull in (
        lambda s: np.asarray(carve.carve_hull(s, rig, grid, min_views=min_views)),
        lambda s: carve.carve_hull_numpy(s, rig, grid, min_views=min_views),
    ):
        big, small = hull(larger), hull(smaller)
        assert big.any()
        assert not np.any(small & ~big), int((small & ~big).sum())
        assert not np.any(big & ~hull(np.ones_like(larger)))


MAX_NODES = pipeline.DEFAULT_MAX_NODES  # the pipeline's padded size: label_graph is compiled for it already


def _random_tree(rng, n_branches, max_nodes=MAX_NODES):
    """A geometric tree rooted at node 0: ``n_branches`` chains of 2-40 nodes (steps of 2-5 cm in
    a slowly turning direction), each starting at a random existing node."""
    positions, parent = [np.array([0.0, 0.0, 1.8])], [-1]
    for _ in range(n_branches):
        room = max_nodes - len(parent)
        if room < 2:
            break
        at = int(rng.integers(0, len(parent)))
        direction = rng.normal(size=3)
        prev = at
        for _ in range(int(rng.integers(2, min(40, room) + 1))):
            direction = direction / np.linalg.norm(direction) + rng.normal(scale=0.3, size=3)
            positions.append(positions[prev] + rng.uniform(0.02, 0.05) * direction / np.linalg.norm(direction))
            parent.append(prev)
            prev = len(parent) - 1
    return _pad(np.array(positions), np.array(parent), max_nodes)


def _pad(positions, parent, max_nodes=MAX_NODES):
    n = len(parent)
    pos = np.zeros((max_nodes, 3), np.float32)
    pos[:n] = positions
    par = np.full(max_nodes, -1, np.int32)
    par[:n] = parent
    mask = np.arange(max_nodes) < n
    return PaddedGraph(positions=pos, parent=par, mask=mask, radius=np.zeros(max_nodes, np.float32))


def _check_bijection(graph, labels):
    """The labelled end joints have distinct nodes, each an end node of the graph (degree <= 1, or
    the root) among the kept ones; the rest of the kept end nodes are the spurious ones; the neck
    and pelvis are real nodes; an ``ok`` labelling labels all five end joints."""
    n = int(np.sum(graph.mask))
    par = np.asarray(graph.parent)[:n]
    degree = np.bincount(par[par >= 0], minlength=n) + (par >= 0)
    end_nodes = set(np.flatnonzero((degree <= 1) | (np.arange(n) == 0)).tolist())
    assert labels.status in match.STATUSES
    event(f"status {labels.status}")  # --hypothesis-show-statistics: which statuses the examples reached
    ends = labels.nodes[:5]
    found = ends[ends >= 0].tolist()
    assert len(set(found)) == len(found), ends
    assert set(found) <= set(labels.end_nodes.tolist()) <= end_nodes
    assert set(labels.spurious.tolist()) == set(labels.end_nodes.tolist()) - set(found)
    interior = labels.nodes[5:]
    assert np.all((interior >= -1) & (interior < n))
    if labels.status == "ok":
        assert len(found) == 5
    if len(end_nodes) < 5:
        assert labels.status == "too_few_end_nodes"


@pytest.fixture(scope="module")
def adult_descriptors():
    return template_graph.template_descriptors(skeleton.template_from_asf(builtin.builtin_skeleton()))


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), n_branches=st.integers(0, 24))
def test_labels_are_distinct_end_nodes_on_random_trees(adult_descriptors, seed, n_branches):
    graph = _random_tree(np.random.default_rng(seed), n_branches)
    _check_bijection(graph, match.label_graph(graph, adult_descriptors))


def _bench_scoop():
    from jaxskel.bench import scoop

    return scoop


@pytest.fixture(scope="module")
def bench_scoop():
    return _bench_scoop()


@settings(max_examples=6, deadline=None, derandomize=True)
@given(
    pose=st.sampled_from(["t", "walk", "loop"]),
    yaw=st.floats(0.0, 2 * np.pi),
    thicken=st.floats(0.0, 0.03),
    holes=st.floats(0.0, 0.3),
    seed=st.integers(0, 2**31 - 1),
)
def test_labels_are_distinct_end_nodes_on_scooped_bodies(
    adult_descriptors, bench_scoop, pose, yaw, thicken, holes, seed
):
    """Synthetic voxel bodies (jaxskel/bench/scoop.py), turned and thickened at random, with a
    fraction ``holes`` of their surface voxels removed, scooped and pruned as the pipeline does."""
    import dataclasses

    from jaxskel.prune import prune_graph
    from jaxskel.scoop import scoop_skeleton

    grid = GridSpec()
    occupancy, _ = bench_scoop.synthetic_body(pose, grid, yaw, thicken=thicken)
    from scipy import ndimage

    surface = occupancy & ~ndimage.binary_erosion(occupancy)
    occupancy = occupancy & ~(surface & (np.random.default_rng(seed).random(occupancy.shape) < holes))
    options = pipeline.PipelineOptions()
    graph = prune_graph(scoop_skeleton(occupancy, grid, options.scoop).graph, **dataclasses.asdict(options.prune))
    padded = graph.to_padded(MAX_NODES)
    _check_bijection(padded, match.label_graph(padded, adult_descriptors))


def _rotation(w):
    angle = np.linalg.norm(w)
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _turned(joints, turns, shift):
    """``joints`` with every bone turned by its rotation vector in ``turns`` (14, 3) and the pelvis
    moved by ``shift``: the bone lengths are kept."""
    out = np.zeros_like(joints)
    out[JOINT_INDEX["Pelvis"]] = joints[JOINT_INDEX["Pelvis"]] + shift
    for b, (p, c) in enumerate(BONES):  # parents first
        out[c] = out[p] + _rotation(turns[b]) @ (joints[c] - joints[p])
    return out


@pytest.fixture(scope="module")
def builtin_template() -> Template:
    return skeleton.template_from_asf(builtin.builtin_skeleton())


@settings(max_examples=10, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    limb_angle=st.floats(0.0, 1.2),
    init_angle=st.floats(0.0, 0.6),
    label_noise=st.floats(0.0, 0.05),
    missing=st.integers(0, 127),
    girdle=st.sampled_from([0.0, 1.0]),
)
def test_fitted_bone_lengths_are_the_templates(
    builtin_template, seed, limb_angle, init_angle, label_noise, missing, girdle
):
    """A known pose (the template's rest pose with every bone turned by up to ``limb_angle`` rad),
    its sampled graph, noisy labels (up to ``label_noise`` m per axis, a random subset missing) and
    an initial pose turned again by up to ``init_angle`` rad per bone: the fitted bones have the
    template's lengths whatever the solver's result code."""
    rng = np.random.default_rng(seed)
    template = builtin_template
    rest = template.rest_positions
    pose = _turned(rest, rng.normal(size=(len(BONES), 3)) * limb_angle / 2, np.array([*rng.normal(0, 0.3, 2), 0.0]))
    np.testing.assert_allclose(bone_lengths(pose), template.bone_lengths, atol=1e-9)
    sg = fit.sample_graph_from_joints(pose, max_nodes=MAX_NODES)
    mask = np.array([(missing >> k) & 1 == 0 for k in range(len(LABELLED_JOINTS))])
    labelled = np.where(mask[:, None], sg.labelled + rng.uniform(-label_noise, label_noise, sg.labelled.shape), 0.0)
    init = _turned(pose, rng.normal(size=(len(BONES), 3)) * init_angle / 2, rng.normal(0, 0.03, 3))
    result = fit.fit_skeleton(
        sg.graph, template, init, labelled.astype(np.float32), mask, fit.FitParams(girdle_prior_weight=girdle)
    )
    joints = np.asarray(result.joints, np.float64)
    assert np.all(np.isfinite(joints))
    np.testing.assert_allclose(bone_lengths(joints), template.bone_lengths, atol=BONE_LENGTH_TOL)
    # the pipeline's own initialisation from the same labels keeps them too
    start = np.asarray(
        fit_init.init_joints_from_labels(labelled.astype(np.float32), template, sg.graph, mask), np.float64
    )
    np.testing.assert_allclose(bone_lengths(start), template.bone_lengths, atol=BONE_LENGTH_TOL)
