"""BVH reading and writing, BVH forward kinematics against hand-derived answers, and ASF/AMC -> BVH
conversion against the ASF forward kinematics."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from jaxskel import builtin, mocap
from jaxskel.errors import ParseError

# BVH text stores repr() floats, so a write/read round trip only adds Euler-angle round-off.
BVH_ROUND_TRIP_TOL = 1e-9  # m


def _raises_at(path, line, match, read):
    with pytest.raises(ParseError) as info:
        read()
    error = info.value
    assert error.path == str(path) and error.line == line, str(error)
    assert str(error).startswith(f"{path}:{line}: ")
    assert re.search(match, error.problem), error.problem
    return error


# A hand-written two-bone BVH: a root with one child and its end site, three frames.
HAND_BVH = (Path(__file__).parent / "data" / "two_bone.bvh").read_text()


def test_bvh_known_answer(tmp_path):
    path = tmp_path / "hand.bvh"
    path.write_bytes(HAND_BVH.replace("\n", "\r\n").encode())
    bvh = mocap.read_bvh(path)
    assert (
        bvh.names == ("hips", "knee", "knee_end") and bvh.parents == (-1, 0, 1) and bvh.end_site == (False, False, True)
    )
    positions, _ = mocap.bvh_forward_kinematics(bvh, length_scale=0.01, up="y")
    # Frame 2: knee R = Rz(90) Rx(90) (listed order), so the end offset (0,-10,0) -> Rx: (0,0,-10)
    # -> Rz: (0,0,-10). Frame 3: the hips' Rz(90) turns (0,-10,0) into (10,0,0) for both offsets.
    y_up = (
        np.array(
            [
                [[0, 100, 0], [0, 90, 0], [0, 80, 0]],
                [[10, 100, 0], [10, 90, 0], [10, 90, -10]],
                [[10, 100, 0], [20, 100, 0], [30, 100, 0]],
            ],
            dtype=float,
        )
        * 0.01
    )
    np.testing.assert_allclose(positions, y_up[..., [0, 2, 1]] * np.array([1, -1, 1]), atol=1e-12)
    z_up, _ = mocap.bvh_forward_kinematics(bvh, length_scale=0.01, up="z")
    np.testing.assert_allclose(z_up, y_up, atol=1e-12)


def test_bvh_write_read_identity(tmp_path):
    bvh = mocap.read_bvh(_write(tmp_path / "a.bvh", HAND_BVH))
    mocap.write_bvh(tmp_path / "b.bvh", bvh)
    again = mocap.read_bvh(tmp_path / "b.bvh")
    assert (again.names, again.parents, again.channels, again.end_site, again.frame_time) == (
        bvh.names,
        bvh.parents,
        bvh.channels,
        bvh.end_site,
        bvh.frame_time,
    )
    np.testing.assert_array_equal(again.offsets, bvh.offsets)
    np.testing.assert_array_equal(again.values, bvh.values)


def _write(path, text):
    path.write_text(text)
    return path


def _assert_bvh_matches_asf(skeleton, motion, tmp_path, rotation_order):
    expected, names = mocap.forward_kinematics(skeleton, motion)
    path = tmp_path / f"{skeleton.name}.bvh"
    mocap.write_bvh(path, mocap.asf_to_bvh(skeleton, motion, length_scale=0.01, rotation_order=rotation_order))
    bvh = mocap.read_bvh(path)
    positions, bvh_names = mocap.bvh_forward_kinematics(bvh, length_scale=0.01, up="y")
    asf_index = {n: i for i, n in enumerate(names)}
    # A BVH joint sits at its ASF bone's base (the parent's tip); an End Site at a leaf bone's tip.
    for k, name in enumerate(bvh_names):
        if name == "root":
            point = "root"
        elif name.endswith("_end"):
            point = name[: -len("_end")]
        else:
            point = skeleton.bone(name).parent
        np.testing.assert_allclose(
            positions[:, k], expected[:, asf_index[point]], rtol=0, atol=BVH_ROUND_TRIP_TOL, err_msg=name
        )
    assert bvh.frame_time == pytest.approx(1 / motion.frame_rate)


def test_bvh_round_trip_builtin(tmp_path):
    _assert_bvh_matches_asf(builtin.builtin_skeleton(), builtin.builtin_motion(seconds=0.5), tmp_path, "ZXY")


def test_bvh_round_trip_cmu(cmu_dir, tmp_path):
    skeleton, motion = mocap.load_cmu_trial(cmu_dir, "13_29")
    _assert_bvh_matches_asf(skeleton, motion.select(slice(0, 4592, 100)), tmp_path, "ZYX")


def test_bad_bvh(tmp_path):
    path = tmp_path / "bad.bvh"
    cases = [
        (HAND_BVH.replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation"), 9, r"CHANNELS: expected names"),
        (HAND_BVH.replace("Frames: 3", "Frames: 4"), 21, r"'Frames: 4' but 3 frame lines"),
        (HAND_BVH.replace("10 100 0 90 0 0 0 0 0", "10 100 0 90 0 0 0 0"), 21, r"expected 9 values, got 8"),
        (
            HAND_BVH.replace("OFFSET 0 -10 0\n    CHANNELS", "OFFSET 0 -1x 0\n    CHANNELS"),
            8,
            r"OFFSET: expected 3 numbers",
        ),
        (HAND_BVH.replace("    End Site", "    End Sight"), 10, r"expected 'Site'"),
    ]
    for text, line, match in cases:
        path.write_text(text)
        _raises_at(path, line, match, lambda: mocap.read_bvh(path))
