"""The skeletal graph: a tree of nodes in world metres, and its padded fixed-size form.

Node 0 is the root: the scooping seed's node (the highest occupied voxel; for a root with one child,
the head, the tip of its branch: the crown, even when the head is bent; see ``jaxskel.scoop``).

``SkeletalGraph`` is the NumPy form that ``scoop_skeleton`` returns and ``prune_graph`` (in
``jaxskel.prune``) cleans; ``SkeletalGraph.to_padded`` gives the fixed-size ``PaddedGraph`` (JAX
arrays) that the jitted stages take, and ``SkeletalGraph.from_padded`` goes back.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxskel.errors import InputError, describe_array


class PaddedGraph(NamedTuple):
    """A skeletal graph padded to ``M`` nodes for the jitted stages (a pytree).

    Edges are ``(i, parent[i])`` for every real node ``i`` with ``parent[i] >= 0``. Padding rows have
    ``mask`` False, ``parent`` -1 and zero position and radius. Node 0 is the root.
    """

    positions: Float[Array, "M 3"]
    parent: Int[Array, M]
    mask: Bool[Array, M]
    radius: Float[Array, M]


# The padded size the jitted stages use unless told otherwise: the paper's graphs have about 10^2
# nodes (§3), so 256 leaves room for noisy hulls while keeping the JAX arrays small.
DEFAULT_MAX_NODES = 256


def _readonly(a, dtype) -> np.ndarray:
    """A read-only view of ``a`` as ``dtype`` (no copy when it already is one; the caller's array
    keeps its own flags)."""
    view = np.asarray(a, dtype=dtype).view()
    view.setflags(write=False)
    return view


@dataclasses.dataclass(frozen=True, eq=False)
class SkeletalGraph:
    """A skeletal graph: a tree of ``N`` nodes, node 0 the root (the scooping seed's node, the head).

    Attributes:
        positions: ``(N, 3)`` float64, node positions in world metres.
        parent: ``(N,)`` int64, parent node of each node; -1 for the root (node 0) only. The
            edges are ``(i, parent[i])``. ``scoop_skeleton`` and ``prune_graph`` number the nodes so
            that ``parent[i] < i``; other producers need only give a tree rooted at 0.
        radius: ``(N,)`` float64, metres: the scoop distance of each node (distance from the node to
            the farthest voxel of the cluster it scooped), a measure of the local body thickness.
        voxels: ``(V, 3)`` int64 grid indices of the voxels the graph was built from (those of the
            component holding the seed); ``(0, 3)`` when unknown (e.g. after ``from_padded``).
        node_of_voxel: ``(V,)`` int64, the node that scooped each voxel of ``voxels``; -1 for voxels
            that were dropped as part of a too-small frontier component.
        end_contacts: ``(K, 2)`` int64, the pairs ``(e, j)`` of an end node ``e`` and another node
            ``j`` with a voxel of ``j`` a 26-neighbour of a voxel of ``e``, each pair once (both
            orders when both are end nodes); ``(0, 2)`` when not given. ``scoop_skeleton`` finds them
            on its blocks at a fraction of the voxels' cost (:func:`jaxskel.prune.voxel_contacts`,
            which :func:`jaxskel.prune.cut_gaps` uses without them).

    Arrays are stored read-only. Derived quantities (``degree``, ``end_nodes``, ...) are computed on
    demand.
    """

    positions: Float[np.ndarray, "N 3"]
    parent: Int[np.ndarray, N]
    radius: Float[np.ndarray, N]
    voxels: Int[np.ndarray, "V 3"] = dataclasses.field(default_factory=lambda: np.zeros((0, 3), np.int64))
    node_of_voxel: Int[np.ndarray, V] = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    end_contacts: Int[np.ndarray, "K 2"] = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int64))

    def __post_init__(self):
        positions = _readonly(self.positions, np.float64)
        parent = _readonly(self.parent, np.int64)
        radius = _readonly(self.radius, np.float64)
        voxels = _readonly(self.voxels, np.int64).reshape(-1, 3)
        node_of_voxel = _readonly(self.node_of_voxel, np.int64).reshape(-1)
        contacts = _readonly(self.end_contacts, np.int64)
        n = positions.shape[0]
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise InputError(f"SkeletalGraph.positions: expected an (N, 3) array, got {describe_array(self.positions)}")
        if parent.shape != (n,) or radius.shape != (n,):
            raise InputError(
                f"SkeletalGraph: parent and radius must have shape ({n},) like positions, got "
                f"parent {describe_array(self.parent)}, radius {describe_array(self.radius)}"
            )
        if not np.all(np.isfinite(positions)) or not np.all(np.isfinite(radius)):
            raise InputError("SkeletalGraph: positions and radius must be finite")
        if node_of_voxel.shape[0] != voxels.shape[0]:
            raise InputError(
                f"SkeletalGraph: node_of_voxel must have one entry per voxel ({voxels.shape[0]}), got "
                f"{describe_array(self.node_of_voxel)}"
            )
        if n > 0:
            _check_tree(parent)
        if node_of_voxel.size and (node_of_voxel.min() < -1 or node_of_voxel.max() >= n):
            raise InputError(
                f"SkeletalGraph.node_of_voxel: expected values in [-1, {n}), got "
                f"[{node_of_voxel.min()}, {node_of_voxel.max()}]"
            )
        if contacts.size == 0:
            contacts = contacts.reshape(0, 2)
        if contacts.ndim != 2 or contacts.shape[1] != 2:
            raise InputError(
                f"SkeletalGraph.end_contacts: expected a (K, 2) array of node pairs, got "
                f"{describe_array(self.end_contacts)}"
            )
        if contacts.size and (contacts.min() < 0 or contacts.max() >= n or np.any(contacts[:, 0] == contacts[:, 1])):
            raise InputError(f"SkeletalGraph.end_contacts: expected pairs of two different nodes in [0, {n})")
        for name, value in (
            ("positions", positions),
            ("parent", parent),
            ("radius", radius),
            ("voxels", voxels),
            ("node_of_voxel", node_of_voxel),
            ("end_contacts", contacts),
        ):
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ structure
    @property
    def n_nodes(self) -> int:
        return int(self.positions.shape[0])

    def __len__(self) -> int:
        return self.n_nodes

    def degree(self) -> Int[np.ndarray, N]:
        """Number of edges at each node (children plus the parent link)."""
        has_parent = self.parent >= 0
        return np.bincount(self.parent[has_parent], minlength=self.n_nodes) + has_parent

    def end_nodes(self) -> Int[np.ndarray, E]:
        """Nodes of degree <= 1, in increasing index. The root is one when it has one child (the head);
        a graph of a single node has that node as its only end node."""
        return np.flatnonzero(self.degree() <= 1)

    def branch_nodes(self) -> Int[np.ndarray, E]:
        """Nodes of degree >= 3, in increasing index."""
        return np.flatnonzero(self.degree() >= 3)

    def edges(self) -> Int[np.ndarray, "E 2"]:
        """``(child, parent)`` node pairs, one per non-root node, in increasing child index."""
        child = np.flatnonzero(self.parent >= 0)
        return np.stack([child, self.parent[child]], axis=1)

    def edge_lengths(self) -> Float[np.ndarray, E]:
        """Euclidean length (metres) of each edge of ``edges()``."""
        e = self.edges()
        return np.linalg.norm(self.positions[e[:, 0]] - self.positions[e[:, 1]], axis=1)

    def depth_order(self) -> Int[np.ndarray, N]:
        """The nodes ordered so that every parent comes before its children."""
        if np.all(self.parent[1:] < np.arange(1, self.n_nodes)):
            return np.arange(self.n_nodes)
        return np.argsort(_depths(self.parent), kind="stable")

    def root_distances(self) -> Float[np.ndarray, N]:
        """Path length (metres, along the edges) from the root to every node."""
        dist = np.zeros(self.n_nodes)
        step = np.zeros(self.n_nodes)
        child = self.parent >= 0
        step[child] = np.linalg.norm(self.positions[child] - self.positions[self.parent[child]], axis=1)
        for i in self.depth_order()[1:]:
            dist[i] = dist[self.parent[i]] + step[i]
        return dist

    def path(self, a: int | np.integer, b: int | np.integer) -> Int[np.ndarray, P]:
        """Nodes on the tree path from ``a`` to ``b`` (both included)."""
        a, b = self._node(a, "a"), self._node(b, "b")
        up_a, up_b = self._ancestors(a), self._ancestors(b)
        common = set(up_a) & set(up_b)
        lca_a = next(i for i, v in enumerate(up_a) if v in common)
        lca_b = up_b.index(up_a[lca_a])
        return np.array(up_a[: lca_a + 1] + up_b[:lca_b][::-1], dtype=np.int64)

    def path_length(self, a: int | np.integer, b: int | np.integer) -> float:
        """Length (metres) of the tree path between nodes ``a`` and ``b``: the geodesic distance of
        the paper's §3.2 (accumulated Euclidean distances between the nodes along the path)."""
        p = self.path(a, b)
        return float(np.linalg.norm(np.diff(self.positions[p], axis=0), axis=1).sum())

    def _node(self, i, name: str) -> int:
        if not (0 <= int(i) < self.n_nodes):
            raise InputError(f"SkeletalGraph.path: node {name}={i} is out of range for a graph of {self.n_nodes} nodes")
        return int(i)

    def _ancestors(self, i: int) -> list[int]:
        out = [i]
        while self.parent[out[-1]] >= 0:
            out.append(int(self.parent[out[-1]]))
        return out

    # ------------------------------------------------------------------ padded form
    def to_padded(self, max_nodes: int = DEFAULT_MAX_NODES) -> PaddedGraph:
        """The graph as a ``PaddedGraph`` of ``max_nodes`` rows (JAX arrays: float32 positions and
        radius, int32 parent, bool mask). Real nodes keep their indices ``0..N-1``; rows ``N..`` are
        padding. Raises ``InputError`` if the graph has more than ``max_nodes`` nodes."""
        import jax.numpy as jnp

        max_nodes = int(max_nodes)
        n = self.n_nodes
        if max_nodes < 1:
            raise InputError(f"to_padded: max_nodes must be a positive integer, got {max_nodes}")
        if n > max_nodes:
            raise InputError(
                f"to_padded: the graph has {n} nodes, more than max_nodes={max_nodes}; prune it first "
                f"(prune_graph) or pass a larger max_nodes"
            )
        positions = np.zeros((max_nodes, 3), np.float32)
        positions[:n] = self.positions
        parent = np.full(max_nodes, -1, np.int32)
        parent[:n] = self.parent
        mask = np.zeros(max_nodes, bool)
        mask[:n] = True
        radius = np.zeros(max_nodes, np.float32)
        radius[:n] = self.radius
        return PaddedGraph(jnp.asarray(positions), jnp.asarray(parent), jnp.asarray(mask), jnp.asarray(radius))

    @classmethod
    def from_padded(cls, padded: PaddedGraph) -> SkeletalGraph:
        """The graph of a ``PaddedGraph``: its masked rows, renumbered in row order (so a graph from
        ``to_padded`` comes back with the same indices). Voxels are not part of the padded form, so
        the result has none. Raises ``InputError`` if a real node's parent is a padding row."""
        positions = np.asarray(padded.positions, dtype=np.float64)
        parent = np.asarray(padded.parent, dtype=np.int64)
        mask = np.asarray(padded.mask, dtype=bool)
        radius = np.asarray(padded.radius, dtype=np.float64)
        m = mask.shape[0]
        if positions.shape != (m, 3) or parent.shape != (m,) or radius.shape != (m,):
            raise InputError(
                f"from_padded: expected positions (M,3), parent (M,), mask (M,), radius (M,); got "
                f"{describe_array(padded.positions)}, {describe_array(padded.parent)}, "
                f"{describe_array(padded.mask)}, {describe_array(padded.radius)}"
            )
        real = np.flatnonzero(mask)
        new_index = np.full(m + 1, -1, np.int64)  # the extra slot maps parent -1 to -1
        new_index[real] = np.arange(real.size)
        par = parent[real]
        if np.any((par < -1) | (par >= m)):
            raise InputError(f"from_padded: parent indices must lie in [-1, {m}), got {par.min()}..{par.max()}")
        new_parent = new_index[par]
        if np.any((par >= 0) & (new_parent < 0)):
            bad = real[(par >= 0) & (new_parent < 0)][0]
            raise InputError(f"from_padded: node {bad} has parent {parent[bad]}, which is a padding row (mask False)")
        return cls(positions[real], new_parent, radius[real])


