"""Silhouettes: exact against the analytic image of a sphere and against trimesh ray casting."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from test_body import tpose  # the hand-written T-pose in the contract's point format

from jaxskel import body, calib, render
from jaxskel import camera as cam
from jaxskel.errors import InputError

# How far (pixels) a wrongly set pixel of a sphere's silhouette may lie from its analytic ellipse.
SPHERE_BORDER_TOL_PX = 1.0
# Pixels sampled per check against ray casting (trimesh's pure-Python intersector is slow).
N_RANDOM_PIXELS = 600
N_BORDER_PIXELS = 600


class BruteForceTree:
    """The part of rtree's interface trimesh's ray caster uses, in NumPy (rtree is not installed)."""

    def __init__(self, triangles):
        self.lo, self.hi = triangles.min(axis=1), triangles.max(axis=1)
        self.bounds = np.concatenate([self.lo.min(axis=0), self.hi.max(axis=0)])

    def intersection(self, box):
        return np.nonzero(np.all(self.lo <= box[3:], axis=1) & np.all(self.hi >= box[:3], axis=1))[0]


def ray_hits(mesh, origin, directions):
    """Whether each ray from ``origin`` hits ``mesh``: trimesh's triangle intersector, one ray at a time
    against the triangles whose bounding sphere the ray's line passes through (a broad phase
    standing in for trimesh's r-tree)."""
    triangles = mesh.triangles
    centres = triangles.mean(axis=1)
    radii = np.linalg.norm(triangles - centres[:, None], axis=2).max(axis=1) * (1 + 1e-9) + 1e-12
    offsets = centres - origin
    distance2 = np.sum(offsets**2, axis=1)
    hit = np.zeros(len(directions), dtype=bool)
    for i, d in enumerate(directions / np.linalg.norm(directions, axis=1, keepdims=True)):
        along = offsets @ d
        near = np.nonzero(distance2 - along**2 <= radii**2)[0]
        if len(near) == 0:
            continue
        index_triangle, _, _ = trimesh.ray.ray_triangle.ray_triangle_id(
            triangles[near],
            origin[None],
            d[None],
            triangles_normal=mesh.face_normals[near],
            tree=BruteForceTree(triangles[near]),
            multiple_hits=False,
        )
        hit[i] = len(index_triangle) > 0
    return hit


def sample_pixels(silhouette, rng, n_random=N_RANDOM_PIXELS, n_border=N_BORDER_PIXELS):
    """(rows, cols): random pixels of the silhouette's bounding box (grown by 5 px) and pixels on its border."""
    rows, cols = np.nonzero(silhouette)
    H, W = silhouette.shape
    r = rng.integers(max(rows.min() - 5, 0), min(rows.max() + 6, H), n_random)
    c = rng.integers(max(cols.min() - 5, 0), min(cols.max() + 6, W), n_random)
    padded = np.pad(silhouette, 1, mode="edge")
    border = np.zeros_like(silhouette)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            border |= padded[1 + dr : H + 1 + dr, 1 + dc : W + 1 + dc] != silhouette
    br, bc = np.nonzero(border)
    pick = rng.choice(len(br), size=min(n_border, len(br)), replace=False)
    return np.concatenate([r, br[pick]]), np.concatenate([c, bc[pick]])


