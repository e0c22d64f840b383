"""Cameras: projection against an independent formula, undistortion, look-at cameras and rigs."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxskel import calib
from jaxskel import camera as cam
from jaxskel.errors import InputError

# Agreement of two float64 projections of the same point, in pixels.
PROJECTION_TOL_PX = 1e-6
# Undistorted pixels must reproject onto themselves this closely (Newton-polished, ~1e-9 px).
REPROJECTION_TOL_PX = 1e-6
# The real data's images and calibration.
INFOMCV = "infomcv_voxel_4cam"
INFOMCV_SIZE = (644, 486)


def independent_projection(K, rvec, t, dist, points):
    """Plain NumPy pinhole + Brown-Conrady distortion, written from OpenCV's documented formula.

    The rotation comes from SciPy (not the package), the distortion is spelt out term by term.
    """
    R = Rotation.from_rotvec(rvec).as_matrix()
    out = []
    for X in points:
        Xc = R @ X + t
        x, y = Xc[0] / Xc[2], Xc[1] / Xc[2]
        k1, k2, p1, p2, k3 = dist
        r2 = x**2 + y**2
        r4, r6 = r2**2, r2**3
        factor = 1 + k1 * r2 + k2 * r4 + k3 * r6
        x2 = x * factor + 2 * p1 * x * y + p2 * (r2 + 2 * x**2)
        y2 = y * factor + p1 * (r2 + 2 * y**2) + 2 * p2 * x * y
        out.append([K[0, 0] * x2 + K[0, 1] * y2 + K[0, 2], K[1, 1] * y2 + K[1, 2]])
    return np.array(out)


def random_camera(rng, dist_scale=1.0):
    rvec = rng.normal(size=3)
    R = Rotation.from_rotvec(rvec).as_matrix()
    K = np.array(
        [
            [rng.uniform(400, 900), rng.uniform(-2, 2), rng.uniform(300, 340)],
            [0, rng.uniform(400, 900), rng.uniform(220, 260)],
            [0, 0, 1],
        ]
    )
    dist = dist_scale * np.array([-0.3, 0.15, 1e-3, -5e-4, -0.05]) * rng.uniform(0.5, 1.0, size=5)
    t = rng.normal(size=3) + [0, 0, 5]
    return rvec, cam.Camera(K=K, R=R, t=t, width=640, height=480, dist=dist, name="rnd")


def test_projection_matches_independent_formula_with_distortion():
    rng = np.random.default_rng(0)
    for _ in range(5):
        rvec, c = random_camera(rng)
        # points in front of the camera, spread over the field of view
        xc = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.4, 0.4, 200), np.ones(200)]) * rng.uniform(
            1, 8, (200, 1)
        )
        world = (xc - c.t) @ c.R  # R^T (x_c - t)
        uv, depth = c.project(world)
        np.testing.assert_allclose(
            uv, independent_projection(c.K, rvec, c.t, c.dist, world), atol=PROJECTION_TOL_PX, rtol=0
        )
        np.testing.assert_allclose(depth, xc[:, 2], rtol=1e-12)
        as_jax = lambda x: jnp.asarray(x, dtype=jnp.float32)  # noqa: E731
        uv_jax, _ = cam.project_points_jax(as_jax(c.K), as_jax(c.R), as_jax(c.t), as_jax(c.dist), as_jax(world))
        # float32 by default in JAX: compare loosely, it is the same formula
        np.testing.assert_allclose(np.asarray(uv_jax), uv, atol=0.05)


def test_undistort_inverts_projection():
    rng = np.random.default_rng(1)
    _, c = random_camera(rng)
    uv = np.column_stack([rng.uniform(0, 639, 2000), rng.uniform(0, 479, 2000)])
    xy = cam.undistort_points(c.K, c.dist, uv)
    ok = np.all(np.isfinite(xy), axis=-1)
    assert ok.mean() > 0.95
    points_cam = np.column_stack([xy[ok], np.ones(ok.sum())]) * 3.0
    back, _ = c.project((points_cam - c.t) @ c.R)
    np.testing.assert_allclose(back, uv[ok], atol=REPROJECTION_TOL_PX, rtol=0)
    # rays through the same pixels, projected back, land on the pixels too
    origin, directions = cam.pixel_rays(c, uv[ok][:50])
    np.testing.assert_allclose(origin, c.center)
    back, depth = c.project(origin + 2.5 * directions)
    np.testing.assert_allclose(back, uv[ok][:50], atol=REPROJECTION_TOL_PX, rtol=0)
    assert np.all(depth > 0)


def test_undistort_without_distortion_is_inverse_intrinsics():
    K = np.array([[500.0, 1.0, 320.0], [0, 480.0, 240.0], [0, 0, 1]])
    uv = np.array([[0.0, 0.0], [639.0, 479.0], [320.0, 240.0]])
    xy = cam.undistort_points(K, np.zeros(5), uv)
    expected = (np.linalg.inv(K) @ np.column_stack([uv, np.ones(3)]).T).T[:, :2]
    np.testing.assert_allclose(xy, expected, atol=1e-15)


def test_normalised_pixel_grid_is_cached_and_read_only():
    rig = cam.ring_rig(n_cameras=1, width=64, height=48)
    grid = cam.normalised_pixel_grid(rig.cameras[0])
    assert grid.shape == (48, 64, 2)
    assert cam.normalised_pixel_grid(rig.cameras[0]) is grid
    assert not grid.flags.writeable


def test_look_at_camera_geometry():
    c = cam.look_at_camera(center=(4.0, 0.0, 1.0), target=(0.0, 0.0, 1.0), width=640, height=480, fov_deg=60.0)
    (u, v), depth = c.project(np.array([0.0, 0.0, 1.0]))
    assert (u, v) == pytest.approx((319.5, 239.5)) and depth == pytest.approx(4.0)
    # up in the world is up in the image
    (_, v_up), _ = c.project(np.array([0.0, 0.0, 1.5]))
    assert v_up < v
    (u_right, _), _ = c.project(np.array([0.0, 1.0, 1.0]))  # looking along -x with z up, +y is on the right
    assert u_right > u
    # a point on the edge of the horizontal field of view lands on the image's edge
    half = math.radians(30.0)
    (u_edge, _), _ = c.project(np.array([0.0, 4.0 * math.tan(half), 1.0]))
    assert u_edge == pytest.approx(639.5)
    np.testing.assert_allclose(c.center, (4.0, 0.0, 1.0), atol=1e-12)


def test_look_at_camera_rejects_bad_input():
    with pytest.raises(InputError, match="center"):
        cam.look_at_camera(center=(np.nan, 0, 0), target=(0, 0, 0))
    with pytest.raises(InputError, match="in front"):
        cam.look_at_camera(center=(1, 1, 1), target=(1, 1, 1), name="c7")
    with pytest.raises(InputError, match="up"):
        cam.look_at_camera(center=(0, 0, 5), target=(0, 0, 0))
    with pytest.raises(InputError, match="both"):
        cam.look_at_camera(center=(0, 4, 1), target=(0, 0, 1), focal_px=500.0, fov_deg=60.0)
    with pytest.raises(InputError, match="K"):  # singular camera matrix (core validation)
        cam.Camera(K=np.zeros((3, 3)), R=np.eye(3), t=np.zeros(3), width=10, height=10)
    with pytest.raises(InputError, match="finite"):
        cam.Camera(K=np.eye(3), R=np.eye(3), t=np.array([0, np.inf, 0]), width=10, height=10)


def test_ring_rig_default_studio_sees_a_person_anywhere_within_1_5_m():
    rig = cam.ring_rig()
    assert len(rig) == 10 and rig.image_shape == (480, 640)
    assert rig.names == tuple(f"cam{k}" for k in range(10))
    centers = rig.centers
    np.testing.assert_allclose(np.hypot(centers[:, 0], centers[:, 1]), cam.RING_RADIUS)
    assert sorted(set(np.round(centers[:, 2], 9))) == sorted(cam.RING_HEIGHTS)
    # a standing person 2 m tall with a 0.3 m body radius whose axis is within 1.5 m of the centre
    theta, z = np.meshgrid(np.linspace(0, 2 * np.pi, 361), np.linspace(0.0, 2.0, 21))
    points = np.stack([1.8 * np.cos(theta), 1.8 * np.sin(theta), z], axis=-1).reshape(-1, 3)
    for c in rig.cameras:
        uv, depth = c.project(points)
        assert np.all(depth > 0)
        assert np.all((uv >= 0) & (uv <= [c.width - 1, c.height - 1])), c.name


def test_ring_rig_prefixes_are_spread_around_the_ring():
    rig = cam.ring_rig()
    azimuth = np.degrees(np.arctan2(rig.centers[:, 1], rig.centers[:, 0])) % 360
    low = rig.centers[:, 2] < np.mean(cam.RING_HEIGHTS)
    # all ten equally spaced, neighbours alternating between the two rings
    order = np.argsort(azimuth)
    np.testing.assert_allclose(np.diff(np.sort(azimuth)), 36.0, atol=1e-9)
    assert np.all(low[order] != np.roll(low[order], 1))
    for n in range(2, 11):
        a = np.sort(azimuth[:n])
        gaps = np.diff(np.concatenate([a, [a[0] + 360]]))
        assert gaps.max() <= 2 * 360 / n + 1e-9, (n, gaps)
        assert abs(low[:n].sum() - (n - low[:n].sum())) <= 1, n
    assert rig.subset(4).names == ("cam0", "cam1", "cam2", "cam3")
    assert cam.ring_order(10) == (0, 5, 2, 7, 3, 8, 1, 6, 4, 9)


def test_ring_rig_options():
    rig = cam.ring_rig(
        n_cameras=3, radius=2.0, heights=(1.5,), target=(1.0, 2.0, 1.0), center_xy=(1.0, 2.0), width=320, height=240
    )
    np.testing.assert_allclose(np.hypot(rig.centers[:, 0] - 1.0, rig.centers[:, 1] - 2.0), 2.0)
    for c in rig.cameras:
        (u, v), _ = c.project(np.array([1.0, 2.0, 1.0]))
        assert (u, v) == pytest.approx((159.5, 119.5))
    with pytest.raises(InputError, match="radius"):
        cam.ring_rig(radius=-1.0)
    with pytest.raises(InputError, match="heights"):
        cam.ring_rig(heights=())


def test_check_in_front_names_the_camera():
    rig = cam.ring_rig(n_cameras=2)
    cam.check_in_front(rig, (0.0, 0.0, 1.0))
    with pytest.raises(InputError, match="cam0"):
        cam.check_in_front(rig, rig.centers[0] * 2)


def test_undistort_the_real_lenses(silhouettes_dir):
    """The INFOMCV lenses are strongly barrel-distorted: every pixel but the far corners (beyond the
    fold of the lens model) has a ray, and each ray reprojects onto its pixel."""
    rig = calib.load_opencv_rig(silhouettes_dir / INFOMCV)
    for c in rig.cameras:
        grid = cam.normalised_pixel_grid(c)
        ok = np.isfinite(grid[..., 0])
        assert ok.mean() > 0.99, c.name
        rows, cols = np.nonzero(~ok)
        corner = np.minimum(rows, c.height - 1 - rows) + np.minimum(cols, c.width - 1 - cols)
        assert np.all(corner < 60), c.name
        points = np.column_stack([grid[ok], np.ones(ok.sum())]) * 2.0
        uv, _ = c.project((points - c.t) @ c.R)
        np.testing.assert_allclose(uv, cam.pixel_grid(c.height, c.width)[ok], atol=REPROJECTION_TOL_PX, rtol=0)
