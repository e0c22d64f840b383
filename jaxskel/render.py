"""Exact binary silhouettes of a posed body for every camera of a rig.

Pixel ``(row, col)`` of camera ``c`` is ``True`` exactly when the ray through the pixel centre
``(u, v) = (col, row)`` (lens distortion undone) hits the body. The body is a union of convex
polyhedra (:mod:`jaxskel.body`), so a ray hits it iff it hits one part, and for a part entirely in
front of the camera the ray through normalised image point ``q`` hits it iff ``q`` lies in the
convex polygon the part projects to (the convex hull of its projected vertices). No voxels and
nothing of the carving code are involved.

Two exact rasterisers of those polygons:

* distortion-free cameras (the synthetic rigs): the pinhole projection is affine in the image
  plane, so each polygon is scan-converted row by row in pixel coordinates. The polygon's outline
  is formed by the part's *silhouette edges* (edges between a face turned towards the camera and
  one turned away); for each pixel row and part, the span is [min, max] of the crossings of those
  edges with the row (other crossings lie inside the span), and pixel centres inside the closed
  span are set. All cameras and parts are done at once in NumPy.
* cameras with distortion: pixel centres are undistorted once per camera
  (:func:`jaxskel.camera.normalised_pixel_grid`, cached) and tested against each part's
  projected convex polygon (2D Qhull) inside a bounding window.

Pixel centres exactly on a polygon's edge may fall either way (floating point); any other pixel is
decided exactly for the polyhedral mesh.
"""

from __future__ import annotations

import dataclasses
import weakref
from collections.abc import Iterator, Sequence

import numpy as np
from jaxtyping import Bool, Float
from scipy.spatial import ConvexHull, QhullError

from jaxskel.body import PART_NAMES, BodyShape, Polytope, body_polytopes, polytope
from jaxskel.camera import Camera, Rig, normalised_pixel_grid
from jaxskel.errors import InputError, describe_array

# Parts must lie at least this far (metres) in front of every camera: a part reaching behind the
# camera plane has no bounded projection (and a camera inside a part sees nothing else).
MIN_DEPTH = 1e-6


@dataclasses.dataclass(frozen=True, eq=False)
class ConvexParts:
    """Convex polyhedra packed into flat arrays for rendering (see :func:`convex_parts`).

    ``vertices`` (V, 3) metres and ``vertex_part`` (V,) their part; ``faces`` (F, 3) vertex indices
    wound counter-clockwise seen from outside; ``planes`` (F, 4) with ``n . x + d <= 0`` inside
    (``n`` outward, unit); ``neighbors`` (F, 3) the face across the edge opposite each corner;
    ``names`` one per part.
    """

    vertices: np.ndarray
    vertex_part: np.ndarray
    faces: np.ndarray
    planes: np.ndarray
    neighbors: np.ndarray
    names: tuple[str, ...]

    @property
    def n_parts(self) -> int:
        return len(self.names)


