"""ASF/AMC parsing and forward kinematics, against the CMU files, hand-derived answers and
an independent SciPy implementation of the Acclaim conventions."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxskel import builtin, mocap
from jaxskel.errors import InputError, ParseError

# Bone lengths are recomputed from float64 rotations: anything beyond 1e-6 m is a bug, not rounding.
BONE_LENGTH_TOL = 1e-6  # m
# Two float64 implementations of the same chain of ~10 rotations agree to ~1e-15 m; 1e-9 leaves room.
SAME_MATH_TOL = 1e-9  # m
FOOT_POINTS = ("lfoot", "rfoot", "ltoes", "rtoes")
# 03_01 is "walk on uneven terrain": in frame 1 the subject stands on a raised block of the set,
# about 0.35-0.40 m above CMU's floor (it steps down to the floor later in the trial).
RAISED_START = {"03_01": (0.30, 0.45)}
FOOT_NEAR_FLOOR = (-0.05, 0.15)  # m: the ball of the foot / toe tip joint is a few cm above the floor


def _readme_frame_counts(cmu_dir: Path) -> dict[str, int]:
    """Frame counts from the data's README table (rows '| 13_17 | boxing | 4840 | 4839 |')."""
    counts = {}
    for line in (cmu_dir / "README.md").read_text().splitlines():
        match = re.match(r"\|\s*(\d+_\d+)\s*\|[^|]*\|\s*(\d+)\s*\|", line)
        if match:
            counts[match.group(1)] = int(match.group(2))
    return counts


@pytest.fixture(scope="module")
def cmu_trials(cmu_dir):
    """Every (skeleton, motion, positions, names) of the data, keyed by trial."""
    trials = {}
    for amc in sorted(cmu_dir.glob("*/*.amc")):
        skeleton, motion = mocap.load_cmu_trial(cmu_dir, amc.stem)
        positions, names = mocap.forward_kinematics(skeleton, motion)
        trials[amc.stem] = (skeleton, motion, positions, names)
    return trials


# ----------------------------------------------------------------------------------------------
# CMU data


def test_frame_counts_match_the_readme(cmu_dir, cmu_trials):
    expected = _readme_frame_counts(cmu_dir)
    assert len(expected) == 9 and set(cmu_trials) == set(expected)
    assert {t: m.n_frames for t, (_, m, _, _) in cmu_trials.items()} == expected
    for _, motion, positions, names in cmu_trials.values():
        assert positions.dtype == np.float64 and positions.shape == (motion.n_frames, len(names), 3)
        assert motion.frame_rate == 120.0


def test_fk_keeps_every_bone_length_in_every_frame(cmu_trials):
    for trial, (skeleton, _motion, positions, names) in cmu_trials.items():
        index = {n: i for i, n in enumerate(names)}
        assert names[0] == "root" and names[1:] == skeleton.bone_names
        for bone in skeleton.bones:
            lengths = np.linalg.norm(positions[:, index[bone.name]] - positions[:, index[bone.parent]], axis=-1)
            np.testing.assert_allclose(
                lengths, bone.length, rtol=0, atol=BONE_LENGTH_TOL, err_msg=f"{trial} {bone.name}"
            )


def test_subjects_stand_upright_in_frame_one(cmu_trials):
    for trial, (_, _, positions, names) in cmu_trials.items():
        p = dict(zip(names, positions[0]))
        feet = min(p[n][2] for n in FOOT_POINTS)
        low, high = RAISED_START.get(trial, FOOT_NEAR_FLOOR)
        assert low <= feet <= high, f"{trial}: lowest foot point at z = {feet:.3f} m"
        assert 1.4 <= p["head"][2] - feet <= 2.0, f"{trial}: head {p['head'][2] - feet:.3f} m above the feet"
        torso = p["thorax"] - p["root"]
        assert np.degrees(np.arccos(torso[2] / np.linalg.norm(torso))) < 20.0, trial
        for side in "lr":  # z up: head over neck over pelvis over knees over ankles
            assert p["head"][2] > p["thorax"][2] > p["root"][2] > p[f"{side}femur"][2] > p[f"{side}tibia"][2], trial
    # Over a whole trial the feet reach CMU's floor (z = 0 after the conversion), also in 03_01.
    for trial, (_, _, positions, names) in cmu_trials.items():
        lowest = positions[:, [names.index(n) for n in FOOT_POINTS], 2].min()
        assert -0.1 < lowest < 0.05, trial


