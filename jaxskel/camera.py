"""Pinhole cameras with OpenCV's 5-coefficient radial-tangential distortion, and camera rigs.

Conventions (OpenCV's): a world point X (metres, z up) maps to camera coordinates
``x_c = R @ X + t``; the camera looks along +z_c, x_c to the right, y_c down. Pixel (u, v) has u
along image columns and v along rows, with pixel centres at integer coordinates, so pixel
``image[row, col]`` covers ``u in [col - 0.5, col + 0.5)``. Distortion coefficients are
``(k1, k2, p1, p2, k3)``.

Beyond the core: :func:`look_at_camera` and :func:`ring_rig` (synthetic studios),
:func:`undistort_points`, :func:`pixel_rays` and :func:`normalised_pixel_grid` (rays of pixel
centres). Rig files (this package's YAML, OpenCV XML calibrations) are read and written by
:mod:`jaxskel.calib`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import weakref
from collections.abc import Sequence
from typing import cast

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxskel.errors import InputError


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera. ``t`` is in metres; ``width``/``height`` in pixels."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    dist: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(5))
    name: str = "cam"

    def __post_init__(self):
        for field, shape in (("K", (3, 3)), ("R", (3, 3)), ("t", (3,)), ("dist", (5,))):
            raw = getattr(self, field)
            try:
                value = np.asarray(raw, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(
                    f"Camera '{self.name}'.{field}: expected an array of numbers of shape {shape}, got {repr(raw)[:120]}"
                ) from None
            if value.shape != shape:
                raise InputError(f"Camera '{self.name}'.{field}: expected shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise InputError(f"Camera '{self.name}'.{field}: expected finite values, got {value.tolist()}")
            value.setflags(write=False)
            object.__setattr__(self, field, value)
        if abs(np.linalg.det(self.K)) < 1e-12 or self.K[2, 2] == 0:
            raise InputError(f"Camera '{self.name}'.K: expected an invertible camera matrix, got {self.K.tolist()}")
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-6) or np.linalg.det(self.R) < 0:
            raise InputError(
                f"Camera '{self.name}'.R: expected a rotation matrix (orthonormal, det +1), got {self.R.tolist()}"
            )
        for field in ("width", "height"):
            value = getattr(self, field)
            is_number = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
            if not is_number or int(value) != value or value <= 0:
                raise InputError(
                    f"Camera '{self.name}'.{field}: expected a positive integer number of pixels, got {value!r}"
                )
            object.__setattr__(self, field, int(value))

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    def project(
        self, points: Float[np.ndarray, "*batch 3"]
    ) -> tuple[Float[np.ndarray, "*batch 2"], Float[np.ndarray, "*batch"]]:
        """World points -> (pixel coordinates (u, v), depth along the optical axis)."""
        return project_points(self.K, self.R, self.t, self.dist, np.asarray(points, dtype=np.float64))


def project_points(K, R, t, dist, points):
    """Projection of ``points`` (..., 3) with distortion; NumPy in, NumPy out: ((..., 2) pixels, (...) depth)."""
    cam = points @ R.T + t
    depth = cam[..., 2]
    safe = np.where(np.abs(depth) < 1e-12, 1e-12, depth)
    x, y = cam[..., 0] / safe, cam[..., 1] / safe
    xd, yd = _distort(x, y, dist, np)
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return np.stack([u, v], axis=-1), depth


def project_points_jax(
    K: Float[Array, "3 3"],
    R: Float[Array, "3 3"],
    t: Float[Array, 3],
    dist: Float[Array, 5],
    points: Float[Array, "*batch 3"],
) -> tuple[Float[Array, "*batch 2"], Float[Array, "*batch"]]:
    """The same projection in jax.numpy, for one camera (vmap over cameras)."""
    cam = points @ R.T + t.reshape((1,) * (points.ndim - 1) + (3,))  # explicit rank: no implicit promotion
    depth = cam[..., 2]
    safe = jnp.where(jnp.abs(depth) < 1e-12, 1e-12, depth)
    x, y = cam[..., 0] / safe, cam[..., 1] / safe
    xd, yd = _distort(x, y, dist, jnp)
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return jnp.stack([u, v], axis=-1), depth


def _distort(x, y, dist, xp):
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


@dataclasses.dataclass(frozen=True, eq=False)
class Rig:
    """Cameras that share one image size, as carving needs stacked (C, H, W) silhouettes."""

    cameras: tuple[Camera, ...]

    def __post_init__(self):
        try:
            cameras = tuple(self.cameras)
        except TypeError:
            raise InputError(f"Rig.cameras: expected a sequence of Camera, got {type(self.cameras).__name__}") from None
        if not cameras:
            raise InputError("Rig.cameras: expected at least one camera, got none")
        wrong = [i for i, c in enumerate(cameras) if not isinstance(c, Camera)]
        if wrong:
            raise InputError(f"Rig.cameras[{wrong[0]}]: expected a Camera, got {type(cameras[wrong[0]]).__name__}")
        sizes: dict[tuple[int, int], list[str]] = {}
        for c in cameras:
            sizes.setdefault((c.width, c.height), []).append(repr(c.name))
        if len(sizes) != 1:
            listed = "; ".join(f"{w}x{h} for {', '.join(names)}" for (w, h), names in sizes.items())
            raise InputError(f"Rig.cameras: expected one image size (width x height) for all cameras, got {listed}")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise InputError(f"Rig.cameras: expected unique camera names, got {names}")
        object.__setattr__(self, "cameras", cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.cameras[0].height, self.cameras[0].width)

    @property
    def K(self) -> Float[np.ndarray, "C 3 3"]:
        return np.stack([c.K for c in self.cameras])

    @property
    def R(self) -> Float[np.ndarray, "C 3 3"]:
        return np.stack([c.R for c in self.cameras])

    @property
    def t(self) -> Float[np.ndarray, "C 3"]:
        return np.stack([c.t for c in self.cameras])

    @property
    def dist(self) -> Float[np.ndarray, "C 5"]:
        return np.stack([c.dist for c in self.cameras])

    @property
    def centers(self) -> Float[np.ndarray, "C 3"]:
        return np.stack([c.center for c in self.cameras])

    def subset(self, n: int) -> Rig:
        """The first ``n`` cameras (rigs from :func:`ring_rig` spread any prefix around the ring)."""
        return Rig(self.cameras[:n])


# --------------------------------------------------------------------------------------------
# Synthetic cameras and studio rigs
# --------------------------------------------------------------------------------------------

Real = float | int
Vector = Sequence[Real] | np.ndarray

# Field of view (horizontal, across the image width) used when neither a focal length nor a field
# of view is given.
DEFAULT_FOV_DEG = 60.0


def _vector3(value, what: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise InputError(f"{what}: expected three finite numbers, got {np.asarray(value).tolist()!r}")
    return array


def look_at_camera(
    center: Vector,
    target: Vector,
    up: Vector = (0.0, 0.0, 1.0),
    width: int = 640,
    height: int = 480,
    focal_px: Real | None = None,
    fov_deg: Real | None = None,
    name: str = "cam",
    dist: Vector | None = None,
) -> Camera:
    """A camera at ``center`` (metres) whose optical axis passes through ``target``.

    ``up`` is the world direction that appears upwards in the image (default +z). The focal length
    is ``focal_px`` pixels, or follows from ``fov_deg``, the horizontal field of view across the
    full image width (``f = (width / 2) / tan(fov / 2)``); with neither, ``fov_deg`` =
    :data:`DEFAULT_FOV_DEG`. Square pixels, no skew, principal point at the image centre
    ``((width - 1) / 2, (height - 1) / 2)`` (pixel centres are at integers). ``dist`` are OpenCV's
    ``(k1, k2, p1, p2, k3)``, zero by default.
    """
    for what, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value <= 0:
            raise InputError(
                f"look_at_camera('{name}').{what}: expected a positive integer number of pixels, got {value!r}"
            )
    center = _vector3(center, f"look_at_camera('{name}').center")
    target = _vector3(target, f"look_at_camera('{name}').target")
    up = _vector3(up, f"look_at_camera('{name}').up")
    if focal_px is not None and fov_deg is not None:
        raise InputError(
            f"look_at_camera('{name}'): expected focal_px or fov_deg, got both ({focal_px!r}, {fov_deg!r})"
        )
    if focal_px is None:
        fov = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
        if not (math.isfinite(fov) and 0 < fov < 180):
            raise InputError(f"look_at_camera('{name}').fov_deg: expected a number in (0, 180), got {fov!r}")
        focal_px = (width / 2) / math.tan(math.radians(fov) / 2)
    if not (math.isfinite(focal_px) and focal_px > 0):
        raise InputError(f"look_at_camera('{name}').focal_px: expected a positive number, got {focal_px!r}")
    forward = target - center
    if np.linalg.norm(forward) < 1e-9:
        raise InputError(
            f"look_at_camera('{name}'): expected the target in front of the camera, got target == center {center.tolist()}"
        )
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9 * np.linalg.norm(up) or np.linalg.norm(up) == 0:
        raise InputError(
            f"look_at_camera('{name}').up: expected a direction not parallel to the view direction {forward.tolist()}, got {up.tolist()}"
        )
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    K = np.array([[focal_px, 0.0, (width - 1) / 2], [0.0, focal_px, (height - 1) / 2], [0.0, 0.0, 1.0]])
    try:
        dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(
            f"look_at_camera('{name}').dist: expected five numbers (k1, k2, p1, p2, k3), got {dist!r}"
        ) from None
    return Camera(K=K, R=R, t=-R @ center, width=width, height=height, dist=dist, name=name)


def ring_order(n: int) -> tuple[int, ...]:
    """Order in which :func:`ring_rig` uses its ``n`` equally spaced ring slots.

    Greedy farthest-point order: slot 0 first, then repeatedly the slot that (1) is farthest, in
    circular distance, from the slots already taken, (2) leaves the most even gaps (smallest sum of
    squared gaps), (3) keeps the taken slots most balanced (smallest resultant of their unit
    vectors), (4) is lowest. Every
    prefix is thus spread around the ring and all ``n`` are equally spaced; n = 10 gives
    0, 5, 2, 7, 3, 8, 1, 6, 4, 9 (2 cameras opposite, 4 at 72/108 degree gaps, ...).
    """
    if int(n) != n or n < 1:
        raise InputError(f"ring_order.n: expected a positive integer, got {n!r}")
    n = int(n)
    angles = 2 * np.pi * np.arange(n) / n
    order = [0]
    while len(order) < n:
        best, best_key = None, None
        for slot in range(n):
            if slot in order:
                continue
            taken = sorted(order + [slot])
            min_distance = min(min(abs(slot - o), n - abs(slot - o)) for o in order)
            gaps = [(taken[(i + 1) % len(taken)] - taken[i]) % n or n for i in range(len(taken))]
            resultant = round(float(np.hypot(np.cos(angles[taken]).sum(), np.sin(angles[taken]).sum())), 9)
            key = (-min_distance, sum(g * g for g in gaps), resultant, slot)
            if best_key is None or key < best_key:
                best, best_key = slot, key
        order.append(cast(int, best))  # a free slot exists while len(order) < n
    return tuple(order)


# Defaults of ring_rig: a 10-camera studio (the paper's camera count) on two rings 4.5 m from the
# capture centre. A standing person up to 2 m tall (0.3 m body radius), anywhere within 1.5 m of
# the centre, is fully inside every image with about 10 px to spare (checked in
# tests/test_camera.py); a person at the centre is about 200 px tall at 640 x 480.
RING_RADIUS = 4.5
RING_HEIGHTS = (1.0, 2.5)
RING_TARGET = (0.0, 0.0, 1.0)
RING_FOV_DEG = 65.0


def ring_rig(
    n_cameras: int = 10,
    radius: Real = RING_RADIUS,
    heights: Sequence[Real] = RING_HEIGHTS,
    target: Vector = RING_TARGET,
    width: int = 640,
    height: int = 480,
    fov_deg: Real = RING_FOV_DEG,
    center_xy: Sequence[Real] = (0.0, 0.0),
    azimuth_deg: Real = 0.0,
    name_prefix: str = "cam",
) -> Rig:
    """``n_cameras`` cameras on one or more horizontal rings around ``center_xy``, all looking at ``target``.

    The ring slots are ``n_cameras`` equally spaced azimuths ``azimuth_deg + 360 * s / n_cameras``
    (degrees, from +x towards +y) on a circle of ``radius`` metres; slot ``s`` stands at height
    ``heights[s % len(heights)]`` (metres), so neighbouring cameras alternate between the rings.
    Camera ``k`` (named ``f"{name_prefix}{k}"``) takes slot :func:`ring_order` ``[k]``, so any
    prefix :meth:`Rig.subset` is spread around the ring (and, for two rings and an even count,
    over both heights: the order takes opposite slots, whose parities differ, in pairs). ``fov_deg`` is the
    horizontal field of view; images are ``width`` x ``height`` pixels, distortion-free.

    Defaults (:data:`RING_RADIUS`, :data:`RING_HEIGHTS`, :data:`RING_TARGET`, :data:`RING_FOV_DEG`):
    10 cameras, radius 4.5 m, heights 1.0 and 2.5 m, looking at (0, 0, 1) m, 65 degree horizontal
    field of view (about 51 degrees vertically) at 640 x 480.
    """
    if int(n_cameras) != n_cameras or n_cameras < 1:
        raise InputError(f"ring_rig.n_cameras: expected a positive integer, got {n_cameras!r}")
    if not (math.isfinite(radius) and radius > 0):
        raise InputError(f"ring_rig.radius: expected a positive number of metres, got {radius!r}")
    heights = tuple(float(h) for h in heights)
    if not heights or not all(math.isfinite(h) for h in heights):
        raise InputError(f"ring_rig.heights: expected one or more finite heights in metres, got {heights!r}")
    target = _vector3(target, "ring_rig.target")
    cx, cy = (float(c) for c in center_xy)
    cameras = []
    for k, slot in enumerate(ring_order(int(n_cameras))):
        azimuth = math.radians(azimuth_deg) + 2 * math.pi * slot / n_cameras
        center = (cx + radius * math.cos(azimuth), cy + radius * math.sin(azimuth), heights[slot % len(heights)])
        cameras.append(
            look_at_camera(center, target, width=width, height=height, fov_deg=fov_deg, name=f"{name_prefix}{k}")
        )
    return Rig(tuple(cameras))


def check_in_front(cameras: Rig | Sequence[Camera], point: Vector, what: str = "capture area") -> None:
    """Raise :class:`InputError` naming every camera that does not have ``point`` in front of it."""
    point = _vector3(point, f"check_in_front.point ({what})")
    cameras = cameras.cameras if isinstance(cameras, Rig) else tuple(cameras)
    behind = [(c.name, float((c.R @ point + c.t)[2])) for c in cameras if not (c.R @ point + c.t)[2] > 0]
    if behind:
        listed = ", ".join(f"'{n}' (depth {d:.3f} m)" for n, d in behind)
        raise InputError(f"camera {listed}: expected the {what} {point.tolist()} in front of the camera, got it behind")


# --------------------------------------------------------------------------------------------
# Undistortion and pixel rays
# --------------------------------------------------------------------------------------------

# Reprojection residual (normalised image units, ~1e-9 px at a 500 px focal length) below which an
# undistorted point counts as converged; larger residuals mean the pixel has no preimage.
UNDISTORT_TOLERANCE = 1e-12


def undistort_points(
    K: Float[np.ndarray, "3 3"],
    dist: Float[np.ndarray, 5],
    uv: Float[np.ndarray, "*batch 2"],
    iterations: int = 20,
) -> Float[np.ndarray, "*batch 2"]:
    """Normalised image coordinates ``(x, y)`` (the ray ``(x, y, 1)`` in camera coordinates) of pixels ``uv``.

    Inverts the distortion of :func:`project_points` as OpenCV's ``undistortPoints`` does
    (fixed-point iteration ``x = (x_d - tangential(x)) / radial(x)``, ``iterations`` steps; OpenCV's
    default is 5), then polishes with Newton steps on the exact Jacobian so that the result
    reprojects onto ``uv`` to about 1e-9 px. Pixels the lens model does not reach from its central,
    orientation-preserving part (beyond the fold of a strong barrel distortion, e.g. the corners of
    wide-angle images) come back as NaN.
    """
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    fx, skew, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    yd = (uv[..., 1] - cy) / fy
    xd = (uv[..., 0] - cx - skew * yd) / fx
    if not np.any(dist):
        return np.stack([xd, yd], axis=-1)
    k1, k2, p1, p2, k3 = dist
    x, y = xd.copy(), yd.copy()
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            r2 = x * x + y * y
            icdist = 1.0 / (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) * icdist, (yd - dy) * icdist
        for _ in range(6):
            det, step_x, step_y = _newton_step(x, y, xd, yd, dist)
            x, y = x - step_x, y - step_y
        det, _, _ = _newton_step(x, y, xd, yd, dist)
        ex, ey = _distort(x, y, dist, np)
        good = (np.hypot(ex - xd, ey - yd) < UNDISTORT_TOLERANCE) & (det > 0)
    return np.stack([np.where(good, x, np.nan), np.where(good, y, np.nan)], axis=-1)


def _newton_step(x, y, xd, yd, dist):
    """(Jacobian determinant, Newton step) of solving distort(x, y) = (xd, yd)."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    ex, ey = _distort(x, y, dist, np)
    ex, ey = ex - xd, ey - yd
    a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x  # d x_d / d x
    b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y  # d x_d / d y
    c = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y  # d y_d / d x
    d = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x  # d y_d / d y
    det = a * d - b * c
    return det, (d * ex - b * ey) / det, (a * ey - c * ex) / det


