"""The joint set, its mapping to CMU points, and the subject's template skeleton."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import shortest_path

from jaxskel import builtin, mocap
from jaxskel.errors import InputError
from jaxskel.skeleton import (
    BONES,
    CMU_JOINT_MAP,
    JOINT_INDEX,
    JOINTS,
    MIRROR,
    Template,
    cmu_joint_indices,
    cmu_joints,
    template_from_asf,
    template_from_positions,
)

BONE_LENGTH_TOL = 1e-6  # m, as for the ASF bones themselves
# A template bone made of a chain with joints in between changes length with the pose: in every CMU
# trial here its standard deviation over the frames is >= 0.2 mm (see test), far above round-off.
CHAIN_VARIES = 1e-4  # m


def _subject_skeletons(cmu_dir):
    return {asf.stem: mocap.read_asf(asf) for asf in sorted(cmu_dir.glob("*/*.asf"))} | {
        "builtin": builtin.builtin_skeleton()
    }


def _chain(skeleton, parent_point: str, child_point: str) -> list[str]:
    """ASF bones from the point ``parent_point`` down to the tip ``child_point``."""
    chain, point = [], child_point
    while point != parent_point:
        assert point != "root", f"{parent_point} is not above {child_point}"
        chain.append(point)
        point = skeleton.bone(point).parent
    return chain[::-1]


def test_joint_tree():
    assert len(JOINTS) == 15 and len(BONES) == 14
    assert sorted(c for _, c in BONES) == sorted(set(range(15)) - {JOINT_INDEX["Pelvis"]})
    seen = {JOINT_INDEX["Pelvis"]}
    for p, c in BONES:  # parents first
        assert p in seen
        seen.add(c)


def test_cmu_joint_map_covers_the_joints_and_is_mirror_symmetric(cmu_dir):
    assert tuple(CMU_JOINT_MAP) == JOINTS
    for joint, point in CMU_JOINT_MAP.items():
        mirrored = CMU_JOINT_MAP[MIRROR[joint]]
        if joint[-1] in "LR":  # CMU's side prefix matches the joint's side
            assert point[0] == joint[-1].lower() and mirrored == {"l": "r", "r": "l"}[point[0]] + point[1:]
        else:
            assert mirrored == point
    for name, skeleton in _subject_skeletons(cmu_dir).items():
        assert set(CMU_JOINT_MAP.values()) <= set(skeleton.point_names), name
    # The chosen points, documented in skeleton.py: limb ends beyond wrist and ankle, neck base, head top.
    assert CMU_JOINT_MAP["HandL"] == "lhand" and CMU_JOINT_MAP["FootR"] == "rfoot"
    assert CMU_JOINT_MAP["Head"] == "head" and CMU_JOINT_MAP["Neck"] == "thorax" and CMU_JOINT_MAP["Pelvis"] == "root"


def test_cmu_joints_selects_by_name():
    names = ("root",) + builtin.builtin_skeleton().bone_names
    positions = np.random.default_rng(0).normal(size=(7, len(names), 3))
    joints = cmu_joints(positions, names)
    assert joints.shape == (7, 15, 3)
    for k, joint in enumerate(JOINTS):
        np.testing.assert_array_equal(joints[:, k], positions[:, names.index(CMU_JOINT_MAP[joint])])
    np.testing.assert_array_equal(cmu_joints(positions[3], names), joints[3])
    assert cmu_joint_indices(names).shape == (15,)
    with pytest.raises(InputError, match="lhand"):
        cmu_joints(positions[:, 1:], names[1:][:9] + ("x",) * (len(names) - 10))
    with pytest.raises(InputError, match="one per name"):
        cmu_joints(positions[:, :-1], names)


def test_template_from_asf_has_the_asf_bone_lengths(cmu_dir):
    for name, skeleton in _subject_skeletons(cmu_dir).items():
        template = template_from_asf(skeleton)
        assert isinstance(template, Template) and template.name == skeleton.name

        # Independently: in the zero pose every rotation is the identity, so a tip is the root
        # position plus the sum of length * direction along its chain.
        def zero_pose(point):
            if point == "root":
                return np.array(skeleton.root_position)
            bone = skeleton.bone(point)
            return zero_pose(bone.parent) + bone.length * np.array(bone.direction)

        for (p, c), length in zip(BONES, template.bone_lengths):
            expected = np.linalg.norm(zero_pose(CMU_JOINT_MAP[JOINTS[c]]) - zero_pose(CMU_JOINT_MAP[JOINTS[p]]))
            assert length == pytest.approx(expected, abs=1e-12), (name, JOINTS[p], JOINTS[c])
        rest = template.rest_positions
        assert rest[JOINT_INDEX["Head"], 2] == rest[:, 2].max()  # z up
        assert rest[JOINT_INDEX["FootL"], 2] < rest[JOINT_INDEX["KneeL"], 2] < rest[JOINT_INDEX["HipL"], 2]
        assert rest[JOINT_INDEX["HipL"], 0] > 0 > rest[JOINT_INDEX["HipR"], 0]
        # The template's geodesics agree with SciPy's shortest paths on the same tree.
        graph = np.zeros((15, 15))
        for (p, c), length in zip(BONES, template.bone_lengths):
            graph[p, c] = length
        np.testing.assert_allclose(template.geodesic_distances(), shortest_path(graph, directed=False), atol=1e-12)


def test_template_bones_over_the_frames(cmu_dir):
    """Which template bones keep their length while the subject moves, and why.

    A template bone is rigid when its two CMU points are the ends of ONE ASF bone (shoulder-elbow =
    humerus, hip-knee = femur, neck-shoulder = clavicle) or of a chain without dofs (pelvis-hip =
    the hip joint bone off the root). The others span ASF joints with dofs (spine: lowerback,
    upperback, thorax; neck: lowerneck, upperneck, head; forearm and hand: radius, wrist, hand; shin
    and foot: tibia, foot), so their length changes with the pose; it can never exceed the chain's
    total length. The fitter treats them as rigid: that is the template's approximation.
    """
    rigid = {
        ("Pelvis", "HipL"),
        ("Pelvis", "HipR"),
        ("Neck", "ShoulderL"),
        ("Neck", "ShoulderR"),
        ("ShoulderL", "ElbowL"),
        ("ShoulderR", "ElbowR"),
        ("HipL", "KneeL"),
        ("HipR", "KneeR"),
    }
    for trial in ("02_01", "13_29", "16_11"):
        skeleton, motion = mocap.load_cmu_trial(cmu_dir, trial)
        positions, names = mocap.forward_kinematics(skeleton, motion)
        joints = cmu_joints(positions, names)
        template = template_from_asf(skeleton)
        for (p, c), length in zip(BONES, template.bone_lengths):
            pair = (JOINTS[p], JOINTS[c])
            chain = _chain(skeleton, CMU_JOINT_MAP[pair[0]], CMU_JOINT_MAP[pair[1]])
            moving = [b for b in chain if skeleton.bone(b).dof and b != chain[0]]
            assert (pair in rigid) == (not moving), (trial, pair, chain)
            distance = np.linalg.norm(joints[:, c] - joints[:, p], axis=-1)
            if pair in rigid:
                np.testing.assert_allclose(distance, length, rtol=0, atol=BONE_LENGTH_TOL, err_msg=f"{trial} {pair}")
            else:
                assert distance.std() > CHAIN_VARIES, (trial, pair)
                assert distance.max() <= sum(skeleton.bone(b).length for b in chain) + 1e-9


def test_template_from_positions():
    skeleton = builtin.builtin_skeleton()
    positions, names = mocap.forward_kinematics(skeleton, builtin.builtin_motion(seconds=0.1))
    template = template_from_positions(positions[5], names, name="frame5")
    np.testing.assert_array_equal(template.rest_positions, cmu_joints(positions[5], names))
    assert template.name == "frame5"


def test_symmetric_template_mirrors_the_left_side():
    from jaxskel.errors import InputError
    from jaxskel.skeleton import symmetric_template

    left = {
        "Head": (0, 0, 1.7),
        "Neck": (0, 0, 1.5),
        "Pelvis": (0, 0, 1.0),
        "ShoulderL": (0.2, 0, 1.45),
        "ElbowL": (0.25, 0, 1.2),
        "HandL": (0.28, 0, 0.95),
        "HipL": (0.1, 0, 0.95),
        "KneeL": (0.1, 0.02, 0.5),
        "FootL": (0.1, 0, 0.08),
    }
    t = symmetric_template(left)
    for joint in ("ShoulderL", "ElbowL", "HandL", "HipL", "KneeL", "FootL"):
        x, y, z = left[joint]
        np.testing.assert_array_equal(t.rest_positions[JOINT_INDEX[joint[:-1] + "R"]], (-x, y, z))
    with pytest.raises(InputError, match="HandL"):
        symmetric_template({k: v for k, v in left.items() if k != "HandL"})


def test_random_pose_keeps_bone_lengths_and_turns_within_the_ranges():
    from jaxskel.builtin import builtin_skeleton
    from jaxskel.skeleton import BONES, random_pose, template_from_asf

    template = template_from_asf(builtin_skeleton())
    rest = template.rest_positions
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = random_pose(rng, template, limb_angle=(0.2, 0.6))
        parent, child = np.array(BONES).T
        np.testing.assert_allclose(
            np.linalg.norm(pose[child] - pose[parent], axis=1), template.bone_lengths, rtol=1e-12
        )
        assert abs(pose[JOINT_INDEX["Pelvis"], 2] - rest[JOINT_INDEX["Pelvis"], 2]) < 1e-12  # moved on the floor only
    # no turns and no shift: a rigid rotation about the vertical through the pelvis
    pose = random_pose(rng, template, limb_angle=(0.0, 0.0), torso_angle=(0.0, 0.0), floor_shift=0.0)
    pairwise = lambda p: np.linalg.norm(p[:, None] - p[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(pairwise(pose), pairwise(rest), atol=1e-12)
    np.testing.assert_allclose(pose[:, 2], rest[:, 2], atol=1e-12)