def test_asf_values_read_as_in_the_file(cmu_dir):
    # Copied by hand from 13.asf: ":units length 0.45", bone 2 'lfemur' and the hierarchy.
    skeleton = mocap.read_asf(cmu_dir / "13" / "13.asf")
    femur = skeleton.bone("lfemur")
    scale = 0.0254 / 0.45
    assert skeleton.length_scale == pytest.approx(scale)
    assert femur.length == pytest.approx(7.61162 * scale)
    np.testing.assert_allclose(
        femur.direction, np.array([0.34202, -0.939693, 0.0]) / np.linalg.norm([0.34202, -0.939693, 0.0])
    )
    assert femur.axis == (0.0, 0.0, 20.0) and femur.axis_order == "XYZ"
    assert femur.dof == ("rx", "ry", "rz") and femur.limits == ((-160.0, 20.0), (-70.0, 70.0), (-60.0, 70.0))
    assert femur.parent == "lhipjoint" and skeleton.bone("lhipjoint").dof == ()
    assert skeleton.bone("lthumb").parent == "lwrist" and skeleton.bone("lclavicle").parent == "thorax"
    assert skeleton.root_order == ("tx", "ty", "tz", "rx", "ry", "rz") and skeleton.root_axis == "XYZ"
    assert len(skeleton.bones) == 30 and skeleton.children("root") == ("lhipjoint", "rhipjoint", "lowerback")


def _amc_frame(path: Path, frame: int) -> dict[str, list[float]]:
    """The raw numbers of one frame, read straight from the AMC text (independent of read_amc)."""
    lines = [line.strip() for line in path.read_text().splitlines()]
    start = lines.index(str(frame)) + 1
    values = {}
    for line in lines[start:]:
        if line.isdigit():
            break
        name, *numbers = line.split()
        values[name] = [float(v) for v in numbers]
    return values


def _scipy_fk(skeleton: mocap.AsfSkeleton, frame: dict[str, list[float]]) -> dict[str, np.ndarray]:
    """Acclaim FK written with SciPy rotations: G = G_parent C M C^-1, tip = base + length G d."""
    assert skeleton.root_order == ("tx", "ty", "tz", "rx", "ry", "rz") and skeleton.root_orientation == (0, 0, 0)
    root = frame["root"]
    rotation = {"root": Rotation.from_euler("xyz", root[3:], degrees=True)}  # extrinsic: x first
    tip = {"root": np.array(root[:3]) * skeleton.length_scale}
    pending = list(skeleton.bones)
    while pending:
        bone = pending.pop(0)
        if bone.parent not in tip:
            pending.append(bone)
            continue
        order = bone.axis_order.lower()
        c = Rotation.from_euler(order, [bone.axis["xyz".index(a)] for a in order], degrees=True)
        m = (
            Rotation.from_euler("".join(d[1] for d in bone.dof), frame[bone.name], degrees=True)
            if bone.dof
            else Rotation.identity()
        )
        rotation[bone.name] = rotation[bone.parent] * c * m * c.inv()
        tip[bone.name] = tip[bone.parent] + bone.length * rotation[bone.name].apply(bone.direction)
    y_up_to_z_up = Rotation.from_euler("x", 90, degrees=True)  # (x, y, z) -> (x, -z, y)
    return {name: y_up_to_z_up.apply(p) for name, p in tip.items()}


