"""Calibration files: rig YAML round trips and errors, the shipped example rig, OpenCV XML
calibrations (the real 4-camera data) and the world's up axis."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_camera import (
    INFOMCV,
    INFOMCV_SIZE,
    PROJECTION_TOL_PX,
    independent_projection,
    random_camera,
)

from jaxskel import calib
from jaxskel import camera as cam
from jaxskel.errors import InputError, ParseError

EXAMPLE_RIG = Path(__file__).resolve().parents[1] / "configs" / "rigs" / "ring4.yaml"


def test_yaml_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(2)
    cameras = list(cam.ring_rig(n_cameras=3).cameras)
    _, distorted = random_camera(rng)
    rig = cam.Rig(tuple(cameras + [distorted]))
    path = calib.save_rig(rig, tmp_path / "rig.yaml")
    back = calib.load_rig(path)
    assert back.names == rig.names and back.image_shape == rig.image_shape
    for a, b in zip(rig.cameras, back.cameras):
        for field in ("K", "R", "t", "dist"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field


def test_load_rig_reports_bad_files(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("format: jaxskel-rig\nversion: 1\ncameras:\n  - name: a\n    width: 10\n")
    with pytest.raises(ParseError, match=r"bad\.yaml.*missing key"):
        calib.load_rig(path)
    path.write_text("cameras: [")
    with pytest.raises(ParseError, match="invalid YAML"):
        calib.load_rig(path)


def test_up_axis_rotations_are_proper():
    axes = {"+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "-y": [0, -1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1]}
    for name, up in axes.items():
        A = calib.up_axis_rotation(name)
        assert np.linalg.det(A) == pytest.approx(1.0)
        np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-15)
        np.testing.assert_allclose(A @ up, [0, 0, 1], atol=1e-15)
    with pytest.raises(InputError, match="up_axis"):
        calib.up_axis_rotation("w")


def test_load_opencv_rig_of_the_real_data(silhouettes_dir):
    folder = silhouettes_dir / INFOMCV
    rig = calib.load_opencv_rig(folder)
    assert rig.names == ("cam1", "cam2", "cam3", "cam4")
    assert rig.image_shape == (INFOMCV_SIZE[1], INFOMCV_SIZE[0])
    heights = rig.centers[:, 2]
    assert np.all((heights > 1.5) & (heights < 2.5)), heights
    distance = np.linalg.norm(rig.centers, axis=1)  # the README: 4-6 m from the origin
    assert np.all((distance > 3.5) & (distance < 6.5)), distance
    # the raw file, read independently: Rodrigues via SciPy, millimetres -> metres, up flipped by
    # 180 degrees about x
    import xml.etree.ElementTree as ET

    root = ET.parse(folder / "cam1" / "config.xml").getroot()
    numbers = lambda tag: np.array(root.find(tag).find("data").text.split(), dtype=float)  # noqa: E731
    R_file = Rotation.from_rotvec(numbers("Rotation")).as_matrix()
    t_file = numbers("Translation") / 1000.0
    c1 = rig.cameras[0]
    np.testing.assert_allclose(c1.K, numbers("CameraMatrix").reshape(3, 3))
    np.testing.assert_allclose(c1.dist, numbers("DistortionCoeffs"))
    np.testing.assert_allclose(c1.t, t_file)
    np.testing.assert_allclose(c1.R, R_file @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    # a point 1 m above the floor origin projects to the same pixel as the file's (0, 0, -1000 mm)
    uv_file = independent_projection(c1.K, numbers("Rotation"), t_file, c1.dist, np.array([[0.0, 0.0, -1.0]]))
    uv, _ = c1.project(np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(uv, uv_file[0], atol=PROJECTION_TOL_PX)


def _copy_without(source, target, tag=None):
    import xml.etree.ElementTree as ET

    tree = ET.parse(source)
    if tag is not None:
        root = tree.getroot()
        root.remove(root.find(tag))
    target.parent.mkdir(parents=True, exist_ok=True)
    tree.write(target)
    return target


def test_xml_without_camera_matrix_names_file_and_node(silhouettes_dir, tmp_path):
    bad = _copy_without(
        silhouettes_dir / INFOMCV / "cam1" / "config.xml", tmp_path / "camX" / "config.xml", "CameraMatrix"
    )
    with pytest.raises(ParseError, match="CameraMatrix") as info:
        calib.load_opencv_camera(bad, image_size=INFOMCV_SIZE)
    assert str(bad) in str(info.value)
    with pytest.raises(ParseError, match="CameraMatrix"):
        calib.load_opencv_rig(tmp_path, image_size=INFOMCV_SIZE)


def test_xml_image_size_from_argument_or_folder_image(silhouettes_dir, tmp_path):
    source = silhouettes_dir / INFOMCV / "cam2"
    config = _copy_without(source / "config.xml", tmp_path / "a" / "config.xml")
    with pytest.raises(ParseError, match="image_width"):
        calib.load_opencv_camera(config)
    c = calib.load_opencv_camera(config, image_size=INFOMCV_SIZE)
    assert (c.width, c.height, c.name) == (*INFOMCV_SIZE, "a")
    shutil.copy(source / "background_frame0000.png", tmp_path / "a")
    rig = calib.load_opencv_rig(tmp_path)
    assert rig.image_shape == (INFOMCV_SIZE[1], INFOMCV_SIZE[0])
    # a size stored in the file is used too
    text = config.read_text().replace(
        "</opencv_storage>", "<image_width>320</image_width><image_height>240</image_height></opencv_storage>"
    )
    config.write_text(text)
    assert calib.load_opencv_camera(config).width == 320


def test_xml_malformed_numbers_and_camera_behind(silhouettes_dir, tmp_path):
    config = _copy_without(silhouettes_dir / INFOMCV / "cam3" / "config.xml", tmp_path / "c" / "config.xml")
    text = config.read_text()
    config.write_text(text.replace("<rows>3</rows>\n  <cols>1</cols>", "<rows>2</rows>\n  <cols>1</cols>", 1))
    with pytest.raises(ParseError, match="Rotation.*2x1") as info:
        calib.load_opencv_camera(config, image_size=INFOMCV_SIZE)
    assert info.value.line is not None
    config.write_text(text)
    center = calib.load_opencv_rig(tmp_path, image_size=INFOMCV_SIZE).centers[0]
    with pytest.raises(InputError, match="'c'"):
        # twice the camera's position is behind a camera that looks at the origin
        calib.load_opencv_rig(tmp_path, image_size=INFOMCV_SIZE, capture_center=2 * center)
    config.write_text("<opencv_storage><CameraMatrix>")
    with pytest.raises(ParseError, match="invalid XML"):
        calib.load_opencv_camera(config, image_size=INFOMCV_SIZE)


def test_the_shipped_example_rig_loads_and_round_trips(tmp_path):
    rig = calib.load_rig(EXAMPLE_RIG)
    assert rig.names == ("cam0", "cam1", "cam2", "cam3") and rig.image_shape == (480, 640)
    # it is the ring its header describes
    ring = cam.ring_rig(n_cameras=4)
    for a, b in zip(rig.cameras, ring.cameras):
        for field in ("K", "R", "t", "dist"):
            np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=1e-12, err_msg=field)
    again = calib.load_rig(calib.save_rig(rig, tmp_path / "again.yaml"))
    assert again.names == rig.names and again.image_shape == rig.image_shape
    for a, b in zip(rig.cameras, again.cameras):
        for field in ("K", "R", "t", "dist"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field
    # Known world points: the ring's target (0, 0, 1) m is every camera's principal point; cam0
    # (at x = 4.5 m, height 1 m, looking along -x) sees (0, 0.5, 1) m half a metre right of it, at
    # depth 4.5 m: u = cx + fx * 0.5 / 4.5.
    points = np.array([[0.0, 0.0, 1.0], [0.0, 0.5, 1.0], [0.3, -0.2, 1.7], [-0.4, 0.6, 0.1]])
    for a, b in zip(rig.cameras, again.cameras):
        uv_a, depth_a = a.project(points)
        uv_b, depth_b = b.project(points)
        assert np.array_equal(uv_a, uv_b) and np.array_equal(depth_a, depth_b), a.name
        np.testing.assert_allclose(uv_a[0], a.K[:2, 2], rtol=0, atol=1e-9)
    c0 = rig.cameras[0]
    uv, depth = c0.project(points[1])
    fx, cx, cy = c0.K[0, 0], c0.K[0, 2], c0.K[1, 2]
    np.testing.assert_allclose(uv, [cx + fx * 0.5 / 4.5, cy], rtol=0, atol=1e-9)
    assert depth == pytest.approx(4.5, abs=1e-12)