def _depths(parent: np.ndarray) -> np.ndarray:
    """Depth of every node of a parent array (pointer doubling); -1 where a node is on a cycle."""
    n = parent.shape[0]
    depth = (parent >= 0).astype(np.int64)
    jump = parent.copy()
    for _ in range(max(1, int(np.ceil(np.log2(n + 1))) + 1)):
        live = jump >= 0
        if not live.any():
            return depth
        depth[live] += depth[jump[live]]
        jump[live] = jump[jump[live]]
    depth[jump >= 0] = -1
    return depth


def _check_tree(parent: np.ndarray) -> None:
    n = parent.shape[0]
    if parent[0] != -1:
        raise InputError(f"SkeletalGraph.parent: node 0 must be the root (parent -1), got parent[0]={parent[0]}")
    if n > 1:
        rest = parent[1:]
        bad = np.flatnonzero((rest < 0) | (rest >= n))
        if bad.size:
            i = bad[0] + 1
            raise InputError(
                f"SkeletalGraph.parent: node {i} has parent {parent[i]}; every node but the root "
                f"needs a parent in [0, {n})"
            )
        if np.any(rest >= np.arange(1, n)) and np.any(_depths(parent) < 0):
            raise InputError("SkeletalGraph.parent: the parent links contain a cycle (not a tree rooted at node 0)")