@pytest.mark.parametrize("trial, frame", [("13_29", 1000), ("02_01", 1), ("16_11", 534)])
def test_frame_matches_an_independent_scipy_fk(cmu_dir, cmu_trials, trial, frame):
    skeleton, _, positions, names = cmu_trials[trial]
    amc = cmu_dir / trial.split("_")[0] / f"{trial}.amc"
    expected = _scipy_fk(skeleton, _amc_frame(amc, frame))
    for k, name in enumerate(names):
        np.testing.assert_allclose(positions[frame - 1, k], expected[name], rtol=0, atol=SAME_MATH_TOL, err_msg=name)


def test_known_answer_chain(tmp_path):
    # 1 unit = 1 m (length 0.0254). Bone 'a' points along +x with its local frame turned 90 degrees
    # about z, so its 'rx' turns about global y; 'b' hangs off a's tip along +y.
    asf = tmp_path / "toy.asf"
    asf.write_text(
        ":units\n length 0.0254\n angle deg\n:root\n order TX TY TZ RX RY RZ\n axis XYZ\n position 0 0 0\n orientation 0 0 0\n"
        ":bonedata\n begin\n  name a\n  direction 1 0 0\n  length 1\n  axis 0 0 90 XYZ\n  dof rx\n end\n"
        " begin\n  name b\n  direction 0 1 0\n  length 0.5\n  axis 0 0 0 XYZ\n end\n"
        ":hierarchy\n begin\n  root a\n  a b\n end\n"
    )
    amc = tmp_path / "toy.amc"
    amc.write_text(":FULLY-SPECIFIED\n:DEGREES\n1\nroot 1 2 3 0 0 0\na 90\n2\nroot 1 2 3 0 90 0\na 90\n")
    skeleton = mocap.read_asf(asf)
    positions, names = mocap.forward_kinematics(skeleton, mocap.read_amc(amc, skeleton))
    assert names == ("root", "a", "b")
    # Frame 1 (y up): a's tip = (1,2,3) + Ry(90)(1,0,0) = (1,2,2); b's tip = + Ry(90)(0,0.5,0) = (1,2.5,2).
    # Frame 2: the root's ry 90 turns a's tip to (1,2,3) + Ry(180)(1,0,0) = (0,2,3), b's to (0,2.5,3).
    # z up: (x, y, z) -> (x, -z, y).
    expected = np.array(
        [
            [[1, -3, 2], [1, -2, 2], [1, -2, 2.5]],
            [[1, -3, 2], [0, -3, 2], [0, -3, 2.5]],
        ],
        dtype=float,
    )
    np.testing.assert_allclose(positions, expected, atol=1e-12)


def test_crlf_lf_and_radians_read_the_same(tmp_path):
    source = Path(builtin.__file__).parent / "data" / "builtin.asf"
    text = source.read_text()
    (tmp_path / "lf.asf").write_text(text)
    (tmp_path / "crlf.asf").write_bytes(text.replace("\n", "\r\n").encode())

    # The same skeleton with its angles in radians: only the (zero) axes and the limits change.
    def to_rad(match):
        return f"({float(np.deg2rad(float(match.group(1))))!r} {float(np.deg2rad(float(match.group(2))))!r})"

    rad = re.sub(r"\(([-\d.]+) ([-\d.]+)\)", to_rad, text.replace("angle deg", "angle rad"))
    (tmp_path / "rad.asf").write_text(rad)
    lf, crlf, rad_sk = (mocap.read_asf(tmp_path / f"{n}.asf") for n in ("lf", "crlf", "rad"))
    assert dataclass_fields(lf) == dataclass_fields(crlf)
    np.testing.assert_allclose(np.array(rad_sk.bone("lfemur").limits), np.array(lf.bone("lfemur").limits), atol=1e-9)

    motion = builtin.builtin_motion(seconds=0.1)
    mocap.write_amc(tmp_path / "walk.amc", lf, motion)
    amc = (tmp_path / "walk.amc").read_text()
    (tmp_path / "crlf.amc").write_bytes(amc.replace("\n", "\r\n").encode())
    lines = amc.splitlines()
    radians = []
    for line in lines:  # ':RADIANS' with every rotation value converted; root translations stay
        parts = line.split()
        if line == ":DEGREES":
            radians.append(":RADIANS")
        elif len(parts) > 1 and not line.startswith("#"):
            vals = [float(v) for v in parts[1:]]
            start = 3 if parts[0] == "root" else 0
            radians.append(
                " ".join([parts[0]] + [repr(v if k < start else float(np.deg2rad(v))) for k, v in enumerate(vals)])
            )
        else:
            radians.append(line)
    (tmp_path / "rad.amc").write_text("\n".join(radians) + "\n")
    for name in ("walk", "crlf", "rad"):
        read = mocap.read_amc(tmp_path / f"{name}.amc", lf)
        np.testing.assert_allclose(read.values, motion.values, rtol=1e-12, atol=1e-12, err_msg=name)


