"""The skeletal graph: a tree of nodes in world metres, its padded fixed-size form, and pruning.

Node 0 is the root: the scooping seed's node (the highest occupied voxel; for a root with one child,
the head, the tip of its branch: the crown, even when the head is bent; see ``jaxskel.scoop``).

``SkeletalGraph`` is the NumPy form that ``scoop_skeleton`` returns and ``prune_graph`` cleans;
``SkeletalGraph.to_padded`` gives the fixed-size ``PaddedGraph`` (JAX arrays) that the jitted stages
take, and ``SkeletalGraph.from_padded`` goes back.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxskel.errors import InputError, describe_array
from jaxskel.grid import NEIGHBOURS_26


class PaddedGraph(NamedTuple):
    """A skeletal graph padded to ``M`` nodes for the jitted stages (a pytree).

    Edges are ``(i, parent[i])`` for every real node ``i`` with ``parent[i] >= 0``. Padding rows have
    ``mask`` False, ``parent`` -1 and zero position and radius. Node 0 is the root.
    """

    positions: Float[Array, "M 3"]
    parent: Int[Array, "M"]
    mask: Bool[Array, "M"]
    radius: Float[Array, "M"]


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
            on its blocks at a fraction of the voxels' cost (:func:`voxel_contacts`, which
            :func:`cut_gaps` uses without them).

    Arrays are stored read-only. Derived quantities (``degree``, ``end_nodes``, ...) are computed on
    demand.
    """

    positions: Float[np.ndarray, "N 3"]
    parent: Int[np.ndarray, "N"]
    radius: Float[np.ndarray, "N"]
    voxels: Int[np.ndarray, "V 3"] = dataclasses.field(default_factory=lambda: np.zeros((0, 3), np.int64))
    node_of_voxel: Int[np.ndarray, "V"] = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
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
                f"parent {describe_array(self.parent)}, radius {describe_array(self.radius)}")
        if not np.all(np.isfinite(positions)) or not np.all(np.isfinite(radius)):
            raise InputError("SkeletalGraph: positions and radius must be finite")
        if node_of_voxel.shape[0] != voxels.shape[0]:
            raise InputError(
                f"SkeletalGraph: node_of_voxel must have one entry per voxel ({voxels.shape[0]}), got "
                f"{describe_array(self.node_of_voxel)}")
        if n > 0:
            _check_tree(parent)
        if node_of_voxel.size and (node_of_voxel.min() < -1 or node_of_voxel.max() >= n):
            raise InputError(f"SkeletalGraph.node_of_voxel: expected values in [-1, {n}), got "
                             f"[{node_of_voxel.min()}, {node_of_voxel.max()}]")
        if contacts.size == 0:
            contacts = contacts.reshape(0, 2)
        if contacts.ndim != 2 or contacts.shape[1] != 2:
            raise InputError(f"SkeletalGraph.end_contacts: expected a (K, 2) array of node pairs, got "
                             f"{describe_array(self.end_contacts)}")
        if contacts.size and (contacts.min() < 0 or contacts.max() >= n or np.any(contacts[:, 0] == contacts[:, 1])):
            raise InputError(f"SkeletalGraph.end_contacts: expected pairs of two different nodes in [0, {n})")
        for name, value in (("positions", positions), ("parent", parent), ("radius", radius),
                            ("voxels", voxels), ("node_of_voxel", node_of_voxel), ("end_contacts", contacts)):
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ structure
    @property
    def n_nodes(self) -> int:
        return int(self.positions.shape[0])

    def __len__(self) -> int:
        return self.n_nodes

    def degree(self) -> Int[np.ndarray, "N"]:
        """Number of edges at each node (children plus the parent link)."""
        has_parent = self.parent >= 0
        return np.bincount(self.parent[has_parent], minlength=self.n_nodes) + has_parent

    def end_nodes(self) -> Int[np.ndarray, "E"]:
        """Nodes of degree <= 1, in increasing index. The root is one when it has one child (the head);
        a graph of a single node has that node as its only end node."""
        return np.flatnonzero(self.degree() <= 1)

    def branch_nodes(self) -> Int[np.ndarray, "E"]:
        """Nodes of degree >= 3, in increasing index."""
        return np.flatnonzero(self.degree() >= 3)

    def edges(self) -> Int[np.ndarray, "E 2"]:
        """``(child, parent)`` node pairs, one per non-root node, in increasing child index."""
        child = np.flatnonzero(self.parent >= 0)
        return np.stack([child, self.parent[child]], axis=1)

    def edge_lengths(self) -> Float[np.ndarray, "E"]:
        """Euclidean length (metres) of each edge of ``edges()``."""
        e = self.edges()
        return np.linalg.norm(self.positions[e[:, 0]] - self.positions[e[:, 1]], axis=1)

    def depth_order(self) -> Int[np.ndarray, "N"]:
        """The nodes ordered so that every parent comes before its children."""
        if np.all(self.parent[1:] < np.arange(1, self.n_nodes)):
            return np.arange(self.n_nodes)
        return np.argsort(_depths(self.parent), kind="stable")

    def root_distances(self) -> Float[np.ndarray, "N"]:
        """Path length (metres, along the edges) from the root to every node."""
        dist = np.zeros(self.n_nodes)
        step = np.zeros(self.n_nodes)
        child = self.parent >= 0
        step[child] = np.linalg.norm(self.positions[child] - self.positions[self.parent[child]], axis=1)
        for i in self.depth_order()[1:]:
            dist[i] = dist[self.parent[i]] + step[i]
        return dist

    def path(self, a: int | np.integer, b: int | np.integer) -> Int[np.ndarray, "P"]:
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
                f"(prune_graph) or pass a larger max_nodes")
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
    def from_padded(cls, padded: PaddedGraph) -> "SkeletalGraph":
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
                f"{describe_array(padded.mask)}, {describe_array(padded.radius)}")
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
            raise InputError(f"SkeletalGraph.parent: node {i} has parent {parent[i]}; every node but the root "
                             f"needs a parent in [0, {n})")
        if np.any(rest >= np.arange(1, n)) and np.any(_depths(parent) < 0):
            raise InputError("SkeletalGraph.parent: the parent links contain a cycle (not a tree rooted at node 0)")


