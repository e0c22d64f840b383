"""Skeletal graph from an occupancy grid by voxel scooping (paper §3.1; Rodriguez et al. 2009).

``scoop_skeleton(occupancy, grid, params)`` reduces the ~10^4 occupied voxels of a visual hull to a
tree of ~10^2 nodes, rooted at the highest occupied voxel (the top of the head).

The algorithm, as implemented ("shell scooping")
------------------------------------------------
The scooping rules of DESIGN.md §2 are kept; the order of work is rearranged so that everything
per voxel is a vectorised NumPy/SciPy pass over the occupied voxels, and the only Python loops run
over layer components (~10^2..10^3) and clusters (~10^2). ``scoop_skeleton`` is the chain of these
steps, one function each:

1. **Voxels and blocks** (:func:`_voxel_blocks`). The occupied voxels are listed once and grouped
   into cubes of ``block**3`` voxels (default 2: 30 mm on the paper's 15 mm grid); the graph work
   runs on the occupied blocks instead of the voxels. Two neighbouring blocks are linked when a
   voxel of one is a 26-neighbour of a voxel of the other, and all voxels of a 2-voxel block touch
   each other, so block connectivity is exactly the voxels' 26-connectivity: parts one empty voxel
   apart stay apart. Per-block voxel counts and coordinate sums come from each block's 8-bit
   occupancy mask by table lookup. The blocks are aligned to the world's voxel lattice, not to the
   grid's corner: the carve places the grid on each frame's person, a voxel this way or that, and
   the graph must not depend on where the grid sits.
2. **Seed** (:func:`_seed_voxel`). The highest occupied voxel (largest z); among several at that
   height, the one nearest to their mean (x, y). The seed's component is kept even when it is not
   the largest (the paper's assumption: the highest voxel is the top of the head).
3. **Frontier** (:func:`_block_neighbours`, :func:`_frontier_depths`). A breadth-first search over
   the block graph from the seed's block gives every block its geodesic depth (number of block
   steps from the seed: the frontiers are cube shells ``block`` voxels thick). A cluster's frontier,
   "the unvisited occupied voxels that touch it", is the next depth layer. Blocks it does not reach
   belong to other components: they are discarded and reported.
4. **Components** (:func:`_layer_components`, :func:`_component_shapes`,
   :func:`_component_parents`). Each layer is split into 26-connected components (one
   ``connected_components`` call for all layers at once). Each component's parent is the component
   of the layer before that most of its blocks were reached from; where a component touches several
   components of the layer before (a loop in the hull, e.g. a hand on the hip), only that one link
   is kept: the loop is cut and the tree stays a tree. The extent of a component is sqrt(2) times
   the RMS distance of its voxels from their centroid (the radius, for a flat disc) plus half a
   voxel.
5. **Scoops and branching** (:func:`_walk`). Walking the component tree from the seed: a cluster
   starts at a frontier component F0 and takes in the following layers while the frontier stays a
   single component and the cluster is thinner than its scoop length, ``step_factor * extent(F0)``,
   and at least one layer: the step adapts to the local thickness. No component after the cluster:
   its node is an end node. One: the next cluster continues the branch. Two or more: the node is a
   branch node and each component starts a child branch. One node per cluster. A frontier component
   whose voxels, together with everything scooped beyond it, number fewer than
   ``min_component_voxels`` is dropped (its voxels get node -1). (Counting what lies beyond it keeps
   a limb that hangs on a thin carving neck.)
6. **Node placement** (:func:`_place_nodes`, DESIGN.md's rule). With ``c`` the centroid of the
   cluster's voxels, ``S`` its size (the largest extent of its layer components) and ``p``, ``S_p``
   the parent node's: ``s = min(S/S_p, S_p/S)``, ``p_new = p + 0.5**s * (c - p)``. On a uniform tube
   this settles each node on the centroid of the cluster before it, so the chain stays centred and
   smooth at bends. The root is the seed voxel's centre.
7. **Scoop radius** (:func:`_scoop_radii`). Each node's radius is the distance (metres) from the
   node to the farthest voxel of its cluster, computed on the nodes as the additions leave them.

Additions to the paper, in the order they run:

- **Tips** (:func:`_tips`): end nodes are placed at the tip instead, so that they mark hands, feet
  and head rather than a point a scoop short of them: the centroid of the end cluster's blocks that
  lie within one block of its block farthest from the parent node.
- **Crown** (:func:`_root_at_crown`; ``ScoopParams.crown_radius=0``: off). A root that is an end
  (one child, the head) is placed at the crown, the head's point farthest from the neck: the
  highest voxel is the top of the head only while the head is upright. The chain of nodes between
  the crown and the neck joins the root, so that the graph's distances from the head run from the
  crown.
- **End contacts** (:func:`_end_contacts`): the nodes whose blocks touch an end node's blocks
  (``SkeletalGraph.end_contacts``, for :func:`jaxskel.prune.cut_gaps`): the voxels' own contacts,
  from 26 looks per end block instead of per end voxel.
- **Root fill** (:func:`_fill_near`): the share of a ball around the root that the hull fills
  (``ScoopResult.root_fill``), a head or not.

Nodes are numbered depth-first from the root, so ``parent[i] < i``.

Where this differs from scooping voxel by voxel: a scoop is a run of geodesic frontier layers (cube
shells of the breadth-first search) whose thickness is set by the frontier's extent, rather than
the voxels within a Euclidean radius of the node grown from the frontier; the frontier of the whole
hull is computed at once instead of cluster by cluster (the level-set relative of DESIGN.md §2),
which is what makes it fast in NumPy. Branching, the minimum component size, loop cutting, the
placement rule and the radius follow the rules above.

Cost: O(V) vectorised work for V occupied voxels plus O(B) for B occupied blocks, with no loop
over voxels; ``jaxskel bench`` times it beside kimimaro's TEASAR and scikit-image.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, cast

import numpy as np
from jaxtyping import Array, Bool, Float
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

from jaxskel.errors import InputError, describe_array
from jaxskel.graph import SkeletalGraph
from jaxskel.grid import NEIGHBOURS_26, GridSpec
from jaxskel.prune import node_pairs

STATUS_OK = "ok"  # one component, all of it scooped
STATUS_DISCONNECTED = "disconnected"  # the seed's component scooped; the others discarded and reported
STATUS_EMPTY = "empty"  # no occupied voxel: the graph has no nodes, seed is None


@dataclasses.dataclass(frozen=True)
class ScoopParams:
    """Parameters of ``scoop_skeleton``.

    Attributes:
        block: side, in voxels, of the cubes the graph work runs on: 1 or 2 (default 2: 30 mm on
            the paper's grid). Connectivity is the voxels' own either way; the block sets how thick
            a frontier layer is (``block`` voxels) and so how finely scoops and tips are placed.
            ``block=1`` is several times slower.
        step_factor: scoop length along a branch as a multiple of the frontier component's extent
            (default 0.6: on a tube of radius R the original rules, a scoop radius reaching the
            frontier's farthest voxel and the DESIGN.md placement rule, settle at a node spacing
            of ``R / sqrt(3)`` = 0.58 R). A scoop is never thinner than one block layer.
        min_component_voxels: frontier components holding, with all beyond them, fewer voxels than
            this are dropped (default 10: single-voxel carving noise and tiny bumps).
        crown_radius: metres. A root with one child (the head) is placed at the head's crown: its
            point farthest from the neck, among the voxels within this distance of the highest
            voxel, measured from the point of the head's branch this far along it (module
            docstring, "Crown"). Default 0.16: about a head's height, so that the point this far
            down the branch is about the neck and the crown of a head bent forward lies within
            reach. 0: the root stays at the highest voxel (the paper's seed). The pipeline moves a
            head labelled at another end node to its crown within the same radius
            (:func:`head_crown`, :func:`jaxskel.rules.place_head`).
        head_probe_radius: metres (default 0.10): ``ScoopResult.root_fill`` is the share of the
            ball of this radius around the root that the hull fills, a head or not a head (see
            :attr:`jaxskel.match.MatchOptions.min_head_fill`).
    """

    block: int = 2
    step_factor: float = 0.6
    min_component_voxels: int = 10
    crown_radius: float = 0.16
    head_probe_radius: float = 0.10

    def __post_init__(self):
        if isinstance(self.block, bool) or self.block not in (1, 2):
            raise InputError(f"ScoopParams.block: expected 1 or 2 (voxels per block side), got {self.block!r}")
        if not (isinstance(self.step_factor, (int, float)) and np.isfinite(self.step_factor) and self.step_factor > 0):
            raise InputError(f"ScoopParams.step_factor: expected a positive finite number, got {self.step_factor!r}")
        if int(self.min_component_voxels) != self.min_component_voxels or self.min_component_voxels < 1:
            raise InputError(
                f"ScoopParams.min_component_voxels: expected an integer >= 1, got {self.min_component_voxels!r}"
            )
        if not (
            isinstance(self.crown_radius, (int, float))
            and not isinstance(self.crown_radius, bool)
            and np.isfinite(self.crown_radius)
            and self.crown_radius >= 0
        ):
            raise InputError(
                f"ScoopParams.crown_radius: expected a finite number of metres >= 0, got {self.crown_radius!r}"
            )
        if not (
            isinstance(self.head_probe_radius, (int, float))
            and not isinstance(self.head_probe_radius, bool)
            and np.isfinite(self.head_probe_radius)
            and self.head_probe_radius > 0
        ):
            raise InputError(
                f"ScoopParams.head_probe_radius: expected a positive finite number of metres, got {self.head_probe_radius!r}"
            )
        object.__setattr__(self, "block", int(self.block))
        object.__setattr__(self, "crown_radius", float(self.crown_radius))
        object.__setattr__(self, "head_probe_radius", float(self.head_probe_radius))
        object.__setattr__(self, "step_factor", float(self.step_factor))
        object.__setattr__(self, "min_component_voxels", int(self.min_component_voxels))


@dataclasses.dataclass(frozen=True, eq=False)
class ScoopResult:
    """What ``scoop_skeleton`` returns.

    Attributes:
        graph: the skeletal graph (unpruned; see ``jaxskel.prune.prune_graph``). Empty (0 nodes)
            when ``status == "empty"``.
        seed: grid index ``(i, j, k)`` of the seed voxel, or None for an empty grid.
        n_voxels: occupied voxels in the grid.
        n_scooped: voxels given to a node (the seed's component less dropped small components).
        discarded_components: voxel counts of the 26-connected components that do not hold the
            seed, largest first (their number is ``len(discarded_components)``).
        status: ``"ok"`` (one component), ``"disconnected"`` (other components discarded) or
            ``"empty"`` (no occupied voxel).
        root_fill: the share (0-1) of the ball of ``ScoopParams.head_probe_radius`` around the
            graph's root that the voxels of the seed's component fill; NaN for an empty grid. A
            head's crown fills about 5/16 of a ball of the head's radius around it (the lens of two
            such balls, one centred on the other's surface), a raised fist or forearm much less.
    """

    graph: SkeletalGraph
    seed: tuple[int, int, int] | None
    n_voxels: int
    n_scooped: int
    discarded_components: tuple[int, ...]
    status: str
    root_fill: float = float("nan")

    @property
    def n_discarded_components(self) -> int:
        return len(self.discarded_components)


def _empty_graph() -> SkeletalGraph:
    return SkeletalGraph(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0))


def _check_occupancy(occupancy, grid) -> np.ndarray:
    if not isinstance(grid, GridSpec):
        raise InputError(f"scoop_skeleton: grid must be a GridSpec, got {type(grid).__name__}")
    occ = np.asarray(occupancy)
    if occ.dtype != np.bool_:
        raise InputError(
            f"scoop_skeleton: occupancy must be a bool array (True = occupied), got {describe_array(occupancy)}"
        )
    if occ.shape != grid.shape:
        raise InputError(f"scoop_skeleton: occupancy shape {occ.shape} does not match grid.shape {grid.shape}")
    return occ


def scoop_skeleton(
    occupancy: Bool[np.ndarray, "X Y Z"] | Bool[Array, "X Y Z"],
    grid: GridSpec,
    params: ScoopParams = ScoopParams(),
) -> ScoopResult:
    """Skeletal graph of an occupancy grid by voxel scooping from the highest voxel.

    The steps (module docstring): 1. voxels and blocks, 2. the seed, 3. the frontier layers,
    4. their components, 5. the scoops, 6. node placement, then the additions (tips, crown), 7. the
    scoop radius, and the additions' end contacts and root fill.

    Args:
        occupancy: ``(X, Y, Z)`` bool, True where a voxel is occupied (NumPy or JAX array).
        grid: the grid the occupancy lives on (gives node positions in world metres).
        params: scooping parameters (``ScoopParams``; defaults documented there).

    Returns:
        A ``ScoopResult``. Empty grid: status ``"empty"``, a graph of 0 nodes. A single voxel: one
        node (the root) of radius 0. Several components: the one holding the seed is scooped, the
        others' voxel counts are in ``discarded_components`` and status is ``"disconnected"``.

    Raises:
        InputError: occupancy not a bool array of ``grid.shape``, or grid not a GridSpec.
    """
    occ = _check_occupancy(occupancy, grid)
    xyz = _occupied_voxels(occ)
    if xyz[0].size == 0:
        return ScoopResult(_empty_graph(), None, 0, 0, (), STATUS_EMPTY)
    blk = _voxel_blocks(xyz, occ.shape, grid, params.block)
    seed_voxel = _seed_voxel(xyz)
    seed = cast("tuple[int, int, int]", tuple(int(c[seed_voxel]) for c in xyz))
    seed_block = int(blk.vb[seed_voxel])
    nb = _block_neighbours(blk)
    pred, depth = _frontier_depths(nb, seed_block)
    comp = _layer_components(nb, depth, blk.count)
    count, sums, extent = _component_shapes(comp.of_block, blk, comp.n)
    comp_parent = _component_parents(comp.of_block, pred, seed_block, comp.n)
    cluster_of, cl_parent = _walk(
        comp_parent.tolist(),
        comp.depth.tolist(),
        count.tolist(),
        (params.step_factor * extent / blk.b).tolist(),
        params.min_component_voxels,
    )
    nodes = _place_nodes(cluster_of, cl_parent, comp.of_block, count, sums, extent, seed)
    nodes = _tips(nodes, comp.of_block, blk)
    nodes = _root_at_crown(nodes, blk, xyz, params.crown_radius / grid.voxel_size)
    r2, n_scooped = _scoop_radii(nodes, blk)
    end_contacts = _end_contacts(nodes, nb)
    columns, node_of_voxel = _graph_voxels(nodes.block_node, blk, xyz, comp.discarded)

    vs = grid.voxel_size
    positions = np.asarray(grid.origin) + (nodes.pos + 0.5) * vs
    graph = SkeletalGraph(
        positions,
        nodes.parent,
        np.sqrt(np.maximum(r2, 0.0)) * vs,
        np.stack(columns, axis=1),
        node_of_voxel,
        end_contacts,
    )
    return ScoopResult(
        graph,
        seed,
        int(xyz[0].size),
        n_scooped,
        comp.discarded,
        STATUS_DISCONNECTED if comp.discarded else STATUS_OK,
        _fill_near(columns, nodes.pos[0], params.head_probe_radius / vs),
    )


# ----------------------------------------------------------------------------- 1. voxels and blocks
class _Blocks(NamedTuple):
    """The occupied voxels grouped into blocks of ``b**3`` voxels (B blocks, in the order of their
    index in the padded block grid)."""

    b: int
    shape: tuple[int, int, int]  # the block grid, padded by one block on every side
    blocks: np.ndarray  # (B,) each block's linear index in the padded block grid
    lut: np.ndarray  # padded block grid -> block number; B where there is no block
    vb: np.ndarray  # (V,) the block of each voxel
    masks: np.ndarray  # (B,) occupancy masks (bit (i*b + j)*b + k for the voxel at offset (i, j, k))
    count: np.ndarray  # type: ignore[assignment]  # (B,) voxels per block; a field named like tuple.count
    base: list  # per axis, (B,) the grid index of each block's first voxel
    sums: list  # per axis, (B,) the sum of the voxels' grid indices
    sq: np.ndarray  # (B,) the sum of the voxels' |index|^2


def _occupied_voxels(occ: np.ndarray):
    """The grid indices of the occupied voxels, as three 1-D columns (x, y, z)."""
    X, Y, Z = occ.shape
    lin = np.flatnonzero(occ)
    yz = Y * Z
    x = lin // yz
    rest = lin - x * yz
    y = rest // Z
    z = rest - y * Z
    return x, y, z


def _voxel_blocks(xyz: tuple[np.ndarray, np.ndarray, np.ndarray], shape, grid: GridSpec, b: int) -> _Blocks:
    """Group the voxels into blocks: a handful of passes over the occupied voxels (their block's
    padded index and their bit within it), one bincount for each block's occupancy mask, and per
    block counts and coordinate sums from the mask by table lookup."""
    phase = _block_phase(grid, b)
    blin, bit_of, bshape = _blocks_of(*xyz, shape, b, phase)
    mask_grid = np.bincount(blin, weights=bit_of, minlength=bshape[0] * bshape[1] * bshape[2])
    blocks = np.flatnonzero(mask_grid > 0)
    n_blocks = int(blocks.size)
    lut = np.full(mask_grid.size, n_blocks, np.int32)  # n_blocks marks "no block"
    lut[blocks] = np.arange(n_blocks, dtype=np.int32)
    vb = np.take(lut, blin)
    masks = mask_grid[blocks].astype(np.intp)
    pop, offx, offy, offz = _MASK_TABLES[b]
    bcount = pop[masks]
    bz_pad = blocks % bshape[2]
    by_pad = (blocks // bshape[2]) % bshape[1]
    bx_pad = blocks // (bshape[1] * bshape[2])
    block_base = [(pad - 1) * b - p for pad, p in zip((bx_pad, by_pad, bz_pad), phase)]
    # per-block sums of x, y, z and of |v|^2 (offsets within a block are 0 or 1, so off^2 = off)
    bsum, bsq = [], np.zeros(n_blocks)
    for base, off in zip(block_base, (offx, offy, offz)):
        so = off[masks]
        bsum.append(bcount * base + so)
        bsq += bcount * base * base + (2 * base + 1) * so
    return _Blocks(b, bshape, blocks, lut, vb, masks, bcount, block_base, bsum, bsq)


def _mask_tables(b: int):
    """For each occupancy mask of a block of b**3 voxels (bit (i*b + j)*b + k for offset (i, j, k)):
    the number of voxels and the sums of their x, y and z offsets."""
    n = b**3
    bits = (np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1
    sub = np.arange(n)
    return (
        bits.sum(1).astype(np.float64),
        (bits @ (sub // (b * b))).astype(np.float64),
        (bits @ ((sub // b) % b)).astype(np.float64),
        (bits @ (sub % b)).astype(np.float64),
    )


_MASK_TABLES = {b: _mask_tables(b) for b in (1, 2)}
# Offsets (3, b**3) of the voxels of a block, by bit.
_SUB_OFFSETS = {
    b: np.stack([np.arange(b**3) // (b * b), (np.arange(b**3) // b) % b, np.arange(b**3) % b]).astype(np.float64)
    for b in (1, 2)
}
# (b**3, n_masks): 0 where a mask has the bit, -inf where not.
_SUB_PENALTY = {
    b: np.where(((np.arange(2 ** (b**3))[None, :] >> np.arange(b**3)[:, None]) & 1) > 0, 0.0, -np.inf) for b in (1, 2)
}


def _block_phase(grid: GridSpec, b: int) -> tuple[int, int, int]:
    """Where the block lattice starts in the grid: blocks are aligned to the world's voxel lattice
    (block corners at multiples of ``b`` voxel sizes from the world origin), not to the grid's
    corner, so the graph of a body does not change when the grid is placed a voxel further on."""
    return cast("tuple[int, int, int]", tuple(int(round(o / grid.voxel_size)) % b for o in grid.origin))


def _blocks_of(x, y, z, shape: tuple[int, int, int], b: int, phase: tuple[int, int, int]):
    """For occupied voxels at grid indices (x, y, z): the linear index of their block in a block
    grid padded by one block on every side (so neighbour offsets never wrap) and their bit in the
    block's occupancy mask; also the padded block grid's shape. Voxel i of an axis with phase p
    lies in block (i + p) // b."""
    bshape = tuple((n + p + b - 1) // b + 2 for n, p in zip(shape, phase))
    # b is 1 or 2: int32 shifts and masks, cheaper than int64 division and remainder
    shift, low = b.bit_length() - 1, b - 1
    sx, sy, sz = (np.add(c, p, dtype=np.int32) for c, p in zip((x, y, z), phase))
    block = (((sx >> shift) + 1) * bshape[1] + ((sy >> shift) + 1)) * bshape[2] + ((sz >> shift) + 1)
    bit = np.left_shift(np.int32(1), ((sx & low) * b + (sy & low)) * b + (sz & low))
    return block, bit, bshape


# ----------------------------------------------------------------------------- 2. seed
def _seed_voxel(xyz) -> int:
    """The seed: the highest voxel (largest z), and among several at that height the one nearest
    to their mean (x, y). Returns its index in the voxel columns."""
    x, y, z = xyz
    top = np.flatnonzero(z == z.max())
    if top.size > 1:
        tx, ty = x[top], y[top]
        top = top[np.argmin((tx - tx.mean()) ** 2 + (ty - ty.mean()) ** 2)]
    else:
        top = top[0]
    return int(top)


# ----------------------------------------------------------------------------- 3. frontier
def _block_neighbours(blk: _Blocks) -> np.ndarray:
    """The (B, 26) int32 table of each block's touching neighbours, in the order of
    ``NEIGHBOURS_26``. Two blocks are neighbours when one of their voxels are 26-neighbours (both
    have a voxel on the sides facing each other), so block connectivity is exactly voxel
    connectivity. Missing neighbours point to an extra node B without edges of its own (a sink),
    so the table needs no masking."""
    bshape, n_blocks = blk.shape, blk.blocks.size
    bstride = np.array([bshape[1] * bshape[2], bshape[2], 1])
    # int32 indices: half the memory traffic of the (n_blocks, 26) table in int64
    nb = np.take(blk.lut, blk.blocks.astype(np.int32)[:, None] + (NEIGHBOURS_26 @ bstride).astype(np.int32)[None, :])
    masks_ext = np.zeros(n_blocks + 1, np.uint8)  # the sink's mask is empty: it touches nothing
    masks_ext[:n_blocks] = blk.masks
    facing = _FACING[blk.b]
    touch = (masks_ext[:n_blocks, None] & facing[None, :]) != 0
    touch &= (np.take(masks_ext, nb) & facing[None, ::-1]) != 0  # offset 25 - c is -(offset c)
    nb += (np.int32(n_blocks) - nb) * ~touch  # = where(touch, nb, n_blocks), branch-free and faster
    return nb


def _facing_masks(b: int) -> np.ndarray:
    """For each of the 26 offsets o, the voxels of a block of side b (as mask bits) on its side
    facing o. Two neighbouring blocks at offset o touch (a voxel of one is a 26-neighbour of a voxel
    of the other) exactly when both have a voxel on their facing sides: for b <= 2 any two voxels on
    facing sides are within one voxel of each other along every axis."""
    n = b**3
    sub = np.stack([np.arange(n) // (b * b), (np.arange(n) // b) % b, np.arange(n) % b], axis=1)
    out = np.zeros(26, np.uint8)
    for c, o in enumerate(NEIGHBOURS_26):
        on_side = np.all(np.where(o > 0, sub == b - 1, np.where(o < 0, sub == 0, True)), axis=1)
        out[c] = int(np.sum(1 << np.arange(n)[on_side]))
    return out


_FACING = {b: _facing_masks(b) for b in (1, 2)}


def _frontier_depths(nb: np.ndarray, seed_block: int):
    """Breadth-first search over the block graph from the seed's block: each block's predecessor and
    its depth (block steps from the seed; -1 where not reached: another component)."""
    n_blocks = nb.shape[0]
    indptr = np.empty(n_blocks + 2, np.int32)
    indptr[: n_blocks + 1] = np.arange(0, 26 * (n_blocks + 1), 26)
    indptr[n_blocks + 1] = 26 * n_blocks
    adjacency = csr_matrix((np.ones(nb.size), nb.reshape(-1), indptr), shape=(n_blocks + 1, n_blocks + 1))
    order, pred = breadth_first_order(adjacency, seed_block, directed=True, return_predecessors=True)
    order = order[order < n_blocks]
    return pred, _bfs_depths(order, pred, n_blocks)


def _bfs_depths(order: np.ndarray, pred: np.ndarray, n: int) -> np.ndarray:
    """Depth of every node from a breadth-first order and its predecessors; -1 where unreached.

    In BFS order the position of each node's predecessor never decreases, so the layers are
    contiguous runs of ``order``; one ``searchsorted`` per layer finds where the next one ends.
    """
    depth = np.full(n, -1, np.int64)
    m = order.size
    pos = np.empty(n, np.int64)
    pos[order] = np.arange(m)
    pred_pos = pos[pred[order[1:]]]  # non-decreasing
    # next_start[b] = 1 + #(pred_pos < b): where the layer after the one starting at b starts
    next_start = np.ones(m + 1, np.int64)
    np.cumsum(np.bincount(pred_pos, minlength=m)[:m], out=next_start[1:])
    next_start[1:] += 1
    bounds = [0, 1]
    while bounds[-1] < m:
        bounds.append(int(next_start[bounds[-1]]))
    depth[order] = np.repeat(np.arange(len(bounds) - 1), np.diff(bounds))
    return depth


# ----------------------------------------------------------------------------- 4. components
class _Components(NamedTuple):
    """The 26-connected components of the frontier layers, numbered by depth (the seed's first)."""

    of_block: np.ndarray  # (B,) each block's component; < 0: a block of a discarded component
    depth: np.ndarray  # (F,) each component's layer
    n: int  # F, the number of components
    discarded: tuple[int, ...]  # voxel counts of the other components of the hull, largest first


def _layer_components(nb: np.ndarray, depth: np.ndarray, bcount: np.ndarray) -> _Components:
    """Split every depth layer into components at once (blocks the search did not reach, depth -1,
    give the discarded components): each adjacent pair once (13 of the 26 offsets), weakly
    connected components."""
    n_blocks = nb.shape[0]
    depth_ext = np.empty(n_blocks + 1, np.int32)
    depth_ext[:n_blocks] = depth
    depth_ext[n_blocks] = -2
    nb13 = np.ascontiguousarray(nb[:, 13:])
    same = np.take(depth_ext, nb13) == depth_ext[:n_blocks, None]
    n_labels, labels = connected_components(_csr(nb13, same, n_blocks), directed=True, connection="weak")
    label_depth = np.empty(n_labels, np.int64)
    label_depth[labels] = depth
    rank = np.argsort(label_depth, kind="stable")
    n_disc = int(np.count_nonzero(label_depth < 0))
    fid_of_label = np.empty(n_labels, np.int64)
    fid_of_label[rank] = np.arange(n_labels) - n_disc
    fb = fid_of_label[labels]  # layer component of each block, ordered by depth; < 0: discarded
    discarded: tuple[int, ...] = ()
    if n_disc:
        gone = fb < 0
        sizes = np.bincount(-fb[gone] - 1, weights=bcount[gone], minlength=n_disc)
        discarded = tuple(int(s) for s in np.sort(sizes)[::-1])
    return _Components(fb, label_depth[rank[n_disc:]], n_labels - n_disc, discarded)


def _csr(nb: np.ndarray, keep: np.ndarray, n: int) -> csr_matrix:
    """CSR adjacency from a neighbour table ``nb (n, k)`` and a mask of the entries to keep."""
    indices = np.compress(keep.ravel(), nb)  # faster than nb[keep] on these scattered masks
    indptr = np.zeros(n + 1, np.int32)
    # row counts by a uint8 dot product: faster than count_nonzero along an axis
    np.cumsum(keep.view(np.uint8) @ np.ones(keep.shape[1], np.uint8), out=indptr[1:])
    return csr_matrix((np.ones(indices.size), indices, indptr), shape=(n, n))


def _component_shapes(fb: np.ndarray, blk: _Blocks, n_comp: int):
    """Per component: its voxel count, its sums of the voxels' grid indices (per axis) and its
    extent: sqrt(2) times the RMS distance of the voxels from the centroid (the radius, for a flat
    disc), plus half a voxel (so a single voxel has extent 1/2), a smooth measure of the
    cross-section."""
    reached = fb >= 0
    fbr = fb[reached]
    fcount = np.bincount(fbr, weights=blk.count[reached], minlength=n_comp)
    fsum = [np.bincount(fbr, weights=w[reached], minlength=n_comp) for w in blk.sums]
    fcen = [w / fcount for w in fsum]
    fvar = np.bincount(fbr, weights=blk.sq[reached], minlength=n_comp) / fcount - sum(c * c for c in fcen)
    return fcount, fsum, np.sqrt(2.0 * np.maximum(fvar, 0.0)) + 0.5


def _component_parents(fb: np.ndarray, pred: np.ndarray, seed_block: int, n_comp: int) -> np.ndarray:
    """The parent of each component: the component of the layer before that most of its blocks
    were reached from (-1 for the seed's). Only this one link of a component is kept: a loop of the
    hull is cut where its two fronts meet."""
    fparent = np.full(n_comp, -1, np.int64)
    if n_comp > 1:
        reached_not_seed = np.flatnonzero(fb >= 0)
        reached_not_seed = reached_not_seed[reached_not_seed != seed_block]
        keys = fb[reached_not_seed] * n_comp + fb[pred[reached_not_seed]]
        if n_comp <= 256:  # a dense (child, parent) count table is cheapest while small
            fparent[1:] = np.bincount(keys, minlength=n_comp * n_comp).reshape(n_comp, n_comp)[1:].argmax(axis=1)
        else:
            keys, counts = np.unique(keys, return_counts=True)
            child, par = keys // n_comp, keys % n_comp
            pick = np.lexsort((-counts, child))
            first = np.ones(pick.size, bool)
            first[1:] = child[pick][1:] != child[pick][:-1]
            fparent[child[pick][first]] = par[pick][first]
    return fparent


# ----------------------------------------------------------------------------- 5. scoops
def _walk(fparent, fdepth, fcount, fthick, min_voxels):
    """Cluster the layer-component tree into scoops. Returns the cluster of each component (-1:
    dropped) and the parent cluster of each cluster (-1 for the root).

    Clusters are numbered depth-first from the root's, so every parent precedes its children."""
    n = len(fparent)
    kids: list[list[int]] = [[] for _ in range(n)]
    for f in range(1, n):
        kids[fparent[f]].append(f)
    sub = list(fcount)
    for f in range(n - 1, 0, -1):  # components are ordered by depth: children after parents
        sub[fparent[f]] += sub[f]
    real = [[c for c in ks if sub[c] >= min_voxels] for ks in kids]

    cluster_of = [-1] * n
    cluster_of[0] = 0
    cl_parent = [-1]
    stack = [(c, 0) for c in reversed(real[0])]
    while stack:
        f, parent_cluster = stack.pop()
        k = len(cl_parent)
        cl_parent.append(parent_cluster)
        limit = fdepth[f] + fthick[f]
        while True:
            cluster_of[f] = k
            nxt = real[f]
            if len(nxt) == 1 and fdepth[nxt[0]] < limit:
                f = nxt[0]
                continue
            break
        stack.extend((c, k) for c in reversed(nxt))
    return cluster_of, cl_parent


# ----------------------------------------------------------------------------- 6. node placement
class _Nodes(NamedTuple):
    """The graph's nodes (clusters) as scooping builds them, in voxel units."""

    pos: np.ndarray  # (N, 3) node positions, voxel indices (a voxel's index is its centre)
    parent: np.ndarray  # (N,) int64 parent node, -1 for the root; parents precede children
    block_node: np.ndarray  # (B,) the node of each block; -1: a dropped component, -2: a discarded one
    cluster_of: np.ndarray | None  # (F,) the node of each layer component (-1: dropped); None after the crown
    count: np.ndarray | None  # type: ignore[assignment]  # (N,) voxels per node; None after the crown


def _place_nodes(cluster_of, cl_parent, fb, fcount, fsum, fext, seed) -> _Nodes:
    """Place each node by DESIGN.md's rule, parents first: with ``c`` the centroid of the cluster's
    voxels, ``S`` its size (the largest extent of its components) and ``p``, ``S_p`` the parent's,
    ``p_new = p + 0.5**s * (c - p)`` with ``s = min(S/S_p, S_p/S)``; the root at the seed voxel."""
    n_nodes = len(cl_parent)
    cluster_of = np.asarray(cluster_of, np.int64)
    parent = np.asarray(cl_parent, np.int64)
    in_cl = cluster_of >= 0
    ccl = cluster_of[in_cl]
    ccount = np.bincount(ccl, weights=fcount[in_cl], minlength=n_nodes)
    ccen = np.stack([np.bincount(ccl, weights=s[in_cl], minlength=n_nodes) for s in fsum], axis=1) / ccount[:, None]
    csize = np.zeros(n_nodes)
    np.maximum.at(csize, ccl, fext[in_cl])
    ratio = csize[1:] / csize[parent[1:]]
    alpha = np.ones(n_nodes)
    alpha[1:] = 0.5 ** np.minimum(ratio, 1.0 / ratio)
    pos = _place(cl_parent, alpha.tolist(), ccen.tolist(), tuple(float(c) for c in seed))
    reached = fb >= 0
    block_node = np.full(fb.size, -2, np.int64)
    block_node[reached] = cluster_of[fb[reached]]
    return _Nodes(pos, parent, block_node, cluster_of, ccount)


def _place(cl_parent, alpha, centroid, seed):
    """Node positions (voxel units): ``p = p_parent + alpha * (c - p_parent)``, parents first."""
    n = len(cl_parent)
    pos = [seed] * n
    for k in range(1, n):
        px, py, pz = pos[cl_parent[k]]
        cx, cy, cz = centroid[k]
        a = alpha[k]
        pos[k] = (px + a * (cx - px), py + a * (cy - py), pz + a * (cz - pz))
    return np.array(pos, dtype=np.float64).reshape(n, 3)


# ----------------------------------------------------------------------------- 7. scoop radius
def _scoop_radii(nodes: _Nodes, blk: _Blocks):
    """The squared scoop radius of each node (voxel units): the distance to the farthest voxel of
    its blocks, exactly, per block: the squared distance from a node p to the voxel at offset o
    (0/1 per axis) of a block at base q is |q - p|^2 + (2 (q - p) + 1) . o, so one small matrix
    product over a block's b**3 offsets and its occupancy mask give its farthest voxel. Also the
    number of voxels given to a node."""
    pos, block_node, b = nodes.pos, nodes.block_node, blk.b
    mine = np.flatnonzero(block_node >= 0)
    node_b = block_node[mine]
    # (3, n) and (8, n) layouts keep the reductions over the leading axis, which NumPy does fast
    t = np.stack([base[mine] - np.take(pos[:, a], node_b) for a, base in enumerate(blk.base)])
    corner = _SUB_OFFSETS[b].T @ (2.0 * t + 1.0)
    corner += np.take(_SUB_PENALTY[b], blk.masks[mine], axis=1)  # -inf where the block has no voxel
    r2 = np.zeros(pos.shape[0])
    np.maximum.at(r2, node_b, (t * t).sum(axis=0) + corner.max(axis=0))
    return r2, int(blk.count[mine].sum())


def _graph_voxels(block_node: np.ndarray, blk: _Blocks, xyz, discarded):
    """The voxels the graph lists (those of the seed's component, as index columns) and the node of
    each (-1: dropped). Selected on the 1-D columns, several times cheaper than selecting rows of
    the stacked (V, 3) array."""
    node_v = np.take(block_node, blk.vb)
    columns = xyz
    if discarded:
        kept_v = node_v >= -1
        columns, node_v = tuple(c[kept_v] for c in columns), node_v[kept_v]
    return columns, node_v


# ----------------------------------------------------------------------------- additions
def _tips(nodes: _Nodes, fb: np.ndarray, blk: _Blocks) -> _Nodes:
    """End nodes (no child; not the root) move to the tip of their limb (:func:`_tip_caps`), so
    that they mark hands, feet and head rather than a point a scoop short of them."""
    parent = nodes.parent
    n_children = np.bincount(parent[1:], minlength=parent.size)
    is_end = n_children == 0
    is_end[0] = False
    ends = np.flatnonzero(is_end)
    if ends.size:
        nodes.pos[ends] = _tip_caps(ends, parent, nodes.pos, nodes.cluster_of, fb, blk.sums, blk.count, blk.b)
    return nodes


def _tip_caps(ends, cl_parent, pos, cluster_of, fb, bsum, bcount, b):
    """Tip of each end cluster (voxel units): the centroid of its blocks whose centroids lie within
    one block of the block farthest from the parent node, i.e. the cap at the far end of the limb.
    (A layer of the breadth-first search is a cube shell, so on a limb that runs diagonally to the
    grid the last layer is a wedge whose centroid lags the tip; this Euclidean cap does not.)"""
    end_rank = np.full(cluster_of.size + 1, -1, np.int64)  # extra slot: cluster -1 (dropped, discarded)
    end_rank[ends] = np.arange(ends.size)
    block_cluster = np.where(fb >= 0, cluster_of[np.maximum(fb, 0)], -1)
    at_end = np.flatnonzero(end_rank[block_cluster] >= 0)  # the end clusters' blocks
    er = end_rank[block_cluster[at_end]]
    cnt = bcount[at_end]
    sums = [w[at_end] for w in bsum]
    anchor = pos[cl_parent[ends]][er]
    d2 = sum((s / cnt - anchor[:, i]) ** 2 for i, s in enumerate(sums))
    far = np.zeros(ends.size)
    np.maximum.at(far, er, d2)
    cap = np.sqrt(d2) >= np.sqrt(far[er]) - b
    n_cap = np.bincount(er[cap], weights=cnt[cap], minlength=ends.size)
    return np.stack([np.bincount(er[cap], weights=s[cap], minlength=ends.size) / n_cap for s in sums], axis=1)


def _root_at_crown(nodes: _Nodes, blk: _Blocks, xyz, reach: float) -> _Nodes:
    """A root with one child (the head) moves to the head's crown (:func:`_crown`, ``reach`` voxels:
    ``ScoopParams.crown_radius``, 0: off), and the head's chain between the crown and the neck
    joins the root (renumbered, parents still first)."""
    pos, parent, block_node = nodes.pos, nodes.parent, nodes.block_node
    n_nodes = pos.shape[0]
    if not (reach > 0 and n_nodes > 2 and np.count_nonzero(parent == 0) == 1):
        return nodes
    pos[0], merged = _crown(parent, pos, nodes.count, block_node, blk.vb, xyz, reach)
    if merged:
        keep = np.ones(n_nodes, bool)
        keep[merged] = False
        new_index = np.cumsum(keep) - 1
        new_index[~keep] = 0
        parent = np.where(parent > 0, new_index[np.maximum(parent, 0)], parent)[keep]
        block_node = np.where(block_node >= 0, new_index[np.maximum(block_node, 0)], block_node)
        pos = pos[keep]
    return _Nodes(pos, parent, block_node, None, None)


def _crown(cl_parent, pos, count, block_node, vb, xyz, reach):
    """The crown of the head (voxel units), for a root with one child, and the head's chain nodes to
    merge into the root.

    The way runs from the root into the child whose subtree holds the most voxels (the body, not a
    bump); the anchor is its point at path length ``reach`` from the seed (on a head: about the
    neck). The crown is the apex of the cap of voxels within one voxel of the farthest from the
    anchor, among the voxels within ``reach`` of the seed that belong to the nodes on the way: the
    point in the cap's direction from the anchor, as far as its farthest voxel (the cap's centroid
    would lie a voxel inside the surface). The nodes merged are those of the way before the anchor
    that have exactly one child: with the root moved to the crown they would leave its first edge
    running back across the head.

    Why: the seed is the highest voxel, which is the top of the head only while the head is upright;
    bent forward, the head's own tip along the neck's direction (the crown) lies well away from it.
    Measured from the neck, the crown is the farthest point of the head, as a limb's tip is of its
    limb (``_tips``)."""
    n = cl_parent.size
    parent = cl_parent.tolist()
    subtree = count.tolist()
    children: list[list[int]] = [[] for _ in range(n)]
    for k in range(n - 1, 0, -1):  # parents precede their children
        subtree[parent[k]] += subtree[k]
        children[parent[k]].append(k)
    seed = pos[0]
    way, k, walked = [0], 0, 0.0
    anchor = seed
    while children[k]:
        nxt = max(children[k], key=subtree.__getitem__)
        step = float(np.linalg.norm(pos[nxt] - pos[k]))
        if walked + step >= reach:  # the point of the way at path length ``reach`` from the seed
            anchor = pos[k] + (reach - walked) / step * (pos[nxt] - pos[k])
            way.append(nxt)
            break
        walked += step
        k = nxt
        way.append(k)
        anchor = pos[k]
    on_way = np.zeros(n + 2, bool)  # block_node -2 and -1 index the two extra slots: never on the way
    on_way[way] = True
    x, y, z = xyz
    pick = np.flatnonzero(z >= seed[2] - reach)  # a cheap first cut: the voxels near the seed's height
    pick = pick[np.take(np.take(on_way, block_node), np.take(vb, pick))]
    # per axis, relative to the anchor (1-D arrays: NumPy's fastest layout here)
    v = [c[pick] - a for c, a in zip(xyz, anchor)]
    from_seed = sum((c - (s - a)) ** 2 for c, s, a in zip(v, seed, anchor))
    near = from_seed <= reach * reach
    apex = _cap_apex([c[near] for c in v])
    if apex is None:  # a blob no larger than a voxel around the anchor: no direction to go
        return seed, []
    merged = []
    for k in way[1:-1]:
        if len(children[k]) != 1:
            break
        merged.append(k)
    return anchor + apex, merged


def _cap_apex(v):
    """The apex of the cap of voxels within one voxel of the farthest from an anchor, relative to
    it (voxel units): the point in the cap's mean direction as far as its farthest voxel (the cap's
    centroid would lie a voxel inside the surface). ``v``: the voxels' offsets from the anchor, one
    1-D array per axis. None when the cap has no direction (a blob no larger than a voxel)."""
    d = np.sqrt(sum(c * c for c in v))
    cap = d >= d.max() - 1.0
    toward = np.array([c[cap].mean() for c in v])
    length = float(np.linalg.norm(toward))
    return None if length == 0.0 else d.max() * toward / length


def _end_contacts(nodes: _Nodes, nb: np.ndarray) -> np.ndarray:
    """The pairs of an end node and another node whose blocks touch. A block's voxels are all one
    node's, and two blocks touch exactly when a voxel of one is a 26-neighbour of a voxel of the
    other, so these are the voxels' contacts (:func:`jaxskel.prune.voxel_contacts`), from 26 looks
    per end block instead of per voxel."""
    parent, block_node = nodes.parent, nodes.block_node
    n_nodes = parent.size
    degree = np.bincount(parent[1:], minlength=n_nodes) + (parent >= 0)
    node_ext = np.append(block_node, -1)  # the sink: no block
    at_end = np.flatnonzero(np.take(np.append(degree <= 1, False), block_node))  # -1, -2: the False
    near = np.take(node_ext, nb[at_end])
    mine = np.broadcast_to(block_node[at_end][:, None], near.shape)
    touching = near >= 0
    return node_pairs(mine[touching], near[touching], n_nodes)


def _fill_near(columns, centre, radius) -> float:
    """Share of the ball of ``radius`` around ``centre`` (both in voxels; a voxel's index is its
    centre) that the voxels fill, given as their three index columns (1-D arrays: reductions over
    the short axis of a (V, 3) array, or its strided columns, cost several times more)."""
    d2 = sum((c - a) ** 2 for c, a in zip(columns, centre))
    return float(np.count_nonzero(d2 <= radius * radius) / (4.0 / 3.0 * np.pi * radius**3))


def head_crown(graph: SkeletalGraph, node: int, grid: GridSpec, reach: float = 0.16) -> Float[np.ndarray, 3]:
    """The crown (world metres) of a head whose end node ``node`` is not the root: the apex of the
    cap of the hull's voxels within one voxel of the farthest from the anchor, among those within
    ``reach`` metres of the node, where the anchor is the point ``reach`` along the graph from the
    node towards the root (on a head: about the neck). The root's own crown (``_crown``) keeps to
    the voxels of the head's nodes; this one takes every voxel of the graph, whichever node scooped
    it.

    Why: when a raised hand is the highest voxel and its arm lies against the head, the arm's scoops
    take in the top of the head, and the head's end node is what is left, a remnant below the top.
    Measured from the neck, the top of the head is still the head's farthest point. Returns the
    node's own position when the graph has no voxels or ``reach`` is 0.
    """
    node = int(node)
    here = graph.positions[node]
    if reach <= 0 or graph.voxels.shape[0] == 0:
        return here
    k, walked, anchor = node, 0.0, here
    while graph.parent[k] >= 0:
        up = int(graph.parent[k])
        step = float(np.linalg.norm(graph.positions[up] - graph.positions[k]))
        if walked + step >= reach:
            anchor = graph.positions[k] + (reach - walked) / step * (graph.positions[up] - graph.positions[k])
            break
        walked += step
        k = up
        anchor = graph.positions[k]
    vs = grid.voxel_size
    # per axis, in voxels (1-D arrays: NumPy's fastest layout here)
    at = (here - np.asarray(grid.origin)) / vs - 0.5  # the node, in voxel indices
    zero = (anchor - np.asarray(grid.origin)) / vs - 0.5
    columns = [graph.voxels[:, i].astype(np.float64) for i in range(3)]
    near = sum((c - a) ** 2 for c, a in zip(columns, at)) <= (reach / vs) ** 2
    v = [c[near] - a for c, a in zip(columns, zero)]
    apex = _cap_apex(v) if v[0].size else None
    return here if apex is None else anchor + vs * apex