def dataclass_fields(skeleton):
    return (skeleton.bones, skeleton.root_order, skeleton.root_axis, skeleton.root_position, skeleton.length_scale)


def test_amc_bone_lines_in_any_order(tmp_path):
    skeleton = builtin.builtin_skeleton()
    motion = builtin.builtin_motion(seconds=0.05)
    path = tmp_path / "walk.amc"
    mocap.write_amc(path, skeleton, motion)
    lines = path.read_text().splitlines()
    frame2 = lines.index("2")
    lines[frame2 + 1 : frame2 + 30] = lines[frame2 + 1 : frame2 + 30][::-1] + [
        "lhipjoint"
    ]  # dof-less bones may be listed
    path.write_text("\n".join(lines) + "\n")
    # (root translations go through cm and back: 1 ulp)
    np.testing.assert_allclose(mocap.read_amc(path, skeleton).values, motion.values, rtol=1e-15, atol=1e-15)


def test_load_cmu_trial_errors(tmp_path):
    (tmp_path / "13").mkdir()
    (tmp_path / "13" / "13.asf").write_text("")
    with pytest.raises(InputError, match="13_99.amc"):
        mocap.load_cmu_trial(tmp_path, "13_99")
    with pytest.raises(InputError, match="like '13_29'"):
        mocap.load_cmu_trial(tmp_path, "walk")


def test_motion_for_another_skeleton_is_refused():
    skeleton = builtin.builtin_skeleton()
    extra = mocap.Motion(np.zeros((2, len(skeleton.channels) + 1)), skeleton.channels + (("x", "rx"),))
    with pytest.raises(InputError, match="channels"):
        mocap.forward_kinematics(skeleton, extra)


# ----------------------------------------------------------------------------------------------
# Malformed input


@pytest.fixture()
def amc_lines(tmp_path):
    """The builtin skeleton and a 3-frame AMC of it as lines (frame k header at line 4 + 30 (k-1))."""
    skeleton = builtin.builtin_skeleton()
    path = tmp_path / "walk.amc"
    mocap.write_amc(path, skeleton, builtin.builtin_motion(seconds=3 / 120))
    lines = path.read_text().splitlines()
    assert lines[3] == "1" and lines[33] == "2" and lines[63] == "3" and len(lines) == 93
    return skeleton, path, lines


def _raises_at(path, line, match, read):
    with pytest.raises(ParseError) as info:
        read()
    error = info.value
    assert error.path == str(path) and error.line == line, str(error)
    assert str(error).startswith(f"{path}:{line}: ")
    assert re.search(match, error.problem), error.problem
    return error