def pixel_rays(
    camera: Camera, uv: Float[np.ndarray, "*batch 2"]
) -> tuple[Float[np.ndarray, 3], Float[np.ndarray, "*batch 3"]]:
    """World rays through pixels ``uv`` of ``camera``: (its centre, unit directions); NaN where undistortion fails."""
    xy = undistort_points(camera.K, camera.dist, uv)
    d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    d_world = d_cam @ camera.R  # R^T d, for row vectors
    return camera.center, d_world / np.linalg.norm(d_world, axis=-1, keepdims=True)


def pixel_grid(height: int, width: int) -> Float[np.ndarray, "H W 2"]:
    """Pixel-centre coordinates ``(u, v) = (col, row)`` of every pixel of a ``height`` x ``width`` image."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], axis=-1)


# Cameras are immutable, so their undistorted pixel grids are computed once and kept while the
# camera lives.
_NORMALISED_GRIDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def normalised_pixel_grid(camera: Camera) -> Float[np.ndarray, "H W 2"]:
    """:func:`undistort_points` of every pixel centre of ``camera`` (read-only; cached per camera)."""
    grid = _NORMALISED_GRIDS.get(camera)
    if grid is None:
        grid = undistort_points(camera.K, camera.dist, pixel_grid(camera.height, camera.width))
        grid.setflags(write=False)
        _NORMALISED_GRIDS[camera] = grid
    return grid