# ---------------------------------------------------------------------------------------- pruning
# Defaults of prune_graph; see its docstring for what each does.
PRUNE_FACTOR = 2.5
PRUNE_MIN_LENGTH = 0.06  # metres, 4 voxels of 15 mm
PRUNE_MIN_END_NODES = 5  # the template's end nodes: head, two hands, two feet
PRUNE_RISE_WEIGHT = 0.5
PRUNE_UPPER_BODY = 0.65
PRUNE_CUT_WEIGHT = 0.1  # metres off the rank of an end at a cut loop
PRUNE_CUT_GAP = 0.4  # metres along the graph between the two sides of a cut


def voxel_contacts(graph: SkeletalGraph, nodes) -> Int[np.ndarray, "K 2"]:
    """The pairs ``(a, j)`` of a node ``a`` of ``nodes`` and another node ``j`` with a voxel of one a
    26-neighbour of a voxel of the other (voxels of node -1, dropped by scooping, belong to no node),
    from ``graph.voxels``, sorted, each once: the reference for the end contacts that
    ``scoop_skeleton`` finds on its blocks. ``(0, 2)`` without voxels."""
    nodes = np.asarray(nodes, dtype=np.int64)
    nov = graph.node_of_voxel
    n = graph.n_nodes
    if graph.voxels.shape[0] == 0 or nodes.size == 0:
        return np.zeros((0, 2), np.int64)
    # Linear indices into the voxels' bounding box, one voxel of margin (column by column: a
    # reduction over the short axis of the (V, 3) array costs ten times more).
    columns = [graph.voxels[:, i] for i in range(3)]
    lows = [int(c.min()) - 1 for c in columns]
    dims = [int(c.max()) - low + 2 for c, low in zip(columns, lows)]
    strides = np.array([dims[1] * dims[2], dims[2], 1])
    linear = sum((c - low) * stride for c, low, stride in zip(columns, lows, strides))
    owner = np.full(dims[0] * dims[1] * dims[2], -1, np.int64)
    owner[linear] = nov
    wanted = np.zeros(n + 1, bool)  # the last entry: node -1
    wanted[nodes] = True
    at = np.flatnonzero(wanted[nov])
    other = owner[linear[at][:, None] + NEIGHBOURS_26 @ strides]
    mine = np.broadcast_to(nov[at][:, None], other.shape)
    touching = (other >= 0) & (other != mine)
    return node_pairs(mine[touching], other[touching], n)