def test_truncated_amc(amc_lines):
    skeleton, path, lines = amc_lines
    path.write_text("\n".join(lines[:45]) + "\n")  # frame 2 stops after 11 of its 29 bone lines
    _raises_at(path, 34, r"truncated.*frame 2 lacks bone\(s\) .*rhumerus", lambda: mocap.read_amc(path, skeleton))
    path.write_text("\n".join(lines[:44]) + "\n" + lines[44][:14])  # and cut inside a line
    _raises_at(path, 45, r"expected \d values", lambda: mocap.read_amc(path, skeleton))


def test_truncated_cmu_amc(cmu_dir, tmp_path):
    skeleton = mocap.read_asf(cmu_dir / "13" / "13.asf")
    source = (cmu_dir / "13" / "13_29.amc").read_bytes()  # CRLF
    path = tmp_path / "13_29.amc"
    path.write_bytes(b"\r\n".join(source.split(b"\r\n")[:100]))  # 3 header lines + 3 frames of 30 + 7
    _raises_at(path, 94, r"truncated.*frame 4 lacks", lambda: mocap.read_amc(path, skeleton))


def test_amc_bone_not_in_the_asf(amc_lines):
    skeleton, path, lines = amc_lines
    lines[40] = lines[40].replace(lines[40].split()[0], "ltail")
    path.write_text("\n".join(lines))
    _raises_at(path, 41, r"bone 'ltail' is not in the skeleton .*builtin.asf", lambda: mocap.read_amc(path, skeleton))


def test_amc_without_degrees(amc_lines):
    skeleton, path, lines = amc_lines
    path.write_text("\n".join(lines[:2] + lines[3:]))
    _raises_at(path, 3, r"missing ':DEGREES'", lambda: mocap.read_amc(path, skeleton))


def test_amc_other_structure_errors(amc_lines):
    skeleton, path, lines = amc_lines
    cases = [
        (33, "5", 34, r"frame number 5 follows frame 1 \(expected 2\)"),
        (35, lines[35] + " 1.0", 36, r"expected \d values .*got \d"),
        (36, lines[35], 37, r"appears twice in frame 2"),
        (37, "lfoot 1 x", 38, r"expected finite numbers"),
        (3, "root 0 0 0 0 0 0", 4, r"expected a frame number"),
    ]
    for index, text, line, match in cases:
        broken = list(lines)
        broken[index] = text
        path.write_text("\n".join(broken))
        _raises_at(path, line, match, lambda: mocap.read_amc(path, skeleton))


def test_bad_asf(tmp_path):
    text = (Path(builtin.__file__).parent / "data" / "builtin.asf").read_text().splitlines()
    where = {k: i for i, k in reversed(list(enumerate(text)))}  # first line of each text
    femur_length = next(
        i for i, t in enumerate(text) if t.strip().startswith("length") and i > where["    name lfemur"]
    )
    end_of_femur = next(i for i in range(femur_length, len(text)) if text[i].strip() == "end")
    hierarchy = text.index("    lfemur ltibia")
    cases = [
        (femur_length, "    length forty", femur_length + 1, r"bone length: expected 1 numbers"),
        (femur_length, "    axis 0 0 0 XXY", femur_length + 1, r"bone axis"),
        (end_of_femur, "", end_of_femur + 2, r"'begin' inside the bone block"),
        (hierarchy, "    lfemur lshin", hierarchy + 1, r"child 'lshin' is not a bone"),
        (hierarchy, "    ltibia lfemur", hierarchy + 1, r"'lfemur' already has parent"),
        (hierarchy, "", None, None),  # ltibia then has no parent: error at its block
    ]
    path = tmp_path / "bad.asf"
    for index, replacement, line, match in cases:
        broken = list(text)
        broken[index] = replacement
        path.write_text("\n".join(broken))
        if match is None:
            begin_line = broken.index("    name ltibia") - 1  # 'begin', 'id 3', 'name ltibia'; 1-based
            _raises_at(path, begin_line, r"bone 'ltibia' has no parent", lambda: mocap.read_asf(path))
        else:
            _raises_at(path, line, match, lambda: mocap.read_asf(path))
    path.write_text("\n".join(t for t in text if not t.startswith(":root")))
    with pytest.raises(ParseError, match=r"bad.asf: .*order|missing section ':root'"):
        mocap.read_asf(path)
    with pytest.raises(ParseError, match="cannot read file"):
        mocap.read_asf(tmp_path / "absent.asf")