def pinhole_ray_directions(camera, rows, cols):
    """World directions through pixel centres, K^-1 written out (no distortion)."""
    K = camera.K
    y = (rows - K[1, 2]) / K[1, 1]
    x = (cols - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.column_stack([x, y, np.ones_like(x)]) @ camera.R


def check_against_ray_casting(
    rig, mesh, silhouettes, rng, directions_of=None, n_pixels=(N_RANDOM_PIXELS, N_BORDER_PIXELS)
):
    for i, camera in enumerate(rig.cameras):
        rows, cols = sample_pixels(silhouettes[i], rng, *n_pixels)
        if directions_of is None:
            directions = pinhole_ray_directions(camera, rows, cols)
        else:
            directions = directions_of(camera, rows, cols)
        hits = ray_hits(mesh, camera.center, directions)
        rendered = silhouettes[i][rows, cols]
        assert hits.any() and not hits.all()
        wrong = np.nonzero(hits != rendered)[0]
        assert len(wrong) == 0, (
            f"{camera.name}: {len(wrong)} of {len(rows)} pixels disagree, e.g. {list(zip(rows[wrong][:5], cols[wrong][:5], strict=True))}"
        )


def distorted_ray_directions(camera, rows, cols):
    _, directions = cam.pixel_rays(camera, np.column_stack([cols, rows]).astype(float))
    return directions


@pytest.fixture(scope="module")
def tpose_scene():
    positions, names = tpose(offset=(0.2, -0.3, 0.0))
    rig = cam.ring_rig().subset(4)
    return rig, positions, names, body.body_mesh(positions, names), render.render_silhouettes(rig, positions, names)


def test_body_silhouettes_match_ray_casting(tpose_scene):
    rig, _, _, mesh, silhouettes = tpose_scene
    check_against_ray_casting(rig, mesh, silhouettes, np.random.default_rng(0))


def test_silhouettes_shape_order_and_inputs(tpose_scene):
    rig, positions, names, _, silhouettes = tpose_scene
    assert silhouettes.shape == (4, 480, 640) and silhouettes.dtype == bool
    # camera order: a prefix rig renders the same first images
    np.testing.assert_array_equal(render.render_silhouettes(rig.subset(2), positions, names), silhouettes[:2])
    # the trimesh parts give the same images as the fast path
    parts = body.body_parts(positions, names)
    np.testing.assert_array_equal(render.render_parts(rig, parts), silhouettes)
    # every joint projects into every silhouette, and nothing touches the image border
    joints = positions[[names.index(n) for n in ("root", "thorax", "lfemur", "rhumerus", "ltibia")]]
    for i, c in enumerate(rig.cameras):
        uv, _ = c.project(joints)
        assert silhouettes[i][np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)].all()
        assert not (silhouettes[i][[0, -1]].any() or silhouettes[i][:, [0, -1]].any())


def test_render_sequence_yields_each_frame(tpose_scene):
    rig, positions, names, _, silhouettes = tpose_scene
    frames = np.stack([positions, positions + [0.3, 0.0, 0.0]])
    images = list(render.render_sequence(rig, frames, names))
    assert len(images) == 2
    np.testing.assert_array_equal(images[0], silhouettes)
    np.testing.assert_array_equal(images[1], render.render_silhouettes(rig, frames[1], names))


def test_scanline_and_polygon_rasterisers_agree(tpose_scene):
    """The two exact rasterisers (row spans for pinhole cameras, point-in-polygon for distorted
    ones) give the same image of a pinhole camera."""
    rig, positions, names, _, silhouettes = tpose_scene
    parts = render.convex_parts(body.body_polytopes(positions, names))
    for i, camera in enumerate(rig.cameras):
        image = np.zeros(rig.image_shape, dtype=bool)
        render._render_distorted(camera, parts, image)
        np.testing.assert_array_equal(image, silhouettes[i])


def sphere_conic(camera, center, radius, xy):
    """The tangent cone of a sphere: Q >= 0 inside, for rays (x, y, 1) in camera coordinates."""
    c = camera.R @ center + camera.t
    d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return (d @ c) ** 2 - np.einsum("...i,...i->...", d, d) * (c @ c - radius**2)


def check_sphere(camera, center, radius, xy):
    sphere = center + radius * body.unit_sphere(4)  # an icosphere: 0.1 % inside the true sphere
    image = render.render_parts(camera, [sphere])[0]
    Q = sphere_conic(camera, center, radius, xy)
    gradient = np.hypot(*np.gradient(Q))  # per pixel
    distance = np.abs(Q) / gradient  # first-order distance (px) to the ellipse
    analytic = Q >= 0
    wrong = analytic != image
    assert 0.9 < image.sum() / analytic.sum() < 1.0001
    assert np.all(distance[wrong] < SPHERE_BORDER_TOL_PX), distance[wrong].max()
    assert analytic.sum() > 2000  # the sphere is big enough for the test to mean something
    return wrong


