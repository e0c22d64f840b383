"""Bad input gives the package's own error, whose message names the argument or the file and line,
what was expected and what was received.

Cameras and rigs (NaN/inf, singular K, non-rotation R, cameras behind the capture area, mixed image
sizes), grid specs, truncated and inconsistent ASF/AMC/BVH files (small hand-written ones and cuts of
the real CMU files), silhouette masks, and experiment configs.

The test session checks annotations at run time (tests/conftest.py); a user's session does not.
Inputs that break an annotation (a width of ``640.5``, a shape of two numbers) would be stopped by
that checker before the package's own validation runs, so those cases run with the checker switched
off (the ``unchecked`` fixture): what a user sees.
"""

from __future__ import annotations

import contextlib
import re
import shutil
from pathlib import Path

import jaxtyping
import numpy as np
import pytest
from PIL import Image

from jaxskel import calib, camera, config, estimate_cli, grid, mocap
from jaxskel.errors import ConfigError, InputError, JaxskelError, ParseError

INFOMCV = "infomcv_voxel_4cam"
INFOMCV_SIZE = (644, 486)  # (width, height) of the real data's images


@pytest.fixture
def unchecked():
    """Runtime annotation checks off, as in a user's session (see the module docstring)."""
    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    yield
    jaxtyping.config.update("jaxtyping_disable", before)


@contextlib.contextmanager
def raises(kind, *fragments):
    """``pytest.raises(kind)`` that also checks that the message holds every fragment (plain text)."""
    assert issubclass(kind, JaxskelError)
    with pytest.raises(kind) as info:
        yield info
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in the message {message!r}"


def line_of(text: str, fragment: str, after: int = 0) -> int:
    """1-based number of the first line (after line ``after``) containing ``fragment``."""
    for number, line in enumerate(text.splitlines(), 1):
        if number > after and fragment in line:
            return number
    raise AssertionError(f"{fragment!r} not in the text")


# ----------------------------------------------------------------------------------------------
# Cameras and rigs

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
T = np.array([0.0, 0.0, 5.0])


def make_camera(**overrides):
    fields = dict(K=K, R=np.eye(3), t=T, width=640, height=480, dist=np.zeros(5), name="c")
    fields.update(overrides)
    return camera.Camera(**fields)


@pytest.mark.parametrize("field", ["K", "R", "t", "dist"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_camera_with_non_finite_values_names_the_field(field, bad):
    value = np.array({"K": K, "R": np.eye(3), "t": T, "dist": np.zeros(5)}[field], dtype=float)
    value.flat[0] = bad
    with raises(InputError, f"Camera 'c'.{field}:", "expected finite values", str(float(bad))):
        make_camera(**{field: value})


@pytest.mark.parametrize(
    "bad_K",
    [
        np.zeros((3, 3)),
        np.diag([500.0, 0.0, 1.0]),  # fy = 0
        np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 0]]),  # last row zero
        np.array([[500.0, 0, 320], [1000.0, 0, 640], [0, 0, 1]]),  # rows 1 and 2 dependent
    ],
)
def test_singular_camera_matrix(bad_K):
    with raises(InputError, "Camera 'c'.K:", "expected an invertible camera matrix", "got [["):
        make_camera(K=bad_K)


@pytest.mark.parametrize(
    "bad_R",
    [
        2 * np.eye(3),  # scaled
        np.diag([1.0, 1.0, -1.0]),  # a reflection: orthonormal, det -1
        np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]),  # shear
        np.zeros((3, 3)),
    ],
)
def test_non_rotation_R(bad_R):
    with raises(InputError, "Camera 'c'.R:", "expected a rotation matrix (orthonormal, det +1)", "got [["):
        make_camera(R=bad_R)


@pytest.mark.parametrize(
    "field, value, shape",
    [("K", np.eye(4), "(3, 3)"), ("R", np.eye(2), "(3, 3)"), ("t", np.zeros(4), "(3,)"), ("dist", np.zeros(4), "(5,)")],
)
def test_camera_array_of_the_wrong_shape(field, value, shape):
    with raises(InputError, f"Camera 'c'.{field}: expected shape {shape}, got {value.shape}"):
        make_camera(**{field: value})


@pytest.mark.parametrize("value", [0, -640, 640.5, float("inf"), float("nan"), "640x", True])
def test_camera_image_size_must_be_a_positive_integer(unchecked, value):
    with raises(InputError, "Camera 'c'.width:", "expected a positive integer number of pixels", f"got {value!r}"):
        make_camera(width=value)


def test_look_at_camera_arguments():
    with raises(InputError, "look_at_camera('c').width: expected a positive integer number of pixels, got 0"):
        camera.look_at_camera((3, 0, 1), (0, 0, 1), width=0, name="c")
    with raises(InputError, "look_at_camera('c'): expected the target in front of the camera, got target == center"):
        camera.look_at_camera((0, 0, 1), (0, 0, 1), name="c")
    assert camera.look_at_camera((3, 0, 1), (0, 0, 1), dist=(-0.1, 0, 0, 0, 0)).dist[0] == -0.1


def test_look_at_camera_dist_must_be_numbers(unchecked):
    # (beartype checks one random item of a sequence: the hook would catch 'k1' only sometimes)
    with raises(InputError, "look_at_camera('c').dist: expected five numbers", "'k1'"):
        camera.look_at_camera((3, 0, 1), (0, 0, 1), dist=("k1", 0, 0, 0, 0), name="c")


def test_camera_arrays_must_be_numbers(unchecked):
    with raises(InputError, "Camera 'c'.K: expected an array of numbers of shape (3, 3)", "'a'"):
        make_camera(K=[["a", 0, 0], [0, 1, 0], [0, 0, 1]])