# ----------------------------------------------------------------------------------------------
# Built-in data


def test_builtin_skeleton_is_an_adult_with_cmu_names(cmu_dir):
    skeleton = builtin.builtin_skeleton()
    cmu = mocap.read_asf(cmu_dir / "13" / "13.asf")
    assert skeleton.bone_names == cmu.bone_names
    assert [b.parent for b in skeleton.bones] == [b.parent for b in cmu.bones]
    assert [b.dof for b in skeleton.bones] == [b.dof for b in cmu.bones]
    rest, names = mocap.rest_positions(skeleton)
    p = dict(zip(names, rest))
    assert p["head"][2] == pytest.approx(1.75, abs=0.01)
    assert min(p[n][2] for n in FOOT_POINTS) == pytest.approx(builtin.SOLE_CLEARANCE, abs=1e-3)
    assert p["lhipjoint"][0] > 0 > p["rhipjoint"][0]  # left is +x; faces -y
    assert p["ltoes"][1] < p["ltibia"][1]


def test_builtin_walk_is_plausible():
    skeleton = builtin.builtin_skeleton()
    motion = builtin.builtin_motion(seconds=4.0, fps=120.0)
    assert motion.n_frames == 480 and motion.frame_rate == 120.0
    positions, names = mocap.forward_kinematics(skeleton, motion)
    index = {n: i for i, n in enumerate(names)}
    for bone in skeleton.bones:
        lengths = np.linalg.norm(positions[:, index[bone.name]] - positions[:, index[bone.parent]], axis=-1)
        np.testing.assert_allclose(lengths, bone.length, atol=BONE_LENGTH_TOL)
    feet = positions[:, [index[n] for n in FOOT_POINTS], 2]
    # One foot is always on the floor and none goes through it; swing feet lift less than 30 cm.
    # The sole is the ball, the toe tip, or at heel strike the ankle less its standing height above the ball.
    rest, _ = mocap.rest_positions(skeleton)
    heels = [
        positions[:, index[f"{s}tibia"], 2] - (rest[index[f"{s}tibia"], 2] - rest[index[f"{s}foot"], 2]) for s in "lr"
    ]
    sole = np.min([*heels, *feet.T], axis=0)
    np.testing.assert_allclose(sole, builtin.SOLE_CLEARANCE, atol=1e-9)
    assert (
        feet.min() > builtin.SOLE_CLEARANCE - 1e-9 and np.mean(feet.min(axis=1) < builtin.SOLE_CLEARANCE + 0.005) > 0.8
    )
    assert feet.max() < 0.30
    # Straight ahead (-y) at 1.3 m/s, passing the origin half-way; the pelvis stays ~1 m up.
    root = positions[:, 0]
    speed = -(root[-1, 1] - root[0, 1]) / (4.0 - 1 / 120)
    assert speed == pytest.approx(builtin.WALK_SPEED, rel=1e-6)
    assert abs(root[240, 1]) < 0.01 and np.abs(root[:, 0]).max() < 0.05
    assert 0.85 < root[:, 2].min() and root[:, 2].max() < 1.01
    assert positions[:, index["head"], 2].min() > 1.6
    # The legs alternate and the arms swing against them: left hand forward when the left foot is behind.
    lead = positions[:, index["lfoot"], 1] - positions[:, index["rfoot"], 1]
    swing = positions[:, index["lhand"], 1] - positions[:, index["rhand"], 1]
    assert lead.max() > 0.4 and lead.min() < -0.4
    assert np.corrcoef(lead, swing)[0, 1] < -0.8
