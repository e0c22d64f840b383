"""Space carving: the JAX kernels against the NumPy reference, known shapes, placement, errors, compiles."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxskel import camera, carve
from jaxskel.camera import Rig, look_at_camera, pixel_grid, pixel_rays, project_points, project_points_jax
from jaxskel.errors import InputError
from jaxskel.grid import GridSpec

# JAX projects in float32, the reference in float64; their pixel coordinates differ by < 1e-4 px at
# these sizes. A voxel whose projection lies closer than this to a pixel border (or to an image
# edge) may round either way, so it is left out of exact comparisons.
AMBIGUOUS_PX = 5e-4
# At most this fraction of voxels may be ambiguous (about 4 x cameras x AMBIGUOUS_PX are; more would
# make the comparison vacuous).
MAX_AMBIGUOUS_FRACTION = 0.05
# How far (a fraction of the sphere's volume) a sphere's carved volume may lie from the sphere's.
SPHERE_VOLUME_TOL = 0.10
# float32 vs float64 projection of the same point, pixels.
PROJECTION_TOL_PX = 2e-3


# --------------------------------------------------------------------------------------------
# Helpers: random rigs and silhouettes, analytic spheres
# --------------------------------------------------------------------------------------------


def random_rig(rng, grid: GridSpec, n_cameras: int, width: int = 64, height: int = 48, distortion: bool = True) -> Rig:
    """Cameras 1.8-3 m around the grid's centre, looking near it; some see only part of the grid."""
    centre = np.asarray(grid.origin) + np.asarray(grid.extent) / 2
    cameras = []
    for k in range(n_cameras):
        azimuth = rng.uniform(0, 2 * np.pi)
        elevation = rng.uniform(-0.3, 0.8)
        distance = rng.uniform(1.8, 3.0)
        eye = centre + distance * np.array(
            [np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)]
        )
        target = centre + rng.normal(scale=0.15, size=3)
        fov = rng.uniform(25, 45) if k % 3 else rng.uniform(12, 18)  # every third camera sees part of the grid
        dist = None
        if distortion and k % 2:
            dist = (
                rng.uniform(-0.3, 0.3),
                rng.uniform(-0.1, 0.1),
                rng.uniform(-0.01, 0.01),
                rng.uniform(-0.01, 0.01),
                rng.uniform(-0.05, 0.05),
            )
        cameras.append(look_at_camera(eye, target, width=width, height=height, fov_deg=fov, name=f"r{k}", dist=dist))
    return Rig(tuple(cameras))