def node_pairs(a: Int[np.ndarray, "P"], b: Int[np.ndarray, "P"], n: int) -> Int[np.ndarray, "K 2"]:
    """The distinct pairs ``(a[i], b[i])`` with ``a[i] != b[i]`` (nodes below ``n``), sorted."""
    differ = a != b
    keys = a[differ] * n + b[differ]
    if n <= 1024:  # a table of all pairs is cheaper than sorting the (many repeated) keys
        seen = np.zeros(n * n, bool)
        seen[keys] = True
        keys = np.flatnonzero(seen)
    else:
        keys = np.unique(keys)
    return np.stack([keys // n, keys % n], axis=1)


def _ancestors_and_depths(parent: np.ndarray, step: np.ndarray):
    """For a tree of ``parent`` pointers (-1 at the root) and parent-edge lengths ``step``: the
    (N, N) ancestor table (``anc[i, j]``: j is i or an ancestor of i) and each node's path length
    from the root, by pointer jumping (log2 of the depth passes, no loop over nodes)."""
    n = parent.size
    jump = np.where(parent >= 0, parent, np.arange(n))
    anc = np.eye(n, dtype=bool)
    anc[np.arange(n), jump] = True
    dist = step.copy()
    while True:  # invariant: anc[i] holds the path from i to jump[i], dist[i] its length
        further = jump[jump]
        if np.array_equal(further, jump):
            return anc, dist
        anc |= anc[jump]
        dist = dist + dist[jump]
        jump = further


def cut_gaps(graph: SkeletalGraph, ends) -> Float[np.ndarray, "E"]:
    """For each node of ``ends``: the longest path along the graph (metres) from it to a node whose
    voxels touch its own (26-neighbours). Scooping cuts each loop of the hull (a hand on the hip, a
    forearm against the face) where its two fronts meet, and the nodes on the two sides of the cut
    touch in the voxels but lie far apart along the tree; at a limb's own tip the touching nodes
    are its neighbours along the branch. The touching pairs are ``graph.end_contacts`` when given
    and ``ends`` are end nodes, else :func:`voxel_contacts`; zeros when the graph has no voxels
    either (e.g. ``from_padded``)."""
    ends = np.asarray(ends, dtype=np.int64)
    gaps = np.zeros(ends.size)
    if ends.size == 0:
        return gaps
    n = graph.n_nodes
    given = graph.end_contacts
    # the given contacts hold those of end nodes only
    if given.shape[0] and np.all(graph.degree()[ends] <= 1):
        contacts = given
    else:
        contacts = voxel_contacts(graph, ends)
    slot = np.full(n, -1, np.int64)
    slot[ends] = np.arange(ends.size)
    keep = slot[contacts[:, 0]] >= 0
    if not keep.any():
        return gaps
    first, second = contacts[keep, 0], contacts[keep, 1]
    # tree path lengths through the lowest common ancestor, the deepest node both paths to the root share
    step = np.zeros(n)
    child = graph.parent >= 0
    step[child] = np.linalg.norm(graph.positions[child] - graph.positions[graph.parent[child]], axis=1)
    anc, dist = _ancestors_and_depths(graph.parent, step)
    common = np.where(anc[first] & anc[second], dist, -np.inf).max(axis=1)
    np.maximum.at(gaps, slot[first], dist[first] + dist[second] - 2.0 * common)
    return gaps


def prune_graph(
    graph: SkeletalGraph,
    prune_factor: float = PRUNE_FACTOR,
    min_length: float = PRUNE_MIN_LENGTH,
    min_end_nodes: int = PRUNE_MIN_END_NODES,
    rise_weight: float = PRUNE_RISE_WEIGHT,
    upper_body: float = PRUNE_UPPER_BODY,
    cut_weight: float = PRUNE_CUT_WEIGHT,
    cut_gap: float = PRUNE_CUT_GAP,
) -> SkeletalGraph:
    """Remove short end branches, one at a time, until none is left (paper §3.1, "a pruning step is
    used to remove very short branches").

    An end branch runs from an end node (degree 1, not the root) up to the nearest junction, a node
    of degree >= 3. Its length is the path length along the edges (metres). It is short when

        length < max(min_length, prune_factor * radius[junction])

    i.e. shorter than ``prune_factor`` times the local body thickness at the junction (the junction's
    scoop radius: a bump on the torso may be longer than one on an arm), and never shorter than
    ``min_length`` metres. At each step the short branch of lowest rank is removed (its nodes, not
    the junction), then degrees and lengths are recomputed, so a junction left with degree 2 joins
    the two remaining branches into one longer branch. The rank is the branch's length, plus
    ``rise_weight`` times the height its end rises above the junction (negative when it hangs
    below) where the junction lies on the upper body: higher than ``upper_body`` times the root's
    height above the graph's lowest node (z is up). Why: when tucked arms merge with the chest into
    one blob, the blob's hands and elbows are all short branches of similar length (0.2-0.35 m), and
    the elbows are a little longer; but the elbows hang down from the blob and the hands, held up
    to the face or chest, rise from it. ``rise_weight=0`` ranks by length alone (the paper's
    "remove very short branches"). Below the hips the rank is the length: where a foot splits at
    the ankle, the real foot is the branch that points down. Last, ``cut_weight`` metres come off
    the rank of an end node at a cut loop: one whose voxels touch those of a node more than
    ``cut_gap`` metres away along the graph (:func:`cut_gaps`). Why: an arm whose hand rests on the
    hip or whose forearm lies against the chest forms a loop in the hull, and scooping cuts it where
    its two fronts meet, often at the elbow, leaving a stub there that imitates a hand. (A hand held
    to the face is a cut end too; measured, the rule gains more frames than it loses.) A graph
    without voxels (``from_padded``) is ranked without it. Rules:

    - a branch that reaches the root without meeting a junction (the root's branch, e.g. the head
      down to the shoulders, or the whole of a chain) is never pruned;
    - pruning stops once the graph has ``min_end_nodes`` end nodes (the root counts when it has
      degree 1), so that a short but real limb is not pruned below the template's five end nodes
      (head, hands, feet); pass 0 to prune purely by length.

    The default factor: on a limb of cross-section radius R the scoop radius of a node is about
    1.5 R, so the threshold is about 3.75 R from the junction node on the axis: a branch reaching
    less than about 2.7 R out of the surface is short (a twin prong at a hand, 10-15 cm). On the
    chest blob of tucked arms (scoop radius about 0.29 m) it is about 0.7 m, so every arm branch
    there is short and the rank, not the threshold, decides which go; the legs (about 1 m from a
    hip junction of radius 0.2-0.25 m) are never short. The default gate ``upper_body`` = 0.65
    lies above the hips (about 0.53 of the height) and below the shoulders (about 0.82): a hand
    hanging by the thigh, whose branch leaves the body at the hip, is ranked by its length and not
    pruned for hanging below its junction.

    Args:
        graph: the graph to prune (unchanged).
        prune_factor: threshold as a multiple of the junction's radius (default 2.5).
        min_length: the smallest threshold, metres (default 0.06, four 15 mm voxels).
        min_end_nodes: pruning never leaves fewer end nodes than this (default 5).
        rise_weight: weight of a branch's rise above its junction in the removal order (default
            0.5; 0: shortest first).
        upper_body: junctions higher than this fraction of the root's height above the lowest node
            rank their branches by rise as well (default 0.65).
        cut_weight: metres taken off the rank of an end node at a cut loop (default 0.1; 0: off).
        cut_gap: an end is at a cut loop when its voxels touch a node more than this far along the
            graph (default 0.4 m).

    Returns:
        A new ``SkeletalGraph``: the remaining nodes renumbered in their old order (``parent[i] < i``
        is kept when it held), with the voxels of removed nodes given to the junction they hung from.
    """
    if not (np.isfinite(prune_factor) and prune_factor >= 0):
        raise InputError(f"prune_graph: prune_factor must be a finite number >= 0, got {prune_factor!r}")
    if not (np.isfinite(min_length) and min_length >= 0):
        raise InputError(f"prune_graph: min_length must be a finite number of metres >= 0, got {min_length!r}")
    if int(min_end_nodes) != min_end_nodes or min_end_nodes < 0:
        raise InputError(f"prune_graph: min_end_nodes must be an integer >= 0, got {min_end_nodes!r}")
    if not (np.isfinite(rise_weight) and rise_weight >= 0):
        raise InputError(f"prune_graph: rise_weight must be a finite number >= 0, got {rise_weight!r}")
    if not (np.isfinite(upper_body) and 0 <= upper_body <= 1):
        raise InputError(f"prune_graph: upper_body must be a fraction in [0, 1], got {upper_body!r}")
    if not (np.isfinite(cut_weight) and cut_weight >= 0):
        raise InputError(f"prune_graph: cut_weight must be a finite number of metres >= 0, got {cut_weight!r}")
    if not (np.isfinite(cut_gap) and cut_gap >= 0):
        raise InputError(f"prune_graph: cut_gap must be a finite number of metres >= 0, got {cut_gap!r}")
    n = graph.n_nodes
    if n <= 2:
        return graph
    parent = graph.parent.tolist()
    step = np.zeros(n)
    step[1:] = np.linalg.norm(graph.positions[1:] - graph.positions[graph.parent[1:]], axis=1)
    step = step.tolist()
    radius = graph.radius.tolist()
    height = graph.positions[:, 2].tolist()
    lowest = min(height)
    upper_from = lowest + upper_body * (height[0] - lowest)
    degree = graph.degree().tolist()
    alive = [True] * n
    owner = list(range(n))  # removed node -> the junction its branch hung from
    ends = {i for i in range(1, n) if degree[i] == 1}
    n_ends = len(ends) + (degree[0] <= 1)
    at_cut = dict.fromkeys(ends, 0.0)
    if cut_weight > 0 and n_ends > min_end_nodes:
        listed = sorted(ends)
        at_cut.update(zip(listed, np.where(cut_gaps(graph, listed) > cut_gap, cut_weight, 0.0).tolist()))

    while n_ends > min_end_nodes:
        best = None
        for e in ends:
            length, j = 0.0, e
            while True:
                length += step[j]
                j = parent[j]
                if j == 0 or degree[j] >= 3:
                    break
            if degree[j] < 3:  # reached the root without a junction: the root's branch
                continue
            if length < max(min_length, prune_factor * radius[j]):
                rank = length + rise_weight * (height[e] - height[j]) if height[j] > upper_from else length
                rank -= at_cut[e]
                if best is None or rank < best[0]:
                    best = (rank, e, j)
        if best is None:
            break
        _, e, junction = best
        j = e
        while j != junction:
            alive[j] = False
            owner[j] = junction
            j = parent[j]
        degree[junction] -= 1  # stays >= 2: the junction never becomes an end node
        ends.discard(e)
        n_ends -= 1

    if all(alive):
        return graph
    return _without(graph, np.asarray(alive), np.array(owner))


def drop_branch(graph: SkeletalGraph, end: int | np.integer) -> SkeletalGraph:
    """The graph without the end branch of ``end`` (an end node, not the root): its nodes from
    ``end`` up to the nearest junction (degree >= 3), the junction kept and given their voxels, as
    one step of :func:`prune_graph` removes them. Raises ``InputError`` when ``end`` is no end node
    or its branch reaches the root without a junction (the root's own branch)."""
    n = graph.n_nodes
    degree = graph.degree()
    if isinstance(end, bool) or not (0 < int(end) < n) or degree[int(end)] != 1:
        raise InputError(f"drop_branch: end must be an end node of the graph other than the root, got {end!r}")
    alive = np.ones(n, dtype=bool)
    owner = np.arange(n)
    j = int(end)
    branch = []
    while True:
        branch.append(j)
        j = int(graph.parent[j])
        if j == 0 or degree[j] >= 3:
            break
    if degree[j] < 3:
        raise InputError(f"drop_branch: node {end} ends the root's own branch (no junction between it and the root)")
    alive[branch] = False
    owner[branch] = j
    return _without(graph, alive, owner)


def _without(graph: SkeletalGraph, alive: np.ndarray, owner: np.ndarray) -> SkeletalGraph:
    """``graph`` with only the ``alive`` nodes, renumbered in their old order; a removed node's
    voxels and contacts go to ``owner[node]`` (resolved through removed owners)."""
    n = graph.n_nodes
    keep = np.flatnonzero(alive)
    new_index = np.full(n, -1, np.int64)
    new_index[keep] = np.arange(keep.size)
    owner_arr = owner
    for _ in range(n):  # resolve chains: a junction may itself have been removed later
        nxt = owner_arr[owner_arr]
        if np.array_equal(nxt, owner_arr):
            break
        owner_arr = nxt
    old_parent = graph.parent[keep]
    new_parent = np.where(old_parent >= 0, new_index[np.maximum(old_parent, 0)], -1)
    nov = graph.node_of_voxel
    # one gather through the composed table; its extra last entry maps nov -1 (no node) to -1
    new_nov = np.append(new_index[owner_arr], -1)[nov] if nov.size else nov
    contacts = graph.end_contacts
    if contacts.shape[0]:
        # the remaining end nodes' contacts; a removed node's pass to the junction that takes its voxels
        contacts = contacts[alive[contacts[:, 0]]]
        contacts = node_pairs(new_index[contacts[:, 0]], new_index[owner_arr[contacts[:, 1]]], keep.size)
    return SkeletalGraph(graph.positions[keep], new_parent, graph.radius[keep], graph.voxels, new_nov, contacts)