def convex_parts(parts: Sequence, names: Sequence[str] | None = None) -> ConvexParts:
    """Pack convex parts for :func:`render_parts`.

    Each part is a :class:`jaxskel.body.Polytope`, a ``trimesh.Trimesh`` (its vertices are used)
    or an (n, 3) array of points; what is rendered is the convex hull of its vertices (for a
    convex mesh, the mesh itself).
    """
    parts = list(parts)
    if not parts:
        raise InputError("parts: expected at least one convex part, got none")
    names = tuple(names) if names is not None else tuple(f"part{i}" for i in range(len(parts)))
    if len(names) != len(parts):
        raise InputError(f"names: expected one name per part ({len(parts)}), got {len(names)}")
    polytopes = []
    for j, part in enumerate(parts):
        if isinstance(part, Polytope):
            polytopes.append(part)
            continue
        points = np.asarray(getattr(part, "vertices", part), dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
            raise InputError(f"parts[{j}] ('{names[j]}'): expected finite points (n, 3), got {describe_array(points)}")
        try:
            polytopes.append(polytope(points))
        except QhullError as error:
            raise InputError(
                f"parts[{j}] ('{names[j]}'): expected a solid (points not all in one plane), got a degenerate hull"
            ) from error
    n_vertices = np.cumsum([0] + [len(p.vertices) for p in polytopes])
    n_faces = np.cumsum([0] + [len(p.faces) for p in polytopes])
    return ConvexParts(
        vertices=np.concatenate([p.vertices for p in polytopes]),
        vertex_part=np.repeat(np.arange(len(polytopes)), np.diff(n_vertices)),
        faces=np.concatenate([p.faces + n_vertices[j] for j, p in enumerate(polytopes)]),
        planes=np.concatenate([p.planes for p in polytopes]),
        neighbors=np.concatenate([p.neighbors + n_faces[j] for j, p in enumerate(polytopes)]),
        names=names,
    )


def render_parts(rig: Rig | Camera, parts) -> Bool[np.ndarray, "C H W"]:
    """Silhouettes (C, H, W) of the union of convex ``parts`` (a :class:`ConvexParts`, or anything :func:`convex_parts` takes)."""
    rig = Rig((rig,)) if isinstance(rig, Camera) else rig
    parts = parts if isinstance(parts, ConvexParts) else convex_parts(parts)
    _check_in_front(rig, parts)
    H, W = rig.image_shape
    pinhole = [i for i, c in enumerate(rig.cameras) if not np.any(c.dist)]
    if len(pinhole) == len(rig):
        return _render_pinhole(list(rig.cameras), parts, H, W)
    out = np.zeros((len(rig), H, W), dtype=bool)
    if pinhole:
        out[pinhole] = _render_pinhole([rig.cameras[i] for i in pinhole], parts, H, W)
    for i, camera in enumerate(rig.cameras):
        if i not in pinhole:
            _render_distorted(camera, parts, out[i])
    return out


def render_silhouettes(
    rig: Rig, positions: Float[np.ndarray, "P 3"], names: Sequence[str], shape: BodyShape = BodyShape()
) -> Bool[np.ndarray, "C H W"]:
    """Exact silhouettes (C, H, W) of the body of :mod:`jaxskel.body` posed by one frame, in the rig's camera order.

    ``positions`` (P, 3) metres and ``names`` are one frame in the contract's CMU point format;
    ``shape`` sets the body's radii. ``True`` = the pixel centre's ray hits the body.
    """
    return render_parts(rig, convex_parts(body_polytopes(positions, names, shape), PART_NAMES))


def render_sequence(
    rig: Rig, positions: Float[np.ndarray, "F P 3"], names: Sequence[str], shape: BodyShape = BodyShape()
) -> Iterator[Bool[np.ndarray, "C H W"]]:
    """:func:`render_silhouettes` of every frame of ``positions`` (F, P, 3), yielded one frame at a
    time (a sequence's images, 3 MB per frame for 10 cameras at 640 x 480, need not fit in memory)."""
    for frame in positions:
        yield render_silhouettes(rig, frame, names, shape)


def _check_in_front(rig: Rig, parts: ConvexParts) -> None:
    depth = parts.vertices @ rig.R[:, 2, :].T + rig.t[:, 2]  # (V, C)
    bad = depth <= MIN_DEPTH
    if np.any(bad):
        problems = []
        for c in np.nonzero(bad.any(axis=0))[0]:
            listed = ", ".join(f"'{parts.names[j]}'" for j in np.unique(parts.vertex_part[bad[:, c]]))
            problems.append(f"camera '{rig.names[c]}' (parts {listed}; minimum depth {depth[:, c].min():.3g} m)")
        raise InputError(
            f"{'; '.join(problems)}: expected every body part entirely in front of the camera, "
            "got part of it behind the camera (or the camera inside it)"
        )


def _render_pinhole(cameras: list[Camera], parts: ConvexParts, H: int, W: int) -> np.ndarray:
    C, n_parts = len(cameras), parts.n_parts
    K = np.stack([c.K for c in cameras])
    Rt = np.concatenate([np.stack([c.R for c in cameras]), np.stack([c.t for c in cameras])[:, :, None]], axis=2)
    centers = np.stack([c.center for c in cameras])

    # Silhouette edges: corner k of a face turned towards the camera, whose neighbour across the
    # opposite edge is turned away.
    front = (parts.planes[:, :3] @ centers.T + parts.planes[:, 3:]).T > 0  # (C, F)
    ci, fi, ki = np.nonzero(front[:, :, None] & ~front[:, parts.neighbors])
    a, b = parts.faces[fi, (ki + 1) % 3], parts.faces[fi, (ki + 2) % 3]

    # Pixel coordinates of the edge ends (pinhole, so affine in the image plane).
    P = K @ Rt  # (C, 3, 4)
    ends = np.concatenate([parts.vertices[a], parts.vertices[b]])
    cams = np.concatenate([ci, ci])
    q = np.einsum("eij,ej->ei", P[cams, :, :3], ends) + P[cams, :, 3]
    uv = q[:, :2] / q[:, 2:]
    ua, ub = np.split(uv[:, 0], 2)
    va, vb = np.split(uv[:, 1], 2)
    part = parts.vertex_part[a]

    # Each edge crosses the pixel rows r with min(va, vb) <= r <= max(va, vb).
    r0 = np.clip(np.ceil(np.minimum(va, vb)), 0, H).astype(np.int64)
    r1 = np.clip(np.floor(np.maximum(va, vb)), -1, H - 1).astype(np.int64)
    counts = np.maximum(r1 - r0 + 1, 0)
    edge = np.repeat(np.arange(len(counts)), counts)
    rows = r0[edge] + np.arange(len(edge)) - np.repeat(np.cumsum(counts) - counts, counts)
    dv = vb[edge] - va[edge]
    flat = dv == 0  # an edge lying along a row contributes both ends
    with np.errstate(divide="ignore", invalid="ignore"):
        u = ua[edge] + (rows - va[edge]) * (ub[edge] - ua[edge]) / dv
    lo = np.where(flat, np.minimum(ua[edge], ub[edge]), u)
    hi = np.where(flat, np.maximum(ua[edge], ub[edge]), u)

    # Span of each (camera, part, row): the extreme crossings.
    key = (ci[edge] * n_parts + part[edge]) * H + rows
    left = np.full(C * n_parts * H, np.inf)
    right = np.full(C * n_parts * H, -np.inf)
    np.minimum.at(left, key, lo)
    np.maximum.at(right, key, hi)
    span = np.nonzero(left <= right)[0]
    start = np.clip(np.ceil(left[span]), 0, W).astype(np.int64)
    end = np.clip(np.floor(right[span]), -1, W - 1).astype(np.int64)
    keep = start <= end
    span, start, end = span[keep], start[keep], end[keep]
    cam, row = span // (n_parts * H), span % H

    # Fill the spans: +1 at the first pixel, -1 after the last, running sum per row within each
    # camera's bounding window.
    count_type = np.int8 if n_parts < 127 else np.int32
    diff = np.zeros((C, H, W + 1), dtype=count_type)
    line = (cam * H + row) * (W + 1)
    np.add.at(diff.reshape(-1), line + start, 1)
    np.add.at(diff.reshape(-1), line + end + 1, -1)
    out = np.zeros((C, H, W), dtype=bool)
    bounds = np.searchsorted(cam, np.arange(C + 1))  # span is sorted, hence cam too
    for c in range(C):
        s, e = bounds[c], bounds[c + 1]
        if s == e:
            continue
        r_lo, r_hi = row[s:e].min(), row[s:e].max() + 1
        c_lo, c_hi = start[s:e].min(), end[s:e].max() + 1
        window: np.ndarray = np.cumsum(diff[c, r_lo:r_hi, c_lo:c_hi], axis=1, dtype=count_type)
        out[c, r_lo:r_hi, c_lo:c_hi] = window > 0
    return out


# Per camera: the undistorted-y range of each pixel row and the undistorted-x range of each
# column, to find the pixel window that can see a part.
_RANGES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _grid_ranges(camera: Camera):
    ranges = _RANGES.get(camera)
    if ranges is None:
        grid = normalised_pixel_grid(camera)
        with np.errstate(invalid="ignore"):
            ranges = (
                np.nan_to_num(np.nanmin(grid[..., 1], axis=1), nan=np.inf),
                np.nan_to_num(np.nanmax(grid[..., 1], axis=1), nan=-np.inf),
                np.nan_to_num(np.nanmin(grid[..., 0], axis=0), nan=np.inf),
                np.nan_to_num(np.nanmax(grid[..., 0], axis=0), nan=-np.inf),
            )
        _RANGES[camera] = ranges
    return ranges


def _render_distorted(camera: Camera, parts: ConvexParts, out: np.ndarray) -> None:
    grid = normalised_pixel_grid(camera)
    row_lo, row_hi, col_lo, col_hi = _grid_ranges(camera)
    cam = parts.vertices @ camera.R.T + camera.t
    xy = cam[:, :2] / cam[:, 2:]
    for j in range(parts.n_parts):
        points = xy[parts.vertex_part == j]
        (x0, y0), (x1, y1) = points.min(axis=0), points.max(axis=0)
        rows = np.nonzero((row_hi >= y0) & (row_lo <= y1))[0]
        cols = np.nonzero((col_hi >= x0) & (col_lo <= x1))[0]
        if len(rows) == 0 or len(cols) == 0:
            continue
        hull = ConvexHull(points)
        r = slice(rows[0], rows[-1] + 1)
        c = slice(cols[0], cols[-1] + 1)
        window = grid[r, c]
        with np.errstate(invalid="ignore"):
            inside = np.all(window @ hull.equations[:, :2].T + hull.equations[:, 2] <= 0, axis=-1)
        out[r, c] |= inside