def random_silhouettes(rng, rig: Rig) -> np.ndarray:
    """Blobs (thresholded, upsampled noise) plus scattered single pixels."""
    H, W = rig.image_shape
    coarse = rng.random((len(rig), H // 8 + 1, W // 8 + 1))
    blobs = np.kron(coarse, np.ones((8, 8)))[:, :H, :W] > 0.45
    speckle = rng.random((len(rig), H, W)) < 0.05
    return blobs ^ speckle


def ambiguous_voxels(rig: Rig, grid: GridSpec) -> np.ndarray:
    """Voxels whose float64 projection lies within AMBIGUOUS_PX of a pixel border in some camera."""
    centres = grid.centers().reshape(-1, 3)
    near = np.zeros(len(centres), bool)
    for cam in rig.cameras:
        uv, depth = project_points(cam.K, cam.R, cam.t, cam.dist, centres)
        frac = (uv + 0.5) % 1.0
        near |= np.any(np.minimum(frac, 1 - frac) < AMBIGUOUS_PX, axis=-1) | (np.abs(depth) < 1e-6)
    return near.reshape(grid.shape)


def assert_matches_reference(occupancy, silhouettes, rig, grid, min_views=carve.DEFAULT_MIN_VIEWS):
    reference = carve.carve_hull_numpy(silhouettes, rig, grid, min_views=min_views)
    occupancy = np.asarray(occupancy)
    assert occupancy.shape == reference.shape and occupancy.dtype == bool
    ambiguous = ambiguous_voxels(rig, grid)
    assert ambiguous.mean() < MAX_AMBIGUOUS_FRACTION
    differ = occupancy != reference
    assert not np.any(differ & ~ambiguous), f"{int((differ & ~ambiguous).sum())} unambiguous voxels differ"
    return reference


def sphere_silhouettes(rig: Rig, centre, radius) -> np.ndarray:
    """Pixels whose centre's ray passes within ``radius`` of ``centre`` (in front): the sphere's image."""
    H, W = rig.image_shape
    out = np.zeros((len(rig), H, W), bool)
    for c, cam in enumerate(rig.cameras):
        origin, rays = pixel_rays(cam, pixel_grid(H, W))
        to_centre = np.asarray(centre) - origin
        along = rays @ to_centre
        miss2 = to_centre @ to_centre - along**2
        out[c] = (along > 0) & (miss2 <= radius**2)
    return out


# --------------------------------------------------------------------------------------------
# The rule against the NumPy reference
# --------------------------------------------------------------------------------------------


# The first rig runs by default; the others with the slow tests.
@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in range(1, 6))])
def test_same_voxels_as_numpy_reference_on_random_rigs(seed):
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(12, 30)), int(rng.integers(12, 30)), int(rng.integers(10, 26)))
    grid = GridSpec(shape=shape, voxel_size=float(rng.uniform(0.02, 0.04)), origin=tuple(rng.uniform(-0.5, 0.5, 3)))
    rig = random_rig(rng, grid, n_cameras=int(rng.integers(3, 7)))
    silhouettes = random_silhouettes(rng, rig)
    min_views = int(rng.integers(1, len(rig) + 1))
    occupancy = carve.carve_hull(silhouettes, rig, grid, min_views=min_views)
    assert isinstance(occupancy, jax.Array)
    assert_matches_reference(occupancy, silhouettes, rig, grid, min_views)


@pytest.mark.parametrize("seed", range(2))
def test_same_voxels_with_odd_image_sizes_and_a_camera_inside_the_grid(seed):
    """Images not a multiple of the 8-pixel pooling; one camera stands inside the grid, so blocks
    straddle its image plane and half the voxels are behind it."""
    rng = np.random.default_rng(100 + seed)
    grid = GridSpec(shape=(22, 18, 14), voxel_size=0.03, origin=(-0.33, -0.27, 0.4))
    rig = random_rig(rng, grid, n_cameras=4, width=61, height=45)
    centre = np.asarray(grid.origin) + np.asarray(grid.extent) / 2
    inside = look_at_camera(centre, centre + [1.0, 0.3, 0.1], width=61, height=45, fov_deg=90, name="inside")
    rig = Rig(rig.cameras + (inside,))
    silhouettes = random_silhouettes(rng, rig)
    for min_views in (1, 2):
        assert_matches_reference(
            carve.carve_hull(silhouettes, rig, grid, min_views=min_views), silhouettes, rig, grid, min_views
        )


@pytest.mark.slow
def test_reference_match_does_not_depend_on_the_fast_path():
    """Capacities too small for the frame: the dense fallback gives the same voxels, and says so."""
    rng = np.random.default_rng(11)
    grid = GridSpec(shape=(24, 20, 16), voxel_size=0.03, origin=(-0.3, -0.2, 0.1))
    rig = random_rig(rng, grid, n_cameras=5)
    silhouettes = random_silhouettes(rng, rig)
    small = carve.make_carver(rig, grid.shape, grid.voxel_size, block_capacity=2, sub_capacity=4)
    roomy = carve.make_carver(rig, grid.shape, grid.voxel_size)
    a = assert_matches_reference(small.hull(silhouettes, grid.origin), silhouettes, rig, grid)
    b = np.asarray(roomy.hull(silhouettes, grid.origin))
    assert np.array_equal(np.asarray(small.hull(silhouettes, grid.origin)), b) or np.all(
        (a != b) <= ambiguous_voxels(rig, grid)
    )


