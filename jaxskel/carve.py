"""Space carving (paper §3, §4.1): the visual hull of a frame's silhouettes on a voxel grid, in jitted JAX.

The rule
--------
A camera *sees* a voxel when the voxel's centre lies in front of it (depth > 0) and projects, with
lens distortion, onto a pixel of its image: pixel ``(row, col) = (floor(v + 0.5), floor(u + 0.5))``
with ``0 <= col < W`` and ``0 <= row < H`` (pixel centres at integers, as in :mod:`jaxskel.camera`).
A voxel is **occupied** when

1. every camera that sees it has a foreground pixel there, and
2. at least ``min_views`` cameras see it (default :data:`DEFAULT_MIN_VIEWS` = 2).

A camera that cannot see a voxel does not vote against it (most carving systems do this). Why 2 and
not "all cameras": the visual hull must contain the body (the later stages rely on it), and with
"all cameras" a hand that leaves one image would be carved away without notice; one view is never
enough (a lone silhouette is an unbounded cone), two views are the least that bound a voxel. With
the paper's set-up (and :func:`jaxskel.camera.ring_rig`) every camera sees the whole fine grid, so the
rule reduces to the paper's "inside the silhouette in every camera". Pass ``min_views=len(rig)``
for the strict rule.

API
---
- :func:`carve_hull` ``(silhouettes (C,H,W), rig, grid) -> occupancy (X,Y,Z)``: the hull on a
  given grid (a :class:`jaxskel.grid.GridSpec`), as a device array.
- :func:`make_carver` ``(rig, grid_shape, voxel_size, ...) -> Carver``: the compiled carver of one
  rig and one grid size; it holds the rig on the device and compiles its kernels once. The grid's
  origin and the silhouettes are traced: a new frame or a new origin never recompiles.
- :func:`carve_frame` ``(silhouettes, carver) -> CarveResult``: places the fine grid from the
  silhouettes alone, then carves it; :func:`carve_batch` does the same for ``(F,C,H,W)`` frames
  with ``vmap``.
- :func:`carve_hull_numpy`: a plain NumPy implementation of the same rule that projects every
  voxel with :func:`jaxskel.camera.project_points` (the tests' reference);
  :func:`carve_hull_tables` the same from projections computed once per rig (the benchmark's peer).

Grid placement (:func:`carve_frame`)
-----------------------------------
1. A coarse carve of the capture area (:attr:`Carver.capture`, see :func:`capture_grid`: the box,
   from the floor up, around the rig's common field of view, in blocks of
   :data:`COARSE_BLOCK` = 16 voxels = 24 cm). A coarse block is kept when it *may* hold an
   occupied voxel (the conservative block test below), so the coarse occupancy contains the hull.
2. The fine grid (its shape and voxel size fixed, the paper's 96 x 96 x 128 x 15 mm by default) is
   centred in x and y on the bounding box of the largest 26-connected piece of kept coarse blocks
   (the person; among pieces of equal size the one nearest the capture area's centre), so that a
   second person or an object apart from the person does not pull the grid off them; its bottom is
   the capture area's floor unless that piece reaches higher than the grid is tall, then it is the
   bottom of its lowest block (a jump). The origin is snapped to the voxel lattice of the capture area.
3. ``CarveResult.fits`` says whether every kept coarse block lies inside the fine grid (then
   nothing can have been cut); ``touches_border`` whether the carved hull reaches a face of the
   fine grid other than a face lying on the floor (then the person most likely continues outside).
   ``status`` sums both up (``"ok"``, ``"cut"``, ``"extra"``, ``"empty"``). Nothing is cut
   silently; nothing comes from ground truth.

Fast path
---------
Coarse to fine with block tests: per camera a summed-area table of the silhouette pooled to 8 x 8
pixel cells ("any foreground") is built by two small matrix products. A block of voxels is
*vetoed* by a camera when all its corners are in front, the bounding box of their projections
(widened by :data:`MARGIN_PX` for lens distortion and rounding) lies inside the image and the
table says the box holds no foreground: then every voxel centre of the block is seen by that camera
and falls on background. Blocks that no camera vetoes and that at least ``min_views`` cameras may
see are candidates. The fine grid is tested in 8^3-voxel blocks, the candidates' eight 4^3
sub-blocks are tested again, and only the voxels of candidate 4^3 blocks are projected and looked
up, in static-capacity lists (:attr:`Carver.block_capacity`, default 512; :attr:`Carver.sub_capacity`,
default 2048 = 131 k voxels; CMU and built-in frames need 230-330 and 1200-1700). When a frame has
more candidates than the capacity, it is carved densely instead (``CarveResult.overflow``) -- the
same answer, slower. The block test never removes an occupied voxel: it is exact for pinhole
cameras and holds for lens distortion whose image of a block bends less than :data:`MARGIN_PX`
away from its corners' box (any real lens at these block sizes); the tests compare every path with
:func:`carve_hull_numpy`, with distortion. For static cameras the capture area's block queries
(which table cells each coarse block reads) are constants and are computed once per rig.

XLA on CPU shaped the code. It fuses a cheap-looking producer into every consumer and evaluates it
again in each -- inside gathers, scatters, scans and reductions -- so the work runs as jitted
stages (placement, 8^3 blocks, 4^3 blocks + voxels, write-out) whose boundaries store the
intermediate arrays, and values read many times inside a stage go through a matrix product (which
XLA stores once): block corners' projections, the running count of :func:`_compact`, the coarse
mask (:func:`_stored`). Pinhole cameras project voxels with the 3 x 4 matrix K [R | t], one
division per coordinate, so the test of a voxel in all cameras is one fused loop with nothing
stored; a rig with lens distortion applies ``camera._distort`` (the polynomial of
:func:`jaxskel.camera.project_points_jax`) in every camera. ``project_points_jax`` itself is not
called in the kernels: XLA runs its ``(P, 3) @ (3, 3)`` product far slower than the element-wise form.

A NumPy peer with precomputed projections
-----------------------------------------
:func:`pixel_tables` projects every fine voxel a placed grid can cover (:func:`placement_lattice`) once (each voxel's
pixel per camera, :class:`PixelTables`); :func:`carve_hull_tables` then carves any grid placed on
that lattice with one gather and one AND per camera. ``jaxskel bench --stages carve`` times it
beside the JAX carver. The kernels do not use such tables: once fused, projecting a voxel costs
about as much as reading its precomputed pixel, and the tables hold one fixed lattice only.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool

from jaxskel.camera import Rig, _distort, project_points
from jaxskel.errors import InputError, describe_array
from jaxskel.grid import PAPER_SHAPE, PAPER_VOXEL_SIZE, GridSpec

# A voxel needs this many seeing cameras to be occupied (see the module docstring).
DEFAULT_MIN_VIEWS = 2
# Widening of a block's projected bounding box, pixels: covers float32 rounding (~1e-3 px) and the
# bending of a block's edges under lens distortion (~0.1 px for k1 = 0.2 at 12 cm blocks).
MARGIN_PX = 1.5
# Silhouettes are pooled into cells of 2**POOL_SHIFT pixels before their summed-area tables are built.
POOL_SHIFT = 3
# Block edges in voxels: the fine grid is tested in BLOCK^3 blocks, then their SUB^3 sub-blocks.
BLOCK = 8
SUB = 4
# Edge of a coarse (placement) block, in fine voxels.
COARSE_BLOCK = 16
# carve_batch runs frames through the vmap-ed kernels in groups of this many: larger groups' working
# set outgrows a CPU's caches, smaller ones share fewer dispatches.
BATCH_CHUNK = 4
# Default headroom of the capture area above the fine grid's height (a jump, a raised arm), metres.
CAPTURE_HEADROOM = 0.48

_F32 = jnp.float32
# Sentinel pixel bounds of a block that is not entirely in front of a camera: never vetoes, may be seen.
_NOT_IN_FRONT = 1e9


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


class CarveResult(NamedTuple):
    """One carved frame.

    ``occupancy`` (X, Y, Z) bool, NumPy, on ``grid``. ``fits``: every coarse block that may hold
    hull voxels lies inside ``grid``, so nothing can have been cut (conservative: blocks are 24 cm,
    so a person within a block of the border may read False although nothing was cut).
    ``touches_border``: the hull reaches a face of ``grid`` other than a face on the floor.
    ``status``: ``"empty"`` (no coarse block holds foreground), ``"cut"`` (touches the border: the
    person most likely continues outside the grid), ``"extra"`` (coarse volume more than a block
    away from the grid, and the hull not touching it: a second object or ghost volume left out),
    else ``"ok"``. ``coarse_outside``: the number of coarse blocks outside the grid.
    ``n_occupied``: voxels set. ``overflow``: the frame had more candidate blocks than the carver's
    capacity and was carved densely (same result, slower).
    """

    occupancy: np.ndarray
    grid: GridSpec
    fits: bool
    touches_border: bool
    status: str
    coarse_outside: int
    n_occupied: int
    overflow: bool


# --------------------------------------------------------------------------------------------
# Kernels (one frame; batched with vmap). Shapes and the per-camera distortion flags are static.
# --------------------------------------------------------------------------------------------


def _project(cams, c, distorted, px, py, pz):
    """Pixel (u, v) and depth of world points (px, py, pz) in camera ``c``, element-wise.

    Pinhole cameras use the 3 x 4 matrix P = K [R | t]: one division per coordinate, each with a
    single consumer, so XLA fuses the whole voxel test into one loop (dividing once and reusing
    the quotient makes XLA store it, and the stored arrays of 10 cameras overflow the cache).
    Distorted cameras apply ``camera._distort``, the polynomial of ``project_points_jax``.
    """
    K, R, t, d, P = cams
    if not distorted[c]:
        nu = P[c, 0, 0] * px + P[c, 0, 1] * py + P[c, 0, 2] * pz + P[c, 0, 3]
        nv = P[c, 1, 0] * px + P[c, 1, 1] * py + P[c, 1, 2] * pz + P[c, 1, 3]
        depth = P[c, 2, 0] * px + P[c, 2, 1] * py + P[c, 2, 2] * pz + P[c, 2, 3]
        return (
            nu / jnp.where(jnp.abs(depth) < 1e-12, 1e-12, depth),
            nv / jnp.where(jnp.abs(depth) < 1e-12, 1e-12, depth),
            depth,
        )
    x_c = R[c, 0, 0] * px + R[c, 0, 1] * py + R[c, 0, 2] * pz + t[c, 0]
    y_c = R[c, 1, 0] * px + R[c, 1, 1] * py + R[c, 1, 2] * pz + t[c, 1]
    depth = R[c, 2, 0] * px + R[c, 2, 1] * py + R[c, 2, 2] * pz + t[c, 2]
    inverse = 1 / jnp.where(jnp.abs(depth) < 1e-12, 1e-12, depth)
    x, y = _distort(x_c * inverse, y_c * inverse, d[c], jnp)
    return K[c, 0, 0] * x + K[c, 0, 1] * y + K[c, 0, 2], K[c, 1, 1] * y + K[c, 1, 2], depth


def _pooled_sat(silhouettes):
    """(C, Hp+1, Wp+1) float32 summed-area tables of the silhouettes pooled to 8 x 8 cells (any set).

    Built with two matrix products: XLA's CPU cumulative sum is far slower at this size.
    """
    C, H, W = silhouettes.shape
    p = 1 << POOL_SHIFT
    hp, wp = -(-H // p), -(-W // p)
    s = jnp.pad(silhouettes, ((0, 0), (0, hp * p - H), (0, wp * p - W)))
    cells = s.reshape(C, hp, p, wp * p).any(axis=2).reshape(C, hp, wp, p).any(axis=3).astype(_F32)
    rows = jnp.tril(jnp.ones((hp + 1, hp), _F32), -1)
    cols = jnp.tril(jnp.ones((wp + 1, wp), _F32), -1)
    return jnp.einsum("ih,chw,jw->cij", rows, cells, cols, precision=jax.lax.Precision.HIGHEST)


def _project_corners(cams, c, distorted, points):
    """(u, v, depth) of block corners ``points`` (4, N) homogeneous, in camera ``c``.

    A matrix product on purpose: each corner feeds several blocks' minima and maxima, and XLA CPU
    re-evaluates a fused producer in every consumer, whereas a product's result is stored once.
    """
    K, R, t, d, P = cams
    if not distorted[c]:
        hom = jnp.dot(P[c], points, precision=jax.lax.Precision.HIGHEST)
        depth = hom[2]
        safe = jnp.where(jnp.abs(depth) < 1e-12, 1e-12, depth)
        return hom[0] / safe, hom[1] / safe, depth
    cam = jnp.dot(jnp.concatenate([R[c], t[c][:, None]], axis=1), points, precision=jax.lax.Precision.HIGHEST)
    depth = cam[2]
    inverse = 1 / jnp.where(jnp.abs(depth) < 1e-12, 1e-12, depth)
    x, y = _distort(cam[0] * inverse, cam[1] * inverse, d[c], jnp)
    return K[c, 0, 0] * x + K[c, 0, 1] * y + K[c, 0, 2], K[c, 1, 1] * y + K[c, 1, 2], depth


def _box_bounds(u, v, depth, reduce):
    """Pixel index bounds (c0, c1, r0, r1) of blocks from their corners' projections; ``reduce(a, f)``
    folds corner arrays into block arrays with f = minimum / maximum."""
    in_front = reduce(depth, jnp.minimum) > 0
    c0 = jnp.floor(reduce(u, jnp.minimum) + (0.5 - MARGIN_PX))
    c1 = jnp.floor(reduce(u, jnp.maximum) + (0.5 + MARGIN_PX))
    r0 = jnp.floor(reduce(v, jnp.minimum) + (0.5 - MARGIN_PX))
    r1 = jnp.floor(reduce(v, jnp.maximum) + (0.5 + MARGIN_PX))
    lo, hi = jnp.float32(-_NOT_IN_FRONT), jnp.float32(_NOT_IN_FRONT)
    return jnp.stack(
        [
            jnp.where(in_front, c0, lo),
            jnp.where(in_front, c1, hi),
            jnp.where(in_front, r0, lo),
            jnp.where(in_front, r1, hi),
        ]
    )


def _fold_lattice(a, f):
    """(nx+1, ny+1, nz+1) corner values -> (nx, ny, nz) block values."""
    a = f(a[1:], a[:-1])
    a = f(a[:, 1:], a[:, :-1])
    return f(a[:, :, 1:], a[:, :, :-1])


def _lattice_bounds(cams, distorted, origin, edge, n):
    """Pixel bounds (C, 4, nx, ny, nz) of the blocks of a lattice of ``n`` blocks of ``edge`` metres."""
    nx, ny, nz = n
    corners = _offsets_grid((nx + 1, ny + 1, nz + 1)).astype(np.float32)  # (N, 3) lattice indices
    points = jnp.concatenate([origin[:, None] + corners.T * edge, jnp.ones((1, corners.shape[0]), _F32)])

    def fold(a, f):
        return _fold_lattice(a.reshape(nx + 1, ny + 1, nz + 1), f)

    return jnp.stack([_box_bounds(*_project_corners(cams, c, distorted, points), fold) for c in range(len(distorted))])


def _box_queries(bounds, image_shape):
    """What the block test asks of the summed-area tables, from pixel bounds (C, 4, *blocks).

    Returns (queries (C, 4, *blocks) int32: flat table indices of the box's corners, in the order
    + - - +; vetoable (C, *blocks): the box lies inside the image, so an empty box vetoes the block;
    may_see (*blocks) int32: cameras whose image the box meets). For static cameras and a fixed
    lattice (the capture area) these are constants, computed once.
    """
    H, W = image_shape
    Wp = -(-W // (1 << POOL_SHIFT)) + 1  # columns of a summed-area table
    queries, vetoable, may_see = [], [], jnp.zeros(bounds.shape[2:], jnp.int32)
    for c in range(bounds.shape[0]):
        c0, c1, r0, r1 = bounds[c, 0], bounds[c, 1], bounds[c, 2], bounds[c, 3]
        vetoable.append((c0 >= 0) & (c1 <= W - 1) & (r0 >= 0) & (r1 <= H - 1))
        may_see += ((c1 >= 0) & (c0 <= W - 1) & (r1 >= 0) & (r0 <= H - 1)).astype(jnp.int32)
        # Pooled cells covering the (clipped) box; shifts, not //, which XLA CPU runs slowly on floats.
        C0 = jnp.clip(c0, 0, W - 1).astype(jnp.int32) >> POOL_SHIFT
        C1 = (jnp.clip(c1, 0, W - 1).astype(jnp.int32) >> POOL_SHIFT) + 1
        R0 = (jnp.clip(r0, 0, H - 1).astype(jnp.int32) >> POOL_SHIFT) * Wp
        R1 = ((jnp.clip(r1, 0, H - 1).astype(jnp.int32) >> POOL_SHIFT) + 1) * Wp
        queries.append(jnp.stack([R1 + C1, R0 + C1, R1 + C0, R0 + C0]))
    return jnp.stack(queries), jnp.stack(vetoable), may_see


def _answer_queries(sat, queries, vetoable, may_see, min_views):
    """Candidate mask (*blocks): no camera vetoes (an empty box inside its image), >= min_views may see."""
    veto = jnp.zeros(may_see.shape, bool)
    for c in range(queries.shape[0]):
        table = sat[c].reshape(-1)
        total = table[queries[c, 0]] - table[queries[c, 1]] - table[queries[c, 2]] + table[queries[c, 3]]
        veto |= vetoable[c] & (total < 0.5)
    return ~veto & (may_see >= min_views)


def _block_candidates(sat, bounds, min_views, image_shape):
    """Candidate mask (*blocks) from pixel bounds (C, 4, *blocks)."""
    return _answer_queries(sat, *_box_queries(bounds, image_shape), min_views)


def _compact(mask, capacity):
    """Indices of the True entries of a 1-D mask, in order, padded with mask.size; and their count.

    The running count is two small matrix products, and the mask is read only by them: XLA CPU's
    scan, and any second reader of a fused mask, would evaluate the (costly) mask again.
    """
    n = mask.shape[0]
    r = max(1, math.isqrt(n - 1) + 1)
    m = jnp.pad(mask, (0, r * r - n)).reshape(r, r).astype(_F32)
    within = jnp.dot(m, jnp.triu(jnp.ones((r, r), _F32)), precision=jax.lax.Precision.HIGHEST)
    before = jnp.dot(jnp.tril(jnp.ones((r, r), _F32), -1), within[:, -1], precision=jax.lax.Precision.HIGHEST)
    running = (within + before[:, None]).reshape(-1)[:n]  # inclusive count, exact in float32
    is_set = jnp.diff(running, prepend=0.0) > 0.5
    position = jnp.where(is_set, running.astype(jnp.int32) - 1, capacity)
    ids = jnp.full((capacity,), n, jnp.int32).at[position].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return ids, running[-1].astype(jnp.int32)


def _test_voxels(silhouettes, cams, distorted, px, py, pz, min_views):
    """The carving rule for voxel centres (px, py, pz): bool of their shape."""
    C, H, W = silhouettes.shape
    ok = jnp.ones(px.shape, bool)
    seen_by = jnp.zeros(px.shape, jnp.int32)
    for c in range(C):
        u, v, depth = _project(cams, c, distorted, px, py, pz)
        col, row = jnp.floor(u + 0.5), jnp.floor(v + 0.5)
        seen = (depth > 0) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
        ci = jnp.clip(col, 0, W - 1).astype(jnp.int32)
        ri = jnp.clip(row, 0, H - 1).astype(jnp.int32)
        ok &= silhouettes[c].reshape(-1)[ri * W + ci] | ~seen
        seen_by += seen.astype(jnp.int32)
    return ok & (seen_by >= min_views)


def _stored(mask):
    """An exact copy of a 3-D bool mask through a small matrix product (identity along the last axis).

    XLA CPU fuses a mask into every reader and evaluates it again in each (the placement reads the
    coarse mask five times); a matrix product's result is stored once.
    """
    n = mask.shape[-1]
    flat = mask.reshape(-1, n).astype(_F32)
    return (jnp.dot(flat, jnp.eye(n, dtype=_F32), precision=jax.lax.Precision.HIGHEST) > 0.5).reshape(mask.shape)


def _offsets(k, step):
    return (np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3) * step).astype(np.int32)


def _stage_window(silhouettes, cams, origin, voxel_size, *, distorted, n_blocks):
    """Stage 1: the silhouettes' tables and the pixel bounds of the fine grid's 8^3 blocks."""
    return _pooled_sat(silhouettes), _lattice_bounds(cams, distorted, origin, BLOCK * voxel_size, n_blocks)


def _stage_blocks(sat, bounds, cams, origin, voxel_size, min_views, *, distorted, image_shape, capacity):
    """Stage 2: candidate 8^3 blocks -> the pixel bounds of their 4^3 sub-blocks."""
    mask = _block_candidates(sat, bounds, min_views, image_shape).reshape(-1)
    n = bounds.shape[2:]
    ids, count = _compact(mask, capacity)
    corner = jnp.asarray(np.concatenate([_block_corners(n), np.zeros((1, 3), np.int32)]))[ids]  # (cap, 3) voxel index
    valid = ids < mask.shape[0]
    base = origin[None, :] + corner.astype(_F32) * voxel_size
    off = _offsets(3, SUB).astype(np.float32) * voxel_size  # (27, 3) corners of the 2 x 2 x 2 sub-blocks
    kb = capacity
    points = (base[:, None, :] + off[None]).reshape(-1, 3).T
    points = jnp.concatenate([points, jnp.ones((1, points.shape[1]), _F32)])

    def fold(a, f):  # (kb * 27,) corners -> (kb, 8) sub-block values
        a = a.reshape(kb, 3, 3, 3)
        a = f(a[:, 1:], a[:, :-1])
        a = f(a[:, :, 1:], a[:, :, :-1])
        return f(a[:, :, :, 1:], a[:, :, :, :-1]).reshape(kb, 8)

    sub_bounds = jnp.stack(
        [_box_bounds(*_project_corners(cams, c, distorted, points), fold) for c in range(len(distorted))]
    )
    sub_corner = (corner[:, None, :] + _offsets(2, SUB)[None]).reshape(-1, 3)
    return sub_bounds, sub_corner, jnp.repeat(valid, 8), count


def _block_corners(n):
    return _offsets_grid(n) * BLOCK


def _offsets_grid(n):
    return np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3).astype(np.int32)


def _stage_voxels(
    silhouettes,
    sat,
    sub_bounds,
    sub_corner,
    sub_valid,
    cams,
    origin,
    voxel_size,
    min_views,
    *,
    distorted,
    grid_shape,
    capacity,
):
    """Stage 3: candidate 4^3 sub-blocks -> the rule on their voxels; (occupied, flat index) per voxel."""
    C, H, W = silhouettes.shape
    mask = _block_candidates(sat, sub_bounds.reshape(C, 4, -1), min_views, (H, W)) & sub_valid
    ids, count = _compact(mask, capacity)
    corner = jnp.concatenate([sub_corner, jnp.zeros((1, 3), jnp.int32)])[ids]
    valid = ids < mask.shape[0]
    occupied, flat, summary = _carve_blocks(
        silhouettes, cams, origin, voxel_size, min_views, corner, valid, distorted, grid_shape
    )
    return occupied, flat, summary, count


def _carve_blocks(silhouettes, cams, origin, voxel_size, min_views, corner, valid, distorted, grid_shape):
    """The rule on every voxel of the SUB^3 blocks with min corners ``corner`` (K, 3).

    Returns (occupied (K, SUB^3), flat index into the grid (X*Y*Z for voxels of invalid blocks or
    outside the grid, which the write-out drops), summary int32 [occupied voxels, any on a side or
    the top face, any on the bottom face]).
    """
    X, Y, Z = grid_shape
    loc = _offsets(SUB, 1)
    vi, vj, vk = (corner[:, a : a + 1] + loc[None, :, a] for a in range(3))
    px, py, pz = (origin[a] + (index.astype(_F32) + 0.5) * voxel_size for a, index in enumerate((vi, vj, vk)))
    inside = valid[:, None] & (vi < X) & (vj < Y) & (vk < Z)
    occupied = _test_voxels(silhouettes, cams, distorted, px, py, pz, min_views) & inside
    flat = jnp.where(inside, (vi * Y + vj) * Z + vk, X * Y * Z)
    side = (vi == 0) | (vi == X - 1) | (vj == 0) | (vj == Y - 1) | (vk == Z - 1)
    summary = jnp.stack(
        [
            jnp.sum(occupied.astype(jnp.int32)),
            jnp.any(occupied & side).astype(jnp.int32),
            jnp.any(occupied & (vk == 0)).astype(jnp.int32),
        ]
    )
    return occupied, flat, summary


def _stage_dense(silhouettes, cams, origin, voxel_size, min_views, *, distorted, grid_shape):
    """Fallback: the rule on every voxel of the grid (all SUB^3 blocks)."""
    n = tuple(-(-s // SUB) for s in grid_shape)
    corner = jnp.asarray(_offsets_grid(n) * SUB)
    valid = jnp.ones(corner.shape[0], bool)
    return _carve_blocks(silhouettes, cams, origin, voxel_size, min_views, corner, valid, distorted, grid_shape)


def _stage_write(occupied, flat, *, grid_shape):
    """Stage 4: scatter the tested voxels into the (X, Y, Z) grid."""
    X, Y, Z = grid_shape
    return jnp.zeros(X * Y * Z, bool).at[flat.reshape(-1)].set(occupied.reshape(-1), mode="drop").reshape(X, Y, Z)


def _main_component(coarse):
    """The 26-connected component of the coarse blocks that holds the most blocks (ties: the one
    whose blocks lie nearest the capture area's centre), where the fine grid goes.

    Labels spread as the largest linear index of each component, one neighbourhood per step, until
    they stop changing (a few steps for a body: its extent in blocks)."""
    n = coarse.size
    ids = jnp.where(coarse, jnp.arange(1, n + 1, dtype=jnp.int32).reshape(coarse.shape), 0)

    def spread(state):
        labels, _ = state
        grown = jax.lax.reduce_window(labels, 0, jax.lax.max, (3, 3, 3), (1, 1, 1), "SAME")
        grown = jnp.where(coarse, grown, 0)
        return grown, jnp.any(grown != labels)

    labels, _ = jax.lax.while_loop(lambda state: state[1], spread, (ids, jnp.asarray(True)))
    flat = labels.ravel()
    size = jnp.zeros(n + 1, _F32).at[flat].add(1.0)
    centre = (np.asarray(coarse.shape, np.float32) - 1) / 2
    cells = np.stack(np.meshgrid(*[np.arange(k) for k in coarse.shape], indexing="ij"), -1).reshape(-1, 3)
    distance_sum = jnp.zeros(n + 1, _F32).at[flat].add(jnp.asarray(np.linalg.norm(cells - centre, axis=1), _F32))
    mean_distance = distance_sum / jnp.maximum(size, 1.0)
    largest = (size == jnp.max(size[1:])) & (jnp.arange(n + 1) > 0)
    return coarse & (labels == jnp.argmin(jnp.where(largest, mean_distance, jnp.inf)))


def _stage_place(
    silhouettes, cams, capture_queries, capture_origin, voxel_size, min_views, *, distorted, grid_shape, n_blocks
):
    """Placement: coarse carve of the capture area -> the fine grid's origin (in capture voxels)
    and the pixel bounds of its 8^3 blocks; also the silhouettes' tables."""
    sat = _pooled_sat(silhouettes)
    coarse = _stored(_answer_queries(sat, *capture_queries, min_views))
    shape = np.asarray(grid_shape)
    nc = coarse.shape
    any_set = coarse.any()
    person = _stored(_main_component(coarse))
    start = []
    spans = []
    for a in range(3):
        along = person.any(axis=tuple(b for b in range(3) if b != a))
        first = jnp.argmax(along)
        last = nc[a] - 1 - jnp.argmax(along[::-1])
        spans.append((first, last))
    for a in range(2):
        first, last = spans[a]
        centre = (first + last + 1) * COARSE_BLOCK // 2  # capture voxels
        start.append(jnp.where(any_set, centre - int(shape[a]) // 2, (nc[a] * COARSE_BLOCK - int(shape[a])) // 2))
    first_z, last_z = spans[2]
    tall = (last_z + 1) * COARSE_BLOCK > int(shape[2])
    start.append(jnp.where(any_set & tall, first_z * COARSE_BLOCK, 0))
    start = jnp.stack(start).astype(jnp.int32)
    # Coarse blocks (capture voxels [i*B, (i+1)*B)) not inside [start, start + shape), and those
    # not even inside it widened by a block on each side (volume apart from the grid's).
    counts = []
    for widen in (0, COARSE_BLOCK):
        inside = jnp.ones(nc, bool)
        for a in range(3):
            i = jnp.arange(nc[a], dtype=jnp.int32) * COARSE_BLOCK
            ok = (i >= start[a] - widen) & (i + COARSE_BLOCK <= start[a] + int(shape[a]) + widen)
            inside &= ok.reshape([-1 if b == a else 1 for b in range(3)])
        counts.append(jnp.sum((coarse & ~inside).astype(jnp.int32)))
    outside = jnp.stack(counts)
    origin = capture_origin + start.astype(_F32) * voxel_size
    bounds = _lattice_bounds(cams, distorted, origin, BLOCK * voxel_size, n_blocks)
    return sat, bounds, origin, start, outside, any_set


# --------------------------------------------------------------------------------------------
# The carver
# --------------------------------------------------------------------------------------------


# Which arguments of each stage carry the frame axis when batched (the rest are shared by all frames).
_FRAME_AXES = dict(
    place=(0, None, None, None, None, None),
    window=(0, None, 0, None),
    blocks=(0, 0, None, 0, None, None),
    voxels=(0, 0, 0, 0, 0, None, 0, None, None),
    dense=(0, None, 0, None, None),
    write=(0, 0),
)


@functools.cache
def _compiled_stages(distorted, image_shape, grid_shape, block_capacity, sub_capacity) -> dict:
    """The jitted stages for one static configuration, shared by every carver that has it (the rig's
    arrays are arguments, so rigs of the same size and lens model share compiled code)."""
    n_blocks = tuple(-(-s // BLOCK) for s in grid_shape)
    stages = dict(
        place=functools.partial(_stage_place, grid_shape=grid_shape, n_blocks=n_blocks, distorted=distorted),
        window=functools.partial(_stage_window, n_blocks=n_blocks, distorted=distorted),
        blocks=functools.partial(_stage_blocks, image_shape=image_shape, capacity=block_capacity, distorted=distorted),
        voxels=functools.partial(_stage_voxels, grid_shape=grid_shape, capacity=sub_capacity, distorted=distorted),
        dense=functools.partial(_stage_dense, grid_shape=grid_shape, distorted=distorted),
        write=functools.partial(_stage_write, grid_shape=grid_shape),
    )
    return {
        "single": {k: jax.jit(f) for k, f in stages.items()},
        "batched": {k: jax.jit(jax.vmap(f, in_axes=_FRAME_AXES[k])) for k, f in stages.items()},
    }


@dataclasses.dataclass(frozen=True, eq=False)
class Carver:
    """A compiled carver for one rig and one fine-grid size. Build it with :func:`make_carver`.

    ``grid_shape`` (X, Y, Z) and ``voxel_size`` (metres) of the fine grid; ``min_views`` the
    rule's view count; ``capture`` the coarse grid of the capture area (voxel size = its block
    edge in metres, :data:`COARSE_BLOCK` fine voxels); ``block_capacity`` / ``sub_capacity`` the
    static numbers of candidate 8^3 blocks / 4^3 sub-blocks tested per frame before a frame is
    carved densely. Kernels compile on first use (batched ones once per group size, see carve_batch)
    and are shared by carvers of the same camera count, image size, lens model and grid.
    """

    rig: Rig
    grid_shape: tuple[int, int, int]
    voxel_size: float
    min_views: int
    capture: GridSpec
    block_capacity: int
    sub_capacity: int
    cams: tuple = dataclasses.field(repr=False)
    distorted: tuple[bool, ...] = dataclasses.field(repr=False)
    capture_queries: tuple = dataclasses.field(repr=False)

    @property
    def n_blocks(self) -> tuple[int, int, int]:
        return cast("tuple[int, int, int]", tuple(-(-s // BLOCK) for s in self.grid_shape))

    @property
    def _kernels(self) -> dict:
        return _compiled_stages(
            self.distorted, self.rig.image_shape, self.grid_shape, self.block_capacity, self.sub_capacity
        )

    @functools.cached_property
    def _scalars(self):
        return jnp.asarray(self.voxel_size, _F32), jnp.asarray(self.min_views, jnp.int32)

    @functools.cached_property
    def _capture_origin(self):
        return jnp.asarray(self.capture.origin, _F32)

    def hull(self, silhouettes, origin) -> Array:
        """Occupancy (X, Y, Z) on the fine grid with min corner ``origin`` (metres); device array."""
        sil = _check_silhouettes(silhouettes, self.rig, "silhouettes", batched=False)
        origin = _check_origin(origin)
        sat, bounds = self._kernels["single"]["window"](sil, self.cams, origin, self._scalars[0])
        return self._carve("single", sil, sat, bounds, origin)[0]

    def _carve(self, mode, sil, sat, bounds, origin):
        """Stages 2-4 from the pixel bounds of the fine grid's blocks.

        Returns (grid: device array, or NumPy when a batch had to fall back; summary (..., 3) NumPy
        [occupied voxels, touches a side/top face, touches the bottom face]; overflow (...) NumPy).
        """
        return self._finish(mode, sil, origin, *self._dispatch(mode, sil, sat, bounds, origin))

    def _dispatch(self, mode, sil, sat, bounds, origin):
        """Stages 2-4, queued on the device without waiting (JAX dispatches asynchronously)."""
        k = self._kernels[mode]
        vs, mv = self._scalars
        sub_bounds, sub_corner, sub_valid, n8 = k["blocks"](sat, bounds, self.cams, origin, vs, mv)
        occupied, flat, summary, n4 = k["voxels"](
            sil, sat, sub_bounds, sub_corner, sub_valid, self.cams, origin, vs, mv
        )
        return k["write"](occupied, flat), summary, n8, n4

    def _finish(self, mode, sil, origin, grid, summary, n8, n4):
        """Waits for :meth:`_dispatch`'s result and carves densely the frames that overflowed."""
        vs, mv = self._scalars
        overflow = (np.asarray(n8) > self.block_capacity) | (np.asarray(n4) > self.sub_capacity)
        if overflow.any():
            # Past the capacity: carve densely (the same answer, slower), a batch frame by frame.
            one = self._kernels["single"]
            if mode == "single":
                occupied, flat, summary = one["dense"](sil, self.cams, origin, vs, mv)
                grid = one["write"](occupied, flat)
            else:
                grid, summary = np.array(grid), np.array(summary)
                for f in np.flatnonzero(overflow):
                    occupied, flat, frame_summary = one["dense"](sil[f], self.cams, origin[f], vs, mv)
                    grid[f], summary[f] = np.asarray(one["write"](occupied, flat)), np.asarray(frame_summary)
        return grid, np.asarray(summary), overflow


def capture_grid(
    rig: Rig,
    grid_shape=PAPER_SHAPE,
    voxel_size: float = PAPER_VOXEL_SIZE,
    views: int | None = None,
    headroom: float = CAPTURE_HEADROOM,
    sample_step: float = 0.05,
) -> GridSpec:
    """The default capture area of a rig: a coarse grid (blocks of :data:`COARSE_BLOCK` fine voxels).

    The floor-to-top box around the floor points that at least ``views`` cameras (default: all of
    them, the rig's common field of view) see at floor level, at half height and at the top,
    sampled every ``sample_step`` metres over the box spanned by the camera centres; the top is the
    fine grid's height plus ``headroom`` metres. The box is at least the fine grid's size plus a
    block, and its corner lies on the fine voxel lattice (multiples of ``voxel_size``). For
    :func:`jaxskel.camera.ring_rig` it is 3.84 x 3.84 x 2.4 m. When no point is seen by ``views``
    cameras, the box of the camera centres is used.
    """
    X, Y, Z = grid_shape
    edge = COARSE_BLOCK * voxel_size
    views = len(rig) if views is None else int(views)
    top = Z * voxel_size + headroom
    centres = rig.centers
    lo, hi = centres[:, :2].min(0), centres[:, :2].max(0)
    xs = np.arange(lo[0], hi[0] + sample_step, sample_step)
    ys = np.arange(lo[1], hi[1] + sample_step, sample_step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    count = np.zeros(gx.shape, np.int32)
    H, W = rig.image_shape
    for z in (0.0, top / 2, top):
        points = np.stack([gx, gy, np.full_like(gx, z)], -1)
        seen_here = np.zeros(gx.shape, np.int32)
        for cam in rig.cameras:
            uv, depth = project_points(cam.K, cam.R, cam.t, cam.dist, points)
            col, row = np.floor(uv[..., 0] + 0.5), np.floor(uv[..., 1] + 0.5)
            seen_here += (depth > 0) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
        count = np.maximum(count, seen_here) if z == 0.0 else np.minimum(count, seen_here)
    keep = count >= views
    if keep.any():
        lo = np.array([gx[keep].min(), gy[keep].min()])
        hi = np.array([gx[keep].max(), gy[keep].max()])
    mid = (lo + hi) / 2
    size = np.maximum(hi - lo, np.array([X, Y]) * voxel_size)
    n_xy = np.ceil(size / edge).astype(int) + 1
    origin_xy = np.round((mid - n_xy * edge / 2) / voxel_size) * voxel_size
    nz = int(math.ceil(top / edge))
    return GridSpec(
        shape=(int(n_xy[0]), int(n_xy[1]), nz), voxel_size=edge, origin=(float(origin_xy[0]), float(origin_xy[1]), 0.0)
    )


def make_carver(
    rig: Rig,
    grid_shape=PAPER_SHAPE,
    voxel_size: float = PAPER_VOXEL_SIZE,
    *,
    min_views: int = DEFAULT_MIN_VIEWS,
    capture: GridSpec | None = None,
    block_capacity: int | None = None,
    sub_capacity: int | None = None,
) -> Carver:
    """A :class:`Carver` for ``rig`` and a fine grid of ``grid_shape`` voxels of ``voxel_size`` metres.

    ``min_views``: cameras that must see a voxel (default 2, see the module docstring).
    ``capture``: the capture area as a coarse :class:`GridSpec` whose voxel size is
    ``COARSE_BLOCK * voxel_size`` (default :func:`capture_grid`). ``block_capacity`` (default 2/9
    of the grid's 8^3 blocks, 512 for the paper's grid) and ``sub_capacity`` (default 4 x
    block_capacity) bound the candidates tested per frame; a frame with more is carved densely.
    """
    if not isinstance(rig, Rig):
        raise InputError(f"make_carver.rig: expected a jaxskel.camera.Rig, got {type(rig).__name__}")
    grid = GridSpec(shape=tuple(grid_shape), voxel_size=voxel_size)  # validates shape and voxel size
    if isinstance(min_views, bool) or int(min_views) != min_views or not 1 <= min_views <= len(rig):
        raise InputError(
            f"make_carver.min_views: expected an integer in [1, {len(rig)}] (the rig's cameras), got {min_views!r}"
        )
    if capture is None:
        capture = capture_grid(rig, grid.shape, grid.voxel_size)
    elif not isinstance(capture, GridSpec) or not math.isclose(
        capture.voxel_size, COARSE_BLOCK * grid.voxel_size, rel_tol=1e-9
    ):
        raise InputError(
            f"make_carver.capture: expected a GridSpec with voxel_size {COARSE_BLOCK} x {grid.voxel_size} m, got {capture!r}"
        )
    n_blocks = int(np.prod([-(-s // BLOCK) for s in grid.shape]))
    if block_capacity is None:
        block_capacity = min(n_blocks, max(64, math.ceil(n_blocks * 2 / 9)))
    if sub_capacity is None:
        sub_capacity = 4 * block_capacity
    for name, value in (("block_capacity", block_capacity), ("sub_capacity", sub_capacity)):
        if isinstance(value, bool) or int(value) != value or not 1 <= value:
            raise InputError(f"make_carver.{name}: expected a positive integer, got {value!r}")
    block_capacity, sub_capacity = min(int(block_capacity), n_blocks), min(int(sub_capacity), 8 * n_blocks)
    P = np.einsum("cij,cjk->cik", rig.K, np.concatenate([rig.R, rig.t[:, :, None]], axis=2))
    cams = tuple(jnp.asarray(a, _F32) for a in (rig.K, rig.R, rig.t, rig.dist, P))
    # A rig with any lens distortion applies the polynomial in every camera (zero coefficients leave a
    # point where it is), so that rigs of one size share compiled kernels; a pinhole rig skips it.
    distorted = (bool(np.any(rig.dist != 0)),) * len(rig)
    capture_bounds = jax.jit(_lattice_bounds, static_argnums=(1, 4))(
        cams, distorted, jnp.asarray(capture.origin, _F32), jnp.asarray(capture.voxel_size, _F32), capture.shape
    )
    capture_queries = jax.jit(_box_queries, static_argnums=1)(capture_bounds, rig.image_shape)
    return Carver(
        rig=rig,
        grid_shape=grid.shape,
        voxel_size=grid.voxel_size,
        min_views=int(min_views),
        capture=capture,
        block_capacity=block_capacity,
        sub_capacity=sub_capacity,
        cams=cams,
        distorted=distorted,
        capture_queries=capture_queries,
    )


# --------------------------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------------------------


def _check_silhouettes(silhouettes, rig: Rig, name: str, batched: bool, to_device: bool = True):
    """Validate (C, H, W) (or (F, C, H, W)) bool / uint8-0-1 silhouettes; return them as bool (on the device)."""
    if not hasattr(silhouettes, "shape") or not hasattr(silhouettes, "dtype"):
        try:
            silhouettes = np.asarray(silhouettes)
        except Exception as error:  # noqa: BLE001 - any non-array input is the user's to fix
            raise InputError(f"{name}: expected a bool array, got {type(silhouettes).__name__} ({error})") from None
    H, W = rig.image_shape
    expected = ("F", len(rig), H, W) if batched else (len(rig), H, W)
    shape = tuple(silhouettes.shape)
    if len(shape) != len(expected) or shape[-3:] != expected[-3:]:
        what = "(F, C, H, W)" if batched else "(C, H, W)"
        raise InputError(
            f"{name}: expected shape {what} = {expected} (the rig's {len(rig)} cameras, {H} x {W} images), "
            f"got {describe_array(silhouettes)}"
        )
    dtype = np.dtype(silhouettes.dtype)
    if dtype == np.uint8:
        if bool((silhouettes > 1).any()):
            raise InputError(
                f"{name}: expected values 0 or 1 in a uint8 array, got a maximum of {int(silhouettes.max())}"
            )
        silhouettes = silhouettes != 0
    elif dtype != np.bool_:
        raise InputError(f"{name}: expected dtype bool (or uint8 of 0/1), got {describe_array(silhouettes)}")
    # device_put, not jnp.asarray: on CPU it shares the NumPy buffer instead of copying 3 MB a frame.
    return jax.device_put(silhouettes) if to_device else silhouettes


def _check_origin(origin):
    origin = np.asarray(origin, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise InputError(f"origin: expected three finite numbers (metres), got {origin.tolist()!r}")
    return jnp.asarray(origin, _F32)


def _rig_key(rig: Rig) -> tuple:
    """The values that define a rig for carving: image size and every camera's K, R, t, distortion."""
    return (rig.image_shape, tuple(np.asarray(a, np.float64).tobytes() for a in (rig.K, rig.R, rig.t, rig.dist)))


# The carvers of carve_hull's last few (rig values, grid shape, voxel size, min_views).
_CARVERS: collections.OrderedDict = collections.OrderedDict()
_CARVERS_KEPT = 8


def _cached_carver(rig: Rig, shape: tuple[int, int, int], voxel_size: float, min_views: int) -> Carver:
    key = (_rig_key(rig), tuple(shape), float(voxel_size), int(min_views))
    if key in _CARVERS:
        _CARVERS.move_to_end(key)
    else:
        _CARVERS[key] = make_carver(rig, shape, voxel_size, min_views=min_views)
        while len(_CARVERS) > _CARVERS_KEPT:
            _CARVERS.popitem(last=False)
    return _CARVERS[key]


def carve_hull(
    silhouettes: ArrayLike, rig: Rig, grid: GridSpec, *, min_views: int = DEFAULT_MIN_VIEWS
) -> Bool[Array, "X Y Z"]:
    """Visual hull of ``silhouettes`` (C, H, W) bool (or uint8 0/1), in ``rig``'s camera order, on ``grid``.

    Returns the occupancy (X, Y, Z) as a JAX device array (the rule: module docstring). The kernels
    are compiled once per (rig, grid shape, voxel size, min_views) and cached (the last 8); the
    grid's origin and the silhouettes are traced. For many frames build a :func:`make_carver` once.
    """
    if not isinstance(rig, Rig):
        raise InputError(f"carve_hull.rig: expected a jaxskel.camera.Rig, got {type(rig).__name__}")
    if not isinstance(grid, GridSpec):
        raise InputError(f"carve_hull.grid: expected a jaxskel.grid.GridSpec, got {type(grid).__name__}")
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)):
        raise InputError(f"carve_hull.min_views: expected an integer, got {min_views!r}")
    carver = _cached_carver(rig, grid.shape, grid.voxel_size, int(min_views))
    return carver.hull(silhouettes, grid.origin)


def _result(carver: Carver, occupancy, start, outside, any_set, summary, overflow) -> CarveResult:
    start = np.asarray(start, dtype=np.int64)
    origin = np.asarray(carver.capture.origin) + start * carver.voxel_size
    grid = GridSpec(shape=carver.grid_shape, voxel_size=carver.voxel_size, origin=tuple(origin.tolist()))
    n_occupied, sides, bottom = (int(v) for v in summary)
    outside, apart = (int(v) for v in outside)
    # The bottom face counts only when the grid does not stand on the floor (a jump).
    touches = bool(sides) or (bool(bottom) and int(start[2]) != 0)
    if not bool(any_set):
        status = "empty"
    elif touches:
        status = "cut"
    elif apart:
        status = "extra"
    else:
        status = "ok"
    return CarveResult(
        occupancy=np.asarray(occupancy),
        grid=grid,
        fits=outside == 0,
        touches_border=touches,
        status=status,
        coarse_outside=outside,
        n_occupied=n_occupied,
        overflow=bool(overflow),
    )


def _place(carver: Carver, mode: str, sil):
    vs, mv = carver._scalars
    return carver._kernels[mode]["place"](sil, carver.cams, carver.capture_queries, carver._capture_origin, vs, mv)


def carve_frame(silhouettes: ArrayLike, carver: Carver) -> CarveResult:
    """Place the fine grid from ``silhouettes`` (C, H, W) alone and carve it (module docstring: placement).

    ``silhouettes``: bool (or uint8 0/1) in the carver's camera order. The occupancy comes back as
    a NumPy array.
    """
    if not isinstance(carver, Carver):
        raise InputError(f"carve_frame.carver: expected a Carver from make_carver, got {type(carver).__name__}")
    sil = _check_silhouettes(silhouettes, carver.rig, "silhouettes", batched=False)
    sat, bounds, origin, start, outside, any_set = _place(carver, "single", sil)
    grid, summary, overflow = carver._carve("single", sil, sat, bounds, origin)
    return _result(carver, grid, start, outside, any_set, summary, overflow)


def carve_batch(silhouettes: ArrayLike, carver: Carver, *, chunk: int = BATCH_CHUNK) -> tuple[CarveResult, ...]:
    """:func:`carve_frame` of every frame of ``silhouettes`` (F, C, H, W), the kernels ``vmap``-ed over frames.

    Frames go through in groups of ``chunk`` (default :data:`BATCH_CHUNK`); the last group is padded
    with copies of its last frame, so any number of frames runs on one compiled batch size.
    """
    if not isinstance(carver, Carver):
        raise InputError(f"carve_batch.carver: expected a Carver from make_carver, got {type(carver).__name__}")
    if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
        raise InputError(f"carve_batch.chunk: expected a positive integer, got {chunk!r}")
    frames = _check_silhouettes(silhouettes, carver.rig, "silhouettes", batched=True, to_device=False)
    # Every group is queued before the first result is read, so the host's work (dispatch, copies,
    # results) overlaps the device's instead of waiting on it group by group.
    queued = []
    for first in range(0, frames.shape[0], chunk):
        group = frames[first : first + chunk]
        n = group.shape[0]
        if n < chunk:
            xp = np if isinstance(group, np.ndarray) else jnp
            group = xp.concatenate([group, xp.repeat(group[-1:], chunk - n, axis=0)])
        sil = jax.device_put(group)
        sat, bounds, origin, start, outside, any_set = _place(carver, "batched", sil)
        queued.append((n, sil, origin, start, outside, any_set, carver._dispatch("batched", sil, sat, bounds, origin)))
    results = []
    for n, sil, origin, start, outside, any_set, dispatched in queued:
        grids, summary, overflow = carver._finish("batched", sil, origin, *dispatched)
        grids, start, outside, any_set = np.asarray(grids), np.asarray(start), np.asarray(outside), np.asarray(any_set)
        results += [
            _result(carver, grids[f], start[f], outside[f], any_set[f], summary[f], overflow[f]) for f in range(n)
        ]
    return tuple(results)


# --------------------------------------------------------------------------------------------
# NumPy reference
# --------------------------------------------------------------------------------------------


def _pixel_indices(cam, centres: np.ndarray, image_shape) -> np.ndarray:
    """Flat pixel index ``row * W + col`` of each voxel centre in ``cam`` (float64 projection), or
    ``H * W`` where the camera does not see it (behind it or outside the image)."""
    H, W = image_shape
    uv, depth = project_points(cam.K, cam.R, cam.t, cam.dist, centres)
    col, row = np.floor(uv[..., 0] + 0.5), np.floor(uv[..., 1] + 0.5)
    seen = (depth > 0) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
    return np.where(seen, np.where(seen, row, 0) * W + np.where(seen, col, 0), H * W).astype(np.int32)


def _with_unseen_pixel(silhouettes: np.ndarray) -> np.ndarray:
    """(C, H * W + 1): each camera's flattened silhouette and one foreground pixel at index H * W,
    which every voxel a camera does not see reads (a camera that does not see a voxel does not veto it)."""
    C = silhouettes.shape[0]
    return np.concatenate([silhouettes.reshape(C, -1), np.ones((C, 1), bool)], axis=1)


def carve_hull_numpy(silhouettes, rig: Rig, grid: GridSpec, *, min_views: int = DEFAULT_MIN_VIEWS) -> np.ndarray:
    """The same rule in plain NumPy (float64, :func:`jaxskel.camera.project_points`): (X, Y, Z) bool.

    Projects every voxel of ``grid`` through every camera: the reference the tests compare with."""
    pixels = _with_unseen_pixel(np.asarray(silhouettes).astype(bool))
    centres = grid.centers().reshape(-1, 3)
    ok = np.ones(len(centres), bool)
    seen_by = np.zeros(len(centres), np.int32)
    for c, cam in enumerate(rig.cameras):
        index = _pixel_indices(cam, centres, rig.image_shape)
        ok &= pixels[c][index]
        seen_by += index != pixels.shape[1] - 1
    return (ok & (seen_by >= min_views)).reshape(grid.shape)


@dataclasses.dataclass(frozen=True, eq=False)
class PixelTables:
    """Each voxel's pixel in each camera over a fixed lattice: the projections of a static rig,
    computed once (:func:`pixel_tables`) and read by :func:`carve_hull_tables` for any grid on it.

    ``lattice``: the fine voxels of the capture area (:func:`placement_lattice`); ``pixels`` (C, X, Y, Z) int32, the flat pixel
    index ``row * W + col`` or ``H * W`` where the camera does not see the voxel; ``seen_by``
    (X, Y, Z) the cameras that see each voxel.
    """

    rig: Rig
    lattice: GridSpec
    pixels: np.ndarray = dataclasses.field(repr=False)
    seen_by: np.ndarray = dataclasses.field(repr=False)

    @property
    def nbytes(self) -> int:
        return int(self.pixels.nbytes + self.seen_by.nbytes)


def pixel_tables(rig: Rig, lattice: GridSpec) -> PixelTables:
    """:class:`PixelTables` of ``rig`` over ``lattice`` (for a carver: :func:`placement_lattice`),
    projected in float64 as :func:`carve_hull_numpy` projects, one z-layer at a time."""
    X, Y, Z = lattice.shape
    pixels = np.empty((len(rig), X, Y, Z), np.int32)
    axes = [lattice.origin[a] + (np.arange(n) + 0.5) * lattice.voxel_size for a, n in enumerate((X, Y))]
    gx, gy = np.meshgrid(*axes, indexing="ij")
    for z in range(Z):
        layer = np.stack([gx, gy, np.full_like(gx, lattice.origin[2] + (z + 0.5) * lattice.voxel_size)], -1)
        for c, cam in enumerate(rig.cameras):
            pixels[c, :, :, z] = _pixel_indices(cam, layer, rig.image_shape)
    H, W = rig.image_shape
    seen_by = (pixels != H * W).sum(axis=0, dtype=np.uint8)
    return PixelTables(rig=rig, lattice=lattice, pixels=pixels, seen_by=seen_by)


def placement_lattice(carver: Carver) -> GridSpec:
    """The fine voxels that the grids :func:`carve_frame` places can cover: the capture area's
    lattice widened by half the fine grid in x and y (a grid is centred on the person, who may stand
    at the capture area's border). Only a jump above the capture area leaves it."""
    pad = np.array([-(-carver.grid_shape[0] // 2), -(-carver.grid_shape[1] // 2), 0])
    shape = np.asarray(carver.capture.shape) * COARSE_BLOCK + 2 * pad
    origin = np.asarray(carver.capture.origin) - pad * carver.voxel_size
    return GridSpec(
        shape=cast("tuple[int, int, int]", tuple(int(n) for n in shape)),
        voxel_size=carver.voxel_size,
        origin=tuple(origin.tolist()),
    )


def carve_hull_tables(
    silhouettes, tables: PixelTables, grid: GridSpec, *, min_views: int = DEFAULT_MIN_VIEWS
) -> np.ndarray:
    """:func:`carve_hull_numpy` from precomputed projections: per camera one gather of the grid's
    voxels' pixels and an AND, then the view count. ``grid`` must lie on ``tables.lattice``; a grid
    that reaches outside it is carved by :func:`carve_hull_numpy`."""
    lattice = tables.lattice
    offset = (np.asarray(grid.origin) - np.asarray(lattice.origin)) / lattice.voxel_size
    start = np.round(offset).astype(np.int64)
    if not math.isclose(grid.voxel_size, lattice.voxel_size, rel_tol=1e-9) or not np.allclose(offset, start, atol=1e-6):
        raise InputError(f"carve_hull_tables.grid: expected a grid on the tables' lattice {lattice}, got {grid}")
    if np.any(start < 0) or np.any(start + np.asarray(grid.shape) > np.asarray(lattice.shape)):
        return carve_hull_numpy(silhouettes, tables.rig, grid, min_views=min_views)
    window = tuple(slice(int(s), int(s) + n) for s, n in zip(start, grid.shape, strict=True))
    pixels = _with_unseen_pixel(np.asarray(silhouettes).astype(bool))
    occupied = tables.seen_by[window] >= min_views
    for c in range(pixels.shape[0]):
        occupied &= pixels[c][tables.pixels[c][window]]
    return occupied