def test_sphere_silhouette_is_the_analytic_ellipse():
    # off-axis (the projection is a true ellipse, not a circle), with skewed intrinsics
    camera = cam.look_at_camera((3.0, -2.0, 1.5), (0.0, 0.0, 1.0), width=320, height=240, focal_px=300.0)
    camera = cam.Camera(
        K=camera.K + [[0, 2.0, 0], [0, 0, 0], [0, 0, 0]], R=camera.R, t=camera.t, width=320, height=240, name="skew"
    )
    xy = cam.undistort_points(camera.K, camera.dist, cam.pixel_grid(240, 320))
    wrong = check_sphere(camera, np.array([0.6, 0.5, 1.3]), 0.35, xy)
    assert wrong.sum() < 100  # only a thin band of border pixels


def test_sphere_silhouette_with_distortion(silhouettes_dir):
    camera = calib.load_opencv_rig(silhouettes_dir / "infomcv_voxel_4cam").cameras[0]
    xy = cam.normalised_pixel_grid(camera)
    # a sphere towards the image corner, where the distortion is strongest
    origin, direction = cam.pixel_rays(camera, np.array([540.0, 400.0]))
    check_sphere(camera, origin + 4.0 * direction, 0.3, xy)


def test_distorted_body_matches_ray_casting(silhouettes_dir):
    rig = calib.load_opencv_rig(silhouettes_dir / "infomcv_voxel_4cam")
    positions, names = tpose(offset=(0.5, 0.4, 0.0))
    silhouettes = render.render_silhouettes(rig, positions, names)
    check_against_ray_casting(
        rig, body.body_mesh(positions, names), silhouettes, np.random.default_rng(1), distorted_ray_directions
    )


def test_real_cmu_frame(cmu_dir):
    from jaxskel import mocap

    skeleton, motion = mocap.load_cmu_trial(cmu_dir, "13_29")
    positions, names = mocap.forward_kinematics(skeleton, motion.select(slice(1200, 1201)))
    rig = cam.ring_rig(azimuth_deg=20.0).subset(3)
    frame = positions[0] - [*positions[0, 0, :2], 0.0]  # the subject over the capture centre
    silhouettes = render.render_silhouettes(rig, frame, names)
    assert np.all(silhouettes.sum(axis=(1, 2)) > 3000)
    check_against_ray_casting(rig, body.body_mesh(frame, names), silhouettes, np.random.default_rng(2))


def test_parts_behind_or_around_the_camera_are_refused():
    positions, names = tpose()
    inside = cam.look_at_camera((0.0, 0.0, 1.2), (0.0, 4.0, 1.2), name="inside")
    with pytest.raises(InputError, match="'inside'.*torso"):
        render.render_silhouettes(cam.Rig((inside,)), positions, names)
    behind = cam.look_at_camera((0.0, 0.5, 1.0), (0.0, 4.0, 1.0), name="away")  # the body is partly behind it
    with pytest.raises(InputError, match="'away'"):
        render.render_silhouettes(cam.Rig((behind,)), positions, names)
    with pytest.raises(InputError, match="degenerate"):
        render.convex_parts([np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])])


def test_random_convex_parts_match_ray_casting():
    """Random convex blobs seen by randomly placed cameras, some with skew."""
    rng = np.random.default_rng(3)
    parts = [rng.normal(size=(30, 3)) * rng.uniform(0.05, 0.3, 3) + rng.uniform(-0.5, 0.5, 3) for _ in range(6)]
    mesh = body.union_mesh([body.polytope(p) for p in parts])
    cameras = []
    for k in range(3):
        direction = Rotation.random(random_state=k).apply([1.0, 0, 0])
        cameras.append(
            cam.look_at_camera(
                3.0 * direction,
                (0.0, 0.0, 0.0),
                up=(0.3, 0.2, 1.0),
                width=200,
                height=160,
                focal_px=150.0,
                name=f"r{k}",
            )
        )
    rig = cam.Rig(tuple(cameras))
    silhouettes = render.render_parts(rig, parts)
    check_against_ray_casting(rig, mesh, silhouettes, rng)