def test_uint8_silhouettes_equal_bool():
    rng = np.random.default_rng(3)
    grid = GridSpec(shape=(16, 16, 16), voxel_size=0.03, origin=(-0.24, -0.24, 0.0))
    rig = random_rig(rng, grid, n_cameras=4)
    silhouettes = random_silhouettes(rng, rig)
    as_bool = np.asarray(carve.carve_hull(silhouettes, rig, grid))
    as_uint8 = np.asarray(carve.carve_hull(silhouettes.astype(np.uint8), rig, grid))
    as_jax = np.asarray(carve.carve_hull(jnp.asarray(silhouettes), rig, grid))
    assert np.array_equal(as_bool, as_uint8) and np.array_equal(as_bool, as_jax)


def test_projection_matches_camera_project_points_jax():
    """The element-wise projection inside the kernels is the camera module's model (float32)."""
    rng = np.random.default_rng(5)
    grid = GridSpec(shape=(8, 8, 8), voxel_size=0.05, origin=(-0.2, -0.2, 0.8))
    rig = random_rig(rng, grid, n_cameras=4)
    carver = carve.make_carver(rig, grid.shape, grid.voxel_size)
    points = jnp.asarray(grid.centers().reshape(-1, 3), jnp.float32)
    for c, cam in enumerate(rig.cameras):
        u, v, depth = carve._project(carver.cams, c, carver.distorted, points[:, 0], points[:, 1], points[:, 2])
        uv_ref, depth_ref = project_points_jax(
            *(jnp.asarray(a, jnp.float32) for a in (cam.K, cam.R, cam.t, cam.dist)), points
        )
        np.testing.assert_allclose(np.asarray(u), np.asarray(uv_ref[:, 0]), atol=PROJECTION_TOL_PX, rtol=0)
        np.testing.assert_allclose(np.asarray(v), np.asarray(uv_ref[:, 1]), atol=PROJECTION_TOL_PX, rtol=0)
        np.testing.assert_allclose(np.asarray(depth), np.asarray(depth_ref), atol=1e-5, rtol=0)


# --------------------------------------------------------------------------------------------
# Known answers
# --------------------------------------------------------------------------------------------


def test_sphere_seen_by_ten_cameras_carves_to_its_volume():
    rig = camera.ring_rig()  # the default 10-camera studio, 640 x 480
    centre, radius = np.array([0.1, -0.2, 1.0]), 0.3
    silhouettes = sphere_silhouettes(rig, centre, radius)
    grid = GridSpec(shape=(48, 48, 48), voxel_size=0.015, origin=tuple(centre - 0.36))
    occupancy = np.asarray(carve.carve_hull(silhouettes, rig, grid))
    inside = np.linalg.norm(grid.centers() - centre, axis=-1) <= radius
    volume = occupancy.sum() * grid.voxel_size**3
    assert abs(volume - 4 / 3 * math.pi * radius**3) <= SPHERE_VOLUME_TOL * 4 / 3 * math.pi * radius**3
    assert occupancy.sum() >= inside.sum()
    # Every voxel deeper than a pixel's footprint (~9 mm at 4.5 m) plus half a voxel diagonal is kept.
    deep = np.linalg.norm(grid.centers() - centre, axis=-1) <= radius - 0.01 - grid.voxel_size * math.sqrt(3) / 2
    assert np.all(occupancy[deep])
    assert_matches_reference(occupancy, silhouettes, rig, grid)


def test_empty_silhouettes_give_an_empty_grid():
    rig = camera.ring_rig(n_cameras=4)
    H, W = rig.image_shape
    empty = np.zeros((4, H, W), bool)
    assert not np.asarray(carve.carve_hull(empty, rig, GridSpec())).any()
    carver = carve.make_carver(rig)
    result = carve.carve_frame(empty, carver)
    assert result.status == "empty" and result.n_occupied == 0 and not result.occupancy.any() and result.fits