def test_check_in_front_names_every_camera_behind_and_its_depth():
    rig = camera.ring_rig(n_cameras=4)
    camera.check_in_front(rig, (0.0, 0.0, 1.0))
    far = 3 * rig.centers[0]  # beyond camera 0, seen from the centre: behind it (and maybe others)
    behind = [c.name for c in rig.cameras if (c.R @ far + c.t)[2] <= 0]
    assert "cam0" in behind
    with raises(InputError, "expected the capture area", "in front of the camera, got it behind", "depth -") as info:
        camera.check_in_front(rig, far)
    for name in rig.names:
        assert (f"'{name}'" in str(info.value)) == (name in behind), str(info.value)
    with raises(InputError, "check_in_front.point", "expected three finite numbers", "nan"):
        camera.check_in_front(rig, (np.nan, 0.0, 1.0))


def _copy_calibrations(silhouettes_dir, target: Path) -> Path:
    for config_xml in sorted((silhouettes_dir / INFOMCV).glob("cam*/config.xml")):
        (target / config_xml.parent.name).mkdir(parents=True)
        shutil.copy(config_xml, target / config_xml.parent.name / "config.xml")
    return target


def test_opencv_rig_with_a_camera_behind_the_capture_area(silhouettes_dir, tmp_path):
    folder = _copy_calibrations(silhouettes_dir, tmp_path / "rig")
    rig = calib.load_opencv_rig(folder, image_size=INFOMCV_SIZE)
    # A capture centre beyond camera 2 (seen from the rig's middle) is behind camera 2.
    beyond = rig.centers[1] + 2.0 * (rig.centers[1] - rig.centers.mean(axis=0))
    behind = [c.name for c in rig.cameras if (c.R @ beyond + c.t)[2] <= 0]
    assert "cam2" in behind
    with raises(
        InputError, "'cam2' (depth -", "in front of the camera, got it behind", f"{folder}/<camera>/config.xml"
    ) as info:
        calib.load_opencv_rig(folder, image_size=INFOMCV_SIZE, capture_center=beyond)
    assert all((f"'{name}' (depth" in str(info.value)) == (name in behind) for name in rig.names), str(info.value)


def test_rig_with_mixed_image_sizes_names_the_cameras(tmp_path):
    a = camera.look_at_camera((3, 0, 1), (0, 0, 1), width=640, height=480, name="a")
    b = camera.look_at_camera((-3, 0, 1), (0, 0, 1), width=800, height=600, name="b")
    c = camera.look_at_camera((0, 3, 1), (0, 0, 1), width=640, height=480, name="c")
    with raises(InputError, "Rig.cameras: expected one image size", "640x480 for 'a', 'c'", "800x600 for 'b'"):
        camera.Rig((a, b, c))
    # the same rig in a file: the error names the line of the odd camera's width
    path = calib.save_rig(camera.Rig((a, c)), tmp_path / "rig.yaml")
    text = path.read_text()
    second = line_of(text, "name: c")
    path.write_text(
        "\n".join(
            line.replace("width: 640", "width: 800") if n > second else line
            for n, line in enumerate(text.splitlines(), 1)
        )
        + "\n"
    )
    with raises(
        ParseError, f"{path}:{line_of(text, 'width', after=second)}:", "expected one image size", "800x480 for 'c'"
    ):
        calib.load_rig(path)


def test_rig_needs_cameras(unchecked):
    with raises(InputError, "Rig.cameras: expected at least one camera, got none"):
        camera.Rig(())
    with raises(InputError, "Rig.cameras[1]: expected a Camera, got str"):
        camera.Rig((make_camera(), "cam2"))


def _rig_file(tmp_path) -> tuple[Path, str]:
    rig = camera.Rig(
        (camera.look_at_camera((3, 0, 1), (0, 0, 1), name="a"), camera.look_at_camera((-3, 0, 1), (0, 0, 1), name="b"))
    )
    path = calib.save_rig(rig, tmp_path / "rig.yaml")
    return path, path.read_text()


def _replace_in_camera(text: str, camera_name: str, old: str, new: str) -> tuple[str, int]:
    """``text`` with the first ``old`` after camera ``camera_name``'s entry replaced; and its line."""
    start = line_of(text, f"name: {camera_name}")
    line = line_of(text, old, after=start - 1)
    lines = text.splitlines()
    lines[line - 1] = lines[line - 1].replace(old, new, 1)
    return "\n".join(lines) + "\n", line


@pytest.mark.parametrize(
    "old, new, fragments",
    [
        ("t: [0.0", "t: [.nan", ["cameras[1]: Camera 'b'.t: expected finite values", "nan"]),
        ("t: [", "t: [1.0, ", ["cameras[1]: Camera 'b'.t: expected shape (3,), got (4,)"]),
        ("dist: [0.0", "dist: [.inf", ["cameras[1]: Camera 'b'.dist: expected finite values", "inf"]),
        ("- [0.0, 0.0, 1.0]", "- [0.0, 0.0, 0.0]", ["cameras[1]: Camera 'b'.K: expected an invertible camera matrix"]),
        ("width: 640", "width: .inf", ["cameras[1].width: expected a positive integer number of pixels, got inf"]),
        (
            "height: 480",
            "height: 480.5",
            ["cameras[1].height: expected a positive integer number of pixels, got 480.5"],
        ),
        ("t: [", "t: [x, ", ["cameras[1].t: expected an array of numbers, got ['x'"]),
    ],
)
def test_rig_yaml_values_name_file_line_and_key(tmp_path, old, new, fragments):
    path, text = _rig_file(tmp_path)
    broken, line = _replace_in_camera(text, "b", old, new)
    if old.startswith("- ["):  # the K row: the error points at the key 'K' above it
        line = line_of(text, "K:", after=line_of(text, "name: b"))
    path.write_text(broken)
    with raises(ParseError, f"{path}:{line}: ", *fragments):
        calib.load_rig(path)


def test_rig_yaml_non_rotation(tmp_path):
    path, text = _rig_file(tmp_path)
    start = line_of(text, "name: b")
    R_line = line_of(text, "R:", after=start)
    lines = text.splitlines()
    lines[R_line] = lines[R_line].replace("0.0, -1.0, 0.0", "0.0, -2.0, 0.0")  # first row of R, doubled
    path.write_text("\n".join(lines) + "\n")
    with raises(ParseError, f"{path}:{R_line}: ", "Camera 'b'.R: expected a rotation matrix"):
        calib.load_rig(path)