def test_full_silhouettes_give_the_full_grid_where_cameras_see():
    rng = np.random.default_rng(7)
    grid = GridSpec(shape=(20, 18, 16), voxel_size=0.04, origin=(-0.4, -0.36, 0.2))
    rig = random_rig(rng, grid, n_cameras=5, distortion=False)
    H, W = rig.image_shape
    full = np.ones((len(rig), H, W), bool)
    # How many cameras see each voxel centre, straight from the camera model.
    centres = grid.centers().reshape(-1, 3)
    seen_by = np.zeros(len(centres), int)
    for cam in rig.cameras:
        uv, depth = cam.project(centres)
        col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
        seen_by += (depth > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    seen_by = seen_by.reshape(grid.shape)
    assert 0 < (seen_by == len(rig)).sum() < grid.n_voxels  # the rig sees part of the grid only
    ambiguous = ambiguous_voxels(rig, grid)
    for min_views in (1, 2, len(rig)):
        occupancy = np.asarray(carve.carve_hull(full, rig, grid, min_views=min_views))
        assert np.all(occupancy[seen_by == len(rig)])
        assert np.all((occupancy == (seen_by >= min_views)) | ambiguous)


@pytest.mark.slow
def test_precomputed_pixel_tables_carve_the_reference_voxels():
    """The NumPy peer with tables built once per rig equals the reference that projects every voxel
    (but for voxels on a pixel border: the two compute voxel centres from different origins, equal
    to within float64 rounding), on grids placed by carve_frame (built-in walk, ring rig) and on a
    grid reaching past the tables (carved by the reference itself)."""
    from jaxskel.builtin import builtin_motion, builtin_skeleton
    from jaxskel.mocap import forward_kinematics
    from jaxskel.render import render_silhouettes

    rig = camera.ring_rig(n_cameras=6, width=160, height=120)
    carver = carve.make_carver(rig, (32, 32, 48), 0.04)
    lattice = carve.placement_lattice(carver)
    tables = carve.pixel_tables(rig, lattice)
    assert tables.pixels.shape == (6, *lattice.shape) and tables.seen_by.max() <= 6
    positions, names = forward_kinematics(builtin_skeleton(), builtin_motion(seconds=2.0, fps=10.0))
    for points in positions[::7]:
        silhouettes = render_silhouettes(rig, points, names)
        grid = carve.carve_frame(silhouettes, carver).grid
        for min_views in (2, 6):
            peer = carve.carve_hull_tables(silhouettes, tables, grid, min_views=min_views)
            assert assert_matches_reference(peer, silhouettes, rig, grid, min_views).any()
    beyond = grid.with_origin(np.asarray(lattice.origin) + (np.asarray(lattice.shape) - 8) * lattice.voxel_size)
    np.testing.assert_array_equal(
        carve.carve_hull_tables(silhouettes, tables, beyond), carve.carve_hull_numpy(silhouettes, rig, beyond)
    )
    with pytest.raises(InputError, match="lattice"):
        carve.carve_hull_tables(silhouettes, tables, grid.with_origin(np.asarray(grid.origin) + 0.01))


def test_carve_hull_caches_carvers_by_the_rig_s_values():
    rig = camera.ring_rig(n_cameras=4, width=64, height=48)
    same = camera.ring_rig(n_cameras=4, width=64, height=48)  # an equal rig, another object
    grid = GridSpec(shape=(16, 16, 16), voxel_size=0.1, origin=(-0.8, -0.8, 0.0))
    assert same is not rig
    assert carve._cached_carver(rig, grid.shape, grid.voxel_size, 2) is carve._cached_carver(
        same, grid.shape, grid.voxel_size, 2
    )
    other = camera.ring_rig(n_cameras=4, width=64, height=48, radius=4.0)
    assert carve._cached_carver(other, grid.shape, grid.voxel_size, 2) is not carve._cached_carver(
        rig, grid.shape, grid.voxel_size, 2
    )


# --------------------------------------------------------------------------------------------
# Placement from the silhouettes
# --------------------------------------------------------------------------------------------


def test_grid_is_placed_on_the_person_and_snapped_to_the_lattice():
    rig = camera.ring_rig()
    centre, radius = np.array([0.62, -0.41, 0.9]), 0.3
    silhouettes = sphere_silhouettes(rig, centre, radius)
    carver = carve.make_carver(rig)
    result = carve.carve_frame(silhouettes, carver)
    grid = result.grid
    assert grid.shape == carve.PAPER_SHAPE and grid.voxel_size == carve.PAPER_VOXEL_SIZE
    middle = np.asarray(grid.origin)[:2] + np.asarray(grid.extent)[:2] / 2
    # Centred on the coarse blocks' box: within one coarse block of the sphere's centre.
    assert np.all(np.abs(middle - centre[:2]) <= carve.COARSE_BLOCK * grid.voxel_size)
    assert grid.origin[2] == carver.capture.origin[2]  # standing on the floor
    steps = (np.asarray(grid.origin) - np.asarray(carver.capture.origin)) / grid.voxel_size
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert result.status == "ok" and result.fits and not result.touches_border and not result.overflow
    assert_matches_reference(result.occupancy, silhouettes, rig, grid)
    assert result.n_occupied == result.occupancy.sum()


def test_a_person_wider_than_the_grid_is_reported_not_cut_silently():
    rig = camera.ring_rig()
    a = sphere_silhouettes(rig, (-0.7, 0.0, 1.0), 0.25)
    b = sphere_silhouettes(rig, (0.7, 0.0, 1.0), 0.25)
    result = carve.carve_frame(a | b, carve.make_carver(rig))
    assert not result.fits and result.coarse_outside > 0
    assert result.status in ("cut", "extra")


def test_the_grid_goes_on_the_largest_piece_and_reports_the_rest():
    """Two apart volumes: the fine grid holds the larger whole (its voxels equal the reference's) and
    the smaller one, outside it, makes the status 'extra' -- whichever side each is on."""
    rig = camera.ring_rig()
    for big_x, small_x in ((-0.6, 0.7), (0.6, -0.7)):
        big, small = np.array([big_x, 0.1, 1.0]), np.array([small_x, -0.1, 1.0])
        silhouettes = sphere_silhouettes(rig, big, 0.3) | sphere_silhouettes(rig, small, 0.12)
        result = carve.carve_frame(silhouettes, carve.make_carver(rig))
        grid = result.grid
        assert result.status == "extra" and not result.fits and not result.touches_border
        centres = grid.centers()
        # every voxel deeper than a pixel's footprint plus half a voxel diagonal (as for one sphere)
        in_big = np.linalg.norm(centres - big, axis=-1) <= 0.3 - 0.01 - grid.voxel_size * math.sqrt(3) / 2
        assert in_big.sum() > 0 and np.all(result.occupancy[in_big])
        lo, hi = np.asarray(grid.origin), np.asarray(grid.origin) + np.asarray(grid.extent)
        assert not np.all((small >= lo) & (small <= hi))  # the small sphere's centre is left out
        assert_matches_reference(result.occupancy, silhouettes, rig, grid)


def test_a_jump_lifts_the_grid_off_the_floor():
    rig = camera.ring_rig()
    # A column from 0.5 m up to 2.3 m (taller than the 1.92 m grid above the floor would reach).
    silhouettes = np.zeros((len(rig), *rig.image_shape), bool)
    for z in np.arange(0.6, 2.25, 0.1):
        silhouettes |= sphere_silhouettes(rig, (0.0, 0.0, z), 0.12)
    carver = carve.make_carver(rig)
    result = carve.carve_frame(silhouettes, carver)
    assert result.grid.origin[2] > 0.2
    assert result.occupancy[:, :, 0].sum() == 0 or result.touches_border


def test_batch_equals_frame_by_frame():
    rig = camera.ring_rig()
    frames = np.stack([sphere_silhouettes(rig, c, 0.25) for c in ((0.3, 0.2, 1.0), (-0.5, 0.1, 0.8), (0.0, -0.6, 1.2))])
    carver = carve.make_carver(rig)
    batch = carve.carve_batch(frames, carver)
    assert len(batch) == 3
    for frames_i, result in zip(frames, batch, strict=True):
        single = carve.carve_frame(frames_i, carver)
        assert single.grid == result.grid and single.status == result.status
        assert np.array_equal(single.occupancy, result.occupancy)


# --------------------------------------------------------------------------------------------
# Compiles once
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_new_frames_and_origins_do_not_recompile():
    rng = np.random.default_rng(2)
    grid = GridSpec(shape=(24, 24, 16), voxel_size=0.03, origin=(-0.36, -0.36, 0.0))
    rig = random_rig(rng, grid, n_cameras=4)
    carver = carve.make_carver(rig, grid.shape, grid.voxel_size)
    kernels = {
        **{f"single.{k}": f for k, f in carver._kernels["single"].items()},
        **{f"batched.{k}": f for k, f in carver._kernels["batched"].items()},
    }

    def run(seed, origin):
        local = np.random.default_rng(seed)
        carver.hull(random_silhouettes(local, rig), origin)
        carve.carve_frame(random_silhouettes(local, rig), carver)
        carve.carve_batch(np.stack([random_silhouettes(local, rig) for _ in range(2)]), carver)

    run(0, grid.origin)
    sizes = {k: f._cache_size() for k, f in kernels.items()}
    assert sizes["single.voxels"] >= 1 and sizes["batched.voxels"] >= 1
    for seed, origin in ((1, (0.1, -0.2, 0.3)), (2, (-1.0, 0.5, 0.0)), (3, (0.013, 0.027, -0.1))):
        run(seed, origin)
    assert {k: f._cache_size() for k, f in kernels.items()} == sizes


# --------------------------------------------------------------------------------------------
# Input errors
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_rig():
    grid = GridSpec(shape=(8, 8, 8), voxel_size=0.05, origin=(-0.2, -0.2, 0.8))
    return random_rig(np.random.default_rng(0), grid, n_cameras=3), grid


@pytest.mark.parametrize(
    "make, expected",
    [
        (lambda C, H, W: np.zeros((C + 1, H, W), bool), "(C, H, W)"),
        (lambda C, H, W: np.zeros((C, H, W + 1), bool), "(C, H, W)"),
        (lambda C, H, W: np.zeros((H, W), bool), "(C, H, W)"),
        (lambda C, H, W: np.zeros((C, H, W), np.float32), "dtype bool"),
        (lambda C, H, W: np.zeros((C, H, W), np.int64), "dtype bool"),
        (lambda C, H, W: np.full((C, H, W), 2, np.uint8), "0 or 1"),
    ],
)
def test_bad_silhouettes_raise_input_error_naming_the_argument(small_rig, make, expected):
    rig, grid = small_rig
    H, W = rig.image_shape
    bad = make(len(rig), H, W)
    with pytest.raises(InputError, match="silhouettes") as error:
        carve.carve_hull(bad, rig, grid)
    assert expected in str(error.value)
    carver = carve.make_carver(rig, grid.shape, grid.voxel_size)
    with pytest.raises(InputError, match="silhouettes"):
        carve.carve_frame(bad, carver)


def test_bad_batch_and_arguments_raise_input_error(small_rig):
    rig, grid = small_rig
    H, W = rig.image_shape
    carver = carve.make_carver(rig, grid.shape, grid.voxel_size)
    with pytest.raises(InputError, match=r"silhouettes.*\(F, C, H, W\)"):
        carve.carve_batch(np.zeros((len(rig), H, W), bool), carver)
    with pytest.raises(InputError, match="min_views"):
        carve.make_carver(rig, min_views=len(rig) + 1)
    with pytest.raises(InputError, match="min_views"):
        carve.carve_hull(np.zeros((len(rig), H, W), bool), rig, grid, min_views=0)
    with pytest.raises(InputError, match="origin"):
        carver.hull(np.zeros((len(rig), H, W), bool), (0.0, np.nan, 0.0))
    with pytest.raises(InputError, match="capture"):
        carve.make_carver(rig, grid.shape, grid.voxel_size, capture=GridSpec(voxel_size=0.1))


# --------------------------------------------------------------------------------------------
# The hull contains the body (CMU frames, rendered by jaxskel.render)
# --------------------------------------------------------------------------------------------


def deepest(parts, points) -> np.ndarray:
    """For each point, its greatest depth inside a convex part (the distance to that part's nearest
    face plane, = to its surface), negative outside every part; ``planes``: n . x + d <= 0 inside."""
    best = np.full(len(points), -1.0)
    for part in parts:
        lo, hi = part.vertices.min(axis=0), part.vertices.max(axis=0)
        near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
        if len(near):
            depth = -np.max(points[near] @ part.planes[:, :3].T + part.planes[:, 3], axis=1)
            best[near] = np.maximum(best[near], depth)
    return best


def deep_inside(parts, grid: GridSpec, depth: float) -> np.ndarray:
    """Voxels whose centre lies inside the body farther than ``depth`` from its surface (a superset).

    A centre that deep inside one convex part is deep inside the union. Near the seams between
    parts, the ball of radius ``depth`` is sampled in 42 directions and must lie inside the union,
    which keeps every truly deep voxel (and may keep a few more, never fewer).
    """
    from jaxskel.body import unit_sphere

    centres = grid.centers().reshape(-1, 3)
    lo = np.min([p.vertices.min(axis=0) for p in parts], axis=0)
    hi = np.max([p.vertices.max(axis=0) for p in parts], axis=0)
    candidates = np.flatnonzero(np.all((centres >= lo) & (centres <= hi), axis=1))
    best = deepest(parts, centres[candidates])
    deep = np.zeros(len(centres), bool)
    deep[candidates[best >= depth]] = True
    seam = candidates[(best >= 0) & (best < depth)]
    samples = centres[seam][:, None, :] + depth * unit_sphere(1)[None]
    keep = np.all(deepest(parts, samples.reshape(-1, 3)).reshape(len(seam), -1) >= 0, axis=1)
    deep[seam[keep]] = True
    return deep.reshape(grid.shape)


@pytest.mark.data
@pytest.mark.parametrize("trial, frame", [("02_01", 120), ("13_17", 400), ("01_01", 60)])
def test_hull_contains_the_body(cmu_dir, trial, frame):
    from jaxskel import body, mocap, render

    skeleton, motion = mocap.load_cmu_trial(cmu_dir, trial)
    positions, names = mocap.forward_kinematics(skeleton, motion.select(slice(frame, frame + 1)))
    pose = positions[0]
    root = pose[names.index("root")]
    rig = camera.ring_rig(center_xy=tuple(root[:2]), target=(root[0], root[1], camera.RING_TARGET[2]))
    silhouettes = render.render_silhouettes(rig, pose, names)
    result = carve.carve_frame(silhouettes, carve.make_carver(rig))
    assert result.status == "ok", result.status  # the whole person is inside the placed grid
    # The body mesh (body.body_mesh) is the union of these convex parts.
    deep = deep_inside(body.body_polytopes(pose, names), result.grid, depth=result.grid.voxel_size * math.sqrt(3) / 2)
    assert deep.sum() > 5000
    missing = deep & ~result.occupancy
    assert not missing.any(), (
        f"{int(missing.sum())} of {int(deep.sum())} voxels deep inside the body are not in the hull"
    )