def test_rig_yaml_structure(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("format: jaxskel-rig\nversion: 1\ncameras:\n  - name: a\n    width: 10\n")
    with raises(ParseError, f"{path}:4: cameras[0]: missing key(s) ['height', 'K', 'R', 't']"):
        calib.load_rig(path)
    path.write_text("format: jaxskel-rig\nversion: 2\ncameras: []\n")
    with raises(ParseError, f"{path}:2: expected version 1, got 2"):
        calib.load_rig(path)
    path.write_text("format: something-else\n")
    with raises(ParseError, f"{path}:1: expected a mapping with format: jaxskel-rig", "'something-else'"):
        calib.load_rig(path)
    path.write_text("format: jaxskel-rig\nversion: 1\ncameras: [\n")
    with raises(ParseError, f"{path}:4: invalid YAML"):
        calib.load_rig(path)
    path.write_bytes(b"format: jaxskel-rig\nversion: 1\ncameras: \xff\n")
    with raises(ParseError, f"{path}:3: expected UTF-8 text, got the byte 0xff"):
        calib.load_rig(path)
    with raises(ParseError, f"{tmp_path / 'nowhere.yaml'}: cannot read the rig file"):
        calib.load_rig(tmp_path / "nowhere.yaml")


def _calibration(silhouettes_dir, tmp_path) -> tuple[Path, str]:
    path = tmp_path / "camX" / "config.xml"
    path.parent.mkdir(parents=True)
    shutil.copy(silhouettes_dir / INFOMCV / "cam1" / "config.xml", path)
    return path, path.read_text()


def test_opencv_xml_singular_matrix_and_non_rotation_name_the_node(silhouettes_dir, tmp_path):
    path, text = _calibration(silhouettes_dir, tmp_path)
    path.write_text(text.replace("4.90756439e+02 0. 3.34690674e+02", "0. 0. 3.34690674e+02"))
    with raises(
        ParseError,
        f"{path}:{line_of(text, '<CameraMatrix')}: ",
        "Camera 'camX'.K: expected an invertible camera matrix",
    ):
        calib.load_opencv_camera(path, image_size=INFOMCV_SIZE)
    rotation = re.search(r"<Rotation.*?</Rotation>", text, re.S).group(0)
    matrix = (
        '<Rotation type_id="opencv-matrix">\n  <rows>3</rows>\n  <cols>3</cols>\n  <dt>d</dt>\n'
        "  <data>1. 0. 0. 0. 1. 0. 0. 0. -1.</data></Rotation>"
    )  # a reflection
    path.write_text(text.replace(rotation, matrix))
    with raises(ParseError, f"{path}:{line_of(text, '<Rotation')}: ", "Camera 'camX'.R: expected a rotation matrix"):
        calib.load_opencv_camera(path, image_size=INFOMCV_SIZE)


@pytest.mark.parametrize(
    "old, new, node, fragments",
    [
        ("2.8902691777857865e+02", "nan", "<Translation", ["<Translation>: expected finite numbers"]),
        (
            "<rows>3</rows>\n  <cols>3</cols>",
            "<rows>-3</rows>\n  <cols>-3</cols>",
            "<CameraMatrix",
            ["expected positive <rows> and <cols>, got -3x-3"],
        ),
        (
            "<rows>3</rows>\n  <cols>3</cols>",
            "<rows>2</rows>\n  <cols>3</cols>",
            "<CameraMatrix",
            ["expected 2x3 = 6 numbers, got 9"],
        ),
        ("3.34690674e+02 0.", "3.34690674e+02 zero", "<CameraMatrix", ["<CameraMatrix>: expected numbers", "zero"]),
        (
            "-1.3729877816020433e+00 4.9613357894194315e-01",
            "1e308 1e308",
            "<Rotation",
            ["<Rotation>: ", "expected a rotation vector of finite length"],
        ),
        (
            "</opencv_storage>",
            "<image_width>644.5</image_width><image_height>486</image_height></opencv_storage>",
            "<image_width",
            ["<image_width>: expected an image size in pixels", "'644.5'"],
        ),
        (
            "</opencv_storage>",
            "<image_width>1e400</image_width><image_height>486</image_height></opencv_storage>",
            "<image_width",
            ["<image_width>: expected an image size in pixels", "'1e400'"],
        ),
    ],
)
def test_opencv_xml_bad_nodes_name_file_and_line(silhouettes_dir, tmp_path, old, new, node, fragments):
    path, text = _calibration(silhouettes_dir, tmp_path)
    assert old in text
    broken = text.replace(old, new, 1)
    path.write_text(broken)
    with raises(ParseError, f"{path}:{line_of(broken, node)}: ", *fragments):
        calib.load_opencv_camera(path, image_size=None if "image_width" in new else INFOMCV_SIZE)


def test_opencv_xml_not_utf8_or_not_xml(silhouettes_dir, tmp_path):
    path, text = _calibration(silhouettes_dir, tmp_path)
    path.write_bytes(text.encode().replace(b"<dt>d</dt>", b"<dt>\xe9</dt>", 1))
    with raises(ParseError, f"{path}:{line_of(text, '<dt>d</dt>')}: expected UTF-8 text, got the byte 0xe9"):
        calib.load_opencv_camera(path, image_size=INFOMCV_SIZE)
    path.write_text(text[: len(text) // 2])
    with raises(ParseError, f"{path}:", "invalid XML"):
        calib.load_opencv_camera(path, image_size=INFOMCV_SIZE)


# ----------------------------------------------------------------------------------------------
# Grid specs


@pytest.mark.parametrize(
    "kwargs, field, expected",
    [
        (dict(shape=(0, 96, 128)), "shape", "three positive integers"),
        (dict(shape=(96, -96, 128)), "shape", "three positive integers"),
        (dict(voxel_size=0.0), "voxel_size", "a positive finite number of metres"),
        (dict(voxel_size=-0.015), "voxel_size", "a positive finite number of metres"),
        (dict(voxel_size=float("nan")), "voxel_size", "a positive finite number of metres"),
        (dict(voxel_size=float("inf")), "voxel_size", "a positive finite number of metres"),
        (dict(origin=(0.0, 0.0, float("inf"))), "origin", "three finite numbers of metres"),
    ],
)
def test_grid_spec_non_positive_or_non_finite(kwargs, field, expected):
    (value,) = kwargs.values()
    with raises(InputError, f"GridSpec.{field}: expected {expected}, got {value!r}"):
        grid.GridSpec(**kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(shape=(96, 96)), "shape"),
        (dict(shape=(96, 96, 128, 1)), "shape"),
        (dict(shape=(96.5, 96, 128)), "shape"),
        (dict(shape=(96, 96, None)), "shape"),
        (dict(shape="96x96x128"), "shape"),
        (dict(shape=96), "shape"),
        (dict(shape=(True, 96, 128)), "shape"),
        (dict(voxel_size="0.015"), "voxel_size"),
        (dict(voxel_size=True), "voxel_size"),
        (dict(origin=(0.0, 0.0)), "origin"),
        (dict(origin="abc"), "origin"),
        (dict(origin=0.0), "origin"),
    ],
)
def test_grid_spec_wrong_shapes_and_types(unchecked, kwargs, field):
    (value,) = kwargs.values()
    with raises(InputError, f"GridSpec.{field}: expected", f"got {value!r}"):
        grid.GridSpec(**kwargs)


def test_grid_spec_accepts_numpy_numbers(unchecked):
    spec = grid.GridSpec(shape=(np.int64(4), 5, 6), voxel_size=np.float32(0.02), origin=np.zeros(3))
    assert spec.shape == (4, 5, 6) and isinstance(spec.voxel_size, float) and spec.origin == (0.0, 0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# ASF / AMC / BVH: small hand-written files

ASF = """# a two-bone skeleton
:version 1.10
:name test
:units
  mass 1.0
  length 1.0
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name thigh
     direction 0 -1 0
     length 10
     axis 0 0 0 XYZ
    dof rx ry rz
    limits (-160.0 20.0)
           (-70.0 70.0)
           (-60.0 70.0)
  end
  begin
     id 2
     name shin
     direction 0 -1 0
     length 10
     axis 0 0 0 XYZ
    dof rx
    limits (-10.0 170.0)
  end
:hierarchy
  begin
    root thigh
    thigh shin
  end
"""

AMC = """:FULLY-SPECIFIED
:DEGREES
1
root 0 30 0 0 0 0
thigh 10 0 0
shin 20
2
root 0 30 0 0 0 5
thigh 11 0 0
shin 21
3
root 0 30 0 0 0 10
thigh 12 0 0
shin 22
"""


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture
def skeleton(tmp_path):
    return mocap.read_asf(_write(tmp_path / "test.asf", ASF))


def test_the_small_files_are_valid(tmp_path, skeleton):
    # so that every error below comes from its edit alone
    assert skeleton.bone_names == ("thigh", "shin") and skeleton.bone("shin").dof == ("rx",)
    motion = mocap.read_amc(_write(tmp_path / "test.amc", AMC), skeleton)
    np.testing.assert_array_equal(motion.bone_values("shin")[:, 0], [20, 21, 22])
    assert mocap.read_bvh(_write(tmp_path / "test.bvh", BVH)).n_frames == 3


def _cut_lines(text: str, n: int) -> str:
    return "\n".join(text.splitlines()[:n]) + "\n"


def _eof_line(text: str) -> int:
    # the readers count the position after the last line break as a line of its own
    return len(text.split("\n"))


THIGH_BEGIN = line_of(ASF, "begin", after=line_of(ASF, ":bonedata"))
SHIN_BEGIN = line_of(ASF, "begin", after=line_of(ASF, "name thigh"))


@pytest.mark.parametrize(
    "cut_after, line, fragment",
    [
        (
            line_of(ASF, "name shin"),
            _eof_line(_cut_lines(ASF, line_of(ASF, "name shin"))),
            f"bone block opened at line {SHIN_BEGIN} has no 'end'",
        ),
        (line_of(ASF, ":hierarchy") - 1, THIGH_BEGIN, "bone 'thigh' has no parent in :hierarchy"),
        (
            line_of(ASF, ":bonedata"),
            _eof_line(_cut_lines(ASF, line_of(ASF, ":bonedata"))),
            "expected bone blocks ('begin' ... 'end') in :bonedata, got none",
        ),
        (line_of(ASF, "order") - 1, None, "missing section ':bonedata'"),
        (0, None, "missing section ':root'"),
    ],
)
def test_truncated_asf(tmp_path, cut_after, line, fragment):
    path = _write(tmp_path / "cut.asf", _cut_lines(ASF, cut_after))
    with raises(ParseError, f"{path}:{line}: " if line is not None else f"{path}: ", fragment):
        mocap.read_asf(path)


def _shin(old: str, new: str) -> str:
    """ASF with ``old`` replaced by ``new`` in the shin's bone block only."""
    at = ASF.index("name shin")
    assert old in ASF[at:]
    return ASF[:at] + ASF[at:].replace(old, new, 1)


MARK = "  # <<"  # a comment the readers ignore, marking the line the error must name


@pytest.mark.parametrize(
    "broken, fragment",
    [
        (
            ASF.replace("name shin", "name thigh" + MARK),
            f"bone name: expected a unique name, got 'thigh', already the bone block opened at line {THIGH_BEGIN}",
        ),
        (ASF.replace("name shin", "name root" + MARK), "bone name: expected a unique name, got 'root'"),
        (_shin("dof rx\n", "dof rx rx" + MARK + "\n"), "bone dof: expected distinct rotations among rx ry rz"),
        (_shin("dof rx\n", "dof rx tx" + MARK + "\n"), "translation and length dofs are not supported"),
        (
            _shin("dof rx\n    limits (-10.0 170.0)", "dof rx" + MARK + "\n    limits (-10.0 170.0) (0 1)"),
            "bone 'shin': 2 limits for 1 dofs",
        ),
        (_shin("limits (-10.0 170.0)", "limits (-10.0 170.0" + MARK), "limits: expected '(min max)' pairs"),
        (_shin("direction 0 -1 0", "direction 0 0 0" + MARK), "bone 'shin': direction is the zero vector"),
        (_shin("direction 0 -1 0", "direction 0 -1" + MARK), "bone direction: expected 3 numbers, got 2"),
        (_shin("length 10", "length ten" + MARK), "bone length: expected 1 numbers, got 'ten'"),
        (_shin("length 10", "length -10" + MARK), "bone 'shin': expected a length >= 0, got -10"),
        (_shin("length 10", "length 1e999" + MARK), "bone length: expected finite numbers, got '1e999'"),
        (_shin("axis 0 0 0 XYZ", "axis 0 0 0 XXZ" + MARK), "bone axis: expected three angles and an order like XYZ"),
        (
            ASF.replace("  end\n  begin", "  begin" + MARK, 1),
            f"'begin' inside the bone block opened at line {THIGH_BEGIN} (missing 'end')",
        ),
        (
            ASF.replace("  end\n:hierarchy", ":hierarchy" + MARK),
            f"bone block opened at line {SHIN_BEGIN} has no 'end' before :hierarchy",
        ),
        (ASF.replace("    thigh shin", "    thigh calf" + MARK), "hierarchy: child 'calf' is not a bone of :bonedata"),
        (ASF.replace("    thigh shin", "    shin thigh" + MARK), "hierarchy: bone 'thigh' already has parent 'root'"),
        (ASF.replace("    thigh shin", "    calf shin" + MARK), "hierarchy: parent 'calf' is not a bone of :bonedata"),
        (
            ASF.replace("   order TX TY TZ RX RY RZ", "   order TX TY TZ RX RY RW" + MARK),
            "root order: expected distinct channels among TX TY TZ RX RY RZ",
        ),
        (ASF.replace("   axis XYZ", "   axis XYW" + MARK), "root axis: expected an order like XYZ, got 'XYW'"),
        (ASF.replace("   position 0 0 0", "   position 0 0 nan" + MARK), "root position: expected finite numbers"),
        (ASF.replace("  length 1.0", "  length 0" + MARK, 1), "units length: expected a positive number, got 0"),
        (ASF.replace("  angle deg", "  angle grad" + MARK), "units angle: expected 'deg' or 'rad', got 'grad'"),
    ],
)
def test_inconsistent_asf(tmp_path, broken, fragment):
    path = _write(tmp_path / "bad.asf", broken)
    with raises(ParseError, f"{path}:{line_of(broken, MARK)}: ", fragment):
        mocap.read_asf(path)


def test_inconsistent_asf_without_a_line(tmp_path):
    path = _write(tmp_path / "bad.asf", ASF.replace("   order TX TY TZ RX RY RZ\n", ""))
    with raises(ParseError, f"{path}: root: missing 'order'"):
        mocap.read_asf(path)
    # shin and thigh parent each other: neither reaches the root
    path.write_text(ASF.replace("    root thigh\n    thigh shin", "    shin thigh\n    thigh shin"))
    with raises(ParseError, f"{path}: ", "are not connected to the root (a cycle?)", "'shin'", "'thigh'"):
        mocap.read_asf(path)


# AMC's lines: 3 = frame 1, 7 = frame 2 (8 root, 9 thigh, 10 shin), 11 = frame 3.
@pytest.mark.parametrize(
    "broken, line, fragment",
    [
        (_cut_lines(AMC, 9), 7, "truncated file? frame 2 lacks bone(s) shin"),
        (AMC[: AMC.index("thigh 11") + 8], 9, "bone 'thigh': expected 3 values (rx ry rz), got 1"),
        (AMC.replace("\n3\n", "\n4\n"), 11, "frame number 4 follows frame 2 (expected 3)"),
        (AMC.replace("thigh 11 0 0", "calf 11 0 0"), 9, "bone 'calf' is not in the skeleton"),
        (AMC.replace("shin 21", "shin 21 0"), 10, "bone 'shin': expected 1 values (rx), got 2"),
        (AMC.replace("shin 21", "thigh 1 2 3"), 10, "bone 'thigh' appears twice in frame 2"),
        (AMC.replace("shin 21", "shin nan"), 10, "bone 'shin': expected finite numbers, got 'nan'"),
        (AMC.replace("shin 21", "shin 1e999"), 10, "bone 'shin': expected finite numbers, got '1e999'"),
        (AMC.replace("shin 21", "shin twenty"), 10, "bone 'shin': expected finite numbers, got 'twenty'"),
        (AMC.replace("\n1\n", "\n²\n"), 3, "expected a frame number, got '²'"),  # isdigit() but not int()
        (AMC.replace("\n1\n", "\n" + "9" * 30 + "\n"), 3, "frame number: expected at most 18 digits"),
        (AMC.replace(":DEGREES\n", ""), 2, "missing ':DEGREES' (or ':RADIANS') header before the first frame"),
        (AMC.replace("1\nroot", "root", 1), 3, "expected a frame number, got 'root 0 30 0 0 0 0'"),
    ],
)
def test_truncated_or_inconsistent_amc(tmp_path, skeleton, broken, line, fragment):
    path = _write(tmp_path / "bad.amc", broken)
    with raises(ParseError, f"{path}:{line}: ", fragment):
        mocap.read_amc(path, skeleton)


def test_amc_without_frames(tmp_path, skeleton):
    path = _write(tmp_path / "empty.amc", ":FULLY-SPECIFIED\n:DEGREES\n")
    with raises(ParseError, f"{path}:", "no frames after the header"):
        mocap.read_amc(path, skeleton)
    path.write_bytes(b"")
    with raises(ParseError, f"{path}", "missing ':DEGREES'"):
        mocap.read_amc(path, skeleton)
    with raises(ParseError, f"{tmp_path / 'none.amc'}: cannot read file"):
        mocap.read_amc(tmp_path / "none.amc", skeleton)


BVH = (Path(__file__).parent / "data" / "two_bone.bvh").read_text()  # the one of test_mocap.py


def _deep_bvh(depth: int) -> str:
    joints = "".join(f"JOINT j{k}\n{{\nOFFSET 0 1 0\n" for k in range(depth))
    return (
        "HIERARCHY\nROOT hips\n{\nOFFSET 0 0 0\nCHANNELS 1 Xposition\n"
        + joints
        + "}\n" * depth
        + "}\nMOTION\nFrames: 1\nFrame Time: 0.1\n0\n"
    )


# BVH's lines: 2 ROOT, 6 JOINT knee, 8 its OFFSET, 9 its CHANNELS, 10 End Site, 17 Frames, 18 Frame
# Time, 19-21 the frames.
@pytest.mark.parametrize(
    "broken, line, fragment",
    [
        (_cut_lines(BVH, 10), 11, "unexpected end of file, expected '{'"),
        (_cut_lines(BVH, 18), 18, "'Frames: 3' but 0 frame lines"),
        (_cut_lines(BVH, 20), 20, "'Frames: 3' but 2 frame lines"),
        (BVH[: BVH.index("10 100 0 90") + 8], 21, "frame line: expected 9 values, got 3"),
        (BVH.replace("10 100 0 90 0 0 0 0 0", "10 100 0 90 0 0 0 nan 0"), 21, "frame line: expected finite numbers"),
        (BVH.replace("10 100 0 90 0 0 0 0 0", "10 100 0 90 0 0 0 1e999 0"), 21, "frame line: expected finite numbers"),
        (
            BVH.replace("10 100 0 90 0 0 0 0 0", "10 100 0 90 0 0 0 x 0"),
            21,
            "frame line: expected numbers, got '10 100 0 90 0 0 0 x 0'",
        ),
        (
            BVH.replace("JOINT knee", "JOINT hips"),
            6,
            "joint name 'hips': expected unique joint names, got it again (first at line 2)",
        ),
        (BVH.replace("CHANNELS 3", "CHANNELS ³"), 9, "CHANNELS: expected a count, got '³'"),
        (BVH.replace("Frames: 3", "Frames: ³"), 17, "Frames: expected a frame count, got '³'"),
        (BVH.replace("Frame Time: 0.0083333", "Frame Time: -1"), 18, "Frame Time: expected > 0 s"),
        (BVH.replace("Frame Time: 0.0083333", "Frame Time: nan"), 18, "Frame Time: expected finite numbers"),
        (BVH.replace("OFFSET 0 -10 0\n    CHANNELS", "OFFSET 0 -1x 0\n    CHANNELS"), 8, "OFFSET: expected 3 numbers"),
        (BVH.replace("Yrotation\n    End", "Wrotation\n    End"), 9, "CHANNELS: expected names among"),
        (BVH.replace("    End Site", "    End Sight"), 10, "expected 'Site', got 'Sight'"),
        # joint j200 (line 6 + 3 * 200) is 201 levels deep
        (
            _deep_bvh(mocap.MAX_BVH_DEPTH + 5),
            6 + 3 * mocap.MAX_BVH_DEPTH,
            f"expected a hierarchy at most {mocap.MAX_BVH_DEPTH} joints deep",
        ),
    ],
)
def test_truncated_or_inconsistent_bvh(tmp_path, broken, line, fragment):
    path = _write(tmp_path / "bad.bvh", broken)
    with raises(ParseError, f"{path}:{line}: ", fragment):
        mocap.read_bvh(path)


# ----------------------------------------------------------------------------------------------
# Cuts of the real CMU files


def test_cmu_asf_cut_at_every_bone_block(cmu_dir, tmp_path):
    lines = (cmu_dir / "02" / "02.asf").read_bytes().split(b"\n")
    path = tmp_path / "02.asf"
    cuts = [k for k, line in enumerate(lines) if line.strip().startswith((b":", b"begin", b"end", b"name"))]
    errors = 0
    for k in cuts[:-1]:  # the last 'end' closes :hierarchy: that cut is the whole file
        # (the cut right after ':bonedata' used to parse as a skeleton without bones)
        path.write_bytes(b"\n".join(lines[: k + 1]))
        with pytest.raises(ParseError) as info:
            mocap.read_asf(path)
        error = info.value
        assert str(error).startswith(f"{path}") and error.problem, str(error)
        assert error.line is None or 1 <= error.line <= k + 2, str(error)  # k + 2: the end of the cut file
        errors += 1
    assert errors > 60  # 02.asf has 30 bones


def test_cmu_amc_cut_inside_a_frame_names_the_line(cmu_dir, tmp_path):
    skeleton = mocap.read_asf(cmu_dir / "02" / "02.asf")
    lines = (cmu_dir / "02" / "02_01.amc").read_bytes().split(b"\n")  # CRLF: each line keeps its \r
    path = tmp_path / "02_01.amc"
    frame5 = next(k for k, line in enumerate(lines) if line.strip() == b"5")
    cut = next(k for k in range(frame5, len(lines)) if lines[k].startswith(b"lhumerus"))
    # cut in the middle of frame 5's 'lhumerus' line: too few values on that line
    path.write_bytes(b"\n".join(lines[:cut]) + b"\n" + lines[cut][:12])
    with raises(ParseError, f"{path}:{cut + 1}: ", "bone 'lhumerus': expected 3 values (rx ry rz), got 1"):
        mocap.read_amc(path, skeleton)
    # cut after that line: frame 5 lacks its later bones
    path.write_bytes(b"\n".join(lines[: cut + 1]))
    with raises(ParseError, f"{path}:{frame5 + 1}: ", "truncated file? frame 5 lacks bone(s) ", "lradius"):
        mocap.read_amc(path, skeleton)
    # cut right before frame 5: four whole frames, equal to the full file's first four
    path.write_bytes(b"\n".join(lines[:frame5]))
    head = mocap.read_amc(path, skeleton)
    full = mocap.read_amc(cmu_dir / "02" / "02_01.amc", skeleton)
    assert head.n_frames == 4
    np.testing.assert_array_equal(head.values, full.values[:4])


def test_cmu_amc_for_the_wrong_skeleton(cmu_dir, tmp_path):
    # a skeleton that lacks a bone of the motion: the AMC names the bone, its line and the ASF
    text = (cmu_dir / "02" / "02.asf").read_text()
    path = tmp_path / "02.asf"
    path.write_text(text.replace("rthumb", "rpinky"))
    skeleton = mocap.read_asf(path)
    amc = cmu_dir / "02" / "02_01.amc"
    first = line_of(amc.read_text(), "rthumb")
    with raises(ParseError, f"{amc}:{first}: ", "bone 'rthumb' is not in the skeleton", str(path)):
        mocap.read_amc(amc, skeleton)


# ----------------------------------------------------------------------------------------------
# Silhouette masks


@pytest.fixture
def mask_setup(tmp_path):
    """A 2-camera rig YAML (8 x 6 images) and a folder of one all-foreground mask per camera."""
    rig = camera.Rig(
        tuple(
            camera.look_at_camera(c, (0, 0, 1), width=8, height=6, name=n)
            for n, c in (("a", (3, 0, 1)), ("b", (-3, 0, 1)))
        )
    )
    rig_path = calib.save_rig(rig, tmp_path / "rig.yaml")
    folder = tmp_path / "masks"
    for name in rig.names:
        (folder / name).mkdir(parents=True)
        Image.fromarray(np.full((6, 8), 255, np.uint8)).save(folder / name / "f0.png")
    rig = estimate_cli.load_rig_any(rig_path)
    frames, masks = estimate_cli.load_silhouette_folder(folder, rig)
    assert frames == ["frame0"] and masks.shape == (1, 2, 6, 8) and masks.all()
    return rig, folder


def test_unreadable_mask_images(mask_setup, tmp_path):
    rig, folder = mask_setup
    target = folder / "b" / "f0.png"
    good = target.read_bytes()
    big = tmp_path / "noise.png"
    Image.fromarray((np.random.default_rng(0).random((6, 8)) * 255).astype(np.uint8)).save(big)
    for content, fragment in [
        (b"", "unreadable image"),  # an empty file
        (b"not an image at all\n", "unreadable image"),
        (good[:8], "unreadable image"),  # the PNG signature alone
        (big.read_bytes()[: len(big.read_bytes()) // 2], "unreadable image"),  # cut in the pixel data
    ]:
        target.write_bytes(content)
        with raises(ParseError, f"{target}: {fragment}"):
            estimate_cli.load_silhouette_folder(folder, rig)
    with raises(ParseError, f"{tmp_path / 'none.png'}: unreadable image"):
        estimate_cli.read_mask(tmp_path / "none.png")
    with raises(ParseError, f"{folder}: unreadable image"):
        estimate_cli.read_mask(folder)


def test_mask_of_the_wrong_size(mask_setup):
    rig, folder = mask_setup
    target = folder / "a" / "f0.png"
    Image.fromarray(np.full((7, 8), 255, np.uint8)).save(target)
    with raises(InputError, f"{target}: expected a 8x6 mask (the rig's image size), got 8x7"):
        estimate_cli.load_silhouette_folder(folder, rig)


def test_mask_folders(mask_setup, tmp_path):
    rig, folder = mask_setup
    with raises(InputError, "--silhouettes: expected a folder", str(tmp_path / "elsewhere"), "not found"):
        estimate_cli.load_silhouette_folder(tmp_path / "elsewhere", rig)
    for stale in (folder / "b").iterdir():
        stale.unlink()
    with raises(InputError, f"--silhouettes: no mask images matching '*' in {folder / 'b'}"):
        estimate_cli.load_silhouette_folder(folder, rig)
    shutil.rmtree(folder / "b")
    with raises(InputError, f"--silhouettes: expected a sub-folder {folder / 'b'} for rig camera 'b'"):
        estimate_cli.load_silhouette_folder(folder, rig)
    (folder / "b").mkdir()
    for name in ("g0.png", "g1.png"):
        Image.fromarray(np.zeros((6, 8), np.uint8)).save(folder / "b" / name)
    Image.fromarray(np.zeros((6, 8), np.uint8)).save(folder / "a" / "f1.png")
    with raises(InputError, "--silhouettes: no frame name is present in every camera folder"):
        estimate_cli.load_silhouette_folder(folder, rig)
    with raises(InputError, "--rig: expected a rig YAML file or a folder", str(tmp_path / "none.yaml")):
        estimate_cli.load_rig_any(tmp_path / "none.yaml")


# ----------------------------------------------------------------------------------------------
# Experiment configs


def _config(tmp_path, text, name="c.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "text, key, line, fragment",
    [
        ("name: x\nnmae: y\n", "nmae", 2, "unknown key (known: carve, chest, data"),
        ("data:\n  source: cmu\n  sequnces: [13_29]\n", "data.sequnces", 3, "unknown key (known: builtin_seconds"),
        ("grid:\n  voxel_size: fifteen\n", "grid.voxel_size", 2, "expected a number, got 'fifteen'"),
        ("data:\n  frame_step: 1.5\n", "data.frame_step", 2, "expected an integer, got 1.5"),
        ("grid:\n  shape: [96, 96]\n", "grid.shape", 2, "expected a list of 3 values, got 2"),
        ("grid:\n  shape: [96, x, 128]\n", "grid.shape[1]", 2, "expected an integer, got 'x'"),
        ("data:\n  source: disk\n", "data.source", 2, "expected one of ['builtin', 'cmu'], got 'disk'"),
        ("data: 5\n", "data", 1, "expected a mapping for DataConfig, got int"),
        ("report_timing: yes please\n", "report_timing", 1, "expected true or false"),
        ("data:\n  sequences: 13_29\n", "data.sequences", 2, "expected a list, got '13_29'"),
        ("grid:\n  voxel_size: -0.015\n", "grid.voxel_size", 2, "expected a positive number of metres, got -0.015"),
        ("grid:\n  voxel_size: .nan\n", "grid.voxel_size", 2, "expected a positive number of metres, got nan"),
        ("grid:\n  shape: [96, 0, 128]\n", "grid.shape", 2, "expected three positive voxel counts"),
        (
            "grid:\n  fallback_shape: [128, 64, 144]\n",
            "grid.fallback_shape",
            2,
            "expected three voxel counts at least those of grid.shape (a larger grid), or null to carve on grid.shape "
            "alone, got (128, 64, 144)",
        ),
        ("rig:\n  n_cameras: 0\n", "rig.n_cameras", 2, "expected an integer >= 1, got 0"),
        ("rig:\n  fov_deg: 200\n", "rig.fov_deg", 2, "expected a field of view in (0, 180) degrees"),
        ("data:\n  frame_step: 0\n", "data.frame_step", 2, "expected an integer >= 1, got 0"),
        ("noise:\n  hole_rate: -1\n", "noise.hole_rate", 2, "expected a rate >= 0"),
        ("workers: 0\n", "workers", 1, "expected a number of worker processes >= 1"),
    ],
)
def test_config_errors_name_file_line_and_key(tmp_path, text, key, line, fragment):
    path = _config(tmp_path, text)
    with raises(ConfigError, f"{path}:{line}: key '{key}': {fragment}") as info:
        config.load_config(path)
    assert (info.value.path, info.value.line, info.value.key) == (str(path), line, key)


def test_a_grid_as_large_as_the_default_fallback_asks_for_a_larger_fallback_or_none(tmp_path):
    path = _config(tmp_path, "grid:\n  shape: [128, 128, 144]\n")
    with raises(
        ConfigError,
        f"{path}: key 'grid.fallback_shape': expected three voxel counts at least those of "
        "grid.shape (a larger grid), or null to carve on grid.shape alone, got (128, 128, 144)",
    ):
        config.load_config(path)
    assert config.load_config(path, ["grid.fallback_shape=null"]).grid.fallback_shape is None
    assert config.load_config(path, ["grid.fallback_shape=[160, 160, 160]"]).grid.fallback_shape == (160, 160, 160)


def test_pipeline_options_reject_a_fallback_grid_no_larger_than_the_grid():
    from jaxskel import pipeline

    for shape in ((96, 96, 128), (128, 128, 100), (0, 128, 144)):
        with raises(InputError, "fallback_grid_shape", "grid_shape (96, 96, 128)" if 0 not in shape else "shape"):
            pipeline.PipelineOptions(fallback_grid_shape=shape)
    assert pipeline.PipelineOptions(fallback_grid_shape=None).fallback_grid_shape is None
    assert pipeline.PipelineOptions(fallback_grid_shape=(100, 100, 130)).fallback_grid_shape == (100, 100, 130)


def test_config_error_in_an_extended_file_names_that_file(tmp_path):
    parent = _config(tmp_path, "name: base\ngrid:\n  voxel_size: 0.015\n  shap: [1, 2, 3]\n", "base.yaml")
    child = _config(tmp_path, "extends: base.yaml\nname: child\n")
    with raises(ConfigError, f"{parent}:4: key 'grid.shap': unknown key"):
        config.load_config(child)


def test_config_override_errors_name_the_key_without_a_line(tmp_path):
    path = _config(tmp_path, "grid:\n  voxel_size: 0.015\n")
    with raises(ConfigError, "--set grid.voxel_size=big: key 'grid.voxel_size': expected a number, got 'big'") as info:
        config.load_config(path, ["grid.voxel_size=big"])
    assert info.value.line is None  # the bad value came from --set, not from line 2
    with raises(ConfigError, f"{path}: override 'grid.voxel_size': expected key=value"):
        config.load_config(path, ["grid.voxel_size"])


def test_config_missing_unreadable_and_invalid_files(tmp_path):
    with raises(ConfigError, f"{tmp_path / 'none.yaml'}: file not found"):
        config.load_config(tmp_path / "none.yaml")
    child = _config(tmp_path, "name: x\nextends: base.yaml\n")
    with raises(ConfigError, f"{child}:2: key 'extends': {tmp_path / 'base.yaml'}: file not found"):
        config.load_config(child)
    cycle = _config(tmp_path, "extends: c.yaml\n")
    with raises(ConfigError, f"{cycle}: key 'extends': extends forms a cycle"):
        config.load_config(cycle)
    path = _config(tmp_path, "name: x\ndata: [\n")
    with raises(ConfigError, f"{path}:3: invalid YAML") as info:
        config.load_config(path)
    assert "\n" not in str(info.value)  # one line, for the CLI
    path.write_text("name: x\ndata:\n\tsource: cmu\n")
    with raises(ConfigError, f"{path}:3: invalid YAML", "'\\t'"):
        config.load_config(path)
    path.write_bytes(b"name: x\nrig:\n  file: caf\xe9.yaml\n")
    with raises(ConfigError, f"{path}:3: expected UTF-8 text, got the byte 0xe9"):
        config.load_config(path)
    path.write_text("- name: x\n")
    with raises(ConfigError, f"{path}: expected a mapping at the top level, got list"):
        config.load_config(path)


# ----------------------------------------------------------------------------------------------
# The errors themselves


@pytest.mark.parametrize(
    "error",
    [
        ParseError("a/b.amc", "bone 'x': expected 3 values", 12),
        ParseError("a/b.amc", "no frames after the header"),
        ConfigError("unknown key", key="grid.sise", path="c.yaml", line=3),
        ConfigError("folder not found", key="data.cmu_dir"),
        InputError("GridSpec.shape: expected three positive integers, got (0, 1, 1)"),
    ],
)
def test_errors_survive_pickling(error):
    # batch runs send a worker's error to the parent process by pickling it
    import pickle

    back = pickle.loads(pickle.dumps(error))
    assert type(back) is type(error) and str(back) == str(error) and vars(back) == vars(error)


def test_range_errors_of_config_sections_are_config_errors():
    import pickle

    with raises(ConfigError, "key 'n_cameras': expected an integer >= 1, got 0") as info:
        config.RigConfig(n_cameras=0)
    assert str(pickle.loads(pickle.dumps(info.value))) == str(info.value)
